"""Crowd state: fixed-capacity agent arrays with an active mask, optionally batched.

Every crowd model in :mod:`crowdpilot.crowd` reads and writes the same :class:`CrowdState`.
Arrays have a fixed number of *slots* ``N`` (the capacity); agents that leave free their slot
(``active`` becomes False, ``ids`` becomes -1) and new agents take free slots. Keeping shapes
fixed lets the cheap models (Gremlins, social force) run with a leading batch axis ``B``
(``B`` independent worlds, each with ``N`` slots) without a Python loop over worlds.

Shapes (``...`` is either empty, a single world, or ``(B,)``, a batch of worlds):

==================  ===============  =====  ==========================================
field               shape            unit   meaning
==================  ===============  =====  ==========================================
positions           (..., N, 2)      m      agent centres in the world frame
velocities          (..., N, 2)      m/s    velocities over the last step
goals               (..., N, 2)      m      goal point each agent walks to
radii               (..., N)         m      body radius
preferred_speeds    (..., N)         m/s    desired walking speed
groups              (..., N)         -      group index into ``Scenario.groups`` (-1: none)
active              (..., N)         -      slot holds an agent now
ids                 (..., N)         -      unique agent id within its world (-1: free)
time                (...)            s      simulated time of the world
==================  ===============  =====  ==========================================

Inactive slots keep finite (but meaningless) positions so kernels never see NaN.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@dataclass
class CrowdState:
    """Arrays describing every agent slot of one world or a batch of worlds.

    Attributes:
        positions: Agent centres, shape ``(..., N, 2)``, metres.
        velocities: Agent velocities, shape ``(..., N, 2)``, metres per second.
        goals: Goal point of each agent, shape ``(..., N, 2)``, metres.
        radii: Body radii, shape ``(..., N)``, metres.
        preferred_speeds: Desired speeds, shape ``(..., N)``, metres per second.
        groups: Group index of each slot, shape ``(..., N)``; -1 for slots of no group.
        active: Whether the slot holds an agent, shape ``(..., N)``.
        ids: Unique agent id per world, shape ``(..., N)``; -1 for free slots.
        time: Simulated time, shape ``(...)``, seconds.
        next_id: Next id to hand out per world, shape ``(...)``.
        spawned: Agents that entered so far per world (initial ones included), shape ``(...)``.
        exited: Agents that left through their goal so far per world, shape ``(...)``.
        spawn_credit: Members waiting to enter per world and group, shape ``(..., G)``.
    """

    positions: FloatArray
    velocities: FloatArray
    goals: FloatArray
    radii: FloatArray
    preferred_speeds: FloatArray
    groups: IntArray
    active: BoolArray
    ids: IntArray
    time: FloatArray
    next_id: IntArray
    spawned: IntArray = field(default_factory=lambda: np.zeros((), np.int64))
    exited: IntArray = field(default_factory=lambda: np.zeros((), np.int64))
    spawn_credit: FloatArray = field(default_factory=lambda: np.zeros((0,)))

    @classmethod
    def empty(cls, capacity: int, batch_shape: tuple[int, ...] = ()) -> CrowdState:
        """Create a state with ``capacity`` free slots per world.

        Args:
            capacity: Number of agent slots ``N`` per world.
            batch_shape: ``()`` for one world or ``(B,)`` for a batch.

        Returns:
            A state whose slots are all inactive, at time 0.
        """
        if capacity < 0:
            raise ValueError(f"capacity must be >= 0, got {capacity}")
        b = tuple(batch_shape)
        return cls(
            positions=np.zeros((*b, capacity, 2)),
            velocities=np.zeros((*b, capacity, 2)),
            goals=np.zeros((*b, capacity, 2)),
            radii=np.full((*b, capacity), 0.25),
            preferred_speeds=np.zeros((*b, capacity)),
            groups=np.full((*b, capacity), -1, dtype=np.int64),
            active=np.zeros((*b, capacity), dtype=bool),
            ids=np.full((*b, capacity), -1, dtype=np.int64),
            time=np.zeros(b),
            next_id=np.zeros(b, dtype=np.int64),
            spawned=np.zeros(b, dtype=np.int64),
            exited=np.zeros(b, dtype=np.int64),
            spawn_credit=np.zeros((*b, 0)),
        )

    @property
    def capacity(self) -> int:
        """Number of agent slots ``N`` per world."""
        return int(self.positions.shape[-2])

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """Leading batch shape: ``()`` for one world, ``(B,)`` for a batch."""
        return tuple(self.positions.shape[:-2])

    @property
    def num_active(self) -> IntArray:
        """Active agents per world, shape ``(...)``."""
        return np.asarray(self.active.sum(axis=-1), dtype=np.int64)

    def copy(self) -> CrowdState:
        """Deep copy (every array copied)."""
        return replace(self, **{k: np.array(v, copy=True) for k, v in self.__dict__.items()})


@dataclass(frozen=True)
class ExternalAgents:
    """Agents the crowd sees but does not move, e.g. the robot ("just another pedestrian").

    Attributes:
        positions: Centres, shape ``(..., M, 2)``, metres (same batch shape as the crowd).
        velocities: Velocities, shape ``(..., M, 2)``, metres per second.
        radii: Radii, shape ``(..., M)``, metres.
    """

    positions: FloatArray
    velocities: FloatArray
    radii: FloatArray

    def __post_init__(self) -> None:
        """Check shapes and finiteness."""
        p, v, r = self.positions, self.velocities, self.radii
        if p.ndim < 2 or p.shape[-1] != 2:
            raise ValueError(f"external positions must have shape (..., M, 2), got {p.shape}")
        if v.shape != p.shape:
            raise ValueError(f"external velocities shape {v.shape} != positions {p.shape}")
        if r.shape != p.shape[:-1]:
            raise ValueError(f"external radii shape {r.shape} != {p.shape[:-1]}")
        for name, a in (("positions", p), ("velocities", v), ("radii", r)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"external agent {name} contain NaN or inf")

    @classmethod
    def single(
        cls,
        position: tuple[float, float] | FloatArray,
        velocity: tuple[float, float] | FloatArray,
        radius: float,
    ) -> ExternalAgents:
        """One external agent in one (unbatched) world."""
        return cls(
            positions=np.asarray(position, dtype=np.float64).reshape(1, 2),
            velocities=np.asarray(velocity, dtype=np.float64).reshape(1, 2),
            radii=np.array([float(radius)]),
        )
