"""Discrete (acceleration, steering) actions, continuity feasibility, the proposal prior and a
closed-form (cumulative-sum) kinematic bicycle rollout for batches of action sequences.

The action grid is the Cartesian product of ``accel_mps2`` and ``steer_rad`` values (clipped to
the vehicle's physical limits). From a node whose incoming action is ``a``, the feasible children
are the grid actions ``b`` with ``|b.accel - a.accel| <= max_accel_change_mps2`` and
``|b.steer - a.steer| <= max_steer_change_rad`` (continuity, per action interval), and with
lateral acceleration ``v^2 tan(steer) / wheelbase <= max_lat_accel_mps2`` at the node's speed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffusearch.types import DT_S, VehicleParams


@dataclass(frozen=True, slots=True)
class ActionGrid:
    """A discrete action set and its continuity graph.

    Attributes:
        accel_mps2: [A] acceleration of each action [m/s^2].
        steer_rad: [A] steering angle of each action [rad].
        successors: [A, K] indices of the actions allowed after each action, padded with -1.
        max_lat_accel_mps2: lateral acceleration limit used by :func:`feasible_children`.
    """

    accel_mps2: np.ndarray
    steer_rad: np.ndarray
    successors: np.ndarray
    max_lat_accel_mps2: float

    @property
    def num_actions(self) -> int:
        return int(self.accel_mps2.shape[0])

    @property
    def values(self) -> np.ndarray:
        """[A, 2] (acceleration, steering) of every action."""
        return np.stack([self.accel_mps2, self.steer_rad], axis=-1)


def make_grid(accel_mps2, steer_rad, *, max_accel_change_mps2: float, max_steer_change_rad: float,
              max_lat_accel_mps2: float, vehicle: VehicleParams = VehicleParams()) -> ActionGrid:
    """Build the grid (product of the two value lists) and its continuity successors.

    Raises:
        ValueError: a value list is empty after applying the vehicle's limits, or an action
            would have no successor.
    """
    acc = np.unique(np.asarray(accel_mps2, np.float64))
    acc = acc[(acc >= -vehicle.max_decel_mps2) & (acc <= vehicle.max_accel_mps2)]
    st = np.unique(np.asarray(steer_rad, np.float64))
    st = st[np.abs(st) <= vehicle.max_steer_rad]
    if acc.size == 0 or st.size == 0:
        raise ValueError("MCTS action grid: no acceleration or steering value within the "
                         "vehicle limits")
    a, s = (g.ravel() for g in np.meshgrid(acc, st, indexing="ij"))
    ok = ((np.abs(a[:, None] - a[None]) <= max_accel_change_mps2 + 1e-9)
          & (np.abs(s[:, None] - s[None]) <= max_steer_change_rad + 1e-9))  # [A, A]
    k = int(ok.sum(1).max())
    order = np.argsort(~ok, axis=1, kind="stable")[:, :k]  # feasible indices first
    succ = np.where(np.take_along_axis(ok, order, 1), order, -1)
    return ActionGrid(accel_mps2=a, steer_rad=s, successors=succ.astype(np.int64),
                      max_lat_accel_mps2=float(max_lat_accel_mps2))


def nearest_action(grid: ActionGrid, actions: np.ndarray, accel_scale: float = 1.0,
                   steer_scale: float = 1.0) -> np.ndarray:
    """Index of the grid action closest to each continuous action ``[..., 2]`` -> ``[...]``.

    Distances are measured in units of ``accel_scale`` [m/s^2] and ``steer_scale`` [rad].
    """
    d = (((actions[..., None, 0] - grid.accel_mps2) / accel_scale) ** 2
         + ((actions[..., None, 1] - grid.steer_rad) / steer_scale) ** 2)
    return np.argmin(d, axis=-1)


def interval_actions(actions: np.ndarray, steps_per_action: int) -> np.ndarray:
    """Mean action of each action interval: ``[T, 2]`` -> ``[ceil(T / h), 2]``."""
    t = actions.shape[0]
    d = -(-t // steps_per_action)
    pad = np.concatenate([actions, np.repeat(actions[-1:], d * steps_per_action - t, 0)], 0)
    return pad.reshape(d, steps_per_action, 2).mean(1)


def feasible_children(grid: ActionGrid, prev_action: np.ndarray, speed_mps: np.ndarray,
                      wheelbase_m: float, steer_base_rad: np.ndarray | None = None) -> np.ndarray:
    """Feasible next actions of a batch of nodes.

    Args:
        grid: the action grid.
        prev_action: [L] incoming action index of each node.
        speed_mps: [L] speed at the end of each node's interval.
        wheelbase_m: for the lateral-acceleration limit.
        steer_base_rad: [L] for a residual grid: the proposal's steering the offsets are added
            to (the lateral limit applies to base + offset); None: absolute grid.
    Returns:
        [L, K] action indices, -1 where infeasible. The successor with the smallest |steering| is
        always kept, so every node has at least one child.
    """
    cand = grid.successors[prev_action]  # [L, K]
    valid = cand >= 0
    steer = grid.steer_rad[np.maximum(cand, 0)]
    absolute = steer if steer_base_rad is None else steer + steer_base_rad[:, None]
    lat = speed_mps[:, None] ** 2 * np.abs(np.tan(absolute)) / wheelbase_m
    keep = valid & (lat <= grid.max_lat_accel_mps2)
    straightest = np.argmin(np.where(valid, np.abs(absolute), np.inf), axis=1)
    keep[np.arange(cand.shape[0]), straightest] = True
    return np.where(keep, cand, -1)


def gaussian_prior(grid: ActionGrid, children: np.ndarray, center: np.ndarray,
                   sigma_accel_mps2: float, sigma_steer_rad: float) -> np.ndarray:
    """Tight Gaussian prior over each node's children, centred on a grid action.

    Args:
        children: [L, K] child action indices (-1 = none).
        center: [L] index of the grid action closest to the proposal's action at the depth of
            the children.
    Returns:
        [L, K] probabilities, rows summing to 1 over the valid children (0 elsewhere).
    """
    c = np.maximum(children, 0)
    z = (((grid.accel_mps2[c] - grid.accel_mps2[center][:, None]) / sigma_accel_mps2) ** 2
         + ((grid.steer_rad[c] - grid.steer_rad[center][:, None]) / sigma_steer_rad) ** 2)
    logit = np.where(children >= 0, -0.5 * z, -np.inf)
    p = np.exp(logit - logit.max(1, keepdims=True))
    return p / p.sum(1, keepdims=True)


def rollout_cumsum(state0: np.ndarray, actions: np.ndarray,
                   vehicle: VehicleParams = VehicleParams(), dt_s: float = DT_S) -> np.ndarray:
    """Kinematic bicycle rollout in closed form, the same model as :func:`dynamics.rollout`.

    Euler on the rear axle with ``v' = max(v + a dt, 0)``; the clamped speed is a reflected
    random walk, ``v_k = S_k - min(0, min_{j<=k} S_j)`` with ``S_k = v_0 + dt * sum a``, so
    speed, heading and position are cumulative sums (no Python loop over time).

    Args:
        state0: [4] centre state (x, y, heading, speed >= 0), map frame.
        actions: [B, T, 2] (acceleration, steering), clipped to the vehicle's limits.
    Returns:
        [B, T, 4] float64 centre states at steps 1..T.
    """
    a = np.clip(actions[..., 0], -vehicle.max_decel_mps2, vehicle.max_accel_mps2)
    d = np.clip(actions[..., 1], -vehicle.max_steer_rad, vehicle.max_steer_rad)
    return rollout_tan(state0, a.astype(np.float32), np.tan(d).astype(np.float32), vehicle, dt_s)


def rollout_tan(state0: np.ndarray, accel: np.ndarray, tan_steer: np.ndarray,
                vehicle: VehicleParams, dt_s: float = DT_S) -> np.ndarray:
    """Fast core of :func:`rollout_cumsum` (no clipping).

    Computes in float32 in a frame at ``state0``'s position (errors ~1e-5 m over 8 s) and
    returns float64 map-frame states.

    Args:
        state0: [4] centre state.
        accel: [B, T] float32 accelerations [m/s^2] (already within the limits).
        tan_steer: [B, T] float32 tangent of the steering angle.
    Returns:
        [B, T, 4] centre states at steps 1..T.
    """
    x0, y0, psi0, v0 = (float(v) for v in state0)
    v0 = max(v0, 0.0)
    off, f32 = vehicle.rear_axle_to_center_m, np.float32
    b, t = accel.shape
    s = v0 + np.cumsum(accel * f32(dt_s), axis=1, dtype=f32)  # unclamped speeds, steps 1..T
    v = s - np.minimum(np.minimum.accumulate(s, axis=1), f32(0.0)) if s.min() < 0 else s
    vp = np.empty((b, t), f32)  # speed used in step k (before its update)
    vp[:, 0], vp[:, 1:] = v0, v[:, :-1]
    ang = np.empty((b, t + 1), f32)  # heading at steps 0..T
    ang[:, 0] = psi0
    np.cumsum(vp * tan_steer * f32(dt_s / vehicle.wheelbase_m), axis=1, out=ang[:, 1:])
    ang[:, 1:] += f32(psi0)
    c, sn = np.cos(ang), np.sin(ang)
    vdt = vp * f32(dt_s)
    out = np.empty((b, t, 4))
    # rear axle at step 0 is state0 - off * (cos, sin); centre = rear + off * (cos, sin)
    out[..., 0] = np.cumsum(vdt * c[:, :-1], axis=1) + off * (c[:, 1:] - f32(np.cos(psi0)))
    out[..., 1] = np.cumsum(vdt * sn[:, :-1], axis=1) + off * (sn[:, 1:] - f32(np.sin(psi0)))
    out[..., 0] += x0
    out[..., 1] += y0
    out[..., 2] = ang[:, 1:]
    out[..., 2] += psi0 - float(f32(psi0))  # restore float64 offset of the initial heading
    out[..., 3] = v
    return out
