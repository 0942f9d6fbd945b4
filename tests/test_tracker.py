"""nuPlan two-stage controller: batched port vs a literal per-item port, tracking behaviour."""

import numpy as np
import pytest

from diffusearch.dynamics import center_to_rear, rear_to_center
from diffusearch.synthetic import make_scenario
from diffusearch.tracker import LQRConfig, track
from diffusearch.types import VehicleParams

DT = 0.1
VEH = VehicleParams()


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _reference_track(state0, plan, veh, steps, accel0, steer0):
    """Literal, unbatched transcription of NUPLAN_METRICS.md section 3 (pinv, 3x3 matrices)."""
    cfg = LQRConfig()
    poses = center_to_rear(np.vstack([state0, plan]), veh.rear_axle_to_center_m)[:, :3]
    poses[:, 2] = np.unwrap(poses[:, 2])
    disp, dh = np.diff(poses[:, :2], axis=0), _wrap(np.diff(poses[:, 2]))
    m = len(disp)
    a_mat = np.zeros((2 * m, m))
    for k, h in enumerate(poses[:-1, 2]):
        a_mat[2 * k:2 * k + 2, 0] = [np.cos(h) * DT, np.sin(h) * DT]
        if k > 0:
            a_mat[2 * k:2 * k + 2, 1:1 + k] = np.array([[np.cos(h) * DT ** 2], [np.sin(h) * DT ** 2]])
    band = -np.eye(m - 1)[:-1]
    for i in range(len(band)):
        band[i, i + 1] = 1.0
    r_mat = np.block([np.zeros((len(band), 1)), band])
    x = np.linalg.pinv(a_mat.T @ a_mat + cfg.jerk_penalty * r_mat.T @ r_mat) @ a_mat.T @ disp.ravel()
    vel = x[0] + np.insert(np.cumsum(x[1:] * DT), 0, 0.0)
    a2 = np.tri(m)
    a2[:, 0] = vel * DT
    for i, v in enumerate(vel):
        if i:
            a2[i, 1:] *= v * DT ** 2
    q2 = cfg.curvature_rate_penalty * np.eye(m)
    q2[0, 0] = cfg.initial_curvature_penalty
    xk = np.linalg.pinv(a2.T @ a2 + q2) @ a2.T @ dh
    kappa = xk[0] + np.insert(np.cumsum(xk[1:] * DT), 0, 0.0)
    times = DT * np.arange(m + 1)
    x_, y_, psi, v = center_to_rear(state0, veh.rear_axle_to_center_m)
    acc, delta, out = accel0, steer0, []
    for i in range(steps):
        t_i = i * DT
        ref = poses[min(i, m)]
        lat = np.array([-(x_ - ref[0]) * np.sin(ref[2]) + (y_ - ref[1]) * np.cos(ref[2]), _wrap(psi - ref[2]), delta])
        v_ref = np.interp(t_i + 10 * DT, times[:-1], vel)
        k_ref = np.interp([t_i + k * DT for k in range(10)], times[:-1], kappa)
        if v_ref <= 0.2 and v <= 0.2:
            a_cmd, u = -0.5 * (v - v_ref), 0.0
        else:
            a_cmd = (-np.linalg.inv(np.array([[1.0 * 10 * 1.0 + 1]])) @ np.array([[1.0 * 10]]) @ np.array([v - v_ref]))[0]
            A, B, g = np.eye(3), np.zeros((3, 1)), np.zeros(3)
            for k in range(10):
                vk = v + a_cmd * k * DT
                S = np.eye(3)
                S[0, 1], S[1, 2] = vk * DT, vk * DT / veh.wheelbase_m
                A, B = S @ A, S @ B + np.array([[0], [0], [DT]])
                g = S @ g + np.array([0, -vk * k_ref[k] * DT, 0])
            err = A @ lat + g
            err[1:] = _wrap(err[1:])
            Q = np.diag([1.0, 10.0, 0.0])
            u = (-np.linalg.inv(B.T @ Q @ B + 1.0) @ B.T @ Q @ err)[0]
        acc = acc + DT / (DT + 0.2) * (a_cmd - acc)
        ideal = DT * u + delta
        d1 = DT / (DT + 0.05) * (ideal - delta) + delta
        rate = (d1 - delta) / DT
        x_, y_, psi = x_ + v * np.cos(psi) * DT, y_ + v * np.sin(psi) * DT, _wrap(psi + v * np.tan(delta) / veh.wheelbase_m * DT)
        v = v + acc * DT
        delta = np.clip(delta + rate * DT, -np.pi / 3, np.pi / 3)
        out.append([x_, y_, psi, v, acc, delta])
    out = np.array(out)
    return rear_to_center(out[:, :4], veh.rear_axle_to_center_m), out[:, 4], out[:, 5]


