import textwrap

import numpy as np
import pytest

from crowdpilot.world import ScenarioError, builtin_scenarios, load_scenario, parse_scenario

BUILTINS = ["open", "lanes", "crossing", "intersection", "mall"]

GOOD = """
name = "t"
[map]
width = 10.0
height = 6.0
[[obstacles]]
type = "rect"
min = [4.0, 0.0]
max = [5.0, 2.0]
[[groups]]
name = "a"
spawn = { min = [0.5, 0.5], max = [2.0, 5.5] }
goal = { min = [8.0, 0.5], max = [9.5, 5.5] }
count = 3
speed = [1.0, 1.2]
[robot]
start = [1.0, 3.0]
goal = [9.0, 3.0]
"""


def test_builtins_listed_and_valid():
    names = builtin_scenarios()
    assert set(BUILTINS) <= set(names)
    for n in BUILTINS:
        sc = load_scenario(n)
        assert sc.name == n and sc.groups and names[n]
        assert sc.robot is not None


def test_mall_has_walls_pillars_and_several_groups():
    sc = load_scenario("mall")
    kinds = {type(o).__name__ for o in sc.map.obstacles}
    assert {"Rect", "Circle", "Polygon"} <= kinds
    assert len(sc.groups) >= 4


def test_good_scenario_parses():
    sc = parse_scenario(GOOD, source="good.toml")
    assert sc.capacity == 3 and sc.groups[0].radius == (0.25, 0.25)
    np.testing.assert_array_equal(sc.slot_groups(), [0, 0, 0])


def test_load_from_path(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text(GOOD)
    assert load_scenario(p).source == str(p)


def _replace(old: str, new: str) -> str:
    assert old in GOOD
    return GOOD.replace(old, new)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (_replace('name = "t"', 'name = "t"\ncolour = 3'), r"scenario: unknown key\(s\) colour"),
        (_replace("count = 3", "count = -2"), r"groups\[0\]\.count: must be >= 0"),
        (_replace("count = 3", "count = 2.5"), r"groups\[0\]\.count: must be an integer"),
        (
            _replace(
                "goal = { min = [8.0, 0.5], max = [9.5, 5.5] }",
                "goal = { min = [8.0, 0.5], max = [12.0, 5.5] }",
            ),
            r"groups\[0\]\.goal: region .* outside the map",
        ),
        (
            _replace(
                "spawn = { min = [0.5, 0.5], max = [2.0, 5.5] }",
                "spawn = { min = [4.2, 0.2], max = [4.8, 1.8] }",
            ),
            r"groups\[0\]\.spawn: region lies inside an obstacle",
        ),
        (_replace("goal = [9.0, 3.0]", "goal = [1.0, 3.0]"), r"robot\.goal: equals robot\.start"),
        (
            _replace("start = [1.0, 3.0]", "start = [4.5, 1.0]"),
            r"robot\.start: .* inside an obstacle",
        ),
        (
            _replace("start = [1.0, 3.0]", "start = [11.0, 3.0]"),
            r"robot\.start: .* outside the map",
        ),
        (
            _replace("speed = [1.0, 1.2]", "speed = [1.5, 1.2]"),
            r"groups\[0\]\.speed: lo must be <= hi",
        ),
        (_replace('type = "rect"', 'type = "star"'), r"obstacles\[0\]\.type"),
        (_replace("width = 10.0", "width = -10.0"), r"map\.width: must be > 0"),
        (_replace("width = 10.0", 'width = "wide"'), r"map\.width: must be a number"),
        (_replace("[robot]", "[robot]\nspeed = 1"), r"robot: unknown key\(s\) speed"),
        ("name = 'x'\n[map\n", r"not valid TOML"),
        (_replace("[[groups]]", "[[groups]]\nmax_agents = 1"), r"max_agents: must be >= count"),
        (
            _replace("count = 3", "count = 3\nradius = 5.0"),
            r"groups\[0\]\.radius: 5\.0 m does not fit in the spawn region",
        ),
        (
            _replace(
                "spawn = { min = [0.5, 0.5], max = [2.0, 5.5] }",
                "spawn = { min = [0.0, 0.5], max = [0.2, 5.5] }",
            ),
            r"groups\[0\]\.radius: 0\.25 m does not fit .* more than 0\.2 m clear",
        ),
        (_replace('name = "t"', 'name = "mall/v2"'), r"name: 'mall/v2' cannot name files"),
        (_replace('name = "t"', 'name = ".."'), r"name: '\.\.' cannot name files"),
        (
            _replace(
                "spawn = { min = [0.5, 0.5], max = [2.0, 5.5] }",
                "spawn = { min = [8.2, 0.7], max = [9.3, 5.3] }",
            ),
            r"groups\[0\]\.goal: region .* holds the whole spawn region .* exit as it spawns",
        ),
        (
            _replace(
                "min = [4.0, 0.0]\nmax = [5.0, 2.0]", "min = [20.0, 20.0]\nmax = [25.0, 25.0]"
            ),
            r"obstacles\[0\]: lies entirely outside the map",
        ),
        (
            _replace(
                'type = "rect"\nmin = [4.0, 0.0]\nmax = [5.0, 2.0]',
                'type = "polygon"\npoints = [[4.0, 1.0], [6.0, 4.0], [6.0, 1.0], [4.0, 2.0]]',
            ),
            r"obstacles\[0\]: polygon is not simple: edge 0 .* meets edge 2",
        ),
    ],
)
def test_malformed_scenarios_name_file_field_problem(text, match):
    with pytest.raises(ScenarioError, match=match) as info:
        parse_scenario(text, source="bad.toml")
    assert str(info.value).startswith("bad.toml: ")


