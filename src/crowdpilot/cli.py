"""The ``crowdpilot`` command line: one program, sub-commands.

* ``crowdpilot scenarios`` lists the built-in scenarios.
* ``crowdpilot simulate SCENARIO --model continuum|gremlins|social-force --steps N --seed S
  --out DIR`` runs a crowd and writes ``trajectories.npz`` (see :mod:`crowdpilot.trajectories`),
  ``simulation.gif`` and ``summary.json`` (keys in :mod:`crowdpilot.simulation`) into ``DIR``.
* ``crowdpilot render --task TASK --policy random|DIR --gif OUT.gif [--seed S] [--steps N]``
  runs one episode of a continuous navigation task (``Goal0`` .. ``Goal3``, ``Crowd``) and
  writes a top-down GIF (scripted policies: :mod:`crowdpilot.navigation.policies`; ``DIR``: a
  trained run, loaded by :mod:`crowdpilot.learning.cli`).

Agents of a scenario group that never entered the run (still pending at the end, or due
after it) are reported as ``crowdpilot: warning: group ...`` lines on stderr.
Invalid input ends with ``crowdpilot: error: ...`` on stderr and exit status 2; a file that
cannot be written (an ``OSError``) with exit status 1; Ctrl-C with ``crowdpilot: interrupted``
and exit status 130 (no traceback in any of these).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from crowdpilot import __version__
from crowdpilot.files import write_json_atomic


class CliError(Exception):
    """A user-facing error: printed without a traceback."""


#: Largest ``--seed``: episodes, worlds and stages are seeded ``seed + i``, and numpy's legacy
#: and torch's seeds stop at ``2**32 - 1`` (the same bound as ``ContinuousTrainConfig.seed``).
MAX_SEED = 2**31 - 1


def seed_int(text: str) -> int:
    """Argparse type of every ``--seed``: an integer in ``[0, MAX_SEED]`` (argparse names it)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {value}")
    if value > MAX_SEED:
        raise argparse.ArgumentTypeError(f"must be an integer <= {MAX_SEED}, got {value}")
    return value


def _cmd_scenarios(args: argparse.Namespace) -> int:
    from crowdpilot.world.scenario import builtin_scenarios

    items = builtin_scenarios()
    if args.json:
        print(json.dumps(items, indent=2))
    else:
        width = max(len(k) for k in items)
        for name, desc in items.items():
            print(f"{name:<{width}}  {desc}")
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    from crowdpilot.crowd.registry import make_model
    from crowdpilot.render import render_gif
    from crowdpilot.simulation import PendingAgentsWarning, check_time_step, run_simulation
    from crowdpilot.trajectories import save_trajectories
    from crowdpilot.world.scenario import load_scenario

    if args.steps < 1:
        raise CliError(f"--steps must be >= 1, got {args.steps}")
    if args.max_frames < 1:
        raise CliError(f"--max-frames must be >= 1, got {args.max_frames}")
    scenario = load_scenario(args.scenario)
    # Before anything is written: finite, > 0 and at most one agent radius per step.
    if args.dt is None:
        check_time_step(scenario, scenario.time_step, f"{scenario.source}: time_step")
    else:
        check_time_step(scenario, args.dt, "--dt")
    model = make_model(args.model)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", PendingAgentsWarning)
        result = run_simulation(
            scenario, model, steps=args.steps, seed=args.seed, dt=args.dt, progress=not args.quiet
        )
    for w in caught:  # agents that never entered: one line per group, even with --quiet
        if issubclass(w.category, PendingAgentsWarning):
            print(f"crowdpilot: warning: {w.message}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    save_trajectories(result.trajectories, out / "trajectories.npz")
    files = ["trajectories.npz", "summary.json"]
    if not args.no_gif:
        render_gif(
            result.trajectories,
            scenario,
            out / "simulation.gif",
            max_frames=args.max_frames,
            density=args.density,
        )
        files.append("simulation.gif")
    summary = {**result.summary, "files": files}
    write_json_atomic(out / "summary.json", summary)
    if not args.quiet:
        print(json.dumps(summary, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``crowdpilot`` program."""
    from crowdpilot.crowd.registry import MODEL_NAMES

    parser = argparse.ArgumentParser(prog="crowdpilot", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"crowdpilot {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("scenarios", help="list the built-in scenarios")
    p.add_argument("--json", action="store_true", help="print a JSON object name -> description")
    p.set_defaults(func=_cmd_scenarios)

    p = sub.add_parser(
        "simulate", help="run a crowd simulation and write trajectories, GIF, summary"
    )
    p.add_argument("scenario", help="built-in scenario name or path to a scenario .toml file")
    p.add_argument("--model", choices=MODEL_NAMES, default="continuum", help="crowd model")
    p.add_argument("--steps", type=int, default=300, help="number of steps (default 300)")
    p.add_argument("--seed", type=seed_int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--dt",
        type=float,
        default=None,
        help="time step in seconds (default: the scenario's time_step); at most the "
        "smallest radius_lo / speed_hi over the scenario's groups (an agent moves at most its "
        "radius per step; 0.167-0.179 s on the built-in scenarios)",
    )
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    p.add_argument("--no-gif", action="store_true", help="skip the animation")
    p.add_argument("--density", action="store_true", help="shade crowd density in the GIF")
    p.add_argument("--max-frames", type=int, default=150, help="frames in the GIF (default 150)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary on stdout")
    p.set_defaults(func=_cmd_simulate)

    from crowdpilot.learning.cli import add_learning_parsers

    add_learning_parsers(sub)
    from crowdpilot.irl.cli import add_irl_parser

    add_irl_parser(sub)
    from crowdpilot.navigation.cli import add_render_parser

    add_render_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``crowdpilot`` console script; returns the exit status."""
    from crowdpilot.trajectories import TrajectoryFileError
    from crowdpilot.world.scenario import ScenarioError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.func(args)
    except (CliError, ScenarioError, TrajectoryFileError, ValueError) as exc:
        print(f"crowdpilot: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"crowdpilot: error: {exc}", file=sys.stderr)
        return 1
    except MemoryError as exc:
        # e.g. a scenario map or crowd capacity far beyond this machine (numpy names the size)
        print(
            f"crowdpilot: error: out of memory ({str(exc) or 'allocation failed'}): the input asks "
            "for more than this machine has (a larger cell size, map or fewer agents?)",
            file=sys.stderr,
        )
        return 1
    except KeyboardInterrupt:
        print("crowdpilot: interrupted", file=sys.stderr)
        return 130
    return code


if __name__ == "__main__":
    sys.exit(main())