def _circle(radius, v, t_steps=80, x0=0.0):
    t = DT * np.arange(1, t_steps + 1)
    th = v / radius * t
    return np.stack([x0 + radius * np.sin(th), radius * (1 - np.cos(th)), th, np.full_like(t, v)], -1)


def _random_plans(rng, b):
    plans, starts = [], []
    for _ in range(b):
        v0, a = rng.uniform(0, 15), rng.uniform(-2, 1.5)
        kap = rng.uniform(-0.05, 0.05)
        t = DT * np.arange(0, 81)
        v = np.maximum(v0 + a * t, 0)
        s = np.concatenate([[0], np.cumsum(v[:-1] * DT)])
        h = kap * s + rng.uniform(-np.pi, np.pi)
        x, y = np.cumsum(np.r_[0, v[:-1] * np.cos(h[:-1]) * DT]), np.cumsum(np.r_[0, v[:-1] * np.sin(h[:-1]) * DT])
        st = np.stack([x, y, h, v], -1)
        start = st[0] + np.r_[rng.normal(0, 0.3, 2), rng.normal(0, 0.03), rng.normal(0, 0.3)]
        plans.append(st[1:])
        starts.append(start)
    return np.array(starts), np.array(plans)


def test_batched_tracker_matches_literal_nuplan_port(rng):
    starts, plans = _random_plans(rng, 6)
    accel0, steer0 = rng.uniform(-1, 1, 6), rng.uniform(-0.05, 0.05, 6)
    res = track(starts, plans, VEH, steps=100, accel0=accel0, steer0=steer0)
    assert res.states.shape == (6, 100, 4) and res.accel.shape == res.steer.shape == (6, 100)
    for b in range(6):
        st, acc, dl = _reference_track(starts[b], plans[b], VEH, 100, accel0[b], steer0[b])
        np.testing.assert_allclose(res.states[b], st, atol=1e-6)
        np.testing.assert_allclose(res.accel[b], acc, atol=1e-7)
        np.testing.assert_allclose(res.steer[b], dl, atol=1e-8)


def test_follows_straight_plan_exactly():
    t = DT * np.arange(1, 81)
    plan = np.stack([12 * t, np.zeros_like(t), np.zeros_like(t), np.full_like(t, 12.0)], -1)
    res = track(np.array([0.0, 0.0, 0.0, 12.0]), plan, VEH)
    assert np.abs(res.states - plan).max() < 1e-9


def test_follows_curved_plan_with_small_error():
    plan = _circle(40.0, 10.0)
    res = track(np.array([0.0, 0.0, 0.0, 10.0]), plan, VEH)
    pos_err = np.hypot(*(res.states[:, :2] - plan[:, :2]).T)
    assert pos_err.max() < 0.5
    assert np.abs(_wrap(res.states[:, 2] - plan[:, 2])).max() < np.radians(3)
    assert abs(np.tan(res.steer[-1]) / VEH.wheelbase_m - 1 / 40.0) < 0.003  # settles on the curvature


def test_brakes_for_a_stopping_plan():
    t = DT * np.arange(1, 81)
    v = np.maximum(12.0 - 2.5 * t, 0.0)
    x = np.cumsum(v * DT)
    plan = np.stack([x, np.zeros_like(t), np.zeros_like(t), v], -1)
    res = track(np.array([0.0, 0.0, 0.0, 12.0]), plan, VEH, steps=150)
    assert res.states[-1, 3] < 0.2 and res.states[:, 3].min() > -0.05
    assert abs(res.states[-1, 0] - x[-1]) < 3.0
    assert res.accel.min() < -2.0  # it really brakes


