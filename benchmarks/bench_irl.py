"""IRL core speed: MaxEnt pass, local update, learning from 200 traces (prints a JSON list).

Records (every record has all keys; null where not applicable):

* ``maxent_pass``: one backward + forward pass to convergence (tol 1e-12, horizon 320) on an
  80 x 80 x 8 lattice (51,200 states, 5 actions, 24 default features, random crowd fields, a
  wall), start and goal in opposite corners. ``pass_ms`` = median of repeats, costs given.
* ``local_update``: one locally observable update (radius 10, horizon 10 -> 23 x 23 x 8
  window incl. ring) on the same grid: features of W_t + backward/forward + gradient.
* ``learn_maxent``/``learn_local``: 200 synthetic traces sampled from the MaxEnt model with
  known weights on a 40 x 40 grid, 10 random crowd worlds x 20 traces (random starts, one
  goal per world). Full MaxEnt with L-BFGS-B; the local learner runs ``--epochs`` passes.
  ``cosine`` = cosine similarity of learned and true weights.

Usage: python benchmarks/bench_irl.py [--repeats 5] [--epochs 1]
Targets: pass_ms <= 100, local_update_ms <= 2, learn_s <= 60.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from bench_args import positive_int

from crowdpilot.irl import (
    DemoGroup,
    Demonstration,
    FeatureSet,
    Lattice,
    LocalConfig,
    LocalIRL,
    MaxEntIRL,
    maxent_pass,
    sample_paths,
)


def record(name: str, **kw: object) -> dict:
    base = {
        "name": name,
        "states": None,
        "pass_ms": None,
        "local_update_ms": None,
        "traces": None,
        "learn_s": None,
    }
    base.update(kw)
    return base


def world(n: int, rng: np.random.Generator) -> tuple[Lattice, np.ndarray, np.ndarray]:
    blocked = np.zeros((n, n), bool)
    blocked[n // 4 : n // 2, n // 2 : n // 2 + 2] = True
    dens = rng.random((n, n)) * 0.9 * (rng.random((n, n)) < 0.5)
    vel = rng.normal(size=(n, n, 2)) * 0.6
    return Lattice(blocked, 0.5), dens, vel


def true_theta(fs: FeatureSet) -> np.ndarray:
    th = np.full(fs.num_features, 0.4)
    th[fs.index("distance")] = 3.0
    th[fs.index("density_high")] = 2.0
    th[fs.index("flow_fast_against")] = 2.5
    return th


def bench_pass(repeats: int) -> dict:
    rng = np.random.default_rng(0)
    lat, dens, vel = world(80, rng)
    fs = FeatureSet()
    feats = fs.compute(lat, dens, vel)
    cost = feats.cost(true_theta(fs))
    p0 = np.zeros(lat.num_states)
    p0[lat.state_index(1, 1, 1)] = 1.0
    goal = (78, 78)
    maxent_pass(lat, cost, goal, p0, 320)  # compile / warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = maxent_pass(lat, cost, goal, p0, 320)
        times.append(time.perf_counter() - t0)
    return record(
        "maxent_pass",
        states=lat.num_states,
        pass_ms=1e3 * float(np.median(times)),
        t_conv=res.t_conv,
        backward_steps=320 - res.t_conv,
        forward_steps=res.forward_steps,
        features=fs.num_features,
    )


def bench_local(repeats: int) -> dict:
    rng = np.random.default_rng(1)
    lat, dens, vel = world(80, rng)
    fs = FeatureSet()
    cells = [(45 + i // 2, 5 + i) for i in range(60)]
    states = lat.path_from_cells(cells)
    demo = Demonstration(states, dens, vel)
    local = LocalIRL(lat, fs, LocalConfig(radius=10.0, horizon=10))
    theta = true_theta(fs)
    local.local_gradient(theta, demo, 0)
    times = []
    for _ in range(repeats):
        for t in range(demo.num_steps):
            t0 = time.perf_counter()
            local.local_gradient(theta, demo, t)
            times.append(time.perf_counter() - t0)
    return record(
        "local_update",
        states=lat.num_states,
        window_states=(2 * 10 + 3) ** 2 * 8,
        local_update_ms=1e3 * float(np.median(times)),
        local_update_p90_ms=1e3 * float(np.percentile(times, 90)),
    )


def synthetic_traces(
    n_worlds: int = 10, per_world: int = 20, size: int = 40
) -> tuple[Lattice, FeatureSet, list, list, np.ndarray]:
    rng = np.random.default_rng(2)
    fs = FeatureSet()
    theta = true_theta(fs)
    groups, demos = [], []
    lat = None
    for _ in range(n_worlds):
        lat, dens, vel = world(size, rng)
        feats = fs.compute(lat, dens, vel)
        cost = feats.cost(theta)
        goal = (int(rng.integers(size // 2, size)), int(rng.integers(0, size)))
        while lat.blocked[goal]:
            goal = (goal[0], (goal[1] + 1) % size)
        value = maxent_pass(lat, cost, goal, None, 2 * size * 2).value
        ok = np.flatnonzero(np.isfinite(value) & ~lat.goal_mask(goal))
        starts = rng.choice(ok, size=per_world)
        paths = sample_paths(lat, cost, goal, starts, 4 * size, rng)
        paths = [p for p in paths if len(p) >= 2]
        groups.append(DemoGroup(feats, goal, paths))
        demos += [Demonstration(p, dens, vel, goal) for p in paths]
    assert lat is not None
    return lat, fs, groups, demos, theta


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def bench_learning(epochs: int) -> list[dict]:
    lat, fs, groups, demos, theta = synthetic_traces()
    n = sum(len(g.paths) for g in groups)
    irl = MaxEntIRL(groups, horizon=160)
    t0 = time.perf_counter()
    fit = irl.fit(method="lbfgs", max_iter=100)
    learn_maxent = time.perf_counter() - t0
    local = LocalIRL(lat, fs, LocalConfig(radius=10.0, horizon=10, lr=0.02))
    t0 = time.perf_counter()
    th_local = local.fit(demos, epochs=epochs, rng=np.random.default_rng(0))
    learn_local = time.perf_counter() - t0
    steps = sum(d.num_steps for d in demos)
    return [
        record(
            "learn_maxent",
            states=lat.num_states,
            traces=n,
            learn_s=learn_maxent,
            iterations=fit.n_iter,
            cosine=cosine(fit.theta, theta),
            grad_max=float(np.max(np.abs(fit.grad))),
        ),
        record(
            "learn_local",
            states=lat.num_states,
            traces=len(demos),
            learn_s=learn_local,
            epochs=epochs,
            local_updates=steps * epochs,
            cosine=cosine(th_local, theta),
        ),
    ]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=positive_int, default=5)
    ap.add_argument("--epochs", type=positive_int, default=1)
    args = ap.parse_args()
    out = [bench_pass(args.repeats), bench_local(args.repeats)]
    out += bench_learning(args.epochs)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
