"""Learn from traces and evaluate in the crowd, as Henry et al. (ICRA 2010) did.

**Learn** (:func:`learn`): locally observable dynamic IRL (:class:`~crowdpilot.irl.local.LocalIRL`,
default) or full-observability MaxEnt (:class:`~crowdpilot.irl.maxent.MaxEntIRL`, one
group per trace with the crowd fields at the trace's first cell) on a
:class:`~crowdpilot.irl.traces.TraceSet`. Writes into ``RUN``:

* ``weights.json``: ``{"labels": [...], "weights": {label: w}}`` (cost per metre, or per step
  for ``constant``);
* ``config.json``: ``method``, ``features``, ``radius``, ``horizon``, ``epochs``, ``stride``,
  ``lr``, ``average``, ``prior``, ``cell_size``, ``turns``, ``scenario``, ``train_seeds``,
  ``traces``, ``n_traces``, ``n_updates``, ``learn_s`` (checked on reading by
  :func:`check_run_config`).

Every argument is checked and the whole fit done before the first file is written;
``weights.json`` is removed first and written last, so a run directory never holds the
weights of one learn beside the config of another (a learn that fails while writing leaves no
``weights.json``, which :func:`load_run` reports as "not a learned run").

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

import math
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from crowdpilot.files import read_json_object, write_atomic, write_json_atomic
from crowdpilot.irl.checks import (
    MAX_RADIUS,
    check_grid,
    check_int,
    check_int_list,
    check_names,
    check_real,
    check_turns,
)
from crowdpilot.irl.crowd_planner import LearnedCost, ShortestCost, crowd_fields, run_robot
from crowdpilot.irl.features import DEFAULT_FEATURES, FeatureSet
from crowdpilot.irl.lattice import FloatArray, Lattice
from crowdpilot.irl.local import LocalConfig, LocalIRL
from crowdpilot.irl.traces import TraceSet, cells_to_path, load_traces, walker_paths
from crowdpilot.world.scenario import Scenario

#: Crowd fields assumed beyond the sensing radius (see :func:`learn`).
PRIORS = ("empty", "mean")
#: Learners of :func:`learn`.
METHODS = ("local", "maxent")
#: Terminal priors of the local learner (see :func:`learn`).
TERMINALS = ("octile", "geodesic")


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


def _choice(value: Any, name: str, choices: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}, got {value!r}")
    return value


def check_learn_options(flags: bool = False, **options: Any) -> dict[str, Any]:
    """The :func:`learn` options checked, as plain Python values.

    Every option of :func:`learn` but ``traces`` and ``out_dir`` is passed by keyword;
    ``flags=True`` names them as the ``crowdpilot irl learn`` flags (``max_iter`` ->
    ``--max-iter``) instead of as arguments.

    Raises:
        ValueError: naming the option and the value (ranges in :func:`learn`).
    """

    def name(key: str) -> str:
        return "--" + key.replace("_", "-") if flags else key

    out: dict[str, Any] = {
        "method": _choice(options["method"], name("method"), METHODS),
        "radius": check_real(options["radius"], name("radius"), 0.0, MAX_RADIUS, unit="cells"),
        "horizon": check_int(options["horizon"], name("horizon"), lo=1),
        "epochs": check_int(options["epochs"], name("epochs"), lo=1),
        "stride": check_int(options["stride"], name("stride"), lo=1),
        "lr": check_real(options["lr"], name("lr"), lo=0.0, lo_open=True),
        "max_traces": (
            None
            if options["max_traces"] is None
            else check_int(options["max_traces"], name("max_traces"), lo=1)
        ),
        "max_iter": check_int(options["max_iter"], name("max_iter"), lo=1),
        "seed": check_int(options["seed"], name("seed"), lo=0),
        "features": check_features(options["features"], name("features")),
        "terminal": _choice(options["terminal"], name("terminal"), TERMINALS),
        "average": check_real(options["average"], name("average"), 0.0, 1.0, hi_open=True),
        "prior": _choice(options["prior"], name("prior"), PRIORS),
    }
    if out["prior"] != "empty" and out["method"] != "local":
        raise ValueError(
            f"{name('prior')} {out['prior']!r} is for the local learner (maxent sees each "
            "trace's whole field)"
        )
    return out


def check_features(value: Any, name: str) -> tuple[str, ...]:
    """Feature group names (a non-empty list of registered, distinct names)."""
    names = check_names(value, name)
    try:
        FeatureSet(names)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None
    return names


#: ``config.json`` keys every run has (written by every version of :func:`learn`).
RUN_CONFIG_KEYS = ("method", "features", "radius", "cell_size", "turns", "scenario", "train_seeds")


def check_run_config(config: dict[str, Any], where: str) -> None:
    """Check a run's ``config.json`` object (``where`` names the file in messages).

    Required: :data:`RUN_CONFIG_KEYS`. Each key present is checked for its type and range:
    ``method`` / ``terminal`` / ``prior`` one of :data:`METHODS` / :data:`TERMINALS` /
    :data:`PRIORS`; ``features`` a list of registered names; ``radius`` in ``[0,
    MAX_RADIUS]`` cells; ``cell_size`` > 0 m; ``turns`` lattice turns; ``scenario`` a name or
    null; ``train_seeds`` integers >= 0; ``horizon``, ``epochs``, ``stride``, ``max_iter``,
    ``n_traces`` integers >= 1; ``seed``, ``n_updates`` integers >= 0; ``lr`` > 0;
    ``average`` in ``[0, 1)``; ``learn_s`` >= 0 s; ``traces`` a string.

    Raises:
        ValueError: ``"<where>: <key> must be ..., got <value>"``, or the missing keys.
    """
    missing = [k for k in RUN_CONFIG_KEYS if k not in config]
    if missing:
        raise ValueError(f"{where}: missing key(s) {', '.join(missing)} (not a learned run?)")

    def name(key: str) -> str:
        return f"{where}: {key}"

    _choice(config["method"], name("method"), METHODS)
    check_features(config["features"], name("features"))
    check_real(config["radius"], name("radius"), 0.0, MAX_RADIUS, unit="cells")
    check_real(config["cell_size"], name("cell_size"), lo=0.0, lo_open=True, unit="m")
    check_turns(config["turns"], name("turns"))
    if config["scenario"] is not None and not isinstance(config["scenario"], str):
        raise ValueError(f"{name('scenario')} must be a name or null, got {config['scenario']!r}")
    check_int_list(config["train_seeds"], name("train_seeds"), lo=0)
    for key, lo in (
        ("horizon", 1),
        ("epochs", 1),
        ("stride", 1),
        ("max_iter", 1),
        ("n_traces", 1),
        ("seed", 0),
        ("n_updates", 0),
    ):
        if key in config:
            check_int(config[key], name(key), lo=lo)
    if "lr" in config:
        check_real(config["lr"], name("lr"), lo=0.0, lo_open=True)
    if "average" in config:
        check_real(config["average"], name("average"), 0.0, 1.0, hi_open=True)
    if "learn_s" in config:
        check_real(config["learn_s"], name("learn_s"), lo=0.0, unit="s")
    if "terminal" in config:
        _choice(config["terminal"], name("terminal"), TERMINALS)
    if "prior" in config:
        _choice(config["prior"], name("prior"), PRIORS)
    if "traces" in config and not isinstance(config["traces"], str):
        raise ValueError(f"{name('traces')} must be a path string, got {config['traces']!r}")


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

    Ranges: ``radius`` in ``[0, MAX_RADIUS]`` cells; ``horizon``, ``epochs``, ``stride``,
    ``max_iter``, ``max_traces`` >= 1; ``lr`` > 0; ``seed`` >= 0; ``average`` in ``[0, 1)``;
    all finite (see :func:`check_learn_options`).

    Files: everything (the fit and the config) is computed before anything is written; then
    ``weights.json`` is removed, ``prior.npz`` written (or an earlier one removed),
    ``config.json`` written and ``weights.json`` written last, each atomically. A learn that
    fails leaves the run as it was, or (failing while writing) without ``weights.json``:
    never the weights of one learn with the config of another.

    Raises:
        ValueError: no usable trace, a bad trace file (:func:`~crowdpilot.irl.traces.
            load_traces`), or a bad parameter (named, with its value).
    """
    opts = check_learn_options(
        method=method,
        radius=radius,
        horizon=horizon,
        epochs=epochs,
        stride=stride,
        lr=lr,
        max_traces=max_traces,
        max_iter=max_iter,
        seed=seed,
        features=features,
        terminal=terminal,
        average=average,
        prior=prior,
    )
    fs = FeatureSet(opts["features"])
    src = traces if isinstance(traces, TraceSet) else load_traces(traces)
    demos = src.demonstrations()
    if max_traces is not None:
        demos = demos[:max_traces]
    if not demos:
        raise ValueError(
            f"no traces to learn from in {src.meta.get('path', 'the trace set')} "
            "(0 complete pedestrian paths; run more or longer episodes)"
        )
    cfg = LocalConfig(
        radius=opts["radius"],
        horizon=opts["horizon"],
        stride=opts["stride"],
        lr=opts["lr"],
        terminal=opts["terminal"],
    )
    prior_d, prior_v = src.mean_fields() if prior == "mean" else (None, None)
    t0 = time.perf_counter()
    n_updates = 0
    if method == "local":
        learner = LocalIRL(src.lattice, fs, cfg, prior_density=prior_d, prior_velocity=prior_v)
        theta = learner.fit(
            demos, epochs=epochs, rng=np.random.default_rng(seed), average=opts["average"]
        )
        n_updates = epochs * sum(len(range(0, d.num_steps, stride)) for d in demos)
    else:
        from crowdpilot.irl.maxent import DemoGroup, MaxEntIRL

        groups = []
        for d in demos:
            dens, vel = d.fields_at(0)
            groups.append(DemoGroup(fs.compute(src.lattice, dens, vel), d.goal, [d.states]))  # type: ignore[arg-type]
        theta = MaxEntIRL(groups).fit(max_iter=max_iter).theta
    learn_s = time.perf_counter() - t0
    weights = {lab: float(w) for lab, w in zip(fs.labels, theta, strict=True)}
    bad = [lab for lab, w in weights.items() if not (math.isfinite(w) and w >= 0)]
    if bad:
        raise ValueError(
            f"learning gave non-finite or negative weights for {', '.join(bad)}; nothing written"
        )
    config = {
        "method": method,
        "features": list(opts["features"]),
        "radius": opts["radius"],
        "horizon": opts["horizon"],
        "epochs": opts["epochs"],
        "stride": opts["stride"],
        "lr": opts["lr"],
        "max_iter": opts["max_iter"],
        "terminal": terminal,
        "average": opts["average"],
        "prior": prior,
        "cell_size": float(src.meta["cell_size"]),
        "turns": [int(t) for t in src.lattice.turns],
        "scenario": src.meta.get("scenario"),
        "train_seeds": src.seeds,
        "traces": str(src.meta.get("path", "")),
        "n_traces": len(demos),
        "n_updates": int(n_updates),
        "learn_s": learn_s,
        "seed": opts["seed"],
    }
    check_run_config(config, "the new config.json")  # what evaluate will read back
    # Everything is computed; now write. weights.json is the run's last file: it is removed
    # first and written last, so a failure while writing leaves no weights.json (`evaluate`
    # says "not a learned run"), never the weights of one learn beside the config of another.
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "weights.json").unlink(missing_ok=True)
    if prior_d is not None and prior_v is not None:
        pd, pv = prior_d, prior_v
        write_atomic(
            out / "prior.npz", lambda f: np.savez_compressed(f, density=pd, velocity=pv), "wb"
        )
    else:
        (out / "prior.npz").unlink(missing_ok=True)  # a prior of an earlier learn
    write_json_atomic(out / "config.json", config)
    write_json_atomic(out / "weights.json", {"labels": list(fs.labels), "weights": weights})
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


