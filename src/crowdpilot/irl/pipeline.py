"""Learn from traces and evaluate in the crowd, as Henry et al. (ICRA 2010) did.

**Learn** (:func:`learn`): locally observable dynamic IRL (:class:`~crowdpilot.irl.local.LocalIRL`,
default) or full-observability MaxEnt (:class:`~crowdpilot.irl.maxent.MaxEntIRL`, one
group per trace with the crowd fields at the trace's first cell) on a
:class:`~crowdpilot.irl.traces.TraceSet`. Writes into ``RUN``:

* ``weights.json``: ``{"labels": [...], "weights": {label: w}}`` (cost per metre, or per step
  for ``constant``);
* ``config.json``: ``method``, ``features``, ``radius``, ``horizon``, ``epochs``, ``stride``,
  ``lr``, ``average``, ``prior``, ``cell_size``, ``turns``, ``scenario``, ``train_seeds``,
  ``traces``, ``n_traces``, ``n_updates``, ``learn_s``.

**Evaluate** (:func:`evaluate`): for ``episodes`` held-out runs (seeds ``seed ..
seed + episodes - 1``; for the training scenario they must be disjoint from the training
seeds) the crowd is simulated once; ``pedestrians`` complete walkers with at least
``min_cells`` cells are drawn per run (``default_rng([seed_e, 7])``). For each, the same crowd
is re-run from the frame the walker appeared (state and random generator restored), with the
walker removed and the robot inserted at its start with its goal cell and speed; the robot
plans and walks with the learned costs and, separately, with the shortest-path baseline
(same replanning). Metric per run: for every robot path cell, the Euclidean distance in
cells to the closest cell of the human's lattice path; mean and max. Reported: averages
over runs, the paired two-sided Wilcoxon signed-rank test (``scipy.stats.wilcoxon``) of
learned vs shortest per-run values, and the improvement ``100 (shortest - learned) /
shortest`` in percent.

Evaluation JSON (stable keys): ``scenario``, ``seed``, ``seeds``, ``episodes``, ``runs``
(number of paired runs), ``shortest`` and ``learned`` (each ``mean_diff``, ``max_diff``,
``mean_diff_se``, ``max_diff_se``, ``reached`` fraction, ``path_cells`` mean, ``same_side``:
the fraction of runs whose path passes every obstacle on the human's side, see
:func:`same_side`),
``improvement_mean_pct``, ``improvement_max_pct``, ``p_value_mean``, ``p_value_max``,
``test``, ``weights`` (label -> weight), ``radius``, ``prior`` (the crowd assumed beyond the
sensing radius: ``"mean"`` only for a run learned with ``prior="mean"`` evaluated on its
training scenario, whose map it is; else ``"empty"``), ``per_run`` (list of per-run
records). Saved as ``RUN/eval_<scenario>_seed<seed>.json``, with the paths (and the density
at the robot's start) in ``RUN/eval_<scenario>_seed<seed>.npz`` for
:mod:`crowdpilot.irl.render`.
"""

from __future__ import annotations

import json
import math
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from crowdpilot.files import write_atomic, write_json_atomic
from crowdpilot.irl.crowd_planner import LearnedCost, ShortestCost, crowd_fields, run_robot
from crowdpilot.irl.features import DEFAULT_FEATURES, FeatureSet
from crowdpilot.irl.lattice import DEFAULT_TURNS, FloatArray, Lattice
from crowdpilot.irl.local import LocalConfig, LocalIRL
from crowdpilot.irl.traces import TraceSet, cells_to_path, load_traces, walker_paths
from crowdpilot.world.scenario import Scenario

#: Crowd fields assumed beyond the sensing radius (see :func:`learn`).
PRIORS = ("empty", "mean")


