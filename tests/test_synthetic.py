"""Synthetic scenarios: determinism, the data contract, and each kind's stated property."""

import dataclasses
import functools

import numpy as np
import pytest

from diffusearch import map_index
from diffusearch.geometry import fcl_first_collision
from diffusearch.synthetic import (CV_COLLIDES, CV_SAFE, DENSITIES, NUM_STEPS, SCENARIO_KINDS,
                                   checks, make_scenario, suite)
from diffusearch.synthetic.maps import curve_road, intersection, on_ramp, straight_road
from diffusearch.types import AgentType, Scene, Tracks

SEEDS = (0, 1)


@functools.lru_cache(maxsize=None)
def _scene(kind, seed, density="medium") -> Scene:
    return make_scenario(kind, seed, density)


def _tracks_equal(a: Tracks, b: Tracks):
    for f in dataclasses.fields(Tracks):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert x == y, f.name


def test_suite_is_deterministic_and_varied():
    a = suite(10, seed=3)
    assert len({s.name for s in a}) == 10
    assert {s.name.split("-")[0] for s in a} == set(SCENARIO_KINDS)
    # regenerating an entry (same kind, seed, density) gives identical arrays
    for s in (a[3], a[7], a[5]):
        kind, *mid, seed = s.name.split("-")
        t = make_scenario(kind, int(seed[1:]), mid[0] if mid else "medium")
        _tracks_equal(s.ego, t.ego)
        _tracks_equal(s.agents, t.agents)
        assert s.route == t.route and s.name == t.name
        np.testing.assert_array_equal(s.goal_xy, t.goal_xy)
    # the 10th entry is the first kind again with the next seed: a different scene
    assert a[9].name.split("-")[0] == a[0].name.split("-")[0]
    assert a[9].agents.num_agents != a[0].agents.num_agents or not np.array_equal(a[9].ego.x, a[0].ego.x)


@pytest.mark.parametrize("kind", SCENARIO_KINDS)
def test_scene_contract(kind):
    s = _scene(kind, 0)
    s.validate()
    assert s.dataset == "synthetic" and s.current == 20 and s.ego.num_steps == NUM_STEPS == 251
    assert s.agents.num_steps == NUM_STEPS and s.ego.valid.all()
    assert s.vehicle.length_m == 4.7 and s.ego.length[0] == s.vehicle.length_m
    assert s.route and all(r in s.map.lanes for r in s.route)
    for a, b in zip(s.route, s.route[1:]):  # consecutive route lanes are linked
        la = s.map.lanes[a]
        assert b in la.successors or b in (la.adjacent_left, la.adjacent_right), (a, b)
    # recorded speed agrees with the motion (forward differences)
    st = s.ego.states()[0]
    step = np.hypot(*np.diff(st[:, :2], axis=0).T) / s.dt_s
    assert np.abs(step - st[:-1, 3]).max() < 0.05
    # expert within the vehicle's limits
    acc = np.diff(st[:, 3]) / s.dt_s
    assert acc.max() <= s.vehicle.max_accel_mps2 + 1e-6 and acc.min() >= -s.vehicle.max_decel_mps2 - 0.3
    # ... and its path curvature asks for feasible steering angles and rates (bicycle, v > 0.5)
    moving = st[:-1, 3] > 0.5
    kappa = np.where(moving, np.diff(np.unwrap(st[:, 2])) / np.maximum(st[:-1, 3] * s.dt_s, 1e-3), 0)
    steer = np.arctan(s.vehicle.wheelbase_m * kappa)
    assert np.abs(steer).max() <= s.vehicle.max_steer_rad
    assert np.abs(np.diff(steer)).max() / s.dt_s <= s.vehicle.max_steer_rate_radps


@pytest.mark.parametrize("kind", SCENARIO_KINDS)
@pytest.mark.parametrize("seed", SEEDS)
def test_expert_is_collision_free_and_on_the_road(kind, seed):
    s = _scene(kind, seed)
    ego = s.ego.boxes()[0]
    assert fcl_first_collision(ego, s.agents.boxes(), s.agents.valid) == -1  # exact (fcl)
    assert checks.expert_clearance(s) >= 0.3
    assert checks.expert_offroad_m(s, start=0) <= 0.05
    assert checks.agents_clearance(s) > 0


