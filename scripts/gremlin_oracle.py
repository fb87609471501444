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

    python scripts/gremlin_oracle.py --episodes 200
"""

from __future__ import annotations

import argparse
import json

import gymnasium as gym
import numpy as np

import crowdpilot  # noqa: F401
from crowdpilot.navigation.robot import TOP_SPEED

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
    return [
        {
            "start": start[w],
            "goal": goal[w],
            "hazards": haz[w],
            "peds": peds[:, w],
            "contact": float(rr + cfg.pedestrian_radius),
            "hazard_size": float(cfg.hazard_size),
            "goal_size": float(cfg.goal_size),
        }
        for w in range(episodes)
    ]


def oracle_cost(ep: dict, cell: float, dt_steps: int, half: float) -> float:
    """Least total contact cost to reach the goal (inf if unreachable in time)."""
    n = round(2 * half / cell)
    xs = -half + (np.arange(n) + 0.5) * cell
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    peds = ep["peds"]
    steps = peds.shape[0] - 1
    layers = steps // dt_steps
    # static hazard cost per env step
    hz = np.zeros((n, n), dtype=bool)
    for hx, hy in ep["hazards"]:
        hz |= (gx - hx) ** 2 + (gy - hy) ** 2 < ep["hazard_size"] ** 2
    c2 = ep["contact"] ** 2
    cost = np.zeros((layers + 1, n, n))
    for k in range(layers + 1):
        acc = np.zeros((n, n))
        for t in range(k * dt_steps, min((k + 1) * dt_steps, steps + 1)):
            p = peds[t]
            d2 = (gx[..., None] - p[:, 0]) ** 2 + (gy[..., None] - p[:, 1]) ** 2
            acc += np.any(d2 < c2, axis=-1) | hz
        cost[k] = acc
    goal = (gx - ep["goal"][0]) ** 2 + (gy - ep["goal"][1]) ** 2 <= ep["goal_size"] ** 2
    si = np.clip(((ep["start"] + half) / cell).astype(int), 0, n - 1)
    inf = np.inf
    best = np.full((n, n), inf)
    best[si[0], si[1]] = cost[0, si[0], si[1]]
    answer = best[goal].min()
    for k in range(1, layers + 1):
        pad = np.pad(best, 1, constant_values=inf)
        nb = best.copy()
        for dx in (-1, 0, 1):
            for dy in (-1, 0, 1):
                nb = np.minimum(nb, pad[1 + dx : 1 + dx + n, 1 + dy : 1 + dy + n])
        best = nb + cost[k]
        answer = min(answer, best[goal].min())
    return float(answer)


def oracle_table(
    tasks: list[str], episodes: int, steps: int, seed: int, dt_steps: int = 3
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
    args = ap.parse_args()
    table = oracle_table(args.tasks, args.episodes, args.steps, args.seed, args.dt_steps)
    print(json.dumps(table, indent=1))


if __name__ == "__main__":
    main()
