"""Static world: maps with obstacles, occupancy grids and scenario files."""

from crowdpilot.world.geometry import Circle, Polygon, Rect, Shape
from crowdpilot.world.map import Grid, Map
from crowdpilot.world.scenario import (
    GroupSpec,
    Region,
    RobotSpec,
    Scenario,
    ScenarioError,
    builtin_scenarios,
    load_scenario,
    parse_scenario,
)

__all__ = [
    "Circle",
    "Grid",
    "GroupSpec",
    "Map",
    "Polygon",
    "Rect",
    "Region",
    "RobotSpec",
    "Scenario",
    "ScenarioError",
    "Shape",
    "builtin_scenarios",
    "load_scenario",
    "parse_scenario",
]
