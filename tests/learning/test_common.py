"""crowdpilot.learning.common: the config comparison shared by resume and the result scripts."""

from hypothesis import given, settings
from hypothesis import strategies as st

from crowdpilot.learning.common import config_diff

values = st.one_of(
    st.none(), st.integers(-3, 3), st.text(max_size=2), st.lists(st.integers(), max_size=2)
)
configs = st.dictionaries(st.sampled_from("abcdef"), values, max_size=6)


def test_known_answer_changed_added_and_ignored_keys():
    old = {"task": "Goal3", "steps": 100, "lr": 3e-4, "shield": False}
    new = {"task": "Goal3", "steps": 200, "lr": 1e-4, "shield": True, "seed": 1}
    assert config_diff(old, new) == ["lr", "seed", "shield", "steps"]
    assert config_diff(old, new, ignore=("steps",)) == ["lr", "seed", "shield"]
    assert config_diff(old, {**old, "extra": None}) == []  # a missing key reads as None


@settings(max_examples=100, deadline=None)
@given(configs, configs)
def test_the_diff_is_exactly_the_keys_whose_values_differ(old, new):
    diff = config_diff(old, new)
    assert diff == sorted(diff) == config_diff(new, old)
    assert all(old.get(k) != new.get(k) for k in diff)  # only keys that differ are listed
    assert config_diff(old, old) == []
    merged = {**old, **{k: new.get(k) for k in diff}}
    assert config_diff(merged, new) == []  # copying the listed keys makes them equal
    assert config_diff(old, new, ignore=diff) == []
