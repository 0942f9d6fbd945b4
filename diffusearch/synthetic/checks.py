"""Properties of synthetic scenes, used to accept a drawn scenario and by the tests.

All checks take a :class:`~diffusearch.types.Scene` and use the exact box geometry of
:mod:`diffusearch.geometry` (SAT signed distance; python-fcl for the constant-velocity test).
"""

from __future__ import annotations

import numpy as np
import shapely

from diffusearch.geometry import box_corners, box_signed_distance, fcl_first_collision
from diffusearch.types import HORIZON_STEPS, Scene


def ego_boxes(scene: Scene) -> np.ndarray:
    """[T, 5] ego boxes over the whole time axis."""
    return scene.ego.boxes()[0]


def min_clearance(ego: np.ndarray, ego_valid: np.ndarray, agents: np.ndarray,
                  agent_valid: np.ndarray) -> float:
    """Smallest signed distance [m] between ego boxes [T, 5] and agent boxes [N, T, 5]
    over the steps where both are valid (inf if they never meet)."""
    both = agent_valid & ego_valid[None, :]
    r = 0.5 * (np.hypot(ego[:, 3], ego[:, 4])[None] + np.hypot(agents[..., 3], agents[..., 4]))
    near = both & (np.hypot(agents[..., 0] - ego[None, :, 0], agents[..., 1] - ego[None, :, 1])
                   < r + 5.0)
    if not near.any():
        return float("inf")
    n_idx, t_idx = np.nonzero(near)
    return float(box_signed_distance(ego[t_idx], agents[n_idx, t_idx]).min())


def expert_clearance(scene: Scene) -> float:
    """Min distance [m] of the recorded ego (history + future) to every agent."""
    return min_clearance(ego_boxes(scene), scene.ego.valid[0], scene.agents.boxes(),
                         scene.agents.valid)


def agents_clearance(scene: Scene) -> float:
    """Min distance [m] between any two agents (inf for fewer than two)."""
    b, v = scene.agents.boxes(), scene.agents.valid
    n = b.shape[0]
    best = float("inf")
    for i in range(n - 1):  # N <= ~60; each row is vectorised over (agents, time)
        best = min(best, min_clearance(b[i], v[i], b[i + 1:], v[i + 1:]))
    return best


def expert_offroad_m(scene: Scene, start: int | None = None) -> float:
    """Largest distance [m] of an ego box corner outside the drivable area (0 if inside),
    over steps ``start`` (default: the current step) to the end of the axis."""
    start = scene.current if start is None else start
    valid = scene.ego.valid[0, start:]
    corners = box_corners(ego_boxes(scene)[start:][valid]).reshape(-1, 2)
    area = scene.map.drivable_area
    inside = shapely.contains_xy(area, corners[:, 0], corners[:, 1])
    if inside.all():
        return 0.0
    out = corners[~inside]
    return float(shapely.distance(area, shapely.points(out[:, 0], out[:, 1])).max())


def constant_velocity_future(scene: Scene, steps: int = HORIZON_STEPS) -> np.ndarray:
    """[steps, 4] ego states extrapolated at constant speed and heading from the present."""
    x, y, h, v = scene.ego_state
    t = scene.dt_s * np.arange(1, steps + 1)
    return np.stack([x + v * np.cos(h) * t, y + v * np.sin(h) * t,
                     np.full_like(t, h), np.full_like(t, v)], -1)


def cv_first_collision(scene: Scene, steps: int = HORIZON_STEPS) -> int:
    """First step (0-based, of steps 1..T) where the constant-velocity ego hits an agent's
    recorded future (exact, python-fcl), or -1."""
    cv = constant_velocity_future(scene, steps)
    ego = np.concatenate([cv[:, :3], np.broadcast_to(
        [scene.vehicle.length_m, scene.vehicle.width_m], (steps, 2))], -1)
    fut = scene.agents_future(steps)
    return fcl_first_collision(ego, fut.boxes(), fut.valid)


def braking_future(scene: Scene, decel_mps2: float, steps: int = HORIZON_STEPS) -> np.ndarray:
    """[steps, 4] ego states braking at a constant ``decel_mps2`` along the current heading."""
    x, y, h, v = scene.ego_state
    t = scene.dt_s * np.arange(1, steps + 1)
    t_stop = v / decel_mps2
    tt = np.minimum(t, t_stop)
    dist = v * tt - 0.5 * decel_mps2 * tt ** 2
    speed = np.maximum(v - decel_mps2 * t, 0.0)
    return np.stack([x + dist * np.cos(h), y + dist * np.sin(h), np.full_like(t, h), speed], -1)


def safe_braking_decels(scene: Scene, decels=(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0),
                        steps: int = HORIZON_STEPS) -> list[float]:
    """Constant decelerations [m/s^2] (within the vehicle's limit) whose straight braking
    future is collision-free against the agents' recorded futures (exact, python-fcl)."""
    fut = scene.agents_future(steps)
    size = np.broadcast_to([scene.vehicle.length_m, scene.vehicle.width_m], (steps, 2))
    out = []
    for d in decels:
        if d > scene.vehicle.max_decel_mps2:
            continue
        ego = np.concatenate([braking_future(scene, d, steps)[:, :3], size], -1)
        if fcl_first_collision(ego, fut.boxes(), fut.valid) < 0:
            out.append(float(d))
    return out
