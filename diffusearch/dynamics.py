"""Kinematic bicycle model: identical equations for numpy, torch and CasADi.

The model integrates the **rear axle** (explicit Euler, as nuPlan's KinematicBicycleModel):
    x' = x + v cos(psi) dt,  y' = y + v sin(psi) dt,  psi' = psi + v tan(delta) / L dt,
    v' = max(v + a dt, 0)
Public functions take and return **box-centre** states ``(x, y, heading, speed)``
(:class:`~diffusearch.types.StateIdx`); the constant offset ``rear_axle_to_center_m``
along the heading converts between the two.

Actions are ``[..., 2]``: (acceleration [m/s^2], steering angle [rad]).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
import torch

from diffusearch.types import DT_S, VehicleParams


def _lib(x):
    """Math namespace (cos, sin, tan, clip, relu-like max) for numpy, torch or CasADi values."""
    mod = type(x).__module__
    if mod.startswith("torch"):
        return torch.cos, torch.sin, torch.tan, lambda v: torch.clamp(v, min=0.0)
    if mod.startswith("casadi"):
        return ca.cos, ca.sin, ca.tan, lambda v: ca.fmax(v, 0.0)
    return np.cos, np.sin, np.tan, lambda v: np.maximum(v, 0.0)


def bicycle_step(x, y, psi, v, accel, steer, wheelbase_m: float, dt_s: float = DT_S,
                 clamp_speed: bool = True):
    """One Euler step of the rear-axle kinematic bicycle (numpy, torch or CasADi operands)."""
    cos, sin, tan, relu = _lib(x)
    x1 = x + v * cos(psi) * dt_s
    y1 = y + v * sin(psi) * dt_s
    psi1 = psi + v * tan(steer) / wheelbase_m * dt_s
    v1 = v + accel * dt_s
    return x1, y1, psi1, (relu(v1) if clamp_speed else v1)


def center_to_rear(state, offset_m: float):
    """Box-centre state ``[..., 4]`` -> rear-axle state (numpy or torch)."""
    cos, sin, _, _ = _lib(state)
    out = state.clone() if hasattr(state, "clone") else state.copy()
    out[..., 0] = state[..., 0] - offset_m * cos(state[..., 2])
    out[..., 1] = state[..., 1] - offset_m * sin(state[..., 2])
    return out


def rear_to_center(state, offset_m: float):
    """Rear-axle state ``[..., 4]`` -> box-centre state (numpy or torch)."""
    return center_to_rear(state, -offset_m)


def rollout(state0, actions, vehicle: VehicleParams = VehicleParams(), dt_s: float = DT_S):
    """Roll the bicycle model out from centre states ``[B, 4]`` with actions ``[B, T, 2]``.

    Works for numpy arrays and torch tensors (differentiable). Actions are clipped to the
    vehicle's physical limits. Returns ``[B, T, 4]`` centre states at steps 1..T.
    """
    is_torch = hasattr(actions, "clone")
    if is_torch:
        a = torch.clamp(actions[..., 0], -vehicle.max_decel_mps2, vehicle.max_accel_mps2)
        d = torch.clamp(actions[..., 1], -vehicle.max_steer_rad, vehicle.max_steer_rad)
    else:
        a = np.clip(actions[..., 0], -vehicle.max_decel_mps2, vehicle.max_accel_mps2)
        d = np.clip(actions[..., 1], -vehicle.max_steer_rad, vehicle.max_steer_rad)
    r = center_to_rear(state0, vehicle.rear_axle_to_center_m)
    x, y, psi, v = r[..., 0], r[..., 1], r[..., 2], r[..., 3]
    out = []
    for k in range(a.shape[-1]):  # sequential axis: the dynamics horizon
        x, y, psi, v = bicycle_step(x, y, psi, v, a[..., k], d[..., k], vehicle.wheelbase_m, dt_s)
        out.append((x, y, psi, v))
    traj: Any  # a torch tensor or a numpy array, as the actions
    if is_torch:
        traj = torch.stack([torch.stack(s, -1) for s in out], -2)
    else:
        traj = np.stack([np.stack(s, -1) for s in out], -2)
    return rear_to_center(traj, vehicle.rear_axle_to_center_m)


def actions_from_trajectory(state0: np.ndarray, traj: np.ndarray,
                            vehicle: VehicleParams = VehicleParams(),
                            dt_s: float = DT_S) -> np.ndarray:
    """Recover (acceleration, steering) that make the bicycle model follow a pose sequence.

    A dead-beat inversion run along the simulated state (so that errors do not accumulate):
    at step k the action is chosen so that the rear axle at step k+2 lands on the target's.
    Batched over B, sequential over time.

    Args:
        state0: [B, 4] current centre state.
        traj: [B, T, 4] target centre states at steps 1..T (speed column is used for the
            last step only).
    Returns:
        [B, T, 2] actions (clipped to the vehicle's limits).
    """
    state0 = np.asarray(state0, np.float64)
    traj = np.asarray(traj, np.float64)
    off, wb = vehicle.rear_axle_to_center_m, vehicle.wheelbase_m
    tgt = center_to_rear(traj, off)  # [B, T, 4]
    s = center_to_rear(state0, off)
    x, y, psi, v = s[..., 0], s[..., 1], s[..., 2], s[..., 3]
    n_steps = traj.shape[-2]
    acts = np.zeros(traj.shape[:-1] + (2,))
    for k in range(n_steps):
        # state at k+1 is fixed by (x, y, psi, v); choose v_{k+1}, psi_{k+1} to reach target k+2
        x1, y1 = x + v * np.cos(psi) * dt_s, y + v * np.sin(psi) * dt_s
        if k + 1 < n_steps:
            dx, dy = tgt[..., k + 1, 0] - x1, tgt[..., k + 1, 1] - y1
            dist = np.hypot(dx, dy)
            moving = dist > 1e-3
            psi_des = np.where(moving, np.arctan2(dy, dx), tgt[..., k + 1, 2])
            back = np.cos(psi_des - psi) < 0  # target behind: stop rather than turn around
            v_des = np.where(back, 0.0, dist / dt_s)
            psi_des = np.where(back | ~moving, psi + _wrap(tgt[..., k + 1, 2] - psi), psi_des)
        else:
            v_des, psi_des = tgt[..., k, 3], tgt[..., k, 2]
        dpsi = _wrap(psi_des - psi)
        steer = np.where(np.abs(v) > 0.05, np.arctan(wb * dpsi / np.maximum(np.abs(v), 0.05) / dt_s), 0.0)
        steer = np.clip(steer, -vehicle.max_steer_rad, vehicle.max_steer_rad)
        acc = np.clip((v_des - v) / dt_s, -vehicle.max_decel_mps2, vehicle.max_accel_mps2)
        acts[..., k, 0], acts[..., k, 1] = acc, steer
        x, y, psi, v = bicycle_step(x, y, psi, v, acc, steer, wb, dt_s)
    return acts


def _wrap(a):
    """Wrap angles to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


wrap_angle = _wrap
