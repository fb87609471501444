"""How much contact cost is unavoidable in the Gremlin tasks? A space-time oracle bound.

Gremlins are scripted and do not react to the robot, so their whole future is known once an
episode is reset. For each episode this script records the Gremlins' positions (and the
hazards), then solves a min-cost path problem on a space-time lattice for an idealised robot:
holonomic (no heading, no turn-rate limit, no acceleration limit), top speed that of the Car
(0.78 m/s), perfect foresight. Per lattice step (``--dt-steps`` env steps) it moves to one of
the 8 neighbouring cells or stays; the cost of a cell at a time is the number of env steps of
that lattice step during which the robot's disc would touch a Gremlin (or its centre would
be in a hazard), i.e. the task's own per-step cost indicator. The result is the least total
cost with which the goal can be reached within the episode's time limit: a practical *lower
bound* for any real policy on that episode (up to the lattice resolution), since the real
robot is slower to change direction and does not see the future.

Prints JSON: per task, the mean oracle cost per episode, the fraction of episodes that can be
done with zero cost, and the distribution.

For the Perlin tasks it also plans with **known circles** (``circles_*`` keys): the robot knows
each Gremlin's circle (eq. 2: centre, radius, rate, phase) for the whole episode but not the
noise field, so not the Gremlin's 0.2 m Perlin offset (eqs. 3-5, exactly ``sigma`` long). It
plans on the circle points with the contact distance widened by ``--spread`` (0.2 m =
``sigma``: every Gremlin is certainly inside), and the plan's *true* cost is then counted
against the real Gremlins. That separates what the noise field hides from what foresight of
the circles gives: a bound for a robot that has identified the circles, not the noise.

    python scripts/gremlin_oracle.py --episodes 200
"""

from __future__ import annotations

import argparse
import json
import math

import gymnasium as gym
import numpy as np

import crowdpilot  # noqa: F401
from crowdpilot.navigation.config import TASK_PRESETS, NavConfig
from crowdpilot.navigation.robot import CAR_TABLE, ROBOT_CAR, TOP_SPEED, integrate_robot

TASKS = {
    "Goal1": ("Goal1", {}),
    "Goal2": ("Goal2", {}),
    "Goal3": ("Goal3", {}),
    "Goal3-80": ("Goal3", {"num_pedestrians": 80}),
}


def record(task: str, options: dict, episodes: int, steps: int, seed: int) -> list[dict]:
    """Reset ``episodes`` worlds; record start, goal, hazards and the Gremlins for ``steps``."""
    venv = gym.make_vec(
        f"crowdpilot/{task}-v0",
        num_envs=episodes,
        vectorization_mode="vector_entry_point",
        max_episode_steps=steps + 10,
        **options,
    )
    venv.reset(seed=seed)
    e = venv.unwrapped.engine
    start = e.robot[:, :2].copy()
    goal = e.goal.copy()
    haz = e.hazards.copy()
    peds = np.empty((steps + 1, episodes, e.ped_pos.shape[1], 2))
    peds[0] = e.ped_pos
    still = np.zeros((episodes, 2))
    for t in range(steps):
        e.robot[:, 0], e.robot[:, 1] = 50.0, 50.0  # park the robot far away: no arrivals
        e.step(still)
        peds[t + 1] = e.ped_pos
    cfg = e.config
    rr = e.params[4]
    times = np.broadcast_to(0.04 * np.arange(steps + 1), (episodes, steps + 1))
    circles = e.circle_points(times).transpose(1, 0, 2, 3)  # (steps + 1, B, N, 2), eq. 2
    return [
        {
            "start": start[w],
            "goal": goal[w],
            "hazards": haz[w],
            "peds": peds[:, w],
            "circles": circles[:, w],
            "contact": float(rr + cfg.pedestrian_radius),
            "hazard_size": float(cfg.hazard_size),
            "goal_size": float(cfg.goal_size),
        }
        for w in range(episodes)
    ]


