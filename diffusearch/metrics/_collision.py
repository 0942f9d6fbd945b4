"""Box collisions and nuPlan collision types, vectorised over (ego, track) pairs.

Shared by the CLS metrics (:mod:`diffusearch.metrics.nuplan`) and the PDM / PLUTO scorer
(:mod:`diffusearch.scoring.pdm`). Spec NUPLAN_METRICS.md sections 0 and 2.1.
"""

from __future__ import annotations

import enum

import numpy as np
import shapely

from diffusearch.geometry import box_corners
from diffusearch.types import AgentType

STOPPED_SPEED_MPS = 0.05  # [m/s] ego / track counted as stopped at or below this
AHEAD_RAD = np.deg2rad(30.0)  # theta < 30 deg: the track is ahead
BEHIND_RAD = np.deg2rad(150.0)  # theta > 150 deg: the track is behind


class CollisionType(enum.IntEnum):
    """nuPlan ``CollisionType`` (tested in this order by :func:`collision_type`)."""

    STOPPED_EGO = 0
    STOPPED_TRACK = 1
    ACTIVE_REAR = 2
    ACTIVE_FRONT = 3
    ACTIVE_LATERAL = 4


class Category(enum.IntEnum):
    """At-fault categories of ``no_ego_at_fault_collisions`` (k_c: allowed hits before 0)."""

    VRU = 0  # pedestrians, bicycles
    VEHICLE = 1  # cars, trucks, buses, motorcycles
    OBJECT = 2  # static objects


CATEGORY_K = np.array([0, 0, 1])  # nuPlan no_ego_at_fault_collisions_statistics.yaml


def category_of(agent_type: np.ndarray) -> np.ndarray:
    """[...] int AgentType -> [...] int :class:`Category`."""
    t = np.asarray(agent_type)
    vru = (t == AgentType.PEDESTRIAN) | (t == AgentType.BICYCLE)
    return np.where(t == AgentType.STATIC, Category.OBJECT,
                    np.where(vru, Category.VRU, Category.VEHICLE)).astype(np.int64)


def _sat_intersects(ca: np.ndarray, cb: np.ndarray) -> np.ndarray:
    """Rectangles (corners ``[n, 4, 2]``) overlap or touch: no separating axis among the 4 edges."""
    axes = np.concatenate([ca[:, 1:3] - ca[:, 0:2], cb[:, 1:3] - cb[:, 0:2]], 1)  # [n, 4, 2]
    pa = np.einsum("nkc,nac->nak", ca, axes)  # [n, 4 axes, 4 corners]
    pb = np.einsum("nkc,nac->nak", cb, axes)
    gap = np.maximum(pa.min(-1) - pb.max(-1), pb.min(-1) - pa.max(-1))  # > 0: separated
    scale = np.einsum("nac,nac->na", axes, axes)  # |axis|^2 (projections are unnormalised)
    return (gap <= 1e-9 * np.maximum(scale, 1e-12) ** 0.5).all(-1)


