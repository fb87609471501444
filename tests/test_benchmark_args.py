"""The benchmarks' option types (benchmarks/bench_args.py): counts and durations in range."""

import argparse
import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_args.py"
_SPEC = importlib.util.spec_from_file_location("bench_args", _PATH)
assert _SPEC is not None and _SPEC.loader is not None
bench_args = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(bench_args)


@pytest.mark.parametrize(
    ("kind", "text", "value"),
    [
        ("positive_int", "3", 3),
        ("non_negative_int", "0", 0),
        ("positive_float", "0.5", 0.5),
    ],
)
def test_values_in_range_are_parsed(kind, text, value):
    assert getattr(bench_args, kind)(text) == value


@pytest.mark.parametrize(
    ("kind", "text"),
    [
        ("positive_int", "0"),
        ("positive_int", "-2"),
        ("positive_int", "1.5"),
        ("non_negative_int", "-1"),
        ("positive_float", "0"),
        ("positive_float", "nan"),
        ("positive_float", "inf"),
        ("positive_float", "x"),
    ],
)
def test_values_out_of_range_are_argparse_errors(kind, text):
    with pytest.raises(argparse.ArgumentTypeError, match="must be"):
        getattr(bench_args, kind)(text)
