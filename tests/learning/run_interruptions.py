"""Interrupting a continuous training run at chosen points (for the resume tests)."""

from collections.abc import Callable

import pytest

from crowdpilot.learning import continuous
from crowdpilot.learning.continuous import train_continuous


def interrupt_after(monkeypatch, after_steps: int) -> Callable[[], None]:
    """Make training raise KeyboardInterrupt past ``after_steps`` env steps; returns the undo."""
    orig = continuous.Tracker.on_step

    def interrupted(self, steps, dones, infos):
        if steps > after_steps:
            raise KeyboardInterrupt
        return orig(self, steps, dones, infos)

    monkeypatch.setattr(continuous.Tracker, "on_step", interrupted)
    return lambda: monkeypatch.setattr(continuous.Tracker, "on_step", orig)


def train_interrupted(cfg, out, monkeypatch, after_steps: int = 600) -> None:
    """Train ``cfg`` into ``out`` until a KeyboardInterrupt past ``after_steps`` env steps."""
    undo = interrupt_after(monkeypatch, after_steps)
    with pytest.raises(KeyboardInterrupt):
        train_continuous(cfg, out, progress=False)
    undo()


def train_killed_at(cfg, out, monkeypatch, name: str = "metrics.json") -> None:
    """Train ``cfg`` into ``out`` and interrupt it as it writes the file ``name`` (a JSON
    file or a model)."""
    write_json, save_model = continuous._write_json, continuous.save_model_atomic

    def killed_json(path, data):
        if path.name == name:
            raise KeyboardInterrupt
        write_json(path, data)

    def killed_model(model, path):
        if path.name == name:
            raise KeyboardInterrupt
        save_model(model, path)

    monkeypatch.setattr(continuous, "_write_json", killed_json)
    monkeypatch.setattr(continuous, "save_model_atomic", killed_model)
    with pytest.raises(KeyboardInterrupt):
        train_continuous(cfg, out, progress=False)
    monkeypatch.setattr(continuous, "_write_json", write_json)
    monkeypatch.setattr(continuous, "save_model_atomic", save_model)
