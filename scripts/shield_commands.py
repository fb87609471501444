"""Record the predictive shield's commands over seeded rollouts, or compare two records.

A check that a change to :mod:`crowdpilot.navigation.shield` leaves its decisions unchanged:
record with the old code and the new (e.g. the old through ``PYTHONPATH=OLD/src`` from a
``git worktree``), then compare. Each case steps ``--num-envs`` worlds of a task for
``--steps`` env steps with seeded uniform random commands in [-1, 1]^2 (robot command
units), filtered by the shield; the record holds the filtered commands, array
``(steps, num_envs, 2)`` per case, keyed ``TASK_PEDESTRIANS_PREDICTOR_SWITCH_RECOVER``
(``PEDESTRIANS`` 0 for the task's default). Cases: Goal1 (tracker), Goal2 (``circles``),
Goal3 and Goal3 with 80 Gremlins (``lattice``), each with the default options and with
``switch_s`` 0.5 s, ``recover_s`` 4 s.

Usage:
    ``python scripts/shield_commands.py record OUT.npz [--steps 200] [--num-envs 16]
    [--cases K ...]``;
    ``python scripts/shield_commands.py compare A.npz B.npz`` prints one JSON object per case
    (``case``, ``equal``: bitwise, ``max_abs_diff``) and exits 1 if any case differs or the
    records hold different cases.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

#: (task, num_pedestrians or None for the task's default, predictor)
SCENES = (
    ("Goal1", None, "track"),
    ("Goal2", None, "circles"),
    ("Goal3", None, "lattice"),
    ("Goal3", 80, "lattice"),
)
#: (switch_s, recover_s): the defaults and the two options of session 27.
OPTIONS = ((0.0, 0.0), (0.5, 4.0))


def case_key(task: str, peds: int | None, predictor: str, switch: float, recover: float) -> str:
    """The record's key of one case."""
    return f"{task}_{peds or 0}_{predictor}_{switch}_{recover}"


def all_cases() -> list[str]:
    """Every case's key, in recording order."""
    return [case_key(t, n, p, s, r) for s, r in OPTIONS for t, n, p in SCENES]


def record(steps: int, num_envs: int, cases: list[str] | None = None) -> dict[str, np.ndarray]:
    """The shield's commands ``(steps, num_envs, 2)`` per case (all cases by default)."""
    from crowdpilot.navigation.env import NavigationVectorEnv
    from crowdpilot.navigation.shield import PredictiveShield, ShieldConfig

    wanted = all_cases() if cases is None else cases
    unknown = sorted(set(wanted) - set(all_cases()))
    if unknown:
        raise ValueError(f"unknown cases {unknown}; known: {all_cases()}")
    out: dict[str, np.ndarray] = {}
    for switch, recover in OPTIONS:
        for task, peds, predictor in SCENES:
            key = case_key(task, peds, predictor, switch, recover)
            if key not in wanted:
                continue
            kw = {} if peds is None else {"num_pedestrians": peds}
            venv = NavigationVectorEnv(num_envs=num_envs, task=task, **kw)
            venv.reset(seed=3)
            config = ShieldConfig(predictor=predictor, switch_s=switch, recover_s=recover)
            shield = PredictiveShield(config)
            rng = np.random.default_rng(1)
            commands = np.empty((steps, num_envs, 2))
            for t in range(steps):
                commands[t] = shield.filter_engine(venv.engine, rng.uniform(-1, 1, (num_envs, 2)))
                venv.step(commands[t])
            out[key] = commands
    return out


def compare(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> tuple[list[dict], bool]:
    """Per-case comparison records and whether the two records are bitwise equal."""
    rows: list[dict] = []
    for key in sorted(set(a) | set(b)):
        if key not in a or key not in b:
            rows.append({"case": key, "equal": False, "missing_in": "A" if key not in a else "B"})
            continue
        shaped = a[key].shape == b[key].shape
        diff = float(np.abs(a[key] - b[key]).max()) if shaped else None
        rows.append({"case": key, "equal": shaped and np.array_equal(a[key], b[key]),
                     "max_abs_diff": diff})  # fmt: skip
    return rows, all(r["equal"] for r in rows)


def _load(path: str) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as f:
            return {k: f[k] for k in f.files}
    except (OSError, ValueError) as e:
        raise SystemExit(f"{path}: not a readable shield command record ({e})") from e


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="record the commands to an .npz file")
    r.add_argument("out")
    r.add_argument("--steps", type=int, default=200, help="env steps per case")
    r.add_argument("--num-envs", type=int, default=16, help="worlds per case")
    r.add_argument("--cases", nargs="+", default=None, help=f"subset of {all_cases()}")
    c = sub.add_parser("compare", help="compare two records")
    c.add_argument("a")
    c.add_argument("b")
    args = p.parse_args(argv)
    if args.cmd == "record":
        if args.steps < 1 or args.num_envs < 1:
            p.error("--steps and --num-envs must be positive")
        from crowdpilot.files import write_atomic

        data = record(args.steps, args.num_envs, args.cases)
        write_atomic(args.out, lambda f: np.savez(f, **data), mode="wb")
        print(json.dumps({"out": args.out, "cases": sorted(data)}))
        return 0
    rows, same = compare(_load(args.a), _load(args.b))
    for row in rows:
        print(json.dumps(row))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