@pytest.mark.parametrize("kind", sorted(CV_COLLIDES))
@pytest.mark.parametrize("seed", SEEDS)
def test_constant_velocity_collides(kind, seed):
    """The 'stress' kinds: driving on at constant velocity hits an agent within 8 s (fcl),
    while braking in lane at some constant 2..8 m/s^2 (within the vehicle limit) does not."""
    s = _scene(kind, seed)
    assert checks.cv_first_collision(s) >= 0
    safe = checks.safe_braking_decels(s)
    assert [d for d in safe if 2.0 <= d <= s.vehicle.max_decel_mps2], safe


@pytest.mark.parametrize("seed", SEEDS)
def test_easy_kinds_are_easy(seed):
    for kind in sorted(CV_SAFE):
        assert checks.cv_first_collision(_scene(kind, seed)) == -1
    s = _scene("curve", seed)  # lane following is safe on the curve (tested above); CV is not
    exp, _ = s.expert(80)
    assert abs(np.unwrap(exp[:, 2])[-1] - s.ego_state[2]) > 0.2  # the road really bends
    cv = checks.constant_velocity_future(s)
    assert np.hypot(*(cv[-1, :2] - exp[-1, :2])) > 3.5  # CV ends more than a lane away


def test_kind_specific_behaviour():
    sb = _scene("stopped_vehicle", 0)
    assert (sb.agents.speed[sb.agents.valid] == 0).any()  # a stopped car
    assert len({round(y, 1) for y in sb.ego.y[0, [sb.current, -1]]}) == 2  # expert changed lane
    lb = _scene("lead_brake", 0)
    assert lb.ego.speed[0, lb.current:].min() < 0.5 * lb.ego_state[3]  # expert braked
    mg = _scene("merge_gap", 0)
    assert mg.route[0] in (9000, 9001) and 100 in mg.route  # ramp -> main lane
    ul = _scene("unprotected_left", 0)
    dh = np.unwrap(ul.ego.heading[0, ul.current:])
    assert abs(dh[-1] - dh[0] - np.pi / 2) < 0.1  # turned left
    assert ul.ego.speed[0, ul.current:].min() < 0.5  # after waiting for a gap
    pc = _scene("pedestrian_crossing", 0)
    assert (pc.agents.agent_type == AgentType.PEDESTRIAN).sum() == 1
    assert pc.ego.speed[0, pc.current:].min() < 0.5 * pc.ego_state[3]  # yielded
    dl = _scene("dense_lane_change", 0)
    assert dl.ego.y[0, -1] - dl.ego.y[0, dl.current] == pytest.approx(3.5, abs=0.05)


def test_density_controls_traffic():
    near = {}
    for d in DENSITIES:
        counts = []
        for seed in SEEDS:
            s = _scene("dense_lane_change", seed, d)
            xy = np.stack([s.agents.x[:, s.current], s.agents.y[:, s.current]], -1)
            counts.append((np.hypot(*(xy - s.ego_state[:2]).T) < 100).sum())
        near[d] = np.mean(counts)
    assert near["low"] < near["medium"] < near["high"]


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="unknown kind 'nope'"):
        make_scenario("nope", 0)
    with pytest.raises(ValueError, match="density"):
        make_scenario("cut_in", 0, density="extreme")


def test_maps_are_consistent():
    import shapely

    for lay in (straight_road(3), curve_road(2, 100.0, -1.2), on_ramp(), intersection()):
        m = lay.map
        m.validate()
        union = shapely.union_all(list(map_index.lane_polygons(m).values()))
        assert abs(union.area - m.drivable_area.area) < 1e-6 * union.area
        for ln in m.lanes.values():
            assert ln.speed_limit_mps and ln.speed_limit_mps > 0
            for j in ln.successors:  # successor starts where the lane ends
                assert np.hypot(*(m.lanes[j].centerline[0] - ln.centerline[-1])) < 1e-6
            for side in ("adjacent_left", "adjacent_right"):
                j = getattr(ln, side)
                if j is not None:
                    assert j in m.lanes
    inter = intersection().map
    assert sum(ln.in_intersection for ln in inter.lanes.values()) == 12


def test_render_cli_writes_png(tmp_path):
    from diffusearch.cli import main

    out = tmp_path / "cut_in.png"
    assert main(["render-synthetic", "--kind", "cut_in", "--seed", "0", "--out", str(out)]) == 0
    from PIL import Image

    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[0] > 300 and len(np.unique(img.reshape(-1, 3), axis=0)) > 20


@pytest.mark.slow
def test_render_cli_all_kinds(tmp_path):
    from diffusearch.cli import main

    out = tmp_path / "all.png"
    assert main(["render-synthetic", "--all", "--out", str(out)]) == 0
    from PIL import Image

    assert Image.open(out).size[0] > 1000
