"""CLS metrics on tiny hand-built worlds whose answer is known (spec NUPLAN_METRICS.md 2.x).

World (tests/worlds.py ``metrics_road``): a straight road along +x, two same-direction lanes
(1 | 2, then 11 | 12 after x = 150) and one opposite lane (13 then 3) on the left; 3.5 m lanes,
speed limit 15 m/s.
"""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from worlds import SPEED_LIMIT, ego_line, make_rollout, metrics_road

from diffusearch.metrics import (METRIC_NAMES, MetricsConfig, aggregate, evaluate, in_lane,
                                 lane_index, route_objs, run_metrics, scenario_score, to_markdown)
from diffusearch.metrics import map_predicates as mp
from diffusearch.types import AgentType, Map, Rollout, VehicleParams

LIMIT = SPEED_LIMIT  # [m/s]
VEH = VehicleParams()


@pytest.fixture(scope="module")
def road():
    return metrics_road()


# ----------------------------------------------------------------------------- map predicates
def test_route_objs_and_in_lane(road):
    assert route_objs(road, np.array([10.0, 1.75])) == [1]
    assert route_objs(road, np.array([200.0, 5.0])) == [12]
    assert route_objs(road, np.array([10.0, -3.0])) == []
    idx = lane_index(road)
    from diffusearch.geometry import box_corners
    inside = box_corners(np.array([[50.0, 1.75, 0.0, 4.7, 1.9]]))
    straddle = box_corners(np.array([[50.0, 3.5, 0.0, 4.7, 1.9]]))
    across_joint = box_corners(np.array([[150.0, 1.75, 0.0, 4.7, 1.9]]))  # rear in 1, front in 11
    got = in_lane(idx, mp.corners_route(idx, np.concatenate([inside, straddle, across_joint])))
    assert got.tolist() == [True, False, True]
    # roadblocks group same-direction neighbours only
    rb = {int(i): int(r) for i, r in zip(idx.ids, idx.roadblock)}
    assert rb[1] == rb[2] != rb[11] == rb[12] and rb[3] not in (rb[1], rb[2])


def test_driven_route_keeps_previous_lane_while_inside(road):
    idx = lane_index(road)
    # drifting from lane 1 into lane 2: nuPlan keeps lane 1 while the centre is still inside it
    xy = np.array([[10.0, 1.75], [11.0, 3.4], [12.0, 3.6], [13.0, 5.0]])
    got = [idx.ids[r].tolist() for r in mp.driven_route(idx, xy)]
    assert got == [[1], [1], [2], [2]]


# ----------------------------------------------------------------------------- 2.1 collisions
def _collision_record(rep):
    assert len(rep.details["collisions"]) == 1, rep.details["collisions"]
    return rep.details["collisions"][0]


def test_rear_ended_by_faster_car_is_not_at_fault(road):
    ego = ego_line(50, 1.75, 8.0, 60)
    chaser = ego_line(30, 1.75, 14.0, 60)  # closes 6 m/s on 15.3 m bumper gap -> hits at ~2.5 s
    rep = evaluate(make_rollout(ego, [chaser], map_=road))
    rec = _collision_record(rep)
    assert rec["type"] == "ACTIVE_REAR" and not rec["at_fault"]
    assert rep.scores["no_ego_at_fault_collisions"] == 1.0
    assert rep.details["first_collision_step"] == rec["step"] > 0
    assert rep.details["collided_track_ids"] == [100]


def test_hitting_a_stopped_car_is_at_fault(road):
    ego = ego_line(20, 1.75, 10.0, 60)
    parked = ego_line(60, 1.75, 0.0, 60)
    rep = evaluate(make_rollout(ego, [parked], map_=road))
    rec = _collision_record(rep)
    assert rec["type"] == "STOPPED_TRACK" and rec["at_fault"] and rec["category"] == "VEHICLE"
    assert rep.scores["no_ego_at_fault_collisions"] == 0.0
    assert rep.scores["time_to_collision_within_bound"] == 0.0
    assert rep.scores["score"] == 0.0
    # nuPlan's quick test: contact happens when the bumper gap (40 - 4.7 m) is closed
    assert rec["step"] == int(np.ceil((40 - 4.7) / 10.0 / 0.1))