def _label_diff(got: Any, want: tuple[str, ...]) -> str:
    """``" (missing ...; unexpected ...)"``: how the labels ``got`` differ from ``want``."""
    if not isinstance(got, list) or not all(isinstance(g, str) for g in got):
        return f", got {got!r}"
    missing = [lab for lab in want if lab not in got]
    extra = [lab for lab in got if lab not in want]
    parts = [f"missing {', '.join(missing)}"] if missing else []
    parts += [f"unexpected {', '.join(extra)}"] if extra else []
    return f" ({'; '.join(parts) or 'another order'})"


def load_run(run_dir: str | Path) -> tuple[dict[str, Any], FeatureSet, FloatArray]:
    """Read and check ``config.json`` and ``weights.json`` of a run.

    Returns:
        ``(config, features, theta)``: the config object (:func:`check_run_config`), its
        feature set and the ``(K,)`` weights in the order of the feature labels.

    Raises:
        ValueError: naming the file (and the field): a file missing, unreadable, not UTF-8
            JSON objects, a bad config field, labels that are not the config's features', or a
            weight that is not a finite number >= 0.
    """
    run = Path(run_dir)
    cpath, wpath = run / "config.json", run / "weights.json"
    for f in (cpath, wpath):
        if not f.is_file():
            raise ValueError(f"{run}: not a learned run ({f} missing; run `crowdpilot irl learn`)")
    try:
        config = read_json_object(cpath, "run config")
        w = read_json_object(wpath, "run weights", required=("labels", "weights"))
    except OSError as exc:
        raise ValueError(f"{exc.filename or run}: cannot be read ({exc.strerror})") from exc
    check_run_config(config, str(cpath))
    fs = FeatureSet(tuple(config["features"]))
    labels, weights = w["labels"], w["weights"]
    if labels != list(fs.labels):
        raise ValueError(
            f"{wpath}: labels must be those of the features in {cpath.name}, in order"
            + _label_diff(labels, fs.labels)
        )
    if not isinstance(weights, dict) or set(weights) != set(fs.labels):
        raise ValueError(
            f"{wpath}: weights must map each label to a number"
            + _label_diff(list(weights) if isinstance(weights, dict) else weights, fs.labels)
        )
    theta = np.array(
        [check_real(weights[lab], f"{wpath}: weights[{lab!r}]", lo=0.0) for lab in fs.labels]
    )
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

    Args:
        run_dir: Run directory of :func:`learn`.
        scenario: Held-out scenario; its ``time_step`` (seconds) must pass
            :func:`crowdpilot.simulation.check_time_step`.
        seed: First held-out seed (>= 0); episode ``e`` uses ``seed + e``.
        episodes: Held-out episodes (>= 1).
        pedestrians: Pedestrians drawn per episode (>= 1).
        steps: Steps per episode (>= 1).
        min_cells: Shortest eligible human path, cells (>= 2).
        model_name: Crowd model.
        progress: Called with a line per run.
        save: Write the JSON table and the ``.npz`` of paths into ``run_dir``.

    Raises:
        ValueError: seeds overlapping the training seeds on the training scenario, a bad
            parameter (named, with its value), a bad run (:func:`load_run`), the run's
            ``cell_size`` making too large a grid on the scenario's map, or no eligible
            held-out pedestrian.
    """
    from crowdpilot.crowd.registry import make_model
    from crowdpilot.simulation import check_time_step

    seed = check_int(seed, "seed", lo=0)
    episodes = check_int(episodes, "episodes", lo=1)
    pedestrians = check_int(pedestrians, "pedestrians", lo=1)
    steps = check_int(steps, "steps", lo=1)
    min_cells = check_int(min_cells, "min_cells", lo=2)
    dt = check_time_step(scenario, scenario.time_step, f"{scenario.source}: time_step")
    config, fs, theta = load_run(run_dir)
    check_grid(
        scenario.map.width,
        scenario.map.height,
        config["cell_size"],
        f"{Path(run_dir) / 'config.json'}: cell_size",
    )
    seeds = [seed + e for e in range(episodes)]
    if scenario.name == config.get("scenario"):
        clash = sorted(set(seeds) & {int(s) for s in config["train_seeds"]})
        if clash:
            raise ValueError(
                f"evaluation seeds {clash} were used for training on {scenario.name!r}; "
                "held-out seeds must be disjoint from the training seeds"
            )
    h = float(config["cell_size"])
    grid = scenario.map.rasterize(h)
    origin = (float(grid.origin[0]), float(grid.origin[1]))
    lattice = Lattice(grid.blocked, h, tuple(config["turns"]))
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
