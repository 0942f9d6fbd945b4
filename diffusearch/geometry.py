"""Oriented boxes and distances: numpy and torch twins of the exact box signed distance,
python-fcl adapters for exact checks, and the ESDF of a drivable area.

Boxes are ``[..., 5]`` arrays (x, y, heading, length, width) of the box centre.
Corner order is FL, RL, RR, FR (as nuPlan). This module is the only one that imports
python-fcl.
"""

from __future__ import annotations

import fcl
import numpy as np
import shapely
import torch

from diffusearch.types import EsdfGrid

_CORNER_SIGNS = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]])  # FL RL RR FR


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners of oriented boxes ``[..., 5]`` -> ``[..., 4, 2]`` (FL, RL, RR, FR)."""
    b = np.asarray(boxes, dtype=np.float64)
    c, s = np.cos(b[..., 2]), np.sin(b[..., 2])
    lx = _CORNER_SIGNS[:, 0] * b[..., 3:4]  # [..., 4] along heading
    ly = _CORNER_SIGNS[:, 1] * b[..., 4:5]  # [..., 4] to the left
    x = b[..., 0:1] + lx * c[..., None] - ly * s[..., None]
    y = b[..., 1:2] + lx * s[..., None] + ly * c[..., None]
    return np.stack([x, y], axis=-1)


def box_corners_torch(boxes):
    """torch twin of :func:`box_corners` (differentiable)."""
    signs = torch.tensor(_CORNER_SIGNS.tolist(), dtype=boxes.dtype, device=boxes.device)
    c, s = torch.cos(boxes[..., 2:3]), torch.sin(boxes[..., 2:3])
    lx = signs[:, 0] * boxes[..., 3:4]
    ly = signs[:, 1] * boxes[..., 4:5]
    x = boxes[..., 0:1] + lx * c - ly * s
    y = boxes[..., 1:2] + lx * s + ly * c
    return torch.stack([x, y], dim=-1)


def _point_segment_dist_np(p, s, e):
    """Distances from points p [..., 4, 1, 2] to segments s->e [..., 1, 4, 2] -> [..., 4, 4]."""
    d = e - s
    t = np.clip(((p - s) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
    q = s + t[..., None] * d
    return np.sqrt(((p - q) ** 2).sum(-1))


def _sat_overlap_np(ca, cb):
    """Minimum projected overlap over the 4 box axes [...]; < 0 means separated."""
    axes = np.concatenate([ca[..., 1:3, :] - ca[..., 0:2, :], cb[..., 1:3, :] - cb[..., 0:2, :]], -2)
    axes = axes / np.maximum(np.linalg.norm(axes, axis=-1, keepdims=True), 1e-12)  # [..., 4, 2]
    pa = np.einsum("...kc,...ac->...ak", ca, axes)  # [..., 4 axes, 4 corners]
    pb = np.einsum("...kc,...ac->...ak", cb, axes)
    ov = np.minimum(pa.max(-1), pb.max(-1)) - np.maximum(pa.min(-1), pb.min(-1))
    return ov.min(-1)


def box_signed_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact signed distance between oriented boxes ``[..., 5]`` (broadcasting) -> ``[...]``.

    Separated: the Euclidean distance between the two rectangles [m] (> 0).
    Overlapping: minus the separating-axis penetration depth (<= 0).
    """
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    ca, cb = box_corners(a), box_corners(b)
    ov = _sat_overlap_np(ca, cb)
    d1 = _point_segment_dist_np(ca[..., :, None, :], cb[..., None, :, :],
                                np.roll(cb, -1, axis=-2)[..., None, :, :])
    d2 = _point_segment_dist_np(cb[..., :, None, :], ca[..., None, :, :],
                                np.roll(ca, -1, axis=-2)[..., None, :, :])
    dist = np.minimum(d1.min(axis=(-1, -2)), d2.min(axis=(-1, -2)))
    return np.where(ov < 0, dist, -ov)


