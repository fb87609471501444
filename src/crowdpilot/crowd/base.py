"""The one interface every crowd model implements.

A crowd model turns a :class:`~crowdpilot.world.scenario.Scenario` into an initial
:class:`~crowdpilot.crowd.state.CrowdState` (``reset``) and advances it by ``dt`` seconds
(``step``), seeing *external agents* (the robot, "just another pedestrian") that it does not
move but must react to. ``step`` returns a new state and leaves its input unchanged, so a
caller can keep a history or roll back. Random draws (spawning) come from the generator given
to ``reset``; the same seed therefore gives bit-identical trajectories.

Models whose kernels accept a leading batch axis say so with ``supports_batch = True``; they
take ``reset(..., batch_size=B)`` and states shaped ``(B, N, ...)``.
"""

from __future__ import annotations

from typing import ClassVar, Protocol, runtime_checkable

import numpy as np

from crowdpilot.crowd.state import CrowdState, ExternalAgents
from crowdpilot.world.scenario import Scenario


@runtime_checkable
class CrowdModel(Protocol):
    """A pedestrian simulator behind the common ``reset`` / ``step`` contract."""

    name: ClassVar[str]
    supports_batch: ClassVar[bool]

    def reset(
        self, scenario: Scenario, rng: np.random.Generator, batch_size: int | None = None
    ) -> CrowdState:
        """Place the scenario's initial agents and return the state at time 0.

        Args:
            scenario: Map, obstacles and groups to simulate.
            rng: Source of every random draw of this run (kept by the model for spawning).
            batch_size: ``None`` for one world, ``B`` for a batch (only if ``supports_batch``).
        """
        ...

    def step(
        self, state: CrowdState, dt: float, external_agents: ExternalAgents | None = None
    ) -> CrowdState:
        """Advance by ``dt`` seconds; agents at their goal leave, inflows enter.

        Args:
            state: Current state (not modified).
            dt: Time step in seconds, > 0.
            external_agents: Agents the crowd sees and reacts to but does not move.
        """
        ...


def check_step_args(state: CrowdState, dt: float, external: ExternalAgents | None) -> None:
    """Validate ``step`` arguments shared by all models; raise ValueError naming the problem."""
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a finite number > 0 seconds, got {dt}")
    if external is not None and external.positions.shape[:-2] != state.batch_shape:
        raise ValueError(
            f"external agents batch shape {external.positions.shape[:-2]} does not match "
            f"the crowd's {state.batch_shape}"
        )


def batch_shape_for(batch_size: int | None, supports_batch: bool, name: str) -> tuple[int, ...]:
    """Turn a ``reset(batch_size=...)`` argument into a batch shape, validating it."""
    if batch_size is None:
        return ()
    if not supports_batch:
        raise ValueError(f"crowd model {name!r} does not support a batch axis")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    return (int(batch_size),)