def test_lateral_collision_fault_depends_on_being_in_lane(road):
    n = 30
    ego_in = ego_line(50, 1.75, 10.0, n)
    # a neighbour drifting from lane 2 into the ego (ego stays in its lane): not at fault
    drift = ego_line(49, 5.25, 10.0, n)
    drift[:, 1] = np.linspace(5.25, 3.2, n)
    rep = evaluate(make_rollout(ego_in, [drift], map_=road))
    rec = _collision_record(rep)
    assert rec["type"] == "ACTIVE_LATERAL" and not rec["at_fault"]
    assert rep.scores["no_ego_at_fault_collisions"] == 1.0
    # the ego drifting over the lane line into a car in lane 2: out of lane, at fault
    ego_out = ego_line(50, 1.75, 10.0, n)
    ego_out[:, 1] = np.linspace(1.75, 3.8, n)
    other = ego_line(49, 5.25, 10.0, n)
    rep = evaluate(make_rollout(ego_out, [other], map_=road))
    rec = _collision_record(rep)
    assert rec["type"] == "ACTIVE_LATERAL" and rec["at_fault"]
    assert rep.scores["no_ego_at_fault_collisions"] == 0.0


def test_static_objects_one_hit_is_half_two_hits_zero(road):
    ego = ego_line(20, 1.75, 10.0, 80)
    cone = ego_line(60, 1.75, 0.0, 80)
    cone2 = ego_line(75, 1.75, 0.0, 80)
    kw = dict(types=[AgentType.STATIC, AgentType.STATIC], sizes=[(0.5, 0.5)] * 2)
    one = evaluate(make_rollout(ego, [cone], map_=road, types=[AgentType.STATIC], sizes=[(0.5, 0.5)]))
    assert _collision_record(one)["category"] == "OBJECT"
    assert one.scores["no_ego_at_fault_collisions"] == 0.5
    two = evaluate(make_rollout(ego, [cone, cone2], map_=road, **kw))
    assert len(two.details["collisions"]) == 2 and two.scores["no_ego_at_fault_collisions"] == 0.0


def test_stopped_ego_hit_is_not_at_fault(road):
    ego = ego_line(60, 1.75, 0.0, 40)
    chaser = ego_line(40, 1.75, 8.0, 40)
    rep = evaluate(make_rollout(ego, [chaser], map_=road))
    assert _collision_record(rep)["type"] == "STOPPED_EGO"
    assert rep.scores["no_ego_at_fault_collisions"] == 1.0


# ----------------------------------------------------------------------------- 2.2 drivable area
@pytest.mark.parametrize("overhang_m, expected", [(0.0, 1.0), (0.2, 1.0), (0.5, 0.0)])
def test_drivable_area_tolerance(road, overhang_m, expected):
    y_c = VEH.width_m / 2 - overhang_m  # right edge at y = -overhang (road edge at y = 0)
    rep = evaluate(make_rollout(ego_line(20, y_c, 10.0, 40), map_=road))
    assert rep.scores["drivable_area_compliance"] == expected
    assert (rep.details["first_violation_step"] is None) == (expected == 1.0)


# ----------------------------------------------------------------------------- 2.3 direction
@pytest.mark.parametrize("speed, expected", [(1.5, 1.0), (5.0, 0.5), (10.0, 0.0)])
def test_driving_the_wrong_way(road, speed, expected):
    # driving -x in a +x lane: 11 steps per 1 s window -> 1.65 m / 5.5 m / 11 m backwards
    ego = ego_line(140, 1.75, speed, 50, heading=np.pi)
    rep = evaluate(make_rollout(ego, map_=road))
    assert rep.scores["driving_direction_compliance"] == expected
    assert rep.details["max_backward_m"] == pytest.approx(11 * speed * 0.1, rel=1e-6)


# ----------------------------------------------------------------------------- 2.4/2.5 progress
def test_progress_ratio_against_expert_across_roadblocks(road):
    expert = ego_line(100, 1.75, 10.0, 101)  # 100 m, crosses the roadblock joint at x = 150
    half = ego_line(100, 1.75, 5.0, 101)
    rep = evaluate(make_rollout(half, expert=expert, map_=road))
    assert rep.details["route_roadblocks"] == 2
    assert rep.details["expert_progress_m"] == pytest.approx(100.0, abs=1e-6)
    assert rep.scores["ego_progress_along_expert_route"] == pytest.approx(0.5, abs=1e-6)
    assert rep.scores["ego_is_making_progress"] == 1.0
    stopped = evaluate(make_rollout(ego_line(100, 1.75, 0.0, 101), expert=expert, map_=road))
    assert stopped.scores["ego_progress_along_expert_route"] == pytest.approx(2.0 / 100.0)
    assert stopped.scores["ego_is_making_progress"] == 0.0


