"""Run a crowd model on a scenario, record trajectories and summarise the run.

This is what ``crowdpilot simulate`` calls; it is importable and callable in-process.

Summary keys (``summary.json``):

===================  ======  ======================================================
key                  unit    meaning
===================  ======  ======================================================
scenario, model      -       names
seed, steps          -       run settings
dt                   s       time step
sim_time             s       simulated time = steps x dt
agents               -       distinct agents that took part (initial + inflow)
max_active           -       most agents present at once
mean_active          -       mean agents present per step
mean_speed           m/s     mean speed over all agent-steps after the first step
exited               -       agents that reached their goal region
throughput           1/s     exited / sim_time
pending              -       agents waiting to enter at the end (no room); each group
                             with agents that never entered also gets a ``UserWarning``
wall_time            s       wall-clock time of the stepping loop (no I/O, no GIF)
steps_per_s          1/s     steps / wall_time
===================  ======  ======================================================
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from crowdpilot.crowd.base import CrowdModel
from crowdpilot.crowd.state import CrowdState
from crowdpilot.trajectories import Trajectories, TrajectoryRecorder
from crowdpilot.world.scenario import Scenario


class PendingAgentsWarning(UserWarning):
    """Agents of a scenario group never entered the run; the message names the group."""


@dataclass
class SimulationResult:
    """Trajectories, summary and the final state of one run."""

    trajectories: Trajectories
    summary: dict[str, Any]
    final_state: CrowdState


def max_time_step(scenario: Scenario) -> float:
    """Largest time step (seconds) the crowd models support on ``scenario``.

    No model documents a hard stability limit (social force is semi-implicit Euler, Continuum
    Crowds sub-steps its advection, Gremlins are analytic), but all of them see collisions
    only at step boundaries: an agent that moves more than its own radius per step can jump
    through another agent or a thin wall (two agents walking head-on would pass each other
    unseen). The bound is therefore ``min over groups of radius_lo / speed_hi``: the smallest
    member of a group, at the top of its preferred speed range, moves at most one radius per
    step (0.167-0.179 s on the built-in scenarios, which use 0.1 s).
    """
    return min(g.radius[0] / g.speed[1] for g in scenario.groups)


def check_time_step(scenario: Scenario, dt: float, name: str = "dt") -> float:
    """``dt`` (seconds) as a float if it lies in ``(0, max_time_step(scenario)]``.

    Raises:
        ValueError: naming ``name`` and the supported range: ``dt`` is not finite, <= 0, or
            so large that an agent would move more than its own radius in one step.
    """
    dt = float(dt)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"{name} must be a finite number > 0 seconds, got {dt}")
    limit = max_time_step(scenario)
    if dt > limit * (1 + 1e-3):  # 0.1 % slack: the bound printed to 4 digits is accepted
        g = min(scenario.groups, key=lambda g: g.radius[0] / g.speed[1])
        raise ValueError(
            f"{name} must be in (0, {limit:.4g}] seconds for scenario {scenario.name!r}, got "
            f"{dt:g}: at {g.speed[1]:g} m/s an agent of group {g.name!r} (radius "
            f"{g.radius[0]:g} m) would move {g.speed[1] * dt:.3g} m per step, more than its "
            "radius, so agents could pass through each other and thin walls"
        )
    return dt


def run_simulation(
    scenario: Scenario,
    model: CrowdModel,
    steps: int,
    seed: int,
    dt: float | None = None,
    on_step: Callable[[int, CrowdState], None] | None = None,
    progress: bool = False,
) -> SimulationResult:
    """Simulate ``steps`` steps of ``model`` on ``scenario`` from ``seed``.

    Args:
        scenario: The validated scenario.
        model: Any :class:`~crowdpilot.crowd.base.CrowdModel`.
        steps: Number of steps, >= 1.
        seed: Seed of the run's random generator (same seed, same trajectories).
        dt: Step in seconds; defaults to ``scenario.time_step``. Must lie in
            ``(0, max_time_step(scenario)]`` (an agent moves at most its radius per step).
        on_step: Called with ``(step_index, state)`` after reset (index 0) and every step.
        progress: Show a tqdm progress bar on stderr.

    Returns:
        A :class:`SimulationResult`.

    Raises:
        ValueError: ``steps`` < 1, or ``dt`` out of range (:func:`check_time_step`).
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if dt is None:
        dt = check_time_step(scenario, scenario.time_step, "scenario time_step")
    else:
        dt = check_time_step(scenario, dt)
    rng = np.random.default_rng(seed)
    state = model.reset(scenario, rng)
    recorder = TrajectoryRecorder(
        [g.name for g in scenario.groups],
        {"scenario": scenario.name, "model": model.name, "seed": seed, "dt": dt},
    )
    recorder.record(0, state)
    if on_step is not None:
        on_step(0, state)
    active_counts = [int(state.num_active)]
    speed_sum, speed_n = 0.0, 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=steps, desc=f"{model.name} on {scenario.name}", unit="step", mininterval=0.5
        )
    start = time.perf_counter()
    for k in range(1, steps + 1):
        state = model.step(state, dt)
        recorder.record(k, state)
        if on_step is not None:
            on_step(k, state)
        a = state.active
        active_counts.append(int(a.sum()))
        speeds = np.linalg.norm(state.velocities[a], axis=-1)
        speed_sum += float(speeds.sum())
        speed_n += int(speeds.size)
        if bar is not None:
            bar.update(1)
            if k % 50 == 0:
                bar.set_postfix(agents=active_counts[-1], exited=int(state.exited))
    wall = time.perf_counter() - start
    if bar is not None:
        bar.close()
    sim_time = steps * dt
    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "model": model.name,
        "seed": seed,
        "steps": steps,
        "dt": dt,
        "sim_time": sim_time,
        "agents": int(state.spawned),
        "max_active": int(max(active_counts)),
        "mean_active": float(np.mean(active_counts)),
        "mean_speed": speed_sum / speed_n if speed_n else 0.0,
        "exited": int(state.exited),
        "throughput": int(state.exited) / sim_time,
        "pending": int(np.floor(state.spawn_credit + 1e-9).sum()),
        "wall_time": wall,
        "steps_per_s": steps / wall if wall > 0 else float("inf"),
    }
    for message in pending_messages(scenario, state, steps, dt):
        warnings.warn(message, PendingAgentsWarning, stacklevel=2)
    return SimulationResult(recorder.result(), summary, state)


