"""PDM-Closed / PLUTO candidate scorer on the hand-built straight road of test_metrics
(tests/worlds.py ``metrics_road``)."""

from __future__ import annotations

import numpy as np
import pytest
from worlds import SPEED_LIMIT as LIMIT
from worlds import ego_line, metrics_road, sized_tracks

from diffusearch.scoring import VARIANTS, score_candidates
from diffusearch.types import AgentType, Scene, Tracks


def _scene(ego0, route=(1, 11)) -> Scene:
    ego = sized_tracks([np.asarray(ego0, float)[None]], ids=[0])
    return Scene(map=metrics_road(), agents=Tracks.empty(1), ego=ego, current=0, route=route)


def _brake(x0, y0, v0, decel, steps):
    return ego_line(x0, y0, v0, steps + 1, accel=-decel)[1:]


def _agents(states, types=None, sizes=None):
    tr = sized_tracks(states, types=types, sizes=sizes)
    return tr.boxes(), tr.valid, np.abs(tr.speed), tr.agent_type


def test_collision_ranked_below_safe_and_offroad_gets_zero():
    t = 80
    start = np.array([20.0, 1.75, 0.0, 10.0])
    scene = _scene(start)
    cruise = ego_line(*start[:2], 10.0, t + 1)[1:]
    brake = _brake(*start[:2], 10.0, 2.0, t)  # stops after 25 m
    offroad = cruise.copy()
    offroad[:, 1] = 1.75 - np.linspace(0, 8, t)  # drifts off the right road edge
    offroad[:, 2] = np.arctan2(-8 / t, 1.0)
    parked = np.tile([55.0, 1.75, 0.0, 0.0], (t, 1))  # bumper gap 30 m: cruise hits at 3 s
    res = score_candidates(np.stack([cruise, brake, offroad]), scene, *_agents([parked]), variant="pdm")
    assert res.terms["no_collision"].tolist() == [0.0, 1.0, 1.0]
    assert res.terms["drivable_area"].tolist() == [1.0, 1.0, 0.0]
    assert res.total[1] > res.total[0] and res.total[0] == 0.0 and res.total[2] == 0.0
    assert res.at_fault_step[0] >= 0 and res.at_fault_step[1] == -1
    # the horizon is 4 s: the brake candidate stops at 25 m, cruise would reach 40 m
    assert res.progress_m[1] == pytest.approx(10 * 4 - 0.5 * 2 * 16, abs=0.5)


def test_static_object_gives_half_and_vehicle_zero():
    t = 40
    start = np.array([20.0, 1.75, 0.0, 10.0])
    cruise = ego_line(*start[:2], 10.0, t + 1)[1:]
    cone = np.tile([45.0, 1.75, 0.0, 0.0], (t, 1))
    res = score_candidates(cruise[None], _scene(start),
                           *_agents([cone], types=[AgentType.STATIC], sizes=[(0.5, 0.5)]))
    assert res.terms["no_collision"][0] == 0.5
    res = score_candidates(cruise[None], _scene(start), *_agents([cone]))
    assert res.terms["no_collision"][0] == 0.0


def test_rear_end_by_follower_is_ignored_but_ttc_catches_closing_in():
    t = 40
    start = np.array([50.0, 1.75, 0.0, 8.0])
    cruise = ego_line(*start[:2], 8.0, t + 1)[1:]
    chaser = ego_line(30.0, 1.75, 14.0, t + 1)[1:]
    res = score_candidates(cruise[None], _scene(start), *_agents([chaser]))
    assert res.terms["no_collision"][0] == 1.0 and res.terms["ttc"][0] == 1.0
    # braking at 3 m/s^2 stops 11.07 m on (Euler), 0.33 m short of a car parked 11.4 m ahead:
    # no contact, but a constant-speed projection hits it within 0.9 s
    parked = np.tile([50 + 4.7 + 11.4, 1.75, 0.0, 0.0], (t, 1))
    late = _brake(*start[:2], 8.0, 3.0, t)
    early = _brake(*start[:2], 8.0, 6.0, t)
    res = score_candidates(np.stack([late, early]), _scene(start), *_agents([parked]))
    assert res.terms["no_collision"].tolist() == [1.0, 1.0]
    assert res.terms["ttc"].tolist() == [0.0, 1.0]