# ----------------------------------------------------------------------------- 2.6 TTC
def test_ttc_fails_when_closing_fast_on_a_leader(road):
    n = 6  # 0.5 s: the gap shrinks from 8 m to 3 m, no contact
    ego = ego_line(20, 1.75, 20.0, n)
    slow = ego_line(20 + 4.7 + 8.0, 1.75, 10.0, n)  # TTC = 8 m / 10 m/s = 0.8 s
    rep = evaluate(make_rollout(ego, [slow], map_=road))
    assert rep.details["collisions"] == []
    assert rep.scores["time_to_collision_within_bound"] == 0.0
    assert rep.details["min_ttc_s"] <= 0.8 + 1e-9
    same = ego_line(20 + 4.7 + 8.0, 1.75, 20.0, n)
    assert run_metrics(make_rollout(ego, [same], map_=road))["time_to_collision_within_bound"] == 1.0
    # a car in the neighbouring lane is neither ahead in our lane nor relevant
    side = ego_line(20 + 4.7 + 8.0, 5.25, 10.0, n)
    assert run_metrics(make_rollout(ego, [side], map_=road))["time_to_collision_within_bound"] == 1.0


# ----------------------------------------------------------------------------- 2.7 speed limit
@pytest.mark.parametrize("speed", [14.0, 16.0, 17.0, 30.0])
def test_speed_limit_score_formula(road, speed):
    n = 51
    got = run_metrics(make_rollout(ego_line(10, 1.75, speed, n), map_=road))["speed_limit_compliance"]
    over = max(0.0, speed - LIMIT)
    expected = 1.0 if over == 0 else max(0.0, 1 - over * n * 0.1 / (2.23 * (n - 1) * 0.1))
    assert got == pytest.approx(expected, abs=1e-9)


# ----------------------------------------------------------------------------- 2.8 comfort
def _accel_profile(a_before, a_after, n=101, switch=40, v0=12.0):
    acc = np.where(np.arange(n) < switch, a_before, a_after).astype(float)
    v = v0 + np.concatenate([[0.0], np.cumsum(acc[:-1] * 0.1)])
    s = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.1)])
    return np.stack([20 + s, np.full(n, 1.75), np.zeros(n), v], -1), acc


def test_comfort_passes_smooth_and_fails_hard_jerk(road):
    smooth, acc = _accel_profile(0.5, -1.0)
    rep = evaluate(make_rollout(smooth, map_=road, accel=acc))
    assert rep.scores["ego_is_comfortable"] == 1.0
    jerky, acc = _accel_profile(1.5, -3.0)  # within the accel bounds, 4.5 m/s^2 step in 0.1 s
    rep = evaluate(make_rollout(jerky, map_=road, accel=acc))
    assert rep.scores["ego_is_comfortable"] == 0.0
    assert rep.details["comfort"]["lon_accel"] and not rep.details["comfort"]["lon_jerk"]


def test_comfort_lateral_accel_from_the_bicycle_is_stricter(road):
    # a 25 m radius arc at 12 m/s: a_y = v^2 / R = 5.76 m/s^2 > 4.89, yaw rate 0.48 rad/s
    n, v, r = 60, 12.0, 25.0
    phi = np.arange(n) * v * 0.1 / r
    ego = np.stack([50 + r * np.sin(phi), 1.75 + r * (1 - np.cos(phi)), phi, np.full(n, v)], -1)
    strict = evaluate(make_rollout(ego, map_=road, accel=np.zeros(n)))
    assert not strict.details["comfort"]["lat_accel"]
    assert strict.details["comfort_max_abs"]["lat_accel"] == pytest.approx(v * v / r, rel=0.02)
    lax = evaluate(make_rollout(ego, map_=road, accel=np.zeros(n)), MetricsConfig(lateral_accel="nuplan"))
    assert lax.details["comfort"]["lat_accel"]


# ----------------------------------------------------------------------------- 1 scenario score
def test_scenario_score_multiplies_and_weights():
    m = {k: 1.0 for k in METRIC_NAMES}
    assert scenario_score(m) == 1.0
    m.update(ego_progress_along_expert_route=0.5, ego_is_comfortable=0.0)
    assert scenario_score(m) == pytest.approx((5 * 0.5 + 5 + 4 + 0) / 16)
    m["no_ego_at_fault_collisions"] = 0.5
    m["driving_direction_compliance"] = 0.5
    assert scenario_score(m) == pytest.approx(0.25 * (5 * 0.5 + 5 + 4) / 16)
    m["drivable_area_compliance"] = 0.0
    assert scenario_score(m) == 0.0
    with pytest.raises(KeyError, match="speed_limit_compliance"):
        scenario_score({k: 1.0 for k in METRIC_NAMES if k != "speed_limit_compliance"})


