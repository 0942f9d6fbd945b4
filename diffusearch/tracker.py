"""nuPlan's two-stage ego controller, batched: LQR tracker + kinematic bicycle with actuator lag.

Spec: ``NUPLAN_METRICS.md`` section 3 (nuPlan ``SIM/controller/tracker/lqr.py``,
``tracker_utils.py``, ``motion_model/kinematic_bicycle.py``, ``two_stage_controller.yaml``).
nuPlan works on rear-axle poses; our plans are box-centre states, so the plan and the state are
converted with :func:`diffusearch.dynamics.center_to_rear` and back. Everything is vectorised
over the batch B; the loops run over simulated steps and the 10-step LQR horizon only.

Per simulated step i (time t_i = i dt on the plan's clock, the plan's point 0 being ``state0``):
  1. (once) least-squares fits of the plan's rear-axle poses: v_0 and a_k with jerk penalty
     1e-4, then kappa_0 and kappa_dot_k with penalty 1e-2 (1e-10 on kappa_0).
  2. v_ref = v_profile(t_i + 10 dt); kappa_ref,k = kappa_profile(t_i + k dt), k = 0..9.
  3. near stop (v_ref <= 0.2 and v <= 0.2): a = -0.5 (v - v_ref), steering rate 0; else
     a = (10/11)(v_ref - v) (one-step LQR, Q = 10, R = 1, B = 10 dt) and the lateral LQR on
     [e_lat, e_psi, delta] over the LTV model gives the steering rate u.
  4. bicycle: a' = a + dt/(dt+0.2)(a_cmd - a); delta' = delta + dt/(dt+0.05)(dt u);
     x += v cos psi dt, y += v sin psi dt, psi += v tan(delta)/L dt (old v, delta); v += a' dt;
     delta = clip(delta', +-pi/3).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from diffusearch.dynamics import center_to_rear, rear_to_center, wrap_angle
from diffusearch.types import DT_S, VehicleParams


@dataclass(frozen=True, slots=True)
class LQRConfig:
    """nuPlan's ``lqr_tracker.yaml`` and ``KinematicBicycleModel`` defaults."""

    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)
    r_lateral: float = 1.0
    tracking_horizon: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10
    stopping_proportional_gain: float = 0.5
    stopping_velocity_mps: float = 0.2
    accel_time_constant_s: float = 0.2
    steering_time_constant_s: float = 0.05
    max_steering_angle_rad: float = np.pi / 3


@dataclass(frozen=True)
class TrackResult:
    """Executed motion, steps 1..``steps`` after ``state0``.

    Attributes:
        states: [B, steps, 4] box-centre states (x, y, heading, speed).
        accel: [B, steps] executed (lagged) longitudinal acceleration a' [m/s^2].
        steer: [B, steps] tire steering angle after each step [rad].
        steer_rate: [B, steps] executed steering rate [rad/s].
    """

    states: np.ndarray
    accel: np.ndarray
    steer: np.ndarray
    steer_rate: np.ndarray


def fit_profiles(poses: np.ndarray, dt_s: float, cfg: LQRConfig = LQRConfig()):
    """nuPlan's velocity/curvature least-squares fits of rear-axle poses, batched.

    Args:
        poses: [B, M + 1, 3] rear-axle (x, y, heading) sampled every ``dt_s``.
    Returns:
        (velocity [B, M], acceleration [B, M - 1], curvature [B, M], curvature rate [B, M - 1]).
    """
    b, m = poses.shape[0], poses.shape[1] - 1
    disp = np.diff(poses[..., :2], axis=1)  # [B, M, 2]
    h = poses[:, :-1, 2]
    # Velocity: displacement_k ~ dt (cos, sin)(h_k) (v0 + dt sum_{j<k} a_j). With c_k the row
    # [dt, dt^2 1(j <= k)], A^T A = sum_k c_k c_k^T (cos^2 + sin^2 = 1) is the same for all B.
    c, solve_v = _velocity_fit_matrices(m, float(dt_s), float(cfg.jerk_penalty))
    proj = disp[..., 0] * np.cos(h) + disp[..., 1] * np.sin(h)  # [B, M]
    x = proj @ solve_v.T  # [B, M] = (A^T A + lambda R^T R)^-1 A^T y per row
    accel = x[:, 1:]
    vel = x[:, :1] + np.concatenate([np.zeros((b, 1)), np.cumsum(accel * dt_s, axis=1)], 1)
    # Curvature: heading displacement_k ~ v_k dt kappa0 + v_k dt^2 sum_{j<k} kappa_dot_j.
    # Row k of nuPlan's matrix A is v_k c_k, so A^T A = C^T diag(v^2) C and A^T y = C^T (v y).
    y = wrap_angle(np.diff(poses[..., 2], axis=1))  # [B, M]
    q = cfg.curvature_rate_penalty * np.eye(m)
    q[0, 0] = cfg.initial_curvature_penalty
    ctv = c.T[None] * (vel ** 2)[:, None, :]  # [B, M, M]
    ata = (ctv.reshape(b * m, m) @ c).reshape(b, m, m) + q
    xk = np.linalg.solve(ata, ((vel * y) @ c)[..., None])[..., 0]
    kdot = xk[:, 1:]
    kappa = xk[:, :1] + np.concatenate([np.zeros((b, 1)), np.cumsum(kdot * dt_s, axis=1)], 1)
    return vel, accel, kappa, kdot


