"""Argparse types of the benchmarks' options: counts and durations in range."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def _int_at_least(least: int) -> Callable[[str], int]:
    """An argparse type: an integer >= ``least`` (argparse names the option on an error)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < least:
            raise argparse.ArgumentTypeError(f"must be an integer >= {least}, got {text!r}")
        return value

    return parse


#: An integer >= 1 (counts: steps, agents, worlds, repeats).
positive_int = _int_at_least(1)
#: An integer >= 0 (warm-up steps, a batch of 0 meaning none).
non_negative_int = _int_at_least(0)


def positive_float(text: str) -> float:
    """A finite number > 0 (argparse names the option on an error)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {value}")
    return value
