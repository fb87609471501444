"""Trace recording on the lattice: valid moves, fields without the walker, file errors."""

from __future__ import annotations

import numpy as np
import pytest

from crowdpilot.crowd.continuum import splat_density_velocity
from crowdpilot.irl import FeatureSet, Lattice, LocalConfig, LocalIRL
from crowdpilot.irl.traces import (
    TraceFileError,
    cells_to_path,
    load_traces,
    record_traces,
    save_traces,
)
from crowdpilot.world.scenario import parse_scenario

TINY = """
name = "tiny"
time_step = 0.1
[map]
width = 8.0
height = 3.0
[[obstacles]]
type = "circle"
center = [4.0, 1.5]
radius = 0.4
[[groups]]
name = "east"
spawn = { min = [0.3, 0.3], max = [1.5, 2.7] }
goal = { min = [7.2, 0.0], max = [8.0, 3.0] }
count = 4
inflow = 0.5
max_agents = 8
speed = [1.2, 1.4]
radius = 0.25
[[groups]]
name = "west"
spawn = { min = [6.5, 0.3], max = [7.7, 2.7] }
goal = { min = [0.0, 0.0], max = [0.8, 3.0] }
count = 4
inflow = 0.5
max_agents = 8
speed = [1.2, 1.4]
radius = 0.25
"""


@pytest.fixture(scope="module")
def traces():
    return record_traces(parse_scenario(TINY), episodes=2, seed=3, steps=120)


def test_traces_are_valid_lattice_paths(traces) -> None:
    assert len(traces) >= 6
    lat = traces.lattice
    for i in range(len(traces)):
        tr = traces.trace(i)
        d = np.abs(np.diff(tr.cells, axis=0))
        assert np.all(d.max(axis=1) == 1)  # 8-adjacent, no repeats
        lat.actions_of(tr.states)  # every move valid (turns, obstacles, corners)
        assert not np.any(lat.blocked[tr.cells[:, 0], tr.cells[:, 1]])
        assert len({tuple(c) for c in tr.cells.tolist()}) == len(tr.cells)  # loop-free
        assert tr.goal == tuple(tr.cells[-1])
        assert np.all(np.diff(tr.frames) >= 0)
        # heading = direction of the move that entered the state
        _, _, o = lat.decode(tr.states)
        step = np.diff(tr.cells, axis=0)
        heading = np.round(np.arctan2(step[:, 0], step[:, 1]) / (np.pi / 4)).astype(int) % 8
        np.testing.assert_array_equal(o[1:], heading)
    assert traces.meta["seeds"] == [3, 4]


def test_fields_exclude_the_walker(traces) -> None:
    tr = traces.trace(0)
    frame = int(tr.frames[1])
    ids, xy, v = traces.crowd_at(tr.episode, frame)
    assert tr.agent_id in ids.tolist()
    full, _ = traces.fields(tr.episode, frame)
    excl, vel = traces.fields(tr.episode, frame, exclude_agent=tr.agent_id)
    me = ids == tr.agent_id
    own, _ = splat_density_velocity(
        xy[me], v[me], None, tuple(traces.meta["origin"]), 0.5, traces.lattice.shape
    )
    assert own.sum() > 0.9
    np.testing.assert_allclose(full - excl, own, atol=1e-12)
    demo = traces.demonstration(0)
    d1, v1 = demo.fields_at(1)
    np.testing.assert_array_equal(d1, excl)
    np.testing.assert_array_equal(v1, vel)


def test_cells_to_path_fills_gaps_cuts_loops_and_skips_blocked() -> None:
    blocked = np.zeros((5, 8), bool)
    blocked[2, 4] = True
    lat = Lattice(blocked, 0.5)
    cells = [(2, 0), (2, 3), (2, 4), (2, 5), (3, 5), (2, 5), (2, 7)]
    states, frames = cells_to_path(lat, cells, np.arange(7))
    lat.actions_of(states)
    iy, ix, _ = lat.decode(states)
    got = list(zip(iy.tolist(), ix.tolist(), strict=True))
    assert got[0] == (2, 0) and got[-1] == (2, 7)
    assert (2, 4) not in got  # blocked cell skipped
    assert len(set(got)) == len(got)  # the loop (2,5) -> (3,5) -> (2,5) is cut
    assert len(got) <= 10
    assert np.all(np.diff(frames) >= 0)
    with pytest.raises(ValueError, match="no free cell"):
        cells_to_path(lat, [(2, 4)])


def test_save_load_roundtrip_and_learning_step(traces, tmp_path) -> None:
    path = save_traces(traces, tmp_path / "tr")
    back = load_traces(tmp_path / "tr")
    assert len(back) == len(traces)
    for k, a in traces.arrays.items():
        np.testing.assert_array_equal(back.arrays[k], a)
    assert path.name == "traces.npz" and (tmp_path / "tr" / "traces.json").is_file()
    demos = back.demonstrations()
    irl = LocalIRL(back.lattice, FeatureSet(), LocalConfig(radius=4, horizon=4))
    r = irl.local_gradient(np.ones(FeatureSet().num_features), demos[0], 0)
    assert np.all(np.isfinite(r.grad))


def test_loader_names_corrupt_files(traces, tmp_path) -> None:
    with pytest.raises(TraceFileError, match="not found"):
        load_traces(tmp_path / "nothing")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(TraceFileError, match=r"bad\.npz"):
        load_traces(bad)
    arrays = dict(traces.arrays)
    del arrays["frames"]
    import json

    np.savez(tmp_path / "missing.npz", meta=np.asarray(json.dumps(traces.meta)), **arrays)
    with pytest.raises(TraceFileError, match=r"missing\.npz.*frames"):
        load_traces(tmp_path / "missing.npz")
    arrays = dict(traces.arrays)
    arrays["cells"] = arrays["cells"] + 100
    np.savez(tmp_path / "off.npz", meta=np.asarray(json.dumps(traces.meta)), **arrays)
    with pytest.raises(TraceFileError, match=r"off\.npz"):
        load_traces(tmp_path / "off.npz")
    meta = {**traces.meta, "schema_version": 99}
    np.savez(tmp_path / "v.npz", meta=np.asarray(json.dumps(meta)), **traces.arrays)
    with pytest.raises(TraceFileError, match="schema_version"):
        load_traces(tmp_path / "v.npz")


def test_record_rejects_bad_arguments() -> None:
    sc = parse_scenario(TINY)
    with pytest.raises(ValueError, match="episodes"):
        record_traces(sc, episodes=0, seed=0)
    with pytest.raises(ValueError, match="steps"):
        record_traces(sc, episodes=1, seed=0, steps=0)


def test_staircase_corners_become_diagonal_moves() -> None:
    lat = Lattice(np.zeros((4, 4), bool), 0.5)
    stairs = [(0, 0), (0, 1), (1, 1), (1, 2), (2, 2)]
    states, _ = cells_to_path(lat, stairs)
    iy, ix, o = lat.decode(states)
    assert list(zip(iy.tolist(), ix.tolist(), strict=True)) == [(0, 0), (1, 1), (2, 2)]
    assert o.tolist() == [1, 1, 1]
    states, _ = cells_to_path(lat, stairs, cut_corners=False)
    assert len(states) == 5
    blocked = np.zeros((4, 4), bool)
    blocked[1, 0] = True  # a diagonal (0,0) -> (1,1) would cut the corner of (1,0)
    lat2 = Lattice(blocked, 0.5)
    states, _ = cells_to_path(lat2, stairs)
    iy, ix, _ = lat2.decode(states)
    assert (0, 1) in list(zip(iy.tolist(), ix.tolist(), strict=True))