@functools.lru_cache(maxsize=16)
def _velocity_fit_matrices(m: int, dt_s: float, jerk_penalty: float):
    """(C [M, M], (C^T C + lambda R^T R)^-1 C^T [M, M]) of nuPlan's velocity fit (cached)."""
    c = np.zeros((m, m))
    c[:, 0] = dt_s
    if m > 1:
        c[:, 1:] = dt_s ** 2 * np.tri(m, m - 1, -1)
    if m > 2:
        band = -np.eye(m - 1, m - 1)[:-1] + np.eye(m - 1, m - 1, 1)[:-1]
    else:
        band = np.zeros((0, m - 1))
    r = np.hstack([np.zeros((band.shape[0], 1)), band])
    ct = np.ascontiguousarray(c.T)
    lhs = np.einsum("ij,jk->ik", ct, c) + jerk_penalty * np.einsum("ji,jk->ik", r, r)
    solve = np.linalg.solve(lhs, ct)
    c.setflags(write=False)
    solve.setflags(write=False)
    return c, solve


def _interp_uniform(profile: np.ndarray, t_s: np.ndarray, dt_s: float) -> np.ndarray:
    """np.interp on the grid 0, dt, ..., (M-1) dt for every row of ``profile`` [B, M] -> [B, K]."""
    m = profile.shape[1]
    f = np.clip(np.asarray(t_s, np.float64) / dt_s, 0.0, m - 1)
    i0 = np.minimum(np.floor(f).astype(np.int64), max(m - 2, 0))
    w = f - i0
    i1 = np.minimum(i0 + 1, m - 1)
    return profile[:, i0] * (1 - w) + profile[:, i1] * w


def track(state0: np.ndarray, plan: np.ndarray, vehicle: VehicleParams = VehicleParams(),
          steps: int | None = None, dt_s: float = DT_S, accel0=None, steer0=None,
          config: LQRConfig = LQRConfig()) -> TrackResult:
    """Execute plans with nuPlan's LQR tracker and kinematic bicycle model.

    Args:
        state0: [B, 4] current centre states (x, y, heading, speed); [4] is treated as B = 1.
        plan: [B, T, 4] planned centre states at steps 1..T after ``state0`` (``dt_s`` apart).
        vehicle: wheelbase and the centre/rear-axle offset come from here.
        steps: number of simulated steps (default T); beyond T the plan's end is held.
        dt_s: step of the plan and of the simulation [s].
        accel0: [B] current acceleration [m/s^2] (actuator state); default 0.
        steer0: [B] current tire steering angle [rad]; default atan(L kappa_0) of the plan fit.
        config: tracker/motion-model constants (nuPlan defaults).
    Returns:
        :class:`TrackResult` with arrays [B, steps, ...] (no batch axis for 1-D ``state0``).
    """
    single = np.ndim(state0) == 1
    s0 = np.atleast_2d(np.asarray(state0, np.float64))
    plan = np.asarray(plan, np.float64)
    plan = plan[None] if plan.ndim == 2 else plan
    if plan.ndim != 3 or plan.shape[-1] != 4 or plan.shape[0] != s0.shape[0] or s0.shape[-1] != 4:
        raise ValueError(f"track: need state0 [B, 4] and plan [B, T, 4], "
                         f"got {s0.shape} and {plan.shape}")
    if not (np.isfinite(s0).all() and np.isfinite(plan).all()):
        raise ValueError("track: state0 or plan contains NaN/inf")
    bsz, t_plan = plan.shape[:2]
    steps = t_plan if steps is None else int(steps)
    off, wb, n_h = vehicle.rear_axle_to_center_m, vehicle.wheelbase_m, config.tracking_horizon
    poses = center_to_rear(np.concatenate([s0[:, None], plan], 1), off)[..., :3]  # [B, T+1, 3]
    poses[..., 2] = np.unwrap(poses[..., 2], axis=1)
    if t_plan >= 3:
        vel, _, kappa, _ = fit_profiles(poses, dt_s, config)
    else:  # too short to fit: hold the plan's speed, no curvature
        vel, kappa = np.repeat(plan[:, -1:, 3], max(t_plan, 1), 1), np.zeros((bsz, max(t_plan, 1)))
    rear = center_to_rear(s0, off)
    x, y, psi, v = (rear[:, k].copy() for k in range(4))
    acc = (np.zeros(bsz) if accel0 is None
           else np.broadcast_to(np.asarray(accel0, np.float64), (bsz,)).copy())
    delta = (np.arctan(wb * kappa[:, 0]) if steer0 is None
             else np.broadcast_to(np.asarray(steer0, np.float64), (bsz,)).copy())
    q_lat = np.asarray(config.q_lateral, np.float64)
    b_lon = n_h * dt_s
    out = np.zeros((bsz, steps, 4))
    out_a, out_d, out_r = (np.zeros((bsz, steps)) for _ in range(3))
    # the references of every step at once: v_ref(t_i + N dt), kappa_ref(t_i + k dt), pose(t_i)
    t_steps = np.arange(steps) * dt_s  # [S] t_i
    v_refs = _interp_uniform(vel, t_steps + n_h * dt_s, dt_s)  # [B, S]
    k_refs = _interp_uniform(kappa, (t_steps[:, None] + dt_s * np.arange(n_h)).ravel(),
                             dt_s).reshape(bsz, steps, n_h)  # [B, S, N]
    refs = poses[:, np.minimum(np.arange(steps), t_plan)]  # [B, S, 3]
    ref_sin, ref_cos = np.sin(refs[..., 2]), np.cos(refs[..., 2])
    for i in range(steps):  # sequential axis: simulated time
        ref = refs[:, i]  # [B, 3] the plan's pose at t_i
        ex, ey = x - ref[:, 0], y - ref[:, 1]
        # heading error wrapped: nuPlan subtracts raw headings, which only differ from this
        # when the two straddle +-pi (our plan headings are unwrapped, so it matters here)
        e_psi = wrap_angle(psi - ref[:, 2])
        lat = np.stack([-ex * ref_sin[:, i] + ey * ref_cos[:, i], e_psi, delta], -1)
        v_ref, k_ref = v_refs[:, i], k_refs[:, i]
        stop = (v_ref <= config.stopping_velocity_mps) & (v <= config.stopping_velocity_mps)
        a_lqr = (b_lon * config.q_longitudinal * (v_ref - v)
                 / (b_lon * config.q_longitudinal * b_lon + config.r_longitudinal))
        a_cmd = np.where(stop, -config.stopping_proportional_gain * (v - v_ref), a_lqr)
        u_lqr = _lateral_lqr(lat, v, a_cmd, k_ref, wb, dt_s, q_lat, config.r_lateral)
        u = np.where(stop, 0.0, u_lqr)
        # motion model: actuator lag, then Euler step with the old v and delta
        acc = acc + dt_s / (dt_s + config.accel_time_constant_s) * (a_cmd - acc)
        d_new = delta + dt_s / (dt_s + config.steering_time_constant_s) * (dt_s * u)
        rate = (d_new - delta) / dt_s
        x, y = x + v * np.cos(psi) * dt_s, y + v * np.sin(psi) * dt_s
        psi = wrap_angle(psi + v * np.tan(delta) / wb * dt_s)
        v = v + acc * dt_s
        lim = config.max_steering_angle_rad
        delta = np.clip(delta + rate * dt_s, -lim, lim)
        out[:, i] = np.stack([x, y, psi, v], -1)
        out_a[:, i], out_d[:, i], out_r[:, i] = acc, delta, rate
    out = rear_to_center(out, off)
    res = TrackResult(states=out, accel=out_a, steer=out_d, steer_rate=out_r)
    if single:
        return TrackResult(*(a[0] for a in (res.states, res.accel, res.steer, res.steer_rate)))
    return res


