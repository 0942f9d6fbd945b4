"""The simulator tests' hand-built worlds (tests/worlds.py: a straight two-lane road, logged
tracks, a braking stand-in planner) are valid."""

from worlds import StopPlanner, busy_scene, road_scene


def test_worlds_are_valid_scenes():
    busy_scene().validate()
    road_scene([]).validate()
    p = StopPlanner().plan(busy_scene())
    assert p.trajectory.shape == (80, 4) and p.trajectory[-1, 3] == 0.0
