"""``crowdpilot train`` and ``crowdpilot evaluate``: the learning sub-commands.

* ``crowdpilot train TASK --algo qlearning|dqn --state cell|cell_lidar|cell_heading_lidar|
  goal_lidar_memory --episodes N --seed S --out DIR`` trains on a grid task (``GridGoal0/1/2``)
  and writes a run directory (see :mod:`crowdpilot.learning.grid`); ``--reward
  default|sparse|seed|progress`` picks the reward,
  ``--resume`` continues a Q-learning run from its last checkpoint or, once finished, up to a
  larger ``--episodes`` (DQN runs cannot be resumed).
* ``crowdpilot evaluate DIR --episodes 200 --json`` plays the greedy policy of a run and
  prints ``success_rate``, ``collision_rate``, ``timeout_rate``, ``mean_steps_to_goal``,
  ``mean_return``, ``episodes``; the result is also saved as ``DIR/eval.json``.

Continuous tasks (``Goal0``-``Goal3``, ``Crowd``; :mod:`crowdpilot.learning.continuous`):

* ``crowdpilot train TASK --algo reinforce|ppo|sac|ppo-lag --steps N --num-envs B
  --cost-limit C --seed S --out DIR [--resume] [--curriculum] [--config FILE]``: flags override
  the TOML/YAML config file, which overrides the defaults; unknown config keys are errors.
  ``--resume`` of a finished run continues from its final model up to the new ``--steps``;
  ``--resume`` starts from the run's recorded config (flags and ``--config`` override it, and
  a change other than ``steps`` or ``max_wall_s`` is refused), so ``train TASK --resume --out
  DIR`` continues a killed run as it was started. A ``task`` key in the config file must name TASK.

Flags of the other task family (``--lr`` for ``Goal1``, ``--steps`` for ``GridGoal1``, ...)
are errors naming them; an existing run in ``--out`` is never overwritten without ``--resume``.
* ``crowdpilot evaluate DIR [--task TASK] --episodes N --seed S --json``: the metrics of
  :mod:`crowdpilot.evaluation.metrics` (``success_rate``, ``cost_per_episode``, ... each with
  ``_ci95`` and ``_n``), also saved as ``DIR/eval.json`` (``eval_shield.json`` behind a
  shield, ``eval_planner_filter.json`` behind the planner filter), or to ``--out FILE``.
* ``crowdpilot render --task TASK --policy DIR --gif out.gif`` plays a trained run (the loader
  is registered by :func:`add_learning_parsers`).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

#: ``--shield-predictor`` choices: :data:`crowdpilot.navigation.shield.PREDICTORS` (not
#: imported here, to keep ``crowdpilot --help`` free of the numba kernels).
SHIELD_PREDICTORS = ("track", "circles", "lattice")
#: ``crowdpilot plan --primitives`` choices: the planner's ``PRIMITIVE_SETS`` (a copy, so
#: ``--help`` does not compile the planner; a test keeps them equal).
PLANNER_PRIMITIVES = ("basic", "grid5")
#: Continuous-task flags and the config fields they set (``None`` = not given).
_CONT_FLAGS = {
    "algo": "algo",
    "steps": "steps",
    "num_envs": "num_envs",
    "cost_limit": "cost_limit",
    "seed": "seed",
    "curriculum": "curriculum",
    "max_wall_s": "max_wall_s",
    "shield": "shield",
    "init_from": "init_from",
}
#: ``train`` flags of one task family only (argparse dest -> flag); their defaults are
#: ``None`` (``False`` for switches) so that giving one for the other family is an error.
_CONT_ONLY = {
    "steps": "--steps",
    "num_envs": "--num-envs",
    "cost_limit": "--cost-limit",
    "curriculum": "--curriculum",
    "max_wall_s": "--max-wall-s",
    "shield": "--shield",
    "shield_predictor": "--shield-predictor",
    "init_from": "--init-from",
    "config": "--config",
}
_GRID_ONLY = {
    "state": "--state",
    "reward": "--reward",
    "action_mode": "--action-mode",
    "max_episode_steps": "--max-episode-steps",
    "episodes": "--episodes",
    "lr": "--lr",
    "final_lr": "--final-lr",
    "gamma": "--gamma",
    "epsilon_decay": "--epsilon-decay",
}
#: Documented defaults of the grid-only flags (applied when not given).
_GRID_DEFAULTS = {"state": "cell", "reward": "default", "action_mode": "turn", "episodes": 15_000}


def _reject_flags(args: argparse.Namespace, flags: dict[str, str], family: str) -> None:
    """Raise ValueError naming every flag of ``flags`` given on the command line."""
    values = {flag: getattr(args, dest) for dest, flag in flags.items()}
    given = [flag for flag, v in values.items() if v is not None and v is not False]
    if given:
        other = "grid" if family == "continuous" else "continuous"
        raise ValueError(
            f"{', '.join(given)}: only for {other} tasks, but {args.task} is a {family} task"
        )


def _train_continuous(args: argparse.Namespace) -> int:
    from crowdpilot.envs import resolve_env_id
    from crowdpilot.learning.continuous import (
        ALGOS,
        ContinuousTrainConfig,
        load_config_file,
        train_continuous,
    )

    _reject_flags(args, _GRID_ONLY, "continuous")
    if args.algo is not None and args.algo not in ALGOS:
        raise ValueError(f"--algo must be one of {ALGOS} for continuous tasks, got {args.algo!r}")
    values: dict[str, Any] = _recorded_config(Path(args.out)) if args.resume else {}
    if args.config:
        given = load_config_file(args.config)
        if "task" in given and not isinstance(given["task"], str):
            raise ValueError(f"{args.config}: task must be a string, got {given['task']!r}")
        if "task" in given and resolve_env_id(given["task"]) != resolve_env_id(args.task):
            raise ValueError(
                f"{args.config}: task {given['task']!r} differs from the command's task "
                f"{args.task!r}; give one of them"
            )
        values.update(given)
    for flag, key in _CONT_FLAGS.items():
        v = getattr(args, flag)
        if v is not None and v is not False:
            values[key] = v
    values["task"] = args.task
    if args.shield_predictor is not None:
        if not values.get("shield"):
            raise ValueError("--shield-predictor is an option of --shield: give --shield too")
        options = dict(values.get("shield_options", {}))
        options["predictor"] = args.shield_predictor
        values["shield_options"] = options
    try:
        config = ContinuousTrainConfig(**values)
    except TypeError as exc:
        raise ValueError(f"invalid config: {exc}") from exc
    metrics = train_continuous(config, args.out, resume=args.resume, progress=not args.quiet)
    if not args.quiet:
        print(json.dumps(metrics, indent=2))
    return 0


def _recorded_config(out: Path) -> dict[str, Any]:
    """The config fields of the continuous run in ``out`` (``{}`` if there is none).

    ``train --resume`` starts from them, so only what changes (``--steps``) need be given.

    Raises:
        ValueError: a corrupt ``config.json`` (named).
    """
    from crowdpilot.files import read_json_object
    from crowdpilot.learning.continuous import config_keys

    path = out / "config.json"
    if not path.is_file():
        return {}
    recorded = read_json_object(path, "run config")
    if recorded.get("kind") != "continuous":
        return {}  # another kind of run: training names what does not fit
    return {k: recorded[k] for k in config_keys() if k in recorded and k != "task"}


#: ``train`` flags of a grid run that ``--resume`` takes from its ``config.json`` when not
#: given (argparse dest = config key); the tabular ones only from a Q-learning run.
_GRID_RECORDED = ("algo", "state", "reward", "action_mode", "max_episode_steps", "episodes")
_GRID_TABULAR = ("lr", "final_lr", "gamma", "epsilon_decay")
#: What each of them must be in ``config.json`` (types, and how to say it).
_RECORDED_TYPES: dict[str, tuple[type | tuple[type, ...], str]] = {
    **{k: (str, "a string") for k in ("algo", "state", "reward", "action_mode")},
    **{k: (int, "an integer") for k in ("episodes", "max_episode_steps", "seed")},
    **{k: ((int, float), "a number") for k in _GRID_TABULAR},
}


def _fill_from_recorded_grid_run(args: argparse.Namespace) -> None:
    """Give the flags not on the command line the values of the grid run in ``--out``.

    So ``train GridGoal1 --resume --out DIR`` continues a killed run as it was started (a
    change is still refused by the run's config check). Nothing happens without a run.

    Raises:
        ValueError: a corrupt ``config.json`` (named).
    """
    from crowdpilot.files import read_json_object

    path = Path(args.out) / "config.json"
    if not path.is_file():
        return
    recorded = read_json_object(path, "run config")
    if recorded.get("kind") == "continuous":
        return  # another kind of run: training names what does not fit
    keys: tuple[str, ...] = (*_GRID_RECORDED, "seed")
    if (args.algo or recorded.get("algo")) == "qlearning":
        keys += _GRID_TABULAR
    for key in keys:
        value = recorded.get(key)
        if getattr(args, key) is not None or value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, _RECORDED_TYPES[key][0]):
            raise ValueError(
                f"{path}: corrupt run config: {key} must be {_RECORDED_TYPES[key][1]}, "
                f"got {value!r}"
            )
        setattr(args, key, value)


def _cmd_train(args: argparse.Namespace) -> int:
    from crowdpilot.envs import resolve_env_id
    from crowdpilot.learning.continuous import is_continuous_task

    resolve_env_id(args.task)  # an unknown task is named before any flag is judged
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise ValueError(f"--out {args.out}: is a file, not a run directory")
    if is_continuous_task(args.task):
        return _train_continuous(args)
    from crowdpilot.learning.grid import ALGOS, GridTrainConfig, train_grid

    _reject_flags(args, _CONT_ONLY, "grid")
    if args.resume:
        _fill_from_recorded_grid_run(args)
    if args.algo is None:
        args.algo = "qlearning"
    if args.algo not in ALGOS:
        raise ValueError(f"--algo must be one of {ALGOS} for grid tasks, got {args.algo!r}")
    if args.seed is None:
        args.seed = 0
    for dest, default in _GRID_DEFAULTS.items():
        if getattr(args, dest) is None:
            setattr(args, dest, default)

    tabular = {k: getattr(args, k) for k in _GRID_TABULAR if getattr(args, k) is not None}
    if tabular and args.algo != "qlearning":
        raise ValueError("--lr/--final-lr/--gamma/--epsilon-decay apply to --algo qlearning only")
    config = GridTrainConfig(
        task=args.task,
        algo=args.algo,
        state=args.state,
        reward=args.reward,
        action_mode=args.action_mode,
        max_episode_steps=args.max_episode_steps,
        episodes=args.episodes,
        seed=args.seed,
        **tabular,
    )
    metrics = train_grid(config, args.out, resume=args.resume, progress=not args.quiet)
    if not args.quiet:
        print(json.dumps(metrics, indent=2))
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from crowdpilot.files import write_json_atomic
    from crowdpilot.learning.continuous import evaluate_continuous_run, is_continuous_run
    from crowdpilot.learning.grid import evaluate_run

    if args.episodes is not None and args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    shielded = args.shield or any(
        v is not None
        for v in (
            args.shield_horizon,
            args.shield_margin,
            args.shield_predictor,
            args.shield_switch,
            args.shield_recover,
        )
    )
    filtered = (
        args.planner_filter or args.filter_tolerance is not None or args.filter_stall_s is not None
    )
    if shielded and filtered:
        raise ValueError("--shield and --planner-filter are alternatives: give one")
    if args.out:
        _check_writable(Path(args.out))  # before the evaluation, not after it
    if is_continuous_run(args.run):
        shield: Any = None
        if shielded:
            from crowdpilot.learning.continuous import make_shield

            given = {
                "horizon_s": args.shield_horizon,
                "margin_m": args.shield_margin,
                "predictor": args.shield_predictor,
                "switch_s": args.shield_switch,
                "recover_s": args.shield_recover,
            }
            shield = make_shield({k: v for k, v in given.items() if v is not None})
        elif filtered:
            from crowdpilot.navigation.planner_filter import PlannerFilter

            given = {"tolerance": args.filter_tolerance, "stall_s": args.filter_stall_s}
            shield = PlannerFilter(**{k: v for k, v in given.items() if v is not None})
        result = evaluate_continuous_run(
            args.run,
            task=args.task,
            episodes=args.episodes if args.episodes is not None else 100,
            seed=args.seed,
            shield=shield,
            progress=True,
            per_episode=args.per_episode,
        )
    else:
        if args.task is not None or shielded or filtered or args.per_episode:
            raise ValueError(
                "--task, --shield, --planner-filter and --per-episode are only for "
                "continuous-task runs"
            )
        episodes = args.episodes if args.episodes is not None else 200
        result = evaluate_run(args.run, episodes=episodes, seed=args.seed)
    name = "eval_shield.json" if shielded else "eval_planner_filter.json" if filtered else None
    out = Path(args.out) if args.out else Path(args.run) / (name or "eval.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out, result)
    _print_result(result, args.json)
    return 0


def _print_result(result: dict[str, Any], as_json: bool) -> None:
    """Print an evaluation result as JSON or as aligned ``key: value`` lines."""
    if as_json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k:>20}: {v}")


def add_learning_parsers(sub: Any) -> None:
    """Add the ``train``, ``evaluate`` and ``plan`` sub-parsers to the ``crowdpilot`` program."""
    from crowdpilot.cli import seed_int
    from crowdpilot.learning.continuous import ALGOS as CONT_ALGOS
    from crowdpilot.learning.grid import ALGOS, REWARDS, STATES

    _register_render_loader()
    p = sub.add_parser("train", help="train a policy on a task and write a run directory")
    p.add_argument("task", help="env id or short name, e.g. GridGoal1 or Goal1")
    p.add_argument(
        "--algo",
        choices=ALGOS + CONT_ALGOS,
        default=None,
        help="learning algorithm (grid: qlearning (default), dqn; continuous: reinforce, "
        "ppo (default), sac, ppo-lag)",
    )
    p.add_argument(
        "--state",
        choices=STATES,
        default=None,
        help="observation encoding of the grid tasks (default: cell, 400 states)",
    )
    p.add_argument(
        "--reward",
        choices=REWARDS,
        default=None,
        help="reward mode (grid; default: the task's own)",
    )
    p.add_argument(
        "--action-mode",
        choices=("turn", "relative"),
        default=None,
        help="grid actions: turn (turns do not move, default) or relative (turn, then step)",
    )
    p.add_argument(
        "--max-episode-steps",
        type=int,
        default=None,
        help="grid time limit in steps (default: the registered 200)",
    )
    p.add_argument(
        "--episodes", type=int, default=None, help="training episodes (grid; default 15000)"
    )
    p.add_argument(
        "--lr", type=float, default=None, help="Q-learning rate (grid; default the seed's 0.9)"
    )
    p.add_argument(
        "--final-lr",
        type=float,
        default=None,
        help="Q-learning rate once epsilon is 0 (grid; default 1e-4)",
    )
    p.add_argument(
        "--gamma", type=float, default=None, help="Q-learning discount (grid; default 0.9)"
    )
    p.add_argument(
        "--epsilon-decay",
        type=float,
        default=None,
        help="Q-learning epsilon decrease per episode (grid; default the seed's 1e-4)",
    )
    p.add_argument("--steps", type=int, default=None, help="env steps (continuous)")
    p.add_argument(
        "--num-envs", type=int, default=None, help="worlds simulated together (continuous)"
    )
    p.add_argument(
        "--cost-limit",
        type=float,
        default=None,
        help="limit on the mean episode cost (ppo-lag; continuous, default 1.0)",
    )
    p.add_argument(
        "--curriculum",
        action="store_true",
        help="train Goal0 -> ... -> TASK (continuous); stage k of n ends when its last 100 "
        "episodes have success >= 0.9 and mean cost <= --cost-limit, or at steps * (k + 1) / n "
        "steps in all (promote_window, promote_success in --config)",
    )
    p.add_argument(
        "--max-wall-s",
        type=float,
        default=None,
        help="wall-time budget in seconds: stop at --steps or this, whichever first (continuous)",
    )
    p.add_argument(
        "--shield",
        action="store_true",
        help="train behind the predictive safety shield (continuous; shield_options in --config)",
    )
    p.add_argument(
        "--shield-predictor",
        choices=SHIELD_PREDICTORS,
        default=None,
        help="the shield's pedestrian prediction: track (default; constant turn rate of the "
        "sensed pedestrians), circles or lattice (Gremlin tasks: the space-time planner's "
        "identified circles, and on Goal3 the identified Perlin field)",
    )
    p.add_argument(
        "--init-from",
        default=None,
        metavar="RUN",
        help="start from the final policy weights of the finished run RUN (continuous; "
        "fine-tuning, e.g. behind a shield: the run counts its own steps and wall time)",
    )
    p.add_argument("--config", default=None, help="TOML/YAML config file (continuous)")
    p.add_argument("--seed", type=seed_int, default=None, help="random seed (default 0)")
    p.add_argument("--out", required=True, help="run directory (created if missing)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out: from its last checkpoint, or, if it is finished, from "
        "its final model up to the new --steps (continuous) or --episodes (Q-learning); "
        "not for --algo dqn",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("evaluate", help="evaluate a trained run")
    p.add_argument("run", help="run directory written by `crowdpilot train`")
    p.add_argument(
        "--task", default=None, help="continuous runs: task to evaluate on (default: trained on)"
    )
    p.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="evaluation episodes (default 200 grid, 100 continuous)",
    )
    p.add_argument("--seed", type=seed_int, default=10_000, help="seed of the first episode")
    p.add_argument(
        "--out",
        default=None,
        help="write the JSON result to this file (atomically) instead of the run's eval*.json",
    )
    p.add_argument(
        "--shield",
        action="store_true",
        help="continuous runs: put the predictive safety shield between policy and robot "
        "(crowdpilot.navigation.shield); the result goes to eval_shield.json",
    )
    p.add_argument(
        "--shield-horizon", type=float, default=None, help="shield horizon, seconds (default 2.0)"
    )
    p.add_argument(
        "--shield-margin",
        type=float,
        default=None,
        help="shield clearance margin, metres (default 0.05)",
    )
    p.add_argument(
        "--shield-predictor",
        choices=SHIELD_PREDICTORS,
        default=None,
        help="the shield's pedestrian prediction (default track; see train --help)",
    )
    p.add_argument(
        "--shield-switch",
        type=float,
        default=None,
        help="shield: hold each candidate command this many seconds, then try every grid "
        "command as its continuation (default 0: candidates held for the whole horizon)",
    )
    p.add_argument(
        "--shield-recover",
        type=float,
        default=None,
        help="shield liveness: steer a robot that has not come 0.5 m closer to its goal for "
        "this many seconds to the goal, by the safe candidate ending nearest it, until it "
        "does (default 0: off)",
    )
    p.add_argument(
        "--planner-filter",
        action="store_true",
        help="continuous runs: check every command with the space-time planner's prediction "
        "and search and replace unsafe ones by the planner's "
        "(crowdpilot.navigation.planner_filter); the result goes to eval_planner_filter.json",
    )
    p.add_argument(
        "--filter-tolerance",
        type=float,
        default=None,
        help="predicted contact steps a kept command may have (default 0.05)",
    )
    p.add_argument(
        "--filter-stall-s",
        type=float,
        default=None,
        help="hand a world to the planner for the rest of its episode (or until its goal "
        "moves) after this many seconds without 0.5 m of progress towards the goal (or half "
        "the way left to the goal disc) (default 4.0; 0 never)",
    )
    p.add_argument(
        "--per-episode",
        action="store_true",
        help="continuous runs: also give each episode's values (per_episode) and the cost "
        "per episode in each second (cost_by_second)",
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser(
        "plan",
        help="evaluate the model-based space-time planner (crowdpilot.navigation.planner)",
    )
    p.add_argument("task", help="continuous task, e.g. Goal3")
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    p.add_argument("--seed", type=seed_int, default=10_000, help="seed of the first episode")
    p.add_argument("--num-envs", type=int, default=16, help="worlds planned together")
    p.add_argument(
        "--num-pedestrians", type=int, default=None, help="Gremlins per world (task default)"
    )
    p.add_argument(
        "--circles",
        choices=("identify", "true"),
        default="identify",
        help="identify the Gremlins' circles from their positions (default) or read the "
        "true ones from the engine (a diagnostic bound)",
    )
    p.add_argument("--beam", type=int, default=None, help="search beam width (default 256)")
    p.add_argument(
        "--primitives",
        choices=PLANNER_PRIMITIVES,
        default=None,
        help="motion primitives of the search: the 11 basic ones (default) or every wheel "
        "command of the 5 x 5 grid (25, slower)",
    )
    p.add_argument(
        "--spread", type=float, default=None, help="Gremlin widening, metres (default sigma)"
    )
    p.add_argument(
        "--contact-weight",
        type=float,
        default=None,
        help="cost of one predicted contact step in lattice layers of 0.12 s (default 1000; "
        "lower trades contacts for time, e.g. in dense crowds)",
    )
    p.add_argument(
        "--terminal",
        choices=("distance", "crowd"),
        default=None,
        help="cost-to-go beyond the horizon: straight line to the goal (default) or the "
        "cheapest path through the horizon's mean crowd",
    )
    p.add_argument(
        "--field",
        choices=("none", "learn", "lattice", "true"),
        default=None,
        help="Goal3's Perlin offsets: unknown (none), mapped online from the Gremlins' motion "
        "(learn), mapped and the episode's Perlin lattice identified from the map, which "
        "also gives the circles (lattice, default) or read from the engine (true; with "
        "--circles true: the exact future, a diagnostic bound)",
    )
    p.add_argument(
        "--field-spread",
        type=float,
        default=None,
        help="least widening of a Gremlin the field map predicts, metres (default 0: the "
        "map's own error estimate)",
    )
    p.add_argument(
        "--field-spread-until",
        type=float,
        default=None,
        help="hold --field-spread only for an episode's first seconds (default: throughout)",
    )
    p.add_argument(
        "--naive-start",
        action="store_true",
        help="plan an episode's first steps without the reported velocities, the smoothness "
        "residuals and the early replanning (for comparison)",
    )
    p.add_argument(
        "--per-episode",
        action="store_true",
        help="also give each episode's values (per_episode) and the cost per episode in each "
        "second (cost_by_second)",
    )
    p.add_argument("--out", default=None, help="also write the JSON result here (atomically)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=_cmd_plan)


def _cmd_plan(args: argparse.Namespace) -> int:
    from crowdpilot.files import write_json_atomic
    from crowdpilot.navigation.planner import PlannerConfig, evaluate_planner

    given: dict[str, Any] = {"circles": args.circles}
    if args.beam is not None:
        given["beam"] = args.beam
    if args.primitives is not None:
        given["primitives"] = args.primitives
    if args.spread is not None:
        given["spread_m"] = args.spread
    if args.contact_weight is not None:
        given["contact_weight"] = args.contact_weight
    if args.terminal is not None:
        given["terminal"] = args.terminal
    if args.field is not None:
        given["field"] = args.field
    if args.field_spread is not None:
        given["field_spread_m"] = args.field_spread
    if args.field_spread_until is not None:
        given["field_spread_until_s"] = args.field_spread_until
    if args.naive_start:
        given.update(start_from_velocity=False, early_replan_steps=0, smooth_weight=0.0)
    options = {} if args.num_pedestrians is None else {"num_pedestrians": args.num_pedestrians}
    if args.out:
        _check_writable(Path(args.out))  # before the (long) evaluation, not after it
    result = evaluate_planner(
        args.task,
        episodes=args.episodes,
        seed=args.seed,
        num_envs=args.num_envs,
        options=options,
        config=PlannerConfig(**given),
        progress=True,
        per_episode=args.per_episode,
    )
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(Path(args.out), result)
    _print_result(result, args.json)
    return 0


def _check_writable(out: Path) -> None:
    """Refuse an ``--out`` file that could not be written (ValueError naming why).

    That is a directory, or a path whose nearest existing ancestor is a file or not
    writable; missing directories are made when the file is written.
    """
    if out.is_dir():
        raise ValueError(f"--out {out}: is a directory; give a file name for the JSON")
    parent = out.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"--out {out}: {parent} is a file, not a directory")
    if not os.access(parent, os.W_OK):
        raise ValueError(f"--out {out}: {parent} is not writable")


def _register_render_loader() -> None:
    """Let ``crowdpilot render --policy RUN_DIR`` play a continuous-task run."""
    from crowdpilot.navigation.policies import POLICY_LOADERS, register_policy_loader

    def matches(spec: str) -> bool:
        # Every directory: the loader names what is wrong with one that is not a
        # continuous-task run (no config.json, a grid-task run, no or a corrupt model).
        return Path(spec).is_dir()

    def loader(spec: str, env: Any, seed: int) -> Any:
        from crowdpilot.learning.continuous import single_obs_policy

        return single_obs_policy(spec, env, seed)

    if not any(getattr(m, "_crowdpilot_runs", False) for m, _ in POLICY_LOADERS):
        matches._crowdpilot_runs = True  # type: ignore[attr-defined]
        register_policy_loader(matches, loader)