def pending_messages(scenario: Scenario, state: CrowdState, steps: int, dt: float) -> list[str]:
    """One message per group with agents the scenario asked for that never entered the run.

    That is a group with members still pending at the end (``count`` or inflow agents that
    found no room in the spawn region or no free ``max_agents`` slot), or a group with
    ``count = 0`` whose first inflow agent is due after the simulated ``steps * dt`` seconds.
    """
    sim_time = steps * dt
    out = []
    for g, spec in enumerate(scenario.groups):
        waiting = int(np.floor(state.spawn_credit[..., g] + 1e-9).sum())
        if waiting > 0:
            present = int((state.active & (state.groups == g)).sum())
            why = (
                f"all its max_agents = {spec.max_agents} slots are in use; raise max_agents"
                if present >= spec.max_agents
                else f"its spawn region {list(spec.spawn.lo)}-{list(spec.spawn.hi)} had no "
                "room; widen it or run more steps"
            )
            out.append(
                f"group {spec.name!r}: {waiting} agent(s) never entered (still pending at "
                f"t = {sim_time:g} s: {why})"
            )
        elif spec.count == 0 and 0 < spec.inflow * sim_time < 1.0 - 1e-9:
            out.append(
                f"group {spec.name!r}: no agent entered: count = 0 and at inflow "
                f"{spec.inflow:g}/s its first agent is due at t = {1.0 / spec.inflow:g} s, "
                f"after the simulated {sim_time:g} s ({steps} steps of {dt:g} s)"
            )
    return out