def box_signed_distance_torch(a, b):
    """torch twin of :func:`box_signed_distance` (differentiable almost everywhere)."""
    a, b = torch.broadcast_tensors(a, b)
    ca, cb = box_corners_torch(a), box_corners_torch(b)
    axes = torch.cat([ca[..., 1:3, :] - ca[..., 0:2, :], cb[..., 1:3, :] - cb[..., 0:2, :]], -2)
    axes = axes / axes.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    pa = torch.einsum("...kc,...ac->...ak", ca, axes)
    pb = torch.einsum("...kc,...ac->...ak", cb, axes)
    ov = (torch.minimum(pa.amax(-1), pb.amax(-1)) - torch.maximum(pa.amin(-1), pb.amin(-1))).amin(-1)

    def seg(p, s, e):
        d = e - s
        t = (((p - s) * d).sum(-1) / (d * d).sum(-1).clamp_min(1e-12)).clamp(0.0, 1.0)
        r = p - (s + t[..., None] * d)
        return (r * r).sum(-1).clamp_min(1e-18).sqrt()

    d1 = seg(ca[..., :, None, :], cb[..., None, :, :], torch.roll(cb, -1, dims=-2)[..., None, :, :])
    d2 = seg(cb[..., :, None, :], ca[..., None, :, :], torch.roll(ca, -1, dims=-2)[..., None, :, :])
    dist = torch.minimum(d1.flatten(-2).amin(-1), d2.flatten(-2).amin(-1))
    return torch.where(ov < 0, dist, -ov)


# ----------------------------------------------------------------------------- python-fcl
def _fcl_object(box: np.ndarray):
    x, y, h, length, width = (float(v) for v in box)
    rot = np.array([[np.cos(h), -np.sin(h), 0.0], [np.sin(h), np.cos(h), 0.0], [0.0, 0.0, 1.0]])
    return fcl.CollisionObject(fcl.Box(length, width, 1.0), fcl.Transform(rot, np.array([x, y, 0.0])))