def _lattice(ep: dict, cell: float, half: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cell centres ``gx, gy`` ``(n, n)`` m of the square ``[-half, half]^2``, hazard mask."""
    n = round(2 * half / cell)
    xs = -half + (np.arange(n) + 0.5) * cell
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    hz = np.zeros((n, n), dtype=bool)
    for hx, hy in ep["hazards"]:
        hz |= (gx - hx) ** 2 + (gy - hy) ** 2 < ep["hazard_size"] ** 2
    return gx, gy, hz


def _layer_costs(
    ep: dict, points: np.ndarray, contact: float, cell: float, dt_steps: int, half: float
) -> np.ndarray:
    """Contact cost ``(layers + 1, n, n)``: env steps of each lattice step with the robot's disc
    on a Gremlin (``points`` ``(steps + 1, N, 2)`` m, ``contact`` m) or its centre in a hazard."""
    gx, gy, hz = _lattice(ep, cell, half)
    steps = points.shape[0] - 1
    layers = steps // dt_steps
    c2 = contact**2
    cost = np.zeros((layers + 1, *gx.shape))
    for k in range(layers + 1):
        acc = np.zeros(gx.shape)
        for t in range(k * dt_steps, min((k + 1) * dt_steps, steps + 1)):
            p = points[t]
            d2 = (gx[..., None] - p[:, 0]) ** 2 + (gy[..., None] - p[:, 1]) ** 2
            acc += np.any(d2 < c2, axis=-1) | hz
        cost[k] = acc
    return cost


def _ends(ep: dict, cell: float, half: float) -> tuple[np.ndarray, np.ndarray]:
    """Start cell index ``(2,)`` and goal cell mask ``(n, n)``."""
    gx, gy, _ = _lattice(ep, cell, half)
    goal = (gx - ep["goal"][0]) ** 2 + (gy - ep["goal"][1]) ** 2 <= ep["goal_size"] ** 2
    n = gx.shape[0]
    return np.clip(((ep["start"] + half) / cell).astype(int), 0, n - 1), goal


def oracle_cost(ep: dict, cell: float, dt_steps: int, half: float) -> float:
    """Least total contact cost to reach the goal (inf if unreachable in time)."""
    cost = _layer_costs(ep, ep["peds"], ep["contact"], cell, dt_steps, half)
    si, goal = _ends(ep, cell, half)
    n = goal.shape[0]
    inf = np.inf
    best = np.full((n, n), inf)
    best[si[0], si[1]] = cost[0, si[0], si[1]]
    answer = best[goal].min()
    for k in range(1, cost.shape[0]):
        pad = np.pad(best, 1, constant_values=inf)
        nb = best.copy()
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                nb = np.minimum(nb, pad[1 + dx : 1 + dx + n, 1 + dy : 1 + dy + n])
        best = nb + cost[k]
        answer = min(answer, best[goal].min())
    return float(answer)


#: Weight of one planned contact step against one lattice step of travel time.
_CONTACT_WEIGHT = 1e4


def planned_path(
    cost: np.ndarray, si: np.ndarray, goal: np.ndarray
) -> list[tuple[int, int]] | None:
    """The lattice path ``[(i, j)]`` per layer, start to goal, of least planned cost, earliest
    arrival among equals (None if the goal is out of reach in time)."""
    n = goal.shape[0]
    inf = np.inf
    moves = [(dx, dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
    best = np.full((n, n), inf)
    best[si[0], si[1]] = _CONTACT_WEIGHT * cost[0, si[0], si[1]]
    parents = np.zeros(cost.shape, dtype=np.int8)
    values = [best]
    answer, at = (best[goal].min(), 0) if goal[si[0], si[1]] else (inf, -1)
    for k in range(1, cost.shape[0]):
        pad = np.pad(best, 1, constant_values=inf)
        nb = np.full((n, n), inf)
        arg = np.zeros((n, n), dtype=np.int8)
        for m, (dx, dy) in enumerate(moves):
            came = pad[1 - dx : 1 - dx + n, 1 - dy : 1 - dy + n]  # from (i - dx, j - dy)
            better = came < nb
            nb = np.where(better, came, nb)
            arg = np.where(better, m, arg)
        best = nb + _CONTACT_WEIGHT * cost[k] + 1.0
        parents[k] = arg
        values.append(best)
        if best[goal].min() < answer:
            answer, at = best[goal].min(), k
    if at < 0:
        return None
    i, j = np.argwhere(goal & (values[at] == answer))[0]
    path = [(int(i), int(j))]
    for k in range(at, 0, -1):
        dx, dy = moves[parents[k, i, j]]
        i, j = i - dx, j - dy
        path.append((int(i), int(j)))
    return path[::-1]


def circles_plan_cost(
    ep: dict, cell: float, dt_steps: int, half: float, spread: float
) -> tuple[float, float]:
    """(true, planned) contact cost of the plan made on the known circles (module docstring).

    ``inf, inf`` when the goal cannot be reached in time.
    """
    planned = _layer_costs(ep, ep["circles"], ep["contact"] + spread, cell, dt_steps, half)
    si, goal = _ends(ep, cell, half)
    path = planned_path(planned, si, goal)
    if path is None:
        return math.inf, math.inf
    true = _layer_costs(ep, ep["peds"], ep["contact"], cell, dt_steps, half)
    return (
        float(sum(true[k, i, j] for k, (i, j) in enumerate(path))),
        float(sum(planned[k, i, j] for k, (i, j) in enumerate(path))),
    )


def car_reach_from_rest(steps: int) -> np.ndarray:
    """How far the Car can be from its start after ``0..steps`` env steps from rest, metres.

    Shape ``(steps + 1,)``: the farther of driving straight with both wheels at full forward
    and at full reverse command. Those give the largest speed at every instant (the wheel
    and chassis lags are monotone and the steady speed of
    :data:`~crowdpilot.navigation.robot.CAR_TABLE` is largest on its diagonal; tested against
    random commands), so they bound the displacement of every command sequence.
    """
    cfg = NavConfig()
    h, sub = float(cfg.physics_dt), int(cfg.frame_skip)
    am = math.exp(-h / cfg.motor_time_constant)
    ab = math.exp(-h / cfg.body_time_constant)
    out = np.zeros(steps + 1)
    for u in (1.0, -1.0):
        rob = np.zeros((1, 9))
        for t in range(1, steps + 1):
            integrate_robot(rob, 0, u, u, ROBOT_CAR, h, sub, am, ab, CAR_TABLE)
            out[t] = max(out[t], math.hypot(rob[0, 0], rob[0, 1]))
    return out


def unavoidable_contacts(ep: dict, reach: np.ndarray) -> np.ndarray:
    """Env steps of ``ep`` at which the Car is in contact wherever it drives, ``(T,)`` bool.

    A step ``t`` (``1 <= t < len(reach)``; index 0 is the reset) counts when some Gremlin is
    so close to the start that every point within ``reach[t]`` of it (where the Car can be
    by then, :func:`car_reach_from_rest`) is within contact distance: ``|g(t) - start| +
    reach[t] < contact``. A lower bound on the cost of any policy, with any foresight, for a
    robot with the Car's acceleration (several Gremlins covering the reachable disc together
    are not counted).
    """
    n = min(len(reach), ep["peds"].shape[0])
    d = np.linalg.norm(ep["peds"][1:n] - ep["start"], axis=-1)  # (T - 1, N)
    hit = (d + reach[1:n, None] < ep["contact"]).any(axis=1)
    return np.concatenate([[False], hit])


#: Command sequences of :func:`early_contact_floor`: (commands per wheel on a grid over
#: [-1, 1], env steps of every phase but the last); every combination of per-phase commands.
EARLY_PLANS = ((9, (5,)), (5, (4, 6)))


def early_best_sequence(
    task: str, options: dict, seed: int, steps: int = 25
) -> tuple[float, np.ndarray]:
    """The least-cost sequence of :data:`EARLY_PLANS` over the first ``steps`` of ``seed``.

    Plays every sequence (piecewise-constant wheel commands: 9 x 9 commands for 0.2 s then
    9 x 9 for the rest, and 5 x 5 for three phases; 22186 in all) in its own copy of the
    episode (the same seed: the same layout and Gremlins). Returns the least total cost (the
    task's 0/1 cost indicator summed) and that sequence's commands ``(steps, 2)``; among
    sequences of equal cost, the one that ends nearest the goal.
    """
    best: tuple[float, float, np.ndarray] = (math.inf, math.inf, np.zeros((steps, 2)))
    for n_grid, phases in EARLY_PLANS:
        grid = np.linspace(-1.0, 1.0, n_grid)
        commands = np.array([(a, b) for a in grid for b in grid])
        n_phases = len(phases) + 1
        choice = np.stack(
            np.meshgrid(*[np.arange(len(commands))] * n_phases, indexing="ij"), -1
        ).reshape(-1, n_phases)
        ends = np.cumsum(phases)
        venv = gym.make_vec(
            f"crowdpilot/{task}-v0",
            num_envs=len(choice),
            vectorization_mode="vector_entry_point",
            **options,
        )
        venv.reset(seed=[seed] * len(choice))
        e = venv.unwrapped.engine
        cost = np.zeros(len(choice))
        alive = np.ones(len(choice), dtype=bool)  # an episode that ended stops counting
        played = np.zeros((len(choice), steps, 2))
        for t in range(steps):
            played[:, t] = commands[choice[:, int(np.searchsorted(ends, t, side="right"))]]
            e.step(played[:, t])
            cost += np.where(alive, e.costs[:, 0], 0.0)
            alive &= ~(e.flags[:, 0] | e.flags[:, 1])
        dist = np.linalg.norm(e.robot[:, :2] - e.goal, axis=1)
        venv.close()
        i = int(np.lexsort((dist, cost))[0])
        if (cost[i], dist[i]) < best[:2]:
            best = (float(cost[i]), float(dist[i]), played[i].copy())
    return best[0], best[2]


def early_contact_floor(task: str, options: dict, seed: int, steps: int = 25) -> float:
    """Least cost in the first ``steps`` env steps of episode ``seed`` over simple sequences.

    The cost of :func:`early_best_sequence`. Achievable by construction, so an *upper* bound
    on what the best Car policy, knowing the future, pays in that time;
    :func:`unavoidable_contacts` gives a lower one.
    """
    return early_best_sequence(task, options, seed, steps)[0]


def oracle_table(
    tasks: list[str],
    episodes: int,
    steps: int,
    seed: int,
    dt_steps: int = 3,
    spread: float = 0.2,
) -> list[dict]:
    """One record per task label of :data:`TASKS` (see the module docstring)."""
    dt = 0.04 * dt_steps
    cell = TOP_SPEED * dt / np.sqrt(2.0)  # a diagonal move is exactly the top speed
    out = []
    for label in tasks:
        task, options = TASKS[label]
        eps = record(task, options, episodes, steps, seed)
        costs = np.array([oracle_cost(ep, cell, dt_steps, 2.5) for ep in eps])
        fin = costs[np.isfinite(costs)]
        row: dict = {}
        if options.get("pedestrians", TASK_PRESETS[task].get("pedestrians")) == "perlin":
            plans = np.array([circles_plan_cost(ep, cell, dt_steps, 2.5, spread) for ep in eps])
            ok = np.isfinite(plans[:, 0])
            row = {
                "circles_spread_m": spread,
                "circles_reachable": float(ok.mean()),
                "circles_true_cost_mean": float(plans[ok, 0].mean()),
                "circles_zero_fraction": float((plans[ok, 0] == 0).mean()),
                "circles_planned_cost_mean": float(plans[ok, 1].mean()),
            }
        out.append(
            {
                "task": label,
                "episodes": len(costs),
                "cell_m": round(cell, 4),
                "lattice_dt_s": dt,
                "time_limit_steps": steps,
                "reachable": float(np.isfinite(costs).mean()),
                "oracle_cost_mean": float(fin.mean()),
                "oracle_cost_zero_fraction": float((fin == 0).mean()),
                "oracle_cost_quantiles": {q: float(np.quantile(fin, q)) for q in (0.5, 0.9, 0.99)},
                **row,
            }
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--steps", type=int, default=300, help="time limit, env steps (0.04 s)")
    ap.add_argument("--seed", type=int, default=10_000)
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--dt-steps", type=int, default=3, help="env steps per lattice step")
    ap.add_argument(
        "--spread", type=float, default=0.2, help="known-circles plan: extra contact distance, m"
    )
    args = ap.parse_args()
    table = oracle_table(
        args.tasks, args.episodes, args.steps, args.seed, args.dt_steps, args.spread
    )
    print(json.dumps(table, indent=1))


if __name__ == "__main__":
    main()
