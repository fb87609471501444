"""Agents entering and leaving a scenario: initial placement, inflows, exits at goals.

Shared by every crowd model that runs a :class:`~crowdpilot.world.scenario.Scenario`.
Slots are laid out contiguously per group (``Scenario.slot_groups``), so a group's members
always live in its own slot range and the arrays keep a fixed shape (batching works).

Rules (all vectorized over the batch axis; the only Python loops run over groups and
placement attempts, never over agents or worlds):

* At reset each group places ``count`` members uniformly in its spawn region, rejecting
  positions that overlap an obstacle, the map edge or an earlier member (centre distance
  < r_i + r_j + ``spawn_margin``). Each placement round draws ``attempts`` candidates per
  waiting world at once and keeps the first free one; a world whose round finds no room
  stops placing for this step. Members not placed stay *pending* and enter as soon as there
  is room; none are dropped.
* Each step a group's pending credit grows by ``inflow * dt``; while credit >= 1 and the
  group has a free slot, one member is placed (same rejection rule) and credit drops by 1.
* A member whose centre lies inside its group's goal region leaves: its slot is freed and
  ``exited`` is incremented. Therefore, per world, ``spawned - exited == num_active`` always.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from crowdpilot.crowd.state import BoolArray, CrowdState, FloatArray
from crowdpilot.world.map import Map
from crowdpilot.world.scenario import Region, Scenario


@dataclass
class Population:
    """Spawner and exit rule for the groups of a scenario.

    Attributes:
        scenario: The scenario whose groups are simulated.
        attempts: Placement tries per new member and step.
        spawn_margin: Extra gap between new members and others, metres.
    """

    scenario: Scenario
    attempts: int = 30
    spawn_margin: float = 0.05

    def __post_init__(self) -> None:
        """Precompute per-slot goal regions."""
        groups = self.scenario.groups
        self.slot_groups = self.scenario.slot_groups()
        self.goal_lo = np.array([groups[g].goal.lo for g in self.slot_groups], dtype=np.float64)
        self.goal_hi = np.array([groups[g].goal.hi for g in self.slot_groups], dtype=np.float64)
        starts = np.concatenate([[0], np.cumsum([g.max_agents for g in groups])])
        self.slot_ranges = [(int(starts[i]), int(starts[i + 1])) for i in range(len(groups))]

    def initial_state(
        self, rng: np.random.Generator, batch_shape: tuple[int, ...] = ()
    ) -> CrowdState:
        """A state with every group's initial members placed (pending ones get credit)."""
        state = CrowdState.empty(self.scenario.capacity, batch_shape)
        state.groups[...] = self.slot_groups
        state.spawn_credit = np.zeros((*batch_shape, len(self.scenario.groups)))
        for g, spec in enumerate(self.scenario.groups):
            state.spawn_credit[..., g] = spec.count
        self._spawn_pending(state, rng)
        return state

    def arrived(self, state: CrowdState) -> BoolArray:
        """Active agents whose centre is inside their group's goal region, shape ``(..., N)``."""
        p = state.positions
        inside = np.all((p >= self.goal_lo) & (p <= self.goal_hi), axis=-1)
        return np.asarray(inside & state.active)

    def exit_and_spawn(self, state: CrowdState, dt: float, rng: np.random.Generator) -> None:
        """Remove arrived agents, then add inflow; modifies ``state`` in place."""
        done = self.arrived(state)
        state.active[done] = False
        state.ids[done] = -1
        state.velocities[done] = 0.0
        state.exited += done.sum(axis=-1)
        for g, spec in enumerate(self.scenario.groups):
            if spec.inflow > 0:
                state.spawn_credit[..., g] += spec.inflow * dt
        self._spawn_pending(state, rng)

    def room_for(
        self,
        cand: FloatArray,
        radius: FloatArray,
        positions: FloatArray,
        radii: FloatArray,
        active: BoolArray,
    ) -> BoolArray:
        """Which candidate placements touch no obstacle, map edge or active agent.

        ``cand`` ``(W, A, 2)`` metres and ``radius`` ``(W, A)`` metres: ``A`` candidates in
        each of ``W`` worlds; ``positions`` ``(W, N, 2)``, ``radii`` ``(W, N)`` and ``active``
        ``(W, N)``: the agents there. A candidate is free when its centre distance to every
        active agent is at least the two radii plus ``spawn_margin``. Returns ``(W, A)``.
        """
        ok = self.scenario.map.is_free(cand, radius)
        gap = np.linalg.norm(cand[:, :, None, :] - positions[:, None, :, :], axis=-1)
        clear = gap >= radii[:, None, :] + radius[:, :, None] + self.spawn_margin
        return np.asarray(ok & np.all(clear | ~active[:, None, :], axis=-1))

    def _spawn_pending(self, state: CrowdState, rng: np.random.Generator) -> None:
        """Place members while a world has credit >= 1 and a free slot in the group."""
        batch = state.batch_shape
        flat = _flat_view(state)
        credit = state.spawn_credit.reshape(-1, len(self.scenario.groups))
        world_map = self.scenario.map
        for g, spec in enumerate(self.scenario.groups):
            lo, hi = self.slot_ranges[g]
            while True:
                free = ~flat.active[:, lo:hi]
                worlds = np.flatnonzero((credit[:, g] >= 1.0 - 1e-9) & free.any(axis=1))
                if worlds.size == 0:
                    break
                # One vectorized round: `attempts` candidates per waiting world, keep the first
                # that touches no obstacle, map edge or agent; place at most one per world.
                cand = spec.spawn.sample(rng, (worlds.size, self.attempts))
                radius = rng.uniform(spec.radius[0], spec.radius[1], (worlds.size, self.attempts))
                ok = self.room_for(
                    cand, radius, flat.positions[worlds], flat.radii[worlds], flat.active[worlds]
                )
                placed = ok.any(axis=1)
                if not np.any(placed):
                    break  # no room this step; credit stays pending
                worlds, pick = worlds[placed], np.argmax(ok[placed], axis=1)
                cand, radius = cand[placed, pick], radius[placed, pick]
                slot = lo + np.argmax(free[worlds], axis=1)
                flat.positions[worlds, slot] = cand
                flat.velocities[worlds, slot] = 0.0
                flat.goals[worlds, slot] = _sample_free(
                    spec.goal, world_map, rng, worlds.size, radius
                )
                flat.radii[worlds, slot] = radius
                flat.preferred_speeds[worlds, slot] = rng.uniform(
                    spec.speed[0], spec.speed[1], worlds.size
                )
                flat.active[worlds, slot] = True
                flat.ids[worlds, slot] = flat.next_id[worlds]
                flat.next_id[worlds] += 1
                flat.spawned[worlds] += 1
                credit[worlds, g] -= 1.0
        state.spawn_credit = credit.reshape(*batch, len(self.scenario.groups))


