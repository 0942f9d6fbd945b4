"""The shared test worlds of tests/worlds.py are valid scenes (straight two-lane roads, logged
tracks, a braking stand-in planner, the model tests' analytic scene)."""

from worlds import StopPlanner, busy_scene, road_scene, toy_scene


def test_worlds_are_valid_scenes():
    busy_scene().validate()
    road_scene([]).validate()
    p = StopPlanner().plan(busy_scene())
    assert p.trajectory.shape == (80, 4) and p.trajectory[-1, 3] == 0.0


def test_toy_scene_is_valid():
    sc = toy_scene(stopped_ahead_m=30.0)
    sc.validate()
    assert sc.agents.speed[0, sc.current] == 0.0
