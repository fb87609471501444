"""Scenario files: a map, its obstacles, pedestrian groups and an optional robot task.

A scenario is a TOML file (format below). :func:`load_scenario` accepts a built-in name
(see :func:`builtin_scenarios`, files in ``crowdpilot/scenarios/``) or a path, validates every
field and raises :class:`ScenarioError` naming the file, the field and the problem, including
a goal that cannot be reached: every group's goal region from its spawn region (for its
smallest radius) and the robot's goal from its start (flood fill on a fine grid).

.. code-block:: toml

    name = "lanes"                    # required, str
    description = "..."               # optional, str
    time_step = 0.1                   # optional, seconds per simulation step (default 0.1)

    [map]
    width = 30.0                      # metres, > 0
    height = 6.0                      # metres, > 0
    origin = [0.0, 0.0]               # optional lower-left corner, metres

    [[obstacles]]                     # any number; type = "rect" | "circle" | "polygon"
    type = "rect"
    min = [10.0, 0.0]                 # rect: lower-left corner, metres
    max = [11.0, 2.0]                 # rect: upper-right corner, metres
    # circle: center = [x, y], radius = r;   polygon: points = [[x, y], ...] (>= 3)

    [[groups]]                        # at least one
    name = "eastbound"
    spawn = { min = [0.0, 0.5], max = [2.0, 5.5] }   # rectangle region, metres
    goal = { min = [28.0, 0.5], max = [30.0, 5.5] }  # agents leave when inside it
    count = 20                        # agents at t = 0, >= 0
    inflow = 0.5                      # optional new agents per second, >= 0 (default 0)
    max_agents = 40                   # optional cap on simultaneous agents (default: count,
                                      # or count + ceil(20 s x inflow) with an inflow)
    speed = [1.2, 1.4]                # preferred speed range, m/s, 0 < lo <= hi
    radius = 0.25                     # body radius, metres: a number or [lo, hi]

    [robot]                           # optional
    start = [1.0, 3.0]                # metres, free of obstacles; goal reachable from it
    goal = [29.0, 3.0]                # metres, free of obstacles, != start
    radius = 0.3                      # metres
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from crowdpilot.world.geometry import Circle, FloatArray, Polygon, Rect, Shape
from crowdpilot.world.map import Grid, Map


class ScenarioError(ValueError):
    """A scenario file or name is invalid; the message names the file, field and problem."""


@dataclass(frozen=True)
class Region:
    """Axis-aligned rectangular region ``[lo, hi]``, metres."""

    lo: tuple[float, float]
    hi: tuple[float, float]

    @property
    def center(self) -> tuple[float, float]:
        """Centre point, metres."""
        return (0.5 * (self.lo[0] + self.hi[0]), 0.5 * (self.lo[1] + self.hi[1]))

    def contains(self, points: FloatArray) -> np.ndarray:
        """True where points (shape ``(..., 2)``) lie inside the region (boundary included)."""
        p = np.asarray(points)
        return np.asarray(
            (p[..., 0] >= self.lo[0])
            & (p[..., 0] <= self.hi[0])
            & (p[..., 1] >= self.lo[1])
            & (p[..., 1] <= self.hi[1])
        )

    def sample(self, rng: np.random.Generator, shape: tuple[int, ...]) -> FloatArray:
        """Uniform points in the region, shape ``(*shape, 2)``, metres."""
        u = rng.random((*shape, 2))
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        return np.asarray(lo + u * (hi - lo))


@dataclass(frozen=True)
class GroupSpec:
    """One pedestrian group: where its members appear, where they go, how they walk.

    Attributes:
        name: Group name.
        spawn: Region new members appear in.
        goal: Region members walk to; they leave the simulation on entering it.
        count: Members at time 0.
        inflow: New members per second (deterministic accumulation), 0 for none.
        max_agents: Cap on simultaneous members (the group's slot count).
        speed: Preferred speed range ``(lo, hi)``, m/s; each member draws uniformly.
        radius: Body radius range ``(lo, hi)``, metres.
    """

    name: str
    spawn: Region
    goal: Region
    count: int
    inflow: float
    max_agents: int
    speed: tuple[float, float]
    radius: tuple[float, float]


@dataclass(frozen=True)
class RobotSpec:
    """Robot start and goal (metres) and its radius (metres)."""

    start: tuple[float, float]
    goal: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. See the module docstring for the file format."""

    name: str
    map: Map
    groups: tuple[GroupSpec, ...]
    robot: RobotSpec | None = None
    description: str = ""
    time_step: float = 0.1
    source: str = "<memory>"

    @property
    def capacity(self) -> int:
        """Total agent slots: the sum of the groups' ``max_agents``."""
        return sum(g.max_agents for g in self.groups)

    def slot_groups(self) -> np.ndarray:
        """Group index of every slot, shape ``(capacity,)``: slots are contiguous per group."""
        return np.repeat(np.arange(len(self.groups)), [g.max_agents for g in self.groups])


_SCENARIO_PACKAGE = "crowdpilot.scenarios"


def builtin_scenarios() -> dict[str, str]:
    """Built-in scenario names mapped to their one-line descriptions."""
    out: dict[str, str] = {}
    for entry in sorted(resources.files(_SCENARIO_PACKAGE).iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".toml"):
            data = tomllib.loads(entry.read_text(encoding="utf-8"))
            out[entry.name[:-5]] = str(data.get("description", "")).strip()
    return out


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load and validate a scenario from a built-in name or a TOML file path.

    Raises:
        ScenarioError: unknown name, unreadable file, bad TOML or any invalid field.
    """
    text_name = str(name_or_path)
    path = Path(text_name)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ScenarioError(f"{path}: scenario file not found")
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ScenarioError(f"{path}: cannot read scenario file: {exc}") from exc
        except UnicodeDecodeError as exc:
            raise ScenarioError(
                f"{path}: not a UTF-8 text file ({exc.reason} at byte {exc.start}); "
                "scenario files are UTF-8 TOML"
            ) from exc
        return parse_scenario(text, source=str(path))
    builtins = builtin_scenarios()
    if text_name not in builtins:
        raise ScenarioError(
            f"unknown scenario {text_name!r}: not a file, and not a built-in "
            f"(built-ins: {', '.join(builtins)})"
        )
    res = resources.files(_SCENARIO_PACKAGE) / f"{text_name}.toml"
    return parse_scenario(res.read_text(encoding="utf-8"), source=f"builtin:{text_name}")


def parse_scenario(text: str, source: str = "<memory>") -> Scenario:
    """Parse and validate scenario TOML ``text``; ``source`` names it in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from exc
    return _Parser(source).scenario(data)


class _Parser:
    """Validating converter from parsed TOML to :class:`Scenario` (errors name the field)."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, field: str, problem: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {field}: {problem}")

    def keys(
        self, table: Any, field: str, required: set[str], optional: set[str]
    ) -> dict[str, Any]:
        if not isinstance(table, dict):
            raise self.fail(field, f"must be a table, got {type(table).__name__}")
        unknown = sorted(set(table) - required - optional)
        if unknown:
            allowed = ", ".join(sorted(required | optional))
            raise self.fail(field, f"unknown key(s) {', '.join(unknown)} (allowed: {allowed})")
        missing = sorted(required - set(table))
        if missing:
            raise self.fail(field, f"missing required key(s) {', '.join(missing)}")
        return table

    def number(
        self, value: Any, field: str, *, positive: bool = False, nonneg: bool = False
    ) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(field, f"must be a number, got {value!r}")
        x = float(value)
        if not math.isfinite(x):
            raise self.fail(field, f"must be finite, got {value!r}")
        if positive and x <= 0:
            raise self.fail(field, f"must be > 0, got {value!r}")
        if nonneg and x < 0:
            raise self.fail(field, f"must be >= 0, got {value!r}")
        return x

    def point(self, value: Any, field: str) -> tuple[float, float]:
        if not isinstance(value, list) or len(value) != 2:
            raise self.fail(field, f"must be a point [x, y], got {value!r}")
        return (self.number(value[0], f"{field}[0]"), self.number(value[1], f"{field}[1]"))

    def range(self, value: Any, field: str) -> tuple[float, float]:
        if isinstance(value, list):
            if len(value) != 2:
                raise self.fail(field, f"must be a number or [lo, hi], got {value!r}")
            lo = self.number(value[0], f"{field}[0]", positive=True)
            hi = self.number(value[1], f"{field}[1]", positive=True)
        else:
            lo = hi = self.number(value, field, positive=True)
        if lo > hi:
            raise self.fail(field, f"lo must be <= hi, got [{lo}, {hi}]")
        return (lo, hi)

    def scenario(self, data: dict[str, Any]) -> Scenario:
        self.keys(
            data,
            "scenario",
            {"name", "map", "groups"},
            {"description", "time_step", "obstacles", "robot"},
        )
        name = data["name"]
        if not isinstance(name, str) or not name:
            raise self.fail("name", "must be a non-empty string")
        if any(c in name for c in "/\\\0") or name in (".", ".."):
            raise self.fail(
                "name",
                f"{name!r} cannot name files (results are written as e.g. "
                "eval_<name>_seed<S>.npz): no '/', '\\' or NUL, not '.' or '..'",
            )
        desc = data.get("description", "")
        if not isinstance(desc, str):
            raise self.fail("description", "must be a string")
        dt = self.number(data.get("time_step", 0.1), "time_step", positive=True)
        m = self.keys(data["map"], "map", {"width", "height"}, {"origin"})
        origin = self.point(m.get("origin", [0.0, 0.0]), "map.origin")
        width = self.number(m["width"], "map.width", positive=True)
        height = self.number(m["height"], "map.height", positive=True)
        obstacles_raw = data.get("obstacles", [])
        if not isinstance(obstacles_raw, list):
            raise self.fail("obstacles", "must be an array of tables [[obstacles]]")
        obstacles = tuple(self.obstacle(o, f"obstacles[{i}]") for i, o in enumerate(obstacles_raw))
        world = Map(width=width, height=height, origin=origin, obstacles=obstacles)
        x0, y0, x1, y1 = world.bounds
        for i, shape in enumerate(obstacles):
            bx0, by0, bx1, by1 = shape.bounding_box()
            if bx1 <= x0 or bx0 >= x1 or by1 <= y0 or by0 >= y1:
                raise self.fail(
                    f"obstacles[{i}]",
                    f"lies entirely outside the map [{x0}, {x1}] x [{y0}, {y1}] "
                    f"(its bounding box is [{bx0}, {bx1}] x [{by0}, {by1}])",
                )
        groups_raw = data["groups"]
        if not isinstance(groups_raw, list) or not groups_raw:
            raise self.fail("groups", "must be a non-empty array of tables [[groups]]")
        groups = tuple(self.group(g, f"groups[{i}]", world) for i, g in enumerate(groups_raw))
        names = [g.name for g in groups]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise self.fail("groups", f"duplicate group name(s) {', '.join(dup)}")
        robot = self.robot(data["robot"], world) if "robot" in data else None
        radii = [g.radius[0] for g in groups] + ([robot.radius] if robot else [])
        paths = _Reachability(world, min(radii))
        for i, g in enumerate(groups):
            if not paths.connected(g.radius[0], _cells_in(g.spawn), _cells_in(g.goal)):
                raise self.fail(
                    f"groups[{i}].goal",
                    f"cannot be reached from the spawn region: obstacles close every path for "
                    f"agents of radius {g.radius[0]} m",
                )
        if robot is not None and not paths.connected(
            robot.radius, np.asarray([robot.start]), np.asarray([robot.goal])
        ):
            raise self.fail(
                "robot.goal",
                f"{list(robot.goal)} cannot be reached from robot.start {list(robot.start)}: "
                f"obstacles close every path for the robot's radius {robot.radius} m",
            )
        return Scenario(
            name=name,
            map=world,
            groups=groups,
            robot=robot,
            description=desc,
            time_step=dt,
            source=self.source,
        )

    def obstacle(self, o: Any, field: str) -> Shape:
        if not isinstance(o, dict) or "type" not in o:
            raise self.fail(field, 'must be a table with a type ("rect", "circle" or "polygon")')
        kind = o["type"]
        try:
            if kind == "rect":
                self.keys(o, field, {"type", "min", "max"}, set())
                return Rect(
                    self.point(o["min"], f"{field}.min"), self.point(o["max"], f"{field}.max")
                )
            if kind == "circle":
                self.keys(o, field, {"type", "center", "radius"}, set())
                return Circle(
                    self.point(o["center"], f"{field}.center"),
                    self.number(o["radius"], f"{field}.radius", positive=True),
                )
            if kind == "polygon":
                self.keys(o, field, {"type", "points"}, set())
                pts = o["points"]
                if not isinstance(pts, list) or len(pts) < 3:
                    raise self.fail(f"{field}.points", "must list at least 3 points [x, y]")
                return Polygon(
                    tuple(self.point(p, f"{field}.points[{j}]") for j, p in enumerate(pts))
                )
        except ValueError as exc:
            if isinstance(exc, ScenarioError):
                raise
            raise self.fail(field, str(exc)) from exc
        raise self.fail(f"{field}.type", f'must be "rect", "circle" or "polygon", got {kind!r}')

    def region(self, value: Any, field: str, world: Map) -> Region:
        r = self.keys(value, field, {"min", "max"}, set())
        lo, hi = self.point(r["min"], f"{field}.min"), self.point(r["max"], f"{field}.max")
        if not (hi[0] > lo[0] and hi[1] > lo[1]):
            raise self.fail(
                field, f"needs max > min on both axes, got min={list(lo)} max={list(hi)}"
            )
        x0, y0, x1, y1 = world.bounds
        if lo[0] < x0 or lo[1] < y0 or hi[0] > x1 or hi[1] > y1:
            raise self.fail(
                field,
                f"region {list(lo)}-{list(hi)} lies outside the map [{x0}, {x1}] x [{y0}, {y1}]",
            )
        region = Region(lo, hi)
        if not np.any(world.obstacle_distance(_cells_in(region)) > 0):
            raise self.fail(field, "region lies inside an obstacle (no free space)")
        return region

    def group(self, g: Any, field: str, world: Map) -> GroupSpec:
        self.keys(
            g,
            field,
            {"name", "spawn", "goal", "count", "speed"},
            {"inflow", "max_agents", "radius"},
        )
        name = g["name"]
        if not isinstance(name, str) or not name:
            raise self.fail(f"{field}.name", "must be a non-empty string")
        count = g["count"]
        if isinstance(count, bool) or not isinstance(count, int):
            raise self.fail(f"{field}.count", f"must be an integer, got {count!r}")
        if count < 0:
            raise self.fail(f"{field}.count", f"must be >= 0, got {count}")
        inflow = self.number(g.get("inflow", 0.0), f"{field}.inflow", nonneg=True)
        default_max = count + (math.ceil(20.0 * inflow) if inflow > 0 else 0)
        max_agents = g.get("max_agents", default_max)
        if isinstance(max_agents, bool) or not isinstance(max_agents, int):
            raise self.fail(f"{field}.max_agents", f"must be an integer, got {max_agents!r}")
        if max_agents < count:
            raise self.fail(f"{field}.max_agents", f"must be >= count ({count}), got {max_agents}")
        if max_agents == 0:
            raise self.fail(field, "has no agents: set count > 0 or an inflow")
        spawn = self.region(g["spawn"], f"{field}.spawn", world)
        goal = self.region(g["goal"], f"{field}.goal", world)
        if spawn == goal:
            raise self.fail(f"{field}.goal", "is the same region as spawn")
        if all(goal.lo[k] <= spawn.lo[k] and spawn.hi[k] <= goal.hi[k] for k in (0, 1)):
            raise self.fail(
                f"{field}.goal",
                f"region {list(goal.lo)}-{list(goal.hi)} holds the whole spawn region "
                f"{list(spawn.lo)}-{list(spawn.hi)}: every agent would exit as it spawns",
            )
        radius = self.range(g.get("radius", 0.25), f"{field}.radius")
        room = float(np.max(world.clearance(_cells_in(spawn))))
        if room < radius[0]:
            raise self.fail(
                f"{field}.radius",
                f"{radius[0]} m does not fit in the spawn region {list(spawn.lo)}-"
                f"{list(spawn.hi)}: no point of it keeps more than {room:.3g} m clear of "
                "obstacles and the map's edge, so no agent could be placed",
            )
        return GroupSpec(
            name=name,
            spawn=spawn,
            goal=goal,
            count=count,
            inflow=inflow,
            max_agents=max_agents,
            speed=self.range(g["speed"], f"{field}.speed"),
            radius=radius,
        )

    def robot(self, r: Any, world: Map) -> RobotSpec:
        self.keys(r, "robot", {"start", "goal"}, {"radius"})
        start = self.point(r["start"], "robot.start")
        goal = self.point(r["goal"], "robot.goal")
        radius = self.number(r.get("radius", 0.3), "robot.radius", positive=True)
        for key, p in (("start", start), ("goal", goal)):
            if world.boundary_distance(np.asarray(p)) < radius:
                raise self.fail(f"robot.{key}", f"{list(p)} is outside the map (radius {radius} m)")
            if world.obstacle_distance(np.asarray(p)) < radius:
                raise self.fail(
                    f"robot.{key}", f"{list(p)} is inside an obstacle (radius {radius} m)"
                )
        if math.dist(start, goal) < 1e-9:
            raise self.fail("robot.goal", f"equals robot.start {list(start)}")
        return RobotSpec(start=start, goal=goal, radius=radius)


def _cells_in(region: Region, per_axis: int = 9) -> FloatArray:
    """A ``per_axis`` x ``per_axis`` lattice of points covering ``region``, ``(K, 2)`` metres."""
    xs = np.linspace(region.lo[0], region.hi[0], per_axis)
    ys = np.linspace(region.lo[1], region.hi[1], per_axis)
    return np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)


class _Reachability:
    """Which points a disc can move between on ``world`` (8-connected flood fill).

    The clearance is sampled once on a grid of ``h = min_radius / 3`` (0.02-0.1 m) over the
    map; for a disc of radius ``r`` the free cells are those whose centres keep ``r`` clear of
    obstacles and the map's edge, and a point joins the free cells within one cell of it. The
    answer is exact up to about one cell: a passage at least ``1.5 h`` wider than the disc is
    always found.
    """

    def __init__(self, world: Map, min_radius: float) -> None:
        self.h = min(0.1, max(0.02, min_radius / 3.0))
        nx = math.ceil(world.width / self.h - 1e-9)
        ny = math.ceil(world.height / self.h - 1e-9)
        self.grid = Grid(world.origin, self.h, np.zeros((ny, nx), dtype=bool))
        self.clearance = world.clearance(self.grid.centers())
        self._labels: dict[float, np.ndarray] = {}

    def connected(self, radius: float, starts: FloatArray, goals: FloatArray) -> bool:
        """Whether a disc of ``radius`` metres can go from some start to some goal point."""
        from scipy import ndimage

        if radius not in self._labels:
            free = self.clearance >= radius
            self._labels[radius] = ndimage.label(free, structure=np.ones((3, 3), dtype=bool))[0]
        labels = self._labels[radius]
        ny, nx = labels.shape

        def reached(points: FloatArray) -> set[int]:
            found: set[int] = set()
            for iy, ix in self.grid.cell_of(points):
                patch = labels[max(0, iy - 1) : min(ny, iy + 2), max(0, ix - 1) : min(nx, ix + 2)]
                found.update(int(v) for v in np.unique(patch) if v > 0)
            return found

        return bool(reached(starts) & reached(goals))
