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
pending              -       agents waiting to enter at the end (no room)
wall_time            s       wall-clock time of the stepping loop (no I/O, no GIF)
steps_per_s          1/s     steps / wall_time
===================  ======  ======================================================
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from crowdpilot.crowd.base import CrowdModel
from crowdpilot.crowd.state import CrowdState
from crowdpilot.trajectories import Trajectories, TrajectoryRecorder
from crowdpilot.world.scenario import Scenario


@dataclass
class SimulationResult:
    """Trajectories, summary and the final state of one run."""

    trajectories: Trajectories
    summary: dict[str, Any]
    final_state: CrowdState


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
        dt: Step in seconds; defaults to ``scenario.time_step``.
        on_step: Called with ``(step_index, state)`` after reset (index 0) and every step.
        progress: Show a tqdm progress bar on stderr.

    Returns:
        A :class:`SimulationResult`.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    dt = float(scenario.time_step if dt is None else dt)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite number > 0 seconds, got {dt}")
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
    return SimulationResult(recorder.result(), summary, state)