def boxes_collide(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """nuPlan ``in_collision`` for oriented boxes ``[..., 5]`` (broadcasting) -> ``[...]`` bool.

    Quick circle test on the half diagonals (broadcast on scalars only), then the exact
    separating-axis test on the near pairs; touching counts as a collision.

    Args:
        a, b: boxes (x, y, heading, length, width), broadcastable.
        mask: optional bool (broadcastable): only these pairs are tested, the rest are False.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    shape = np.broadcast_shapes(a.shape[:-1], b.shape[:-1])
    if shape == ():
        return boxes_collide(a[None], b[None], None if mask is None else np.atleast_1d(mask))[0]
    reach = (np.hypot(a[..., 3], a[..., 4]) + np.hypot(b[..., 3], b[..., 4])) / 2
    dx, dy = a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]
    near = dx * dx + dy * dy < reach * reach
    if mask is not None:
        near = near & mask
    out = np.zeros(shape, bool)
    idx = np.nonzero(np.broadcast_to(near, shape))
    if idx[0].size:
        pa = box_corners(np.broadcast_to(a, shape + (5,))[idx])
        pb = box_corners(np.broadcast_to(b, shape + (5,))[idx])
        out[idx] = _sat_intersects(pa, pb)
    return out


def relative_angle(ego_rear_xy: np.ndarray, ego_heading: np.ndarray, agent_xy: np.ndarray) -> np.ndarray:
    """theta [rad] in [0, pi] between the ego heading and the ray rear axle -> agent centre.

    Args:
        ego_rear_xy: [..., 2] ego rear-axle position. ego_heading: [...] [rad].
        agent_xy: [..., 2] agent box centre.
    """
    d = np.asarray(agent_xy, np.float64) - ego_rear_xy
    n = np.hypot(d[..., 0], d[..., 1])
    c = (np.cos(ego_heading) * d[..., 0] + np.sin(ego_heading) * d[..., 1]) / np.maximum(n, 1e-12)
    return np.arccos(np.clip(c, -1.0, 1.0))


def front_edge_hits(ego_box: np.ndarray, agent_box: np.ndarray) -> np.ndarray:
    """Does the ego's front edge (segment FL-FR) intersect the agent box? ``[n, 5]`` -> ``[n]``."""
    if len(ego_box) == 0:
        return np.zeros(0, bool)
    ec = box_corners(ego_box)
    edge = shapely.linestrings(ec[:, [0, 3], :])
    poly = shapely.polygons(box_corners(agent_box))
    return shapely.intersects(edge, poly)


def collision_type(ego_speed: np.ndarray, ego_box: np.ndarray, ego_rear_xy: np.ndarray,
                   agent_box: np.ndarray, agent_speed: np.ndarray,
                   agent_static: np.ndarray) -> np.ndarray:
    """nuPlan ``_get_collision_type`` for n colliding pairs.

    Args:
        ego_speed: [n] [m/s]. ego_box: [n, 5] centre boxes. ego_rear_xy: [n, 2].
        agent_box: [n, 5]. agent_speed: [n] |v| [m/s]. agent_static: [n] bool.
    Returns:
        [n] int :class:`CollisionType`.
    """
    ego_box = np.asarray(ego_box, np.float64).reshape(-1, 5)
    agent_box = np.asarray(agent_box, np.float64).reshape(-1, 5)
    theta = relative_angle(ego_rear_xy, ego_box[:, 2], agent_box[:, :2])
    front = front_edge_hits(ego_box, agent_box)
    out = np.full(ego_box.shape[0], CollisionType.ACTIVE_LATERAL, np.int64)
    out[front] = CollisionType.ACTIVE_FRONT
    out[theta > BEHIND_RAD] = CollisionType.ACTIVE_REAR
    out[agent_static | (np.abs(agent_speed) <= STOPPED_SPEED_MPS)] = CollisionType.STOPPED_TRACK
    out[np.abs(ego_speed) <= STOPPED_SPEED_MPS] = CollisionType.STOPPED_EGO
    return out


def at_fault(ctype: np.ndarray, ego_in_lane: np.ndarray) -> np.ndarray:
    """At-fault rule: front, stopped-track, or lateral while not in one lane. ``[n]`` bool."""
    c = np.asarray(ctype)
    return ((c == CollisionType.ACTIVE_FRONT) | (c == CollisionType.STOPPED_TRACK)
            | ((c == CollisionType.ACTIVE_LATERAL) & ~np.asarray(ego_in_lane, bool)))


def delta_v(ego_speed, ego_heading, agent_speed, agent_heading) -> np.ndarray:
    """nuPlan collision energy proxy: 1/2 sqrt(ve^2 + vo^2 - 2 ve vo cos(psi_e - psi_o)) [m/s]."""
    q = ego_speed ** 2 + agent_speed ** 2 - 2 * ego_speed * agent_speed * np.cos(ego_heading - agent_heading)
    return 0.5 * np.sqrt(np.maximum(q, 0.0))
