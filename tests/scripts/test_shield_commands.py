"""scripts/shield_commands.py: a record is reproducible and a changed command is reported."""

import json

import numpy as np
import pytest
from script_loader import load_script


def _load():
    return load_script("shield_commands")


def test_a_record_is_reproducible_and_a_changed_command_is_reported(tmp_path, capsys):
    m = _load()
    cases = ["Goal1_0_track_0.0_0.0", "Goal2_0_circles_0.5_4.0"]
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    args = ["--steps", "12", "--num-envs", "3", "--cases", *cases]
    assert m.main(["record", str(a), *args]) == 0
    assert m.main(["record", str(b), *args]) == 0
    capsys.readouterr()
    assert m.main(["compare", str(a), str(b)]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["case"] for r in rows] == sorted(cases) and all(r["equal"] for r in rows)
    data = dict(np.load(a))
    assert data[cases[0]].shape == (12, 3, 2) and np.all(np.abs(data[cases[0]]) <= 1.0)
    # a record of the shield's decisions: it replaced some of the random commands
    rng = np.random.default_rng(1)
    raw = np.stack([rng.uniform(-1, 1, (3, 2)) for _ in range(12)])
    assert any(not np.array_equal(data[c], raw) for c in cases)
    data[cases[1]][5, 1, 0] = np.nextafter(data[cases[1]][5, 1, 0], 2.0)  # one ulp
    np.savez(b, **data)
    assert m.main(["compare", str(a), str(b)]) == 1
    rows = {r["case"]: r for r in map(json.loads, capsys.readouterr().out.splitlines())}
    assert rows[cases[0]]["equal"] and not rows[cases[1]]["equal"]
    assert 0.0 < rows[cases[1]]["max_abs_diff"] < 1e-12


def test_unknown_cases_and_unreadable_records_are_named(tmp_path):
    m = _load()
    with pytest.raises(ValueError, match="unknown cases"):
        m.record(2, 1, ["Goal9_0_track_0.0_0.0"])
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a record")
    with pytest.raises(SystemExit, match=r"bad\.npz: not a readable shield command record"):
        m.main(["compare", str(bad), str(bad)])