def fcl_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Exact distance between two boxes ``[5]`` with python-fcl (<= 0 when they overlap)."""
    oa, ob = _fcl_object(a), _fcl_object(b)
    if fcl_collide(a, b):
        return 0.0
    res = fcl.DistanceResult()
    return float(fcl.distance(oa, ob, fcl.DistanceRequest(), res))


def fcl_collide(a: np.ndarray, b: np.ndarray) -> bool:
    """Exact overlap test of two boxes ``[5]`` with python-fcl."""
    req, res = fcl.CollisionRequest(), fcl.CollisionResult()
    return bool(fcl.collide(_fcl_object(a), _fcl_object(b), req, res))


def fcl_first_collision(ego: np.ndarray, agents: np.ndarray, valid: np.ndarray | None = None) -> int:
    """First time step at which the ego box collides with any agent box (exact, python-fcl).

    Args:
        ego: [T, 5] ego boxes.
        agents: [N, T, 5] agent boxes.
        valid: [N, T] bool, agents to consider (default: all).
    Returns:
        The first colliding step index, or -1 if there is none.
    """
    ego = np.asarray(ego, np.float64)
    agents = np.asarray(agents, np.float64)
    n, t = agents.shape[:2]
    if valid is None:
        valid = np.ones((n, t), bool)
    # cheap bounding-circle prefilter, then exact fcl on the candidates only
    r_e = 0.5 * np.hypot(ego[:, 3], ego[:, 4])
    r_a = 0.5 * np.hypot(agents[..., 3], agents[..., 4])
    near = valid & (np.hypot(agents[..., 0] - ego[None, :, 0], agents[..., 1] - ego[None, :, 1])
                    <= r_e[None] + r_a + 1e-6)
    req = fcl.CollisionRequest()
    for step in np.flatnonzero(near.any(axis=0)):
        oe = _fcl_object(ego[step])
        for k in np.flatnonzero(near[:, step]):
            if fcl.collide(oe, _fcl_object(agents[k, step]), req, fcl.CollisionResult()):
                return int(step)
    return -1


# ----------------------------------------------------------------------------- drivable area
def esdf_grid(drivable_area, center_xy: np.ndarray, size_m: float, resolution_m: float):
    """Exact signed distance of a shapely area on a square grid (negative inside).

    Returns an :class:`~diffusearch.types.EsdfGrid` of ``ceil(size/res) + 1`` points a side.
    """
    n = int(np.ceil(size_m / resolution_m)) + 1
    origin = np.asarray(center_xy, np.float64) - 0.5 * (n - 1) * resolution_m
    values = signed_distance_grid(drivable_area, origin, (n, n), resolution_m)
    return EsdfGrid(origin_xy=origin, resolution_m=float(resolution_m), values=values)


_ESDF_BLOCK = 16  # grid points per block side in signed_distance_grid


def _boundary_segments(area) -> np.ndarray:
    """Segments ``[S, 2, 2]`` of the boundary of a shapely area (every ring, every part)."""
    parts = shapely.get_parts(area.boundary)
    xy, idx = shapely.get_coordinates(parts, return_index=True)
    same = idx[1:] == idx[:-1]  # consecutive vertices of the same line
    return np.stack([xy[:-1][same], xy[1:][same]], axis=1)


def _point_segment_distance(px: np.ndarray, py: np.ndarray, seg: np.ndarray) -> np.ndarray:
    """Distance ``[P]`` of points ``[P]`` to the nearest of segments ``[S, 2, 2]``."""
    ax, ay = seg[:, 0, 0], seg[:, 0, 1]
    dx, dy = seg[:, 1, 0] - ax, seg[:, 1, 1] - ay
    ll = dx * dx + dy * dy
    inv = np.where(ll > 0, 1.0 / np.where(ll > 0, ll, 1.0), 0.0)
    rx, ry = px[:, None] - ax, py[:, None] - ay  # [P, S]
    t = np.clip((rx * dx + ry * dy) * inv, 0.0, 1.0)
    ex, ey = rx - t * dx, ry - t * dy
    return np.sqrt((ex * ex + ey * ey).min(axis=1))


def signed_distance_grid(drivable_area, origin_xy: np.ndarray, shape: tuple[int, int],
                         resolution_m: float) -> np.ndarray:
    """Exact signed distance ``[H, W]`` float32 (negative inside) to the boundary of a shapely
    area at ``origin + res * (j, i)``.

    Same values as ``shapely.distance(area.boundary, points)`` (to float rounding), but each
    block of ``_ESDF_BLOCK``^2 points is measured (numpy) only against the boundary segments
    that can hold a block point's nearest boundary point: with ``d_c`` the distance of the
    block centre and ``r`` its half diagonal, that point lies within ``d_c + 2 r`` of the
    centre (triangle inequality), so segments whose bounding box misses that square are
    skipped. ~10-50x faster than one shapely distance per point on a long boundary.
    """
    h, w = int(shape[0]), int(shape[1])
    o = np.asarray(origin_xy, np.float64)
    res = float(resolution_m)
    xs = o[0] + res * np.arange(w)
    ys = o[1] + res * np.arange(h)
    boundary = drivable_area.boundary
    shapely.prepare(boundary)
    shapely.prepare(drivable_area)
    seg = _boundary_segments(drivable_area)
    smin, smax = seg.min(axis=1), seg.max(axis=1)  # [S, 2] segment bounding boxes
    k = _ESDF_BLOCK
    bi, bj = np.arange(0, h, k), np.arange(0, w, k)  # block starts (rows, cols)
    i1, j1 = np.minimum(bi + k, h) - 1, np.minimum(bj + k, w) - 1
    cy, cx = 0.5 * (ys[bi] + ys[i1]), 0.5 * (xs[bj] + xs[j1])  # block centres
    ry, rx = 0.5 * (ys[i1] - ys[bi]), 0.5 * (xs[j1] - xs[bj])
    cxx, cyy = np.meshgrid(cx, cy)  # [nbi, nbj]
    r = np.hypot(*np.meshgrid(rx, ry))
    dc = shapely.distance(boundary, shapely.points(cxx.ravel(), cyy.ravel())).reshape(cxx.shape)
    half = dc + 2.0 * r + res  # + res: margin against rounding at the box border
    d = np.empty((h, w), np.float64)
    for a in range(len(bi)):  # loop over blocks (~15 x 15 for a 120 m grid at 0.25 m)
        for b in range(len(bj)):
            c, hb = np.array([cxx[a, b], cyy[a, b]]), half[a, b]
            near = np.all((smax >= c - hb) & (smin <= c + hb), axis=1)
            s = seg[near] if near.any() else seg
            px, py = np.meshgrid(xs[bj[b]:j1[b] + 1], ys[bi[a]:i1[a] + 1])
            d[bi[a]:i1[a] + 1, bj[b]:j1[b] + 1] = _point_segment_distance(
                px.ravel(), py.ravel(), s).reshape(px.shape)
    gx, gy = np.meshgrid(xs, ys)
    inside = shapely.contains_xy(drivable_area, gx, gy)
    return np.where(inside, -d, d).astype(np.float32)