def path_difference(robot_cells: object, human_cells: object) -> tuple[float, float]:
    """Mean and max over robot cells of the distance (cells) to the closest human cell.

    Args:
        robot_cells: ``(n, 2)`` cells of the robot path (n >= 1).
        human_cells: ``(m, 2)`` cells of the human path (m >= 1).
    """
    r = np.asarray(robot_cells, dtype=np.float64).reshape(-1, 2)
    hc = np.asarray(human_cells, dtype=np.float64).reshape(-1, 2)
    if len(r) == 0 or len(hc) == 0:
        raise ValueError("path_difference needs two non-empty cell paths")
    d = np.sqrt(((r[:, None, :] - hc[None, :, :]) ** 2).sum(axis=-1)).min(axis=1)
    return float(d.mean()), float(d.max())


def obstacle_points(blocked: np.ndarray) -> FloatArray:
    """One cell ``(iy, ix)`` inside every obstacle that does not touch the map's border.

    Obstacles are the 8-connected components of ``blocked`` ``(H, W)``; a component that
    touches the border cannot be walked around, so it has no sides. Returns ``(K, 2)``.
    """
    from scipy import ndimage

    b = np.asarray(blocked, dtype=bool)
    labels, n = ndimage.label(b, structure=np.ones((3, 3), dtype=bool))
    edge = set(np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])))
    pts = [np.argwhere(labels == k)[0] for k in range(1, n + 1) if k not in edge]
    return np.array(pts, dtype=np.float64).reshape(-1, 2)


def same_side(robot_cells: object, human_cells: object, obstacles: FloatArray) -> bool:
    """Whether the robot passes every obstacle on the same side as the human.

    The two paths (``(n, 2)`` / ``(m, 2)`` cells, same start) are in the same homotopy class
    when the closed loop human path -> reversed robot path (closed by straight segments
    between their ends) winds around no obstacle: its winding number about each point of
    ``obstacles`` ``(K, 2)`` (from :func:`obstacle_points`) is 0.
    """
    r = np.asarray(robot_cells, dtype=np.float64).reshape(-1, 2)
    hc = np.asarray(human_cells, dtype=np.float64).reshape(-1, 2)
    if len(r) == 0 or len(hc) == 0:
        raise ValueError("same_side needs two non-empty cell paths")
    pts = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        return True
    loop = np.concatenate([hc, r[::-1]])
    ang = np.arctan2(loop[None, :, 0] - pts[:, None, 0], loop[None, :, 1] - pts[:, None, 1])
    turn = np.diff(np.concatenate([ang, ang[:, :1]], axis=1), axis=1)
    turn = (turn + np.pi) % (2.0 * np.pi) - np.pi
    return bool(np.all(np.abs(turn.sum(axis=1)) < np.pi))


# --------------------------------------------------------------------------------------------
# Learn
# --------------------------------------------------------------------------------------------