def _running(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[B, N] -> (sum over N, the running sum BEFORE each entry [B, N]), summed in order."""
    c = np.cumsum(a, 1)
    return c[:, -1], np.concatenate([np.zeros_like(c[:, :1]), c[:, :-1]], 1)


def _lateral_lqr(x0, v0, a_cmd, kappa, wb, dt_s, q, r) -> np.ndarray:
    """One-step LQR over the LTV lateral model; x0 [B, 3] = (e_lat, e_psi, delta) -> u [B].

    Each step matrix is [[1, v dt, 0], [0, 1, v dt / L], [0, 0, 1]], so the rolled-out A keeps
    that unit upper-triangular form: A = [[1, p, pq], [0, 1, rr], [0, 0, 1]] is tracked entrywise.
    Every entry is a running sum over the horizon (step k adds al_k, be_k or al_k times another
    entry before step k), so the horizon is cumulative sums, in the order of a step loop.
    """
    n_h = kappa.shape[1]
    vk = v0[:, None] + a_cmd[:, None] * np.arange(n_h) * dt_s  # [B, N] speed at horizon step k
    al, be = vk * dt_s, vk * dt_s / wb
    b2, b2_before = _running(np.full((1, n_h), dt_s))  # B entry 2 (steering), the same for all
    p, _ = _running(al)
    rr, rr_before = _running(be)
    b1, b1_before = _running(be * b2_before)
    g1, g1_before = _running(-vk * kappa * dt_s)
    pq, _ = _running(al * rr_before)
    b0, _ = _running(al * b1_before)
    g0, _ = _running(al * g1_before)
    e0 = x0[:, 0] + p * x0[:, 1] + pq * x0[:, 2] + g0
    e1 = wrap_angle(x0[:, 1] + rr * x0[:, 2] + g1)  # heading error and steering are angles
    e2 = wrap_angle(x0[:, 2])
    num = b0 * q[0] * e0 + b1 * q[1] * e1 + b2 * q[2] * e2
    return -num / (b0 * q[0] * b0 + b1 * q[1] * b1 + b2 * q[2] * b2 + r)
