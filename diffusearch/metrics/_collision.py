"""Box collisions and nuPlan collision types, vectorised over (ego, track) pairs.

Shared by the CLS metrics (:mod:`diffusearch.metrics.nuplan`) and the PDM / PLUTO scorer
(:mod:`diffusearch.metrics.pdm_scorer`). Spec NUPLAN_METRICS.md sections 0 and 2.1.
"""

from __future__ import annotations

import enum

import numpy as np
import shapely

from diffusearch.geometry import box_corners, box_signed_distance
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


def boxes_collide(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """nuPlan ``in_collision`` for oriented boxes ``[..., 5]`` (broadcasting) -> ``[...]`` bool.

    Quick circle test on the half diagonals, then the exact separating-axis test; touching
    counts as a collision.
    """
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    out = np.zeros(a.shape[:-1], bool)
    reach = (np.hypot(a[..., 3], a[..., 4]) + np.hypot(b[..., 3], b[..., 4])) / 2
    near = np.hypot(a[..., 0] - b[..., 0], a[..., 1] - b[..., 1]) < reach
    if near.any():
        out[near] = box_signed_distance(a[near], b[near]) <= 1e-9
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
