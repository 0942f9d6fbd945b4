"""The model tests' analytic scene (tests/worlds.py ``toy_scene``: a straight two-lane road,
constant-velocity traffic) is valid."""

from worlds import toy_scene


def test_toy_scene_is_valid():
    sc = toy_scene(stopped_ahead_m=30.0)
    sc.validate()
    assert sc.agents.speed[0, sc.current] == 0.0