def test_wrong_way_and_progress_normalisation():
    t = 40
    start = np.array([100.0, 1.75, 0.0, 10.0])
    scene = _scene(start)
    fast = ego_line(*start[:2], 10.0, t + 1)[1:]
    slow = ego_line(*start[:2], 5.0, t + 1)[1:]
    oncoming = fast.copy()
    oncoming[:, 1] = 8.75  # in the opposite lane (teleported: only the area flags matter here)
    res = score_candidates(np.stack([fast, slow, oncoming]), scene, np.zeros((0, t, 5)),
                           np.zeros((0, t), bool), np.zeros((0, t)), np.zeros(0))
    assert res.terms["driving_direction"].tolist() == [1.0, 1.0, 0.0]
    assert res.terms["progress"][:2] == pytest.approx([1.0, 0.5], abs=1e-3)
    assert res.total[0] == pytest.approx(1.0) and res.total[2] == 0.0


def test_pluto_variant_speed_limit_and_multipliers():
    t = 80
    start = np.array([20.0, 1.75, 0.0, LIMIT + 2.0])
    over = ego_line(*start[:2], LIMIT + 2.0, t + 1)[1:]
    legal = ego_line(*start[:2], LIMIT + 2.0, t + 1, accel=-1.0)  # eases down to 14 m/s
    legal[:, 3] = np.maximum(legal[:, 3], LIMIT - 1.0)
    legal[1:, 0] = legal[0, 0] + np.cumsum(legal[:-1, 3] * 0.1)
    legal = legal[1:]
    no_agents = (np.zeros((0, t, 5)), np.zeros((0, t), bool), np.zeros((0, t)), np.zeros(0))
    res = score_candidates(np.stack([over, legal]), _scene(start), *no_agents, variant="pluto")
    expected = [1 - np.maximum(c[:, 3] - LIMIT, 0).sum() / (2.23 * t) for c in (over, legal)]
    assert res.terms["speed_limit"] == pytest.approx(expected)
    assert res.terms["speed_limit"][0] < 0.5 < res.terms["speed_limit"][1] < 1.0
    assert res.terms["comfort"].tolist() == [1.0, 1.0]
    assert res.multiplier.tolist() == [0.5, 1.0]  # PLUTO halves a speed score below 0.5
    assert set(res.terms) == {"no_collision", "drivable_area", "driving_direction", "ttc",
                              "comfort", "speed_limit", "progress"}
    assert sum(VARIANTS["pluto"].weights.values()) == 14 and sum(VARIANTS["pdm"].weights.values()) == 12


def test_batch_matches_one_by_one():
    """Candidates are scored independently (except the progress normaliser)."""
    rng = np.random.default_rng(0)
    t = 40
    start = np.array([20.0, 1.75, 0.0, 10.0])
    scene = _scene(start)
    cands = np.stack([_brake(*start[:2], 10.0, d, t) for d in rng.uniform(0, 3, 6)])
    cands[2, :, 1] += np.linspace(0, 2.5, t)  # one drifts into lane 2
    parked = np.tile([55.0, 1.75, 0.0, 0.0], (t, 1))
    side = ego_line(15, 5.25, 11.0, t + 1)[1:]
    agents = _agents([parked, side])
    batch = score_candidates(cands, scene, *agents)
    for k in range(len(cands)):
        one = score_candidates(cands[k:k + 1], scene, *agents)
        for name in ("no_collision", "drivable_area", "driving_direction", "ttc", "comfort"):
            assert one.terms[name][0] == batch.terms[name][k], (k, name)
        assert one.progress_m[0] == pytest.approx(batch.progress_m[k])


def test_bad_input_errors():
    start = np.array([20.0, 1.75, 0.0, 10.0])
    with pytest.raises(ValueError, match="variant"):
        score_candidates(np.zeros((1, 10, 4)), _scene(start), np.zeros((0, 10, 5)),
                         np.zeros((0, 10), bool), np.zeros((0, 10)), np.zeros(0), variant="x")
    with pytest.raises(ValueError, match="candidates"):
        score_candidates(np.zeros((10, 4)), _scene(start), np.zeros((0, 10, 5)),
                         np.zeros((0, 10), bool), np.zeros((0, 10)), np.zeros(0))