def learn(
    traces: TraceSet | str | Path,
    out_dir: str | Path,
    method: str = "local",
    radius: float = 10.0,
    horizon: int = 10,
    epochs: int = 1,
    stride: int = 2,
    lr: float = 0.02,
    max_traces: int | None = None,
    max_iter: int = 30,
    seed: int = 0,
    features: tuple[str, ...] = DEFAULT_FEATURES,
    terminal: str = "octile",
    average: float = 0.0,
    prior: str = "empty",
) -> dict[str, Any]:
    """Learn weights from traces; write ``weights.json`` and ``config.json`` into ``out_dir``.

    Args:
        traces: A trace set or its directory/file.
        out_dir: Run directory (created).
        method: ``"local"`` (locally observable dynamic IRL) or ``"maxent"``.
        radius: Sensing radius, cells.
        horizon: Local horizon ``H``, steps.
        epochs: Passes over all local demonstrations (local), >= 1.
        stride: Use every ``stride``-th step of each trace (local).
        lr: Adam step size on log-weights (local).
        max_traces: Use at most this many traces (the first ones), None = all.
        max_iter: L-BFGS iterations (maxent), >= 1.
        seed: Shuffling seed.
        features: Feature group names.
        terminal: Terminal prior of the local learner: ``"octile"`` or ``"geodesic"``
            (obstacle-aware distance to the goal; see :mod:`crowdpilot.irl.local`).
        average: Iterate averaging of the local learner: mean log-weights over the last
            ``average`` fraction of its steps (0 = last iterate; see ``LocalIRL.fit``).
        prior: Crowd fields assumed beyond the sensing radius, in learning and planning:
            ``"empty"`` (no crowd) or ``"mean"`` (the traces' average crowd,
            :meth:`~crowdpilot.irl.traces.TraceSet.mean_fields`, saved as ``prior.npz``).

    Returns:
        The config dict (also written), with ``weights``.

    Raises:
        ValueError: no usable trace, unknown method, bad parameters.
    """
    src = traces if isinstance(traces, TraceSet) else load_traces(traces)
    if method not in ("local", "maxent"):
        raise ValueError(f"method must be 'local' or 'maxent', got {method!r}")
    if max_traces is not None and max_traces < 1:
        raise ValueError(f"max_traces must be >= 1, got {max_traces}")
    if epochs < 1:
        raise ValueError(f"epochs must be >= 1, got {epochs}")
    if max_iter < 1:
        raise ValueError(f"max_iter must be >= 1, got {max_iter}")
    demos = src.demonstrations()
    if max_traces is not None:
        demos = demos[:max_traces]
    if not demos:
        raise ValueError(
            f"no traces to learn from in {src.meta.get('path', 'the trace set')} "
            "(0 complete pedestrian paths; run more or longer episodes)"
        )
    fs = FeatureSet(features)
    if terminal not in ("octile", "geodesic"):
        raise ValueError(f"terminal must be 'octile' or 'geodesic', got {terminal!r}")
    if prior not in PRIORS:
        raise ValueError(f"prior must be one of {PRIORS}, got {prior!r}")
    if prior != "empty" and method != "local":
        raise ValueError(
            f"prior={prior!r} is for the local learner (maxent sees each trace's whole field)"
        )
    cfg = LocalConfig(radius=radius, horizon=horizon, stride=stride, lr=lr, terminal=terminal)  # type: ignore[arg-type]
    prior_d, prior_v = src.mean_fields() if prior == "mean" else (None, None)
    t0 = time.perf_counter()
    n_updates = 0
    if method == "local":
        learner = LocalIRL(src.lattice, fs, cfg, prior_density=prior_d, prior_velocity=prior_v)
        theta = learner.fit(demos, epochs=epochs, rng=np.random.default_rng(seed), average=average)
        n_updates = epochs * sum(len(range(0, d.num_steps, stride)) for d in demos)
    else:
        from crowdpilot.irl.maxent import DemoGroup, MaxEntIRL

        groups = []
        for d in demos:
            dens, vel = d.fields_at(0)
            groups.append(DemoGroup(fs.compute(src.lattice, dens, vel), d.goal, [d.states]))  # type: ignore[arg-type]
        theta = MaxEntIRL(groups).fit(max_iter=max_iter).theta
    learn_s = time.perf_counter() - t0
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    weights = {lab: float(w) for lab, w in zip(fs.labels, theta, strict=True)}
    write_json_atomic(out / "weights.json", {"labels": list(fs.labels), "weights": weights})
    if prior_d is not None and prior_v is not None:
        pd, pv = prior_d, prior_v
        write_atomic(
            out / "prior.npz", lambda f: np.savez_compressed(f, density=pd, velocity=pv), "wb"
        )
    config = {
        "method": method,
        "features": list(features),
        "radius": float(radius),
        "horizon": int(horizon),
        "epochs": int(epochs),
        "stride": int(stride),
        "lr": float(lr),
        "max_iter": int(max_iter),
        "terminal": terminal,
        "average": float(average),
        "prior": prior,
        "cell_size": float(src.meta["cell_size"]),
        "turns": list(src.meta.get("turns", DEFAULT_TURNS)),
        "scenario": src.meta.get("scenario"),
        "train_seeds": src.seeds,
        "traces": str(src.meta.get("path", "")),
        "n_traces": len(demos),
        "n_updates": int(n_updates),
        "learn_s": learn_s,
        "seed": int(seed),
    }
    write_json_atomic(out / "config.json", config)
    return {**config, "weights": weights}


