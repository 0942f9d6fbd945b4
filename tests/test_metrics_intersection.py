"""CLS rules that depend on lane connectors (intersection lanelets): speed limit from the
connector's neighbours, TTC's lateral candidates inside intersections, route continuity."""

from __future__ import annotations

import numpy as np
import pytest
from worlds import LANE_W as W
from worlds import ego_line, lane_map, make_rollout, straight_lane

from diffusearch.metrics import evaluate, run_metrics
from diffusearch.metrics import map_predicates as mp
from diffusearch.types import Lane, Map


def _lane(lid, x0, x1, limit, **kw):  # y from 0 to W, 21 points
    return straight_lane(lid, W / 2, x0, x1, 21, speed_limit_mps=limit, **kw)


def crossing(connector: bool = True, before_limit: float | None = 10.0) -> Map:
    """A (-60..0, 10 m/s) -> C (0..40, own limit 5 m/s, in an intersection) -> B (40..120, 20 m/s)."""
    lanes = [_lane(1, -60, 0, before_limit, successors=(2,)),
             _lane(2, 0, 40, 5.0, successors=(3,), predecessors=(1,), in_intersection=connector),
             _lane(3, 40, 120, 20.0, predecessors=(2,))]
    return lane_map(lanes)


def test_connector_speed_limit_is_the_max_of_its_neighbours():
    m = crossing()
    ego = ego_line(5.0, 1.75, 18.0, 15)  # 1.4 s inside the connector only
    assert run_metrics(make_rollout(ego, map_=m))["speed_limit_compliance"] == 1.0  # limit 20
    plain = crossing(connector=False)  # a plain lane uses its own 5 m/s limit
    got = run_metrics(make_rollout(ego, map_=plain))["speed_limit_compliance"]
    assert got == pytest.approx(max(0.0, 1 - 13.0 * 15 / (2.23 * 14)))


def test_connector_speed_limit_needs_every_neighbour_to_have_one():
    """The devkit's ``if all(speed_limits)``: a neighbour without a limit -> no overspeed there."""
    ego = ego_line(5.0, 1.75, 30.0, 12)  # 30 m/s inside the connector: above every limit
    assert run_metrics(make_rollout(ego, map_=crossing()))["speed_limit_compliance"] < 1.0
    m = crossing(before_limit=None)
    assert run_metrics(make_rollout(ego, map_=m))["speed_limit_compliance"] == 1.0


def test_overspeed_uses_the_speed_magnitude():
    """A reversing ego at -18 m/s on the 5 m/s lane is 13 m/s over the limit, as at +18 m/s."""
    plain = crossing(connector=False)
    fwd = ego_line(5.0, 1.75, 18.0, 15)
    back = fwd[::-1].copy()  # the same poses driven backwards: heading 0, speed -18 m/s
    back[:, 3] = -18.0
    assert back[-1, 0] < back[0, 0] and np.all(back[:, 3] < 0)
    a = run_metrics(make_rollout(fwd, map_=plain))["speed_limit_compliance"]
    b = run_metrics(make_rollout(back, map_=plain))["speed_limit_compliance"]
    assert b == pytest.approx(a) and a < 1.0


def test_ttc_counts_crossing_traffic_only_inside_an_intersection():
    ego = ego_line(10.0, 1.75, 10.0, 3)  # 0.2 s: no contact
    crosser = ego_line(20.0, -8.0, 10.0, 3, heading=np.pi / 2)  # 40 deg to the right, not "ahead"
    inside = evaluate(make_rollout(ego, [crosser], map_=crossing()))
    assert inside.details["collisions"] == []
    assert inside.scores["time_to_collision_within_bound"] == 0.0
    assert 0.0 < inside.details["min_ttc_s"] <= 0.95
    outside = evaluate(make_rollout(ego, [crosser], map_=crossing(connector=False)))
    assert outside.scores["time_to_collision_within_bound"] == 1.0


def test_route_follows_successors_through_the_connector():
    m = crossing()
    idx = mp.lane_index(m)
    xy = np.stack([np.linspace(-10, 60, 15), np.full(15, 1.75)], -1)
    got = [int(idx.ids[r[0]]) for r in mp.driven_route(idx, xy)]
    assert got == sorted(got) and set(got) == {1, 2, 3}
    # a pose that slips out of connector 2 into a crossing connector 4 keeps 2 while < 5 m away
    ys = np.linspace(-20, 20, 21)
    cross = Lane(id=4, centerline=np.stack([np.full_like(ys, 20.0), ys], -1),
                 left=np.stack([np.full_like(ys, 20.0 - W / 2), ys], -1),
                 right=np.stack([np.full_like(ys, 20.0 + W / 2), ys], -1), in_intersection=True)
    lanes = {**m.lanes, 4: cross}
    m2 = lane_map(lanes)
    idx2 = mp.lane_index(m2)
    xy2 = np.array([[5.0, 1.75], [10.0, 1.75], [15.0, 1.75], [20.0, 5.5], [20.0, 12.0]])
    got = [idx2.ids[r].tolist() for r in mp.driven_route(idx2, xy2)]
    assert got == [[2], [2], [2], [2], [4]]  # 2 m from connector 2: kept; 8.5 m: switches
    assert mp.ego_in_lane(m, np.array([[20.0, 1.75, 0.0, 4.7, 1.9], [20.0, 3.5, 0.0, 4.7, 1.9]])).tolist() == [True, False]


def test_progress_counts_a_skipped_roadblock():
    """Ego jumps from lane 1 over connector 2 into lane 3 in one step: nuPlan adds the rest of
    lane 1, the skipped connector and the part of lane 3, i.e. the straight-line distance."""
    m = crossing()
    expert = ego_line(-50.0, 1.75, 10.0, 16, dt=1.0)  # -50 .. 100 m through 3 roadblocks
    ego = np.array([[-50.0, 1.75, 0.0, 10.0], [-40.0, 1.75, 0.0, 10.0],
                    [50.0, 1.75, 0.0, 10.0], [60.0, 1.75, 0.0, 10.0]])
    r = make_rollout(ego, map_=m, expert=expert)
    rep = evaluate(r)
    assert rep.details["route_roadblocks"] == 3
    assert rep.details["ego_progress_m"] == pytest.approx(110.0, abs=1e-6)
    assert rep.details["expert_progress_m"] == pytest.approx(150.0, abs=1e-6)