def test_run_metrics_score_matches_formula(road):
    expert = ego_line(100, 1.75, 10.0, 101)
    got = run_metrics(make_rollout(ego_line(100, 1.75, 5.0, 101), expert=expert, map_=road))
    assert set(METRIC_NAMES) <= set(got)
    assert got["score"] == pytest.approx((5 * 0.5 + 5 + 4 + 2) / 16)


def test_bad_rollout_is_rejected_with_field_name(road):
    bad = make_rollout(ego_line(10, 1.75, 5.0, 20), map_=road)
    import dataclasses
    with pytest.raises(ValueError, match="ego_accel"):
        evaluate(dataclasses.replace(bad, ego_accel=np.zeros(3)))
    nan = bad.ego.copy()
    nan[3, 0] = np.nan
    with pytest.raises(ValueError, match="ego"):
        evaluate(dataclasses.replace(bad, ego=nan))


# ----------------------------------------------------------------------------- aggregate
def test_aggregate_means_per_split_and_breakdown():
    base = {k: 1.0 for k in METRIC_NAMES}
    rows = [
        {"split": "highD", **base, "score": 1.0},
        {"split": "highD", **base, "no_ego_at_fault_collisions": 0.0, "score": 0.0},
        {"split": "SinD", **base, "ego_is_comfortable": 0.0, "score": 14 / 16},
        {"split": "SinD", "error": "RuntimeError: boom"},
    ]
    table = aggregate(rows, by=("split",))
    assert list(table) == [("SinD",), ("highD",)]
    assert table[("highD",)]["CLS"] == pytest.approx(50.0) and table[("highD",)]["NC"] == pytest.approx(50.0)
    assert table[("SinD",)]["n"] == 1 and table[("SinD",)]["failed"] == 1
    assert table[("SinD",)]["C"] == 0.0 and table[("SinD",)]["CLS"] == pytest.approx(87.5)
    nested = [{"split": r["split"], "score": r.get("score"), "error": r.get("error"),
               "metrics": {k: v for k, v in r.items() if k in METRIC_NAMES}} for r in rows]
    assert aggregate(nested, by=("split",)) == table
    md = to_markdown(table, by=("split",))
    assert md.splitlines()[0].startswith("| split | n | failed | CLS | NC |") and "87.50" in md


# ----------------------------------------------------------------------------- invariance
def _moved(r: Rollout, angle: float, shift: tuple[float, float]) -> Rollout:
    """The same rollout in a rotated and shifted map frame."""
    import dataclasses

    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])

    def pts(a):
        return a @ rot.T + np.asarray(shift)

    def states(a):
        out = a.copy()
        out[..., :2] = pts(a[..., :2])
        out[..., 2] = a[..., 2] + angle
        return out

    lanes = {i: dataclasses.replace(ln, centerline=pts(ln.centerline), left=pts(ln.left), right=pts(ln.right))
             for i, ln in r.map.lanes.items()}
    m = Map(lanes=lanes, drivable_area=shapely.union_all([ln.polygon() for ln in lanes.values()]))
    ag = r.agents
    xy = pts(np.stack([ag.x, ag.y], -1))
    vxy = np.stack([ag.vx, ag.vy], -1) @ rot.T
    ag = dataclasses.replace(ag, x=xy[..., 0], y=xy[..., 1], heading=ag.heading + angle,
                             vx=vxy[..., 0], vy=vxy[..., 1])
    return dataclasses.replace(r, map=m, ego=states(r.ego), expert=states(r.expert), agents=ag)


@pytest.mark.parametrize("case", ["stopped_car", "rear_end", "wrong_way", "half_progress", "lateral_out"])
def test_metrics_invariant_to_rigid_motion_of_the_world(road, case):
    n = 60
    if case == "stopped_car":
        r = make_rollout(ego_line(20, 1.75, 10.0, n), [ego_line(60, 1.75, 0.0, n)], map_=road)
    elif case == "rear_end":
        r = make_rollout(ego_line(50, 1.75, 8.0, n), [ego_line(30, 1.75, 14.0, n)], map_=road)
    elif case == "wrong_way":
        r = make_rollout(ego_line(140, 1.75, 5.0, n, heading=np.pi), map_=road)
    elif case == "half_progress":
        r = make_rollout(ego_line(120, 1.75, 5.0, n), expert=ego_line(120, 1.75, 10.0, n), map_=road)
    else:
        ego = ego_line(50, 1.75, 10.0, n)
        ego[:, 1] = np.linspace(1.75, 3.8, n)
        r = make_rollout(ego, [ego_line(49, 5.25, 10.0, n)], map_=road)
    ref = evaluate(r)
    for angle, shift in ((0.65, (1000.0, -250.0)), (-2.5, (-30.0, 4000.0))):
        got = evaluate(_moved(r, angle, shift))
        for k, v in ref.scores.items():
            assert got.scores[k] == pytest.approx(v, abs=1e-6), (case, angle, k)
        assert [c["type"] for c in got.details["collisions"]] == [c["type"] for c in ref.details["collisions"]]