def load_prior(run_dir: str | Path, shape: tuple[int, int]) -> tuple[FloatArray, FloatArray]:
    """The ``prior.npz`` fields of a run learned with ``prior="mean"``, checked.

    Raises:
        ValueError: missing or corrupt file, wrong shapes or non-finite values.
    """
    path = Path(run_dir) / "prior.npz"
    try:
        with np.load(path, allow_pickle=False) as z:
            dens = np.asarray(z["density"], dtype=np.float64)
            vel = np.asarray(z["velocity"], dtype=np.float64)
    except FileNotFoundError as exc:
        raise ValueError(f"{path}: missing (the run was learned with prior='mean')") from exc
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{path}: corrupt prior file ({exc})") from exc
    if dens.shape != shape or vel.shape != (*shape, 2):
        raise ValueError(f"{path}: fields of shape {dens.shape} do not match the map {shape}")
    if not (np.isfinite(dens).all() and np.isfinite(vel).all()) or np.any(dens < 0):
        raise ValueError(f"{path}: prior fields must be finite, density >= 0")
    return dens, vel


def load_run(run_dir: str | Path) -> tuple[dict[str, Any], FeatureSet, FloatArray]:
    """Read ``config.json`` and ``weights.json`` of a run; returns (config, features, theta)."""
    run = Path(run_dir)
    try:
        config = json.loads((run / "config.json").read_text())
        w = json.loads((run / "weights.json").read_text())
        fs = FeatureSet(tuple(config["features"]))
        theta = np.array([float(w["weights"][lab]) for lab in fs.labels])
    except FileNotFoundError as exc:
        raise ValueError(f"{run}: not a learned run ({exc.filename} missing)") from exc
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{run}: corrupt config.json/weights.json ({exc})") from exc
    if not np.all(np.isfinite(theta)) or np.any(theta < 0):
        raise ValueError(f"{run}: weights must be finite and >= 0")
    return config, fs, theta


# --------------------------------------------------------------------------------------------
# Evaluate
# --------------------------------------------------------------------------------------------


def _paired_p(a: list[float], b: list[float]) -> float:
    """Two-sided Wilcoxon signed-rank p-value (1.0 if all differences are 0 or n < 2)."""
    d = np.asarray(a) - np.asarray(b)
    if len(d) < 2 or np.all(d == 0):
        return 1.0
    return float(stats.wilcoxon(a, b).pvalue)