def test_radius_range_fits_when_its_smallest_radius_fits():
    sc = parse_scenario(_replace("count = 3", "count = 3\nradius = [0.2, 5.0]"))
    assert sc.groups[0].radius == (0.2, 5.0)


def test_non_utf8_scenario_file_is_named(tmp_path):
    p = tmp_path / "latin1.toml"
    p.write_bytes(GOOD.replace('name = "t"', 'name = "caf\xe9"').encode("latin-1"))
    with pytest.raises(ScenarioError, match=r"latin1\.toml: not a UTF-8 text file"):
        load_scenario(p)


def test_unknown_builtin_and_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match=r"unknown scenario 'nowhere'.*built-ins: "):
        load_scenario("nowhere")
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "missing.toml")


def test_duplicate_group_names():
    group = GOOD[GOOD.index("[[groups]]") : GOOD.index("[robot]")]
    with pytest.raises(ScenarioError, match="duplicate group name"):
        parse_scenario(GOOD.replace("[robot]", textwrap.dedent(group) + "[robot]"))


def _with_wall(gap_lo: float, gap_hi: float, robot_radius: float = 0.3) -> str:
    """GOOD with a wall across the map at x in [6, 6.5], open only for y in [gap_lo, gap_hi]."""
    walls = ""
    for lo, hi in ((0.0, gap_lo), (gap_hi, 6.0)):
        if hi > lo:
            walls += f'[[obstacles]]\ntype = "rect"\nmin = [6.0, {lo}]\nmax = [6.5, {hi}]\n'
    text = GOOD.replace("[[groups]]", walls + "[[groups]]", 1)
    return text.replace("goal = [9.0, 3.0]", f"goal = [9.0, 3.0]\nradius = {robot_radius}")


def test_unreachable_goals_are_errors_naming_who_cannot_get_there():
    with pytest.raises(ScenarioError, match=r"groups\[0\]\.goal: cannot be reached"):
        parse_scenario(_with_wall(6.0, 6.0), source="wall.toml")
    # a 0.75 m gap: 0.25 m pedestrians and a 0.3 m robot pass, a 0.4 m robot does not
    with pytest.raises(ScenarioError, match=r"robot\.goal: \[9\.0, 3\.0\] cannot be reached"):
        parse_scenario(_with_wall(2.625, 3.375, robot_radius=0.4), source="gap.toml")
    sc = parse_scenario(_with_wall(2.625, 3.375, robot_radius=0.3), source="gap.toml")
    assert sc.robot is not None and sc.robot.radius == 0.3