# ----------------------------------------------------------------------------- devkit fixtures
def test_comfort_series_reproduce_devkit_fixtures():
    """Inputs and expected series of nuplan-devkit's own metric tests
    (``evaluation_metrics/common/test/json/ego_jerk/ego_jerk.json`` and ``ego_yaw_rate.json``,
    1 s steps, expectations rounded to 2 decimals there)."""
    from diffusearch.metrics._comfort import comfort_series

    acc = np.array([0, 1, .5, 1, .5, .7, .3, 1, .5, 1, .5, .7])
    jerk = comfort_series(acc, np.zeros(12), acc, np.zeros(12), 1.0)["jerk"]
    assert np.round(jerk, 2).tolist() == pytest.approx(
        [0.07, 0.06, 0.05, 0.04, 0.04, 0.03, 0.02, 0.01, -0.00, -0.01, -0.02, -0.03], abs=1e-12)
    psi = np.array([-1.534863576938717] * 4 + [1.534863576938717])
    yaw = comfort_series(np.zeros(5), np.zeros(5), np.zeros(5), psi, 1.0)["yaw_rate"]
    assert np.round(yaw, 2).tolist() == pytest.approx([-1.14, -0.26, 0.61, 1.49, 2.37], abs=1e-12)


def test_random_rollouts_give_scores_in_their_value_sets(road, rng):
    """Random wiggly ego paths (on and off the road, any speed) with random traffic never crash
    and every component stays in its documented value set."""
    allowed = {"no_ego_at_fault_collisions": {0.0, 0.5, 1.0}, "drivable_area_compliance": {0.0, 1.0},
               "ego_is_making_progress": {0.0, 1.0}, "driving_direction_compliance": {0.0, 0.5, 1.0},
               "time_to_collision_within_bound": {0.0, 1.0}, "ego_is_comfortable": {0.0, 1.0}}
    n = 80
    for _ in range(8):
        v = np.abs(rng.normal(10, 6)) + np.cumsum(rng.normal(0, 0.3, n))
        v = np.maximum(v, 0.0)
        h = rng.normal(0, 0.3) + np.cumsum(rng.normal(0, 0.03, n))
        x = rng.uniform(0, 250) + np.concatenate([[0], np.cumsum(v[:-1] * np.cos(h[:-1]) * 0.1)])
        y = rng.uniform(-4, 12) + np.concatenate([[0], np.cumsum(v[:-1] * np.sin(h[:-1]) * 0.1)])
        ego = np.stack([x, y, h, v], -1)
        others = [ego_line(rng.uniform(0, 300), rng.choice([1.75, 5.25, 8.75]), rng.uniform(0, 15), n,
                           heading=rng.choice([0.0, np.pi])) for _ in range(6)]
        types = rng.choice([AgentType.CAR, AgentType.PEDESTRIAN, AgentType.STATIC], 6)
        expert = ego_line(x[0], 1.75, rng.uniform(0, 15), n)
        got = run_metrics(make_rollout(ego, others, expert=expert, map_=road, types=types))
        for k, vals in allowed.items():
            assert got[k] in vals, (k, got[k])
        for k in ("ego_progress_along_expert_route", "speed_limit_compliance", "score"):
            assert 0.0 <= got[k] <= 1.0, (k, got[k])
        assert got["score"] == pytest.approx(scenario_score(got))


def test_metrics_config_rejects_unknown_lateral_mode():

    with pytest.raises(ValueError, match="lateral_accel"):
        MetricsConfig(lateral_accel="magic")


def test_driving_on_past_a_cut_off_lane_end_is_on_the_road(road):
    # lanes 11 | 12 stop at x = 300 where the map is cut off: the road goes on
    past_end = ego_line(280, 1.75, 10.0, 40)  # along lane 11, 20 m past its end
    beside = ego_line(310, 1.75 - 4.0, 10.0, 20)  # past the end, beside the continued road
    assert evaluate(make_rollout(past_end, map_=road)).scores["drivable_area_compliance"] == 1.0
    recorded = MetricsConfig(open_map_ends=False)  # the map as recorded ends there
    assert evaluate(make_rollout(past_end, map_=road), recorded).scores[
        "drivable_area_compliance"] == 0.0
    assert evaluate(make_rollout(beside, map_=road)).scores["drivable_area_compliance"] == 0.0