def test_stepwise_use_with_carried_actuators_tracks_a_curve():
    """The simulator's use: steps=1 per cycle with the actuator state carried over. As in
    nuPlan, the plan's point 0 is the ego state, so a planner corrects drift by re-planning:
    here each plan starts at the ego and converges back onto the circle within ~1 s.
    (Measured: a steady ~0.5 m outward offset on R = 30 m at 8 m/s.)"""
    radius, v = 30.0, 8.0
    state, acc, steer = np.array([0.0, 0.0, 0.0, v]), 0.0, np.arctan(VEH.wheelbase_m / radius)
    radial = []
    k = np.arange(1, 81)
    for _ in range(150):
        phi = np.arctan2(state[0], radius - state[1])  # ego's angle on the circle around (0, R)
        th = phi + v / radius * DT * k
        on = np.stack([radius * np.sin(th), radius * (1 - np.cos(th))], -1)
        offset = state[:2] - np.array([radius * np.sin(phi), radius * (1 - np.cos(phi))])
        xy = on + offset * np.exp(-k / 10.0)[:, None]
        d = np.gradient(xy, axis=0)
        plan = np.c_[xy, np.arctan2(d[:, 1], d[:, 0]), np.full(80, v)]
        r = track(state[None], plan[None], VEH, steps=1, accel0=[acc], steer0=[steer])
        state, acc, steer = r.states[0, 0], r.accel[0, 0], r.steer[0, 0]
        radial.append(abs(np.hypot(state[0], state[1] - radius) - radius))
    radial = np.array(radial)
    assert radial.max() < 0.7  # nuPlan's tracker cuts/widens curves by a few decimetres
    assert np.ptp(radial[-50:]) < 0.05  # settled, not drifting
    assert abs(state[3] - v) < 0.1


def test_batch_items_are_independent(rng):
    starts, plans = _random_plans(rng, 5)
    res = track(starts, plans, VEH)
    for b in range(5):
        one = track(starts[b], plans[b], VEH)
        np.testing.assert_allclose(one.states, res.states[b], atol=1e-9)


def test_tracks_synthetic_experts():
    """Including the left turn that ends heading west (plan headings cross +-pi)."""
    for kind in ("cut_in", "stopped_vehicle", "curve", "unprotected_left"):
        s = make_scenario(kind, 0)
        st = s.ego.states()[0]
        for c in (s.current, s.current + 100):
            plan = st[c + 1:c + 81]
            res = track(st[c], plan, s.vehicle)
            assert np.hypot(*(res.states[:, :2] - plan[:, :2]).T).max() < 2.0, (kind, c)


def test_plan_heading_across_pi():
    """A gentle left arc whose heading passes through pi (west): the wrapped ego heading and the
    unwrapped plan heading must not make a 2 pi heading error."""
    k = np.arange(0, 81)
    h = np.pi - 0.01 + 0.0025 * k  # crosses pi after 4 steps; R = 400 m at 10 m/s
    x = np.r_[0, np.cumsum(10 * DT * np.cos(h[:-1]))]
    y = np.r_[0, np.cumsum(10 * DT * np.sin(h[:-1]))]
    st = np.stack([x, y, (h + np.pi) % (2 * np.pi) - np.pi, np.full_like(x, 10.0)], -1)
    c = rear_to_center(st, VEH.rear_axle_to_center_m)
    res = track(c[0], c[1:], VEH)
    assert np.hypot(*(res.states[:, :2] - c[1:, :2]).T).max() < 0.1


def test_bad_input_names_the_problem():
    with pytest.raises(ValueError, match="plan"):
        track(np.zeros((2, 4)), np.zeros((3, 80, 4)))
    with pytest.raises(ValueError, match="NaN"):
        track(np.zeros(4), np.full((80, 4), np.nan))
