"""``crowdpilot irl`` sub-commands: ``traces``, ``learn``, ``evaluate``, ``render``.

* ``crowdpilot irl traces SCENARIO --model continuum --episodes N --seed S --out DIR``
  records pedestrian traces (:mod:`crowdpilot.irl.traces`) into ``DIR/traces.npz``.
* ``crowdpilot irl learn --traces DIR --out RUN`` learns weights (:func:`~crowdpilot.irl.
  pipeline.learn`) into ``RUN/weights.json`` and ``RUN/config.json`` and prints them.
  Flags of one method only (local: ``--horizon --terminal --epochs --stride --lr --average
  --seed``; maxent: ``--max-iter``) are errors with the other ``--method``; ``--epochs``,
  ``--max-iter``, ``--horizon``, ``--stride`` and ``--max-traces`` must be >= 1, ``--lr``
  finite > 0, ``--radius`` in ``[0, 1e6]`` cells, ``--average`` in ``[0, 1)``.

Every flag is checked before anything is run or written; a bad value is an error that names
the flag and the value (``crowdpilot: error: --lr must be a finite number > 0, got inf``).
``irl traces --cell-size`` (metres) must make a grid of at most
:data:`crowdpilot.irl.checks.MAX_GRID_CELLS` cells on the scenario's map.
* ``crowdpilot irl evaluate RUN --scenario S --seed S [--json]`` runs the held-out
  comparison against the shortest path and prints/saves the table
  (``RUN/eval_<scenario>_seed<seed>.json``; keys in :mod:`crowdpilot.irl.pipeline`).
* ``crowdpilot irl render RUN --scenario S --seed S --index K --out FILE.png|.gif`` draws run
  ``K`` (a GIF draws the paths growing from start to goal).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def _out_dir(flag: str, value: str) -> Path:
    """``value`` as an output directory: refused (before any work) if it is an existing file."""
    out = Path(value)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{flag} {value}: exists and is not a directory")
    return out


def _traces(args: argparse.Namespace) -> int:
    from crowdpilot.irl.checks import check_grid, check_int
    from crowdpilot.irl.traces import record_traces, save_traces
    from crowdpilot.world.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    check_int(args.episodes, "--episodes", lo=1)
    check_int(args.steps, "--steps", lo=1)
    check_int(args.min_cells, "--min-cells", lo=2)
    check_grid(scenario.map.width, scenario.map.height, args.cell_size, "--cell-size")
    _out_dir("--out", args.out)
    ts = record_traces(
        scenario,
        args.episodes,
        args.seed,
        steps=args.steps,
        cell_size=args.cell_size,
        model_name=args.model,
        min_cells=args.min_cells,
    )
    path = save_traces(ts, args.out)
    if not args.quiet:
        print(json.dumps({**ts.meta, "file": str(path)}, indent=2))
    return 0


#: ``irl learn`` flags of one method only: argparse dest -> (flag, documented default).
#: Their argparse defaults are ``None`` so that giving one for the other method is an error.
_METHOD_FLAGS: dict[str, dict[str, tuple[str, Any]]] = {
    "local": {
        "horizon": ("--horizon", 10),
        "terminal": ("--terminal", "octile"),
        "epochs": ("--epochs", 1),
        "stride": ("--stride", 2),
        "lr": ("--lr", 0.02),
        "average": ("--average", 0.0),
        "seed": ("--seed", 0),
    },
    "maxent": {"max_iter": ("--max-iter", 30)},
}


def _method_options(args: argparse.Namespace) -> dict[str, Any]:
    """The method-specific ``learn`` arguments, defaults filled in.

    Raises:
        ValueError: a flag of the other method given, or a value out of range (named as
            the flag: ``--epochs must be >= 1, got 0``; ranges in
            :func:`crowdpilot.irl.pipeline.learn`).
    """
    from crowdpilot.irl.pipeline import check_learn_options

    for method, flags in _METHOD_FLAGS.items():
        given = [flag for dest, (flag, _) in flags.items() if getattr(args, dest) is not None]
        if given and method != args.method:
            raise ValueError(
                f"{', '.join(given)}: only for --method {method}, not --method {args.method}"
            )
    values = {
        dest: default if getattr(args, dest) is None else getattr(args, dest)
        for flags in _METHOD_FLAGS.values()
        for dest, (_, default) in flags.items()
    }
    check_learn_options(
        flags=True,
        method=args.method,
        radius=args.radius,
        max_traces=args.max_traces,
        features=_features(args),
        prior=args.prior,
        **values,
    )
    return values


def _features(args: argparse.Namespace) -> tuple[str, ...]:
    """The ``--features`` groups (default :data:`~crowdpilot.irl.features.DEFAULT_FEATURES`)."""
    from crowdpilot.irl.features import DEFAULT_FEATURES

    if args.features is None:
        return DEFAULT_FEATURES
    return tuple(f.strip() for f in args.features.split(",") if f.strip())


def _learn(args: argparse.Namespace) -> int:
    from crowdpilot.irl.pipeline import learn

    options = _method_options(args)
    feats = _features(args)
    _out_dir("--out", args.out)
    result = learn(
        args.traces,
        args.out,
        method=args.method,
        radius=args.radius,
        max_traces=args.max_traces,
        features=feats,
        prior=args.prior,
        **options,
    )
    if not args.quiet:
        print(json.dumps(result, indent=2))
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from crowdpilot.irl.checks import check_int
    from crowdpilot.irl.pipeline import evaluate, format_table
    from crowdpilot.world.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    for flag, value, lo in (
        ("--episodes", args.episodes, 1),
        ("--pedestrians", args.pedestrians, 1),
        ("--steps", args.steps, 1),
        ("--min-cells", args.min_cells, 2),
    ):
        check_int(value, flag, lo=lo)

    def progress(msg: str) -> None:
        print(msg, file=sys.stderr)

    table = evaluate(
        args.run,
        scenario,
        args.seed,
        episodes=args.episodes,
        pedestrians=args.pedestrians,
        steps=args.steps,
        min_cells=args.min_cells,
        model_name=args.model,
        progress=None if args.quiet else progress,
    )
    if args.json:
        print(json.dumps(table, indent=2))
    else:
        print(format_table(table))
    return 0


def _render(args: argparse.Namespace) -> int:
    from crowdpilot.irl.render import render_run
    from crowdpilot.world.scenario import load_scenario

    name = load_scenario(args.scenario).name
    src = Path(args.run) / f"eval_{name}_seed{args.seed}.npz"
    out = render_run(src, args.index, args.out)
    print(out)
    return 0


def add_irl_parser(subparsers: Any) -> None:
    """Add the ``irl`` command with its sub-commands to an argparse sub-parser set."""
    from crowdpilot.cli import seed_int
    from crowdpilot.crowd.registry import MODEL_NAMES

    irl = subparsers.add_parser("irl", help="learn to navigate like pedestrians (IRL)")
    sub = irl.add_subparsers(dest="irl_command", required=True)

    p = sub.add_parser("traces", help="record pedestrian traces on the lattice")
    p.add_argument("scenario", help="built-in scenario name or .toml path")
    p.add_argument("--model", choices=MODEL_NAMES, default="continuum", help="crowd model")
    p.add_argument("--episodes", type=int, default=2, help="episodes (default 2)")
    p.add_argument("--seed", type=seed_int, default=0, help="first seed (episode e: seed + e)")
    p.add_argument("--steps", type=int, default=600, help="steps per episode (default 600)")
    p.add_argument("--cell-size", type=float, default=0.5, help="lattice cell, m (default 0.5)")
    p.add_argument("--min-cells", type=int, default=4, help="shortest trace kept (cells)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--quiet", action="store_true", help="print nothing")
    p.set_defaults(func=_traces)

    p = sub.add_parser("learn", help="learn cost weights from traces")
    p.add_argument("--traces", required=True, help="trace directory (or traces.npz)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--method", choices=("local", "maxent"), default="local")
    p.add_argument("--radius", type=float, default=10.0, help="sensing radius, cells")
    # Method-specific flags default to None (see _METHOD_FLAGS for the documented defaults).
    p.add_argument("--horizon", type=int, default=None, help="horizon, steps (local; default 10)")
    p.add_argument(
        "--terminal",
        choices=("octile", "geodesic"),
        default=None,
        help="terminal prior of the local learner (distance to the goal beyond the window; "
        "default octile)",
    )
    p.add_argument(
        "--epochs", type=int, default=None, help="passes over the data, >= 1 (local; default 1)"
    )
    p.add_argument(
        "--stride", type=int, default=None, help="use every k-th step (local; default 2)"
    )
    p.add_argument(
        "--lr", type=float, default=None, help="Adam step on log-weights (local; default 0.02)"
    )
    p.add_argument("--max-traces", type=int, default=None, help="use at most N traces")
    p.add_argument(
        "--max-iter", type=int, default=None, help="L-BFGS iterations, >= 1 (maxent; default 30)"
    )
    p.add_argument("--seed", type=seed_int, default=None, help="shuffling seed (local; default 0)")
    p.add_argument(
        "--prior",
        choices=("empty", "mean"),  # crowdpilot.irl.pipeline.PRIORS (imported lazily)
        default="empty",
        help="crowd assumed beyond the sensing radius: none, or the traces' average crowd",
    )
    p.add_argument(
        "--average",
        type=float,
        default=None,
        help="iterate averaging: mean log-weights over the last fraction of the steps "
        "(local; default 0)",
    )
    p.add_argument(
        "--features",
        default=None,
        help="comma-separated feature groups (default: crowdpilot.irl.features.DEFAULT_FEATURES)",
    )
    p.add_argument("--quiet", action="store_true", help="print nothing")
    p.set_defaults(func=_learn)

    p = sub.add_parser("evaluate", help="learned vs shortest path on held-out pedestrians")
    p.add_argument("run", help="run directory written by `irl learn`")
    p.add_argument("--scenario", required=True, help="scenario name or .toml path")
    p.add_argument("--seed", type=seed_int, required=True, help="first held-out seed")
    p.add_argument("--episodes", type=int, default=5, help="held-out episodes (default 5)")
    p.add_argument("--pedestrians", type=int, default=4, help="pedestrians per episode")
    p.add_argument("--steps", type=int, default=600, help="steps per episode (default 600)")
    p.add_argument("--min-cells", type=int, default=20, help="shortest eligible human path")
    p.add_argument("--model", choices=MODEL_NAMES, default="continuum", help="crowd model")
    p.add_argument("--json", action="store_true", help="print the table as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=_evaluate)

    p = sub.add_parser("render", help="draw human / learned / shortest paths (PNG or animated GIF)")
    p.add_argument("run", help="run directory")
    p.add_argument("--scenario", required=True, help="scenario of the evaluation")
    p.add_argument("--seed", type=seed_int, required=True, help="seed of the evaluation")
    p.add_argument("--index", type=int, default=0, help="run index (default 0)")
    p.add_argument("--out", required=True, help="output .png, or .gif for an animation")
    p.set_defaults(func=_render)
