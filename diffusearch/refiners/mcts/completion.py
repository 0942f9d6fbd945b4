"""Completion of tree prefixes: closed-form re-convergence to the proposal ("track").

A tree node fixes the actions of the first ``k0`` steps; the completion supplies steps
``k0..T-1``. "replay" reuses the proposal's own actions (drifts when the prefix left the ego
at another state). "track" adds to the proposal's actions a correction that brings the ego
back onto the proposal's executed trajectory (its path and its speed profile, time-indexed)
within ``n = min(horizon_steps, T - k0)`` steps, in closed form for a whole batch:

At the branching step ``k0`` the ego's error w.r.t. the reference ``r_k0`` (the proposal as
the bicycle model executes it) is taken in the reference's frame: along-track ``e_s``, speed
``e_v``, rear-axle lateral offset ``e_y`` and heading ``e_psi``. Both error pairs follow a
discrete double integrator of the Euler bicycle linearised about the reference
(``e_v' = e_v + dt du_a``, ``e_s' = e_s + dt e_v``; ``e_psi' = e_psi + g du_t``,
``e_y' = e_y + v dt e_psi`` with ``g = v dt / L`` and ``du_t`` the change of tan(steering);
the heading also receives ``dt / L e_v(k) tan_ref(k)`` from the speed error on a curved
reference, which is known once the acceleration ramp is fixed and is compensated).
The correction ``du_j = c0 + c1 j`` (j = 0..n-1, zero after) is the linear ramp that zeroes
both errors of its pair exactly at step ``k0 + n`` of that linear model; ``(c0, c1)`` come
from a precomputed 2x2 inverse per ``n``. Accelerations and steering are then clipped to the
vehicle's limits (the only place where the re-convergence can be incomplete).
"""

from __future__ import annotations

import numpy as np

from diffusearch.types import VehicleParams

_MIN_SPEED_MPS = 1.0  # speed used for the lateral gain below this (avoids huge steering)


def ramp_inverses(max_steps: int) -> np.ndarray:
    """[max_steps + 1, 2, 2] matrices mapping (sum u, sum (n-1-j) u) targets to (c0, c1).

    For ``u_j = c0 + c1 j`` over ``j < n``: ``[sum u, sum (n-1-j) u] = S_n [c0, c1]``; entry
    ``n`` is ``pinv(S_n)`` (n = 1 can only meet the first target; n = 0 is all zero).
    """
    out = np.zeros((max_steps + 1, 2, 2))
    for n in range(1, max_steps + 1):  # precomputation, once per search
        j = np.arange(n, dtype=np.float64)
        w = n - 1 - j
        s = np.array([[n, j.sum()], [w.sum(), (w * j).sum()]])
        out[n] = np.linalg.pinv(s)
    return out


def track_completion(traj: np.ndarray, k0: np.ndarray, accel: np.ndarray, tan_steer: np.ndarray,
                     reference: np.ndarray, inverses: np.ndarray, horizon_steps: int,
                     vehicle: VehicleParams, dt_s: float,
                     longitudinal: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Corrected completion actions that re-converge to ``reference``.

    Args:
        traj: [B, T, 4] rollout with the prefix (any completion); only step ``k0`` is read.
        k0: [B] first completion step, 1 <= k0 < T (the prefix covers steps 0..k0-1).
        accel, tan_steer: [B, T] actions of that rollout; steps >= k0 hold the proposal's.
        reference: [T + 1, 4] the proposal as executed by the bicycle model, steps 0..T.
        inverses: :func:`ramp_inverses` of at least ``horizon_steps``.
        horizon_steps: re-convergence window [steps].
        longitudinal: also correct speed and along-track lag (False: the proposal's
            accelerations are replayed, only the path is tracked).
    Returns:
        ([B, T] accel, [B, T] tan(steering)) with the corrected completion.
    """
    b, t = accel.shape
    rows = np.arange(b)
    s = traj[rows, k0 - 1]  # [B, 4] centre state at step k0
    r = reference[k0]  # [B, 4]
    c, sn = np.cos(r[:, 2]), np.sin(r[:, 2])
    dx, dy = s[:, 0] - r[:, 0], s[:, 1] - r[:, 1]
    e_s, e_y = dx * c + dy * sn, -dx * sn + dy * c
    e_psi = (s[:, 2] - r[:, 2] + np.pi) % (2 * np.pi) - np.pi
    e_y = e_y - vehicle.rear_axle_to_center_m * np.sin(e_psi)  # rear axle
    e_v = s[:, 3] - r[:, 3]
    n = np.minimum(horizon_steps, t - k0)  # [B]
    nd = n * dt_s
    v = np.maximum(0.5 * (s[:, 3] + r[:, 3]), _MIN_SPEED_MPS)
    g = v * dt_s / vehicle.wheelbase_m
    inv = inverses[n]  # [B, 2, 2]
    j = np.arange(t)[None] - k0[:, None]  # [B, T] step within the completion
    win = (j >= 0) & (j < n[:, None])
    if longitudinal:
        tgt_a = np.stack([-e_v / dt_s, -(e_s + nd * e_v) / dt_s**2], -1)  # [B, 2]
        ca = np.einsum("bij,bj->bi", inv, tgt_a)
        du_a = np.where(win, ca[:, :1] + ca[:, 1:] * j, 0.0)
    else:
        du_a = np.zeros_like(accel, dtype=np.float64)
    # heading disturbance of the speed error on a curved reference: dt / L * e_v(k) tan_ref(k)
    ev = e_v[:, None] + dt_s * (np.cumsum(du_a, 1) - du_a)
    dist = np.where(win, dt_s / vehicle.wheelbase_m * ev * tan_steer, 0.0)
    w = np.where(win, n[:, None] - 1 - j, 0)
    tgt_t = np.stack([-(e_psi + dist.sum(1)) / g,
                      -(e_y + nd * v * e_psi + v * dt_s * (w * dist).sum(1)) / (v * dt_s * g)], -1)
    ct = np.einsum("bij,bj->bi", inv, tgt_t)
    acc = accel + du_a
    tan = tan_steer + np.where(win, ct[:, :1] + ct[:, 1:] * j, 0.0)
    tmax = np.tan(vehicle.max_steer_rad)
    acc = np.clip(acc, -vehicle.max_decel_mps2, vehicle.max_accel_mps2)
    return acc.astype(np.float32), np.clip(tan, -tmax, tmax).astype(np.float32)
