"""Open-loop baselines of `diffusearch eval-openloop`: the constant-speed lane-following one."""

import numpy as np
from worlds import ego_scene

from diffusearch.experiments.openloop import lane_following
from diffusearch.synthetic.maps import LANE_WIDTH_M, straight_road


def test_lane_following_keeps_the_current_lane_across_segments():
    road = straight_road(num_lanes=2, length_m=800.0, segment_m=100.0)
    # ego 0.6 m off the lane-1 centre, slightly yawed: LF snaps onto the centreline
    sc = ego_scene(road, LANE_WIDTH_M + 0.6, 0.05, 20.0, route=(101, 100, 200, 300))
    xy = lane_following(sc)
    assert xy.shape == (80, 2)
    np.testing.assert_allclose(xy[:, 1], LANE_WIDTH_M, atol=1e-6)  # lane 1, not the route's lane 0
    step = np.hypot(*np.diff(np.vstack([xy[:1] - [2.0, 0.0], xy]), axis=0).T)
    np.testing.assert_allclose(step[1:], 2.0, atol=1e-6)  # 20 m/s at 10 Hz, across 100 m segments
    assert xy[-1, 0] > 150.0 + 155.0  # 160 m travelled along the lane


def test_lane_following_falls_back_to_constant_velocity_off_the_map():
    road = straight_road(num_lanes=2, length_m=800.0)
    sc = ego_scene(road, -30.0, 0.3, 10.0)
    xy = lane_following(sc)
    t = np.arange(1, 81) * 0.1
    np.testing.assert_allclose(xy[:, 0], 150.0 + 10 * np.cos(0.3) * t, atol=1e-9)
    np.testing.assert_allclose(xy[:, 1], -30.0 + 10 * np.sin(0.3) * t, atol=1e-9)


def test_evaluate_scenes_baselines_are_exact_on_constant_velocity_traffic():
    import torch
    from worlds import toy_scene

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
