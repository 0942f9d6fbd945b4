"""Open-loop baselines of `diffusearch eval-openloop`: the constant-speed lane-following one."""

import dataclasses

import numpy as np

from diffusearch.experiments.openloop import lane_following
from diffusearch.synthetic.maps import LANE_WIDTH_M, straight_road
from diffusearch.types import Scene, Tracks


def _ego_scene(layout, y0: float, heading: float, speed: float, route=()) -> Scene:
    T, cur = 121, 20
    t = (np.arange(T) - cur) * 0.1
    c, s = np.cos(heading), np.sin(heading)
    x = 150.0 + speed * c * t
    y = y0 + speed * s * t
    one = np.ones((1, T))
    ego = Tracks(ids=np.array([0]), x=x[None], y=y[None], heading=heading * one,
                 speed=speed * one, vx=speed * c * one, vy=speed * s * one,
                 length=np.array([4.5]), width=np.array([1.8]), agent_type=np.zeros(1, np.int8),
                 valid=np.ones((1, T), bool))
    none = dataclasses.replace(ego, ids=np.zeros(0, np.int64), x=np.zeros((0, T)),
                               y=np.zeros((0, T)), heading=np.zeros((0, T)),
                               speed=np.zeros((0, T)), vx=np.zeros((0, T)), vy=np.zeros((0, T)),
                               length=np.zeros(0), width=np.zeros(0),
                               agent_type=np.zeros(0, np.int8), valid=np.zeros((0, T), bool))
    return Scene(map=layout.map, agents=none, ego=ego, current=cur, route=tuple(route), name="lf")


def test_lane_following_keeps_the_current_lane_across_segments():
    road = straight_road(num_lanes=2, length_m=800.0, segment_m=100.0)
    # ego 0.6 m off the lane-1 centre, slightly yawed: LF snaps onto the centreline
    sc = _ego_scene(road, LANE_WIDTH_M + 0.6, 0.05, 20.0, route=(101, 100, 200, 300))
    xy = lane_following(sc)
    assert xy.shape == (80, 2)
    np.testing.assert_allclose(xy[:, 1], LANE_WIDTH_M, atol=1e-6)  # lane 1, not the route's lane 0
    step = np.hypot(*np.diff(np.vstack([xy[:1] - [2.0, 0.0], xy]), axis=0).T)
    np.testing.assert_allclose(step[1:], 2.0, atol=1e-6)  # 20 m/s at 10 Hz, across 100 m segments
    assert xy[-1, 0] > 150.0 + 155.0  # 160 m travelled along the lane


def test_lane_following_falls_back_to_constant_velocity_off_the_map():
    road = straight_road(num_lanes=2, length_m=800.0)
    sc = _ego_scene(road, -30.0, 0.3, 10.0)
    xy = lane_following(sc)
    t = np.arange(1, 81) * 0.1
    np.testing.assert_allclose(xy[:, 0], 150.0 + 10 * np.cos(0.3) * t, atol=1e-9)
    np.testing.assert_allclose(xy[:, 1], -30.0 + 10 * np.sin(0.3) * t, atol=1e-9)


def test_evaluate_scenes_baselines_are_exact_on_constant_velocity_traffic():
    import torch
    from test_model_scenes import toy_scene

    from diffusearch.model import DiffusionModel, JointModel, ModelConfig
    from diffusearch.experiments.openloop import evaluate_scenes, markdown

    torch.manual_seed(0)
    model = DiffusionModel(JointModel(ModelConfig(d_model=32, heads=2, encoder_layers=1,
                                                  dit_layers=1)))
    scenes = [toy_scene(seed=i) for i in range(3)]
    res = evaluate_scenes(model, scenes, guided=2, batch=2)
    ov = res["overall"]
    assert ov["scenes"] == 3 and ov["guided_scenes"] == 2
    assert ov["ego_ade_cv"] < 1e-4 and ov["ego_ade_lf"] < 1e-4  # the toy ego is CV on its lane
    assert ov["nb_ade_cv"] < 1e-4
    assert ov["ego_ade_model"] > 0.1  # an untrained model is not
    assert ov["inside_expert"] == 1.0 and 0.0 <= ov["on_inside"] <= 1.0
    assert 0 <= ov["drivable_up_collision_down"] <= ov["drivable_up"] <= 2
    text = markdown(res, "## t")
    assert "ego footprint inside drivable area on [% scenes]" in text
    assert "scenes where guidance raises the drivable term" in text
