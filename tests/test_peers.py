"""Referee (commonroad-drivability-checker) and the reactive-planner peer on hand-built roads."""

import numpy as np
import pytest
from worlds import straight_road, tracks

from diffusearch.geometry import fcl_first_collision
from diffusearch.types import Rollout, Scene, Tracks, VehicleParams

pytest.importorskip("commonroad_dc", reason="peers need commonroad-drivability-checker")

T = 100
TT = np.arange(T) * 0.1


def _road():
    return straight_road(x0=-50.0, x1=400.0, speed_limit_mps=20.0)  # lanes 1 (y = 0), 2 (y = 3.5)


def _line(ids, x, y, v, length=4.5):
    """Tracks (1.9 m wide) at heading 0 with ``x, y, v`` broadcast to [N, T]."""
    st = np.stack([np.broadcast_to(np.asarray(a, float), (len(ids), T)) for a in (x, y, 0.0, v)], -1)
    return tracks(st, ids=ids, length=length, width=1.9)


def _rollout(ego: Tracks, agents: Tracks) -> Rollout:
    s = ego.states()[0]
    return Rollout("hand", "synthetic", _road(), VehicleParams(), s, np.zeros(T), np.zeros(T),
                   agents, s, np.ones(T, bool))


def test_referee_finds_rear_end_at_the_analytic_step_and_agrees_with_fcl():
    from diffusearch.peers.referee import referee_rollout

    ego = _line([0], 10 * TT, 0.0, 10.0, length=4.7)
    lead = _line([5], 40 + 5 * TT, 0.0, 5.0)
    res = referee_rollout(_rollout(ego, lead))
    # bumper gap 40 - (4.7 + 4.5)/2 closes at 5 m/s: 35.4 / 5 = 7.08 s -> first step 71
    assert res.first_collision_step == 71
    boxes = np.c_[ego.states()[0, :, :3], np.full(T, 4.7), np.full(T, 1.9)]
    assert fcl_first_collision(boxes, lead.boxes()) == res.first_collision_step
    assert res.first_offroad_step == -1


def test_referee_enclosure_catches_leaving_the_road():
    from diffusearch.peers.referee import referee_rollout

    ego = _line([0], 10 * TT, np.linspace(0, 12, T)[None], 10.0)
    res = referee_rollout(_rollout(ego, ego.select([])))
    # road top edge at y = 5.25; ego half width 0.95 -> leaves when y > 4.30, i.e. step 36
    assert res.first_offroad_step == 36
    assert not res.collided


def test_kinematic_feasibility_accepts_smooth_and_rejects_teleport():
    from diffusearch.peers.referee import kinematic_feasibility

    s = _line([0], 10 * TT, 0.0, 10.0).states()[0]
    ok, _ = kinematic_feasibility(s[1:21], s[0], VehicleParams())
    assert ok
    bad = s[1:21].copy()
    bad[10:, 1] += 3.0  # a 3 m sideways jump
    ok, n = kinematic_feasibility(bad, s[0], VehicleParams())
    assert not ok and n < 20


def test_reactive_planner_avoids_a_stopped_vehicle_in_closed_loop():
    pytest.importorskip("commonroad_rp", reason="install the peers extra")
    from diffusearch.peers.reactive import ReactivePlannerPeer

    road = _road()
    stopped = _line([7], 60.0, 0.0, 0.0)
    state = np.array([0.0, 0.0, 0.0, 10.0])
    hist = [state.copy()] * 21
    peer = ReactivePlannerPeer()
    executed = []
    for _ in range(40):  # 4 s of closed loop, executing the first step of each plan
        ego = tracks(np.array(hist[-21:])[None], ids=[0])
        scene = Scene(road, stopped.window(0, 21), ego, current=20, route=(1,), name="stop")
        plan = peer.plan(scene)
        assert plan.trajectory.shape == (80, 4) and np.isfinite(plan.trajectory).all()
        state = plan.trajectory[0]
        hist.append(state)
        executed.append(state)
    ex = np.array(executed)
    boxes = np.c_[ex[:, :3], np.full(len(ex), 4.7), np.full(len(ex), 1.9)]
    agent = np.broadcast_to(np.array([60.0, 0, 0, 4.5, 1.9]), (1, len(ex), 5))
    assert fcl_first_collision(boxes, agent) == -1