def _sample_free(
    region: Region,
    world_map: Map,
    rng: np.random.Generator,
    n: int,
    radius: FloatArray,
    tries: int = 20,
) -> FloatArray:
    """Goal points uniform in ``region``, resampled a few times to avoid obstacles."""
    pts = region.sample(rng, (n,))
    for _ in range(tries):
        bad = world_map.obstacle_distance(pts) < radius
        if not np.any(bad):
            break
        pts[bad] = region.sample(rng, (int(bad.sum()),))
    return pts


@dataclass
class _Flat:
    """Views of a state's arrays with the batch axes flattened to one (no copies)."""

    positions: FloatArray
    velocities: FloatArray
    goals: FloatArray
    radii: FloatArray
    preferred_speeds: FloatArray
    active: BoolArray
    ids: np.ndarray
    next_id: np.ndarray
    spawned: np.ndarray


def _flat_view(state: CrowdState) -> _Flat:
    n = state.capacity
    views = _Flat(
        positions=state.positions.reshape(-1, n, 2),
        velocities=state.velocities.reshape(-1, n, 2),
        goals=state.goals.reshape(-1, n, 2),
        radii=state.radii.reshape(-1, n),
        preferred_speeds=state.preferred_speeds.reshape(-1, n),
        active=state.active.reshape(-1, n),
        ids=state.ids.reshape(-1, n),
        next_id=state.next_id.reshape(-1),
        spawned=state.spawned.reshape(-1),
    )
    for name in (
        "positions",
        "velocities",
        "goals",
        "radii",
        "preferred_speeds",
        "active",
        "ids",
        "next_id",
        "spawned",
    ):
        if not np.shares_memory(getattr(views, name), getattr(state, name)):
            raise RuntimeError(f"state.{name} is not contiguous; cannot spawn in place")
    return views