def _se(x: list[float]) -> float:
    return float(np.std(x, ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0


def evaluate(  # noqa: C901
    run_dir: str | Path,
    scenario: Scenario,
    seed: int,
    episodes: int = 5,
    pedestrians: int = 4,
    steps: int = 600,
    min_cells: int = 20,
    model_name: str = "continuum",
    progress: Callable[[str], None] | None = None,
    save: bool = True,
) -> dict[str, Any]:
    """Evaluate a learned run against the shortest path in the crowd (module docstring).

    Raises:
        ValueError: seeds overlapping the training seeds on the training scenario, bad
            parameters, or no eligible held-out pedestrian.
    """
    from crowdpilot.crowd.registry import make_model

    config, fs, theta = load_run(run_dir)
    if episodes < 1 or pedestrians < 1 or steps < 1 or min_cells < 2:
        raise ValueError("episodes, pedestrians, steps must be >= 1 and min_cells >= 2")
    seeds = [seed + e for e in range(episodes)]
    if scenario.name == config.get("scenario"):
        clash = sorted(set(seeds) & {int(s) for s in config.get("train_seeds", [])})
        if clash:
            raise ValueError(
                f"evaluation seeds {clash} were used for training on {scenario.name!r}; "
                "held-out seeds must be disjoint from the training seeds"
            )
    h = float(config["cell_size"])
    grid = scenario.map.rasterize(h)
    origin = (float(grid.origin[0]), float(grid.origin[1]))
    lattice = Lattice(grid.blocked, h, tuple(config.get("turns", DEFAULT_TURNS)))
    dt = float(scenario.time_step)
    sides = obstacle_points(grid.blocked)
    # The mean-crowd prior is a map of the training scene: used on that scene only; on
    # another scene the same weights plan with the empty prior (reported as "prior").
    use_mean = config.get("prior") == "mean" and scenario.name == config.get("scenario")
    prior_d, prior_v = load_prior(run_dir, lattice.shape) if use_mean else (None, None)
    learned = LearnedCost(
        lattice,
        fs,
        theta,
        float(config["radius"]),
        prior_density=prior_d,
        prior_velocity=prior_v,
    )
    shortest = ShortestCost(lattice)
    per_run: list[dict[str, Any]] = []
    saved: dict[str, list[Any]] = {"human": [], "learned": [], "shortest": [], "density": []}
    for e, s in enumerate(seeds):
        model = make_model(model_name)
        rng = np.random.default_rng(s)
        state = model.reset(scenario, rng)
        states = [state.copy()]
        rng_states = [rng.bit_generator.state]
        for _ in range(steps):
            state = model.step(state, dt)
            states.append(state)
            rng_states.append(rng.bit_generator.state)
        paths = walker_paths(states, origin, h, grid.shape)
        eligible = []
        for aid in sorted(paths):
            rec = paths[aid]
            if not rec["complete"]:
                continue
            try:
                st, _ = cells_to_path(lattice, np.array(rec["cells"]), np.array(rec["frames"]))
            except ValueError:
                continue
            if st.size >= min_cells:
                eligible.append((aid, st))
        if not eligible:
            continue
        pick_rng = np.random.default_rng([s, 7])
        picks = sorted(
            pick_rng.choice(len(eligible), size=min(pedestrians, len(eligible)), replace=False)
        )
        for j in picks:
            aid, human_states = eligible[int(j)]
            rec = paths[aid]
            iy, ix, _ = lattice.decode(human_states)
            human = np.stack([iy, ix], axis=-1)
            goal = (int(iy[-1]), int(ix[-1]))
            k0 = int(rec["first"])
            trip = int(rec["last"]) - k0
            dens0, _ = crowd_fields(states[k0], origin, h, grid.shape)
            result: dict[str, Any] = {
                "episode": e,
                "seed": s,
                "agent_id": int(aid),
                "start_frame": k0,
                "human_cells": len(human),
                "human_steps": trip,
            }
            robot_paths = {}
            for name, cost in (("shortest", shortest), ("learned", learned)):
                replay = make_model(model_name)
                r2 = np.random.default_rng(0)
                replay.reset(scenario, r2)
                r2.bit_generator.state = rng_states[k0]
                crowd = states[k0].copy()
                slot = int(rec["slot"])
                crowd.active[slot] = False
                crowd.ids[slot] = -1
                crowd.velocities[slot] = 0.0
                run = run_robot(
                    replay,
                    crowd,
                    lattice,
                    origin,
                    rec["start_xy"],
                    goal,
                    rec["speed"],
                    cost,
                    dt,
                    max_steps=3 * trip + 100,
                    radius=rec["radius"],
                    start_cell=(int(human[0, 0]), int(human[0, 1])),
                )
                mean_d, max_d = path_difference(run.cells, human)
                result[name] = {
                    "mean_diff": mean_d,
                    "max_diff": max_d,
                    "reached": run.reached,
                    "steps": run.steps,
                    "replans": run.replans,
                    "path_cells": len(run.cells),
                    "same_side": same_side(run.cells, human, sides),
                }
                robot_paths[name] = run.cells
            per_run.append(result)
            saved["human"].append(human)
            saved["learned"].append(robot_paths["learned"])
            saved["shortest"].append(robot_paths["shortest"])
            saved["density"].append(dens0)
            if progress is not None:
                progress(
                    f"run {len(per_run)} (seed {s}, agent {aid}): shortest "
                    f"{result['shortest']['mean_diff']:.2f}/{result['shortest']['max_diff']:.2f}"
                    f"  learned {result['learned']['mean_diff']:.2f}/"
                    f"{result['learned']['max_diff']:.2f}"
                )
    if not per_run:
        raise ValueError(
            f"no held-out pedestrian with >= {min_cells} cells completed its path in "
            f"{episodes} episode(s) of {steps} steps; use more or longer episodes"
        )
    table: dict[str, Any] = {
        "scenario": scenario.name,
        "seed": int(seed),
        "seeds": seeds,
        "episodes": int(episodes),
        "runs": len(per_run),
    }
    for name in ("shortest", "learned"):
        mean_v = [r[name]["mean_diff"] for r in per_run]
        max_v = [r[name]["max_diff"] for r in per_run]
        table[name] = {
            "mean_diff": float(np.mean(mean_v)),
            "max_diff": float(np.mean(max_v)),
            "mean_diff_se": _se(mean_v),
            "max_diff_se": _se(max_v),
            "reached": float(np.mean([r[name]["reached"] for r in per_run])),
            "path_cells": float(np.mean([r[name]["path_cells"] for r in per_run])),
            "same_side": float(np.mean([r[name]["same_side"] for r in per_run])),
        }
    s_mean, l_mean = table["shortest"]["mean_diff"], table["learned"]["mean_diff"]
    s_max, l_max = table["shortest"]["max_diff"], table["learned"]["max_diff"]
    table["improvement_mean_pct"] = 100.0 * (s_mean - l_mean) / s_mean if s_mean > 0 else 0.0
    table["improvement_max_pct"] = 100.0 * (s_max - l_max) / s_max if s_max > 0 else 0.0
    table["p_value_mean"] = _paired_p(
        [r["learned"]["mean_diff"] for r in per_run], [r["shortest"]["mean_diff"] for r in per_run]
    )
    table["p_value_max"] = _paired_p(
        [r["learned"]["max_diff"] for r in per_run], [r["shortest"]["max_diff"] for r in per_run]
    )
    table["test"] = "scipy.stats.wilcoxon (paired signed-rank, two-sided) over runs"
    table["weights"] = {lab: float(w) for lab, w in zip(fs.labels, theta, strict=True)}
    table["radius"] = float(config["radius"])
    table["prior"] = "mean" if use_mean else "empty"
    table["min_cells"] = int(min_cells)
    table["steps"] = int(steps)
    table["per_run"] = per_run
    if save:
        run_path = Path(run_dir)
        stem = f"eval_{scenario.name}_seed{seed}"
        write_json_atomic(run_path / f"{stem}.json", table)
        arrays: dict[str, Any] = {"blocked": grid.blocked, "origin": np.array(origin)}
        for key in ("human", "learned", "shortest"):
            lens = [len(c) for c in saved[key]]
            arrays[f"{key}_offsets"] = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
            arrays[f"{key}_cells"] = np.concatenate(saved[key]).astype(np.int64)
        arrays["density"] = np.stack(saved["density"])
        arrays["cell_size"] = np.array(h)
        write_atomic(run_path / f"{stem}.npz", lambda f: np.savez_compressed(f, **arrays), "wb")
    return table


def format_table(table: dict[str, Any]) -> str:
    """Human-readable summary of an evaluation table."""
    s, lrn = table["shortest"], table["learned"]
    lines = [
        f"scenario {table['scenario']}  seeds {table['seeds']}  runs {table['runs']}",
        f"{'planner':<10} {'mean diff':>10} {'max diff':>10} {'reached':>8}",
        f"{'shortest':<10} {s['mean_diff']:>10.3f} {s['max_diff']:>10.3f} {s['reached']:>8.2f}",
        f"{'learned':<10} {lrn['mean_diff']:>10.3f} {lrn['max_diff']:>10.3f} "
        f"{lrn['reached']:>8.2f}",
        f"improvement mean {table['improvement_mean_pct']:.1f}% (p = {table['p_value_mean']:.3g})"
        f", max {table['improvement_max_pct']:.1f}% (p = {table['p_value_max']:.3g}); "
        f"{table['test']}",
    ]
    return "\n".join(lines)
