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


_ESDF_BLOCK = 16  # grid points per block side in signed_distance_grid (first pruning level)
_ESDF_SUBBLOCK = 4  # ... and per sub-block side (second level); divides _ESDF_BLOCK
_ESDF_SLACK_M = 1e-6  # added to the pruning radii against rounding (float64 at 1e6 m: 1e-10 m)


def _boundary_segments(area) -> np.ndarray:
    """Segments ``[S, 2, 2]`` of the boundary of a shapely area (every ring, every part)."""
    parts = shapely.get_parts(area.boundary)
    xy, idx = shapely.get_coordinates(parts, return_index=True)
    same = idx[1:] == idx[:-1]  # consecutive vertices of the same line
    return np.stack([xy[:-1][same], xy[1:][same]], axis=1)


def _segment_terms(seg: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per-segment (ax, ay, dx, dy, 1 / |d|^2 or 0) of segments ``[S, 2, 2]``."""
    ax, ay = seg[:, 0, 0], seg[:, 0, 1]
    dx, dy = seg[:, 1, 0] - ax, seg[:, 1, 1] - ay
    ll = dx * dx + dy * dy
    return ax, ay, dx, dy, np.where(ll > 0, 1.0 / np.where(ll > 0, ll, 1.0), 0.0)


def _pair_sq_distance(px: np.ndarray, py: np.ndarray, terms: tuple, s: np.ndarray) -> np.ndarray:
    """Squared distance ``[N]`` of points ``[N]`` to segments ``s [N]`` (indices into ``terms``)."""
    ax, ay, dx, dy, inv = terms
    sdx, sdy = dx[s], dy[s]
    rx, ry = px - ax[s], py - ay[s]
    t = np.clip((rx * sdx + ry * sdy) * inv[s], 0.0, 1.0)
    ex, ey = rx - t * sdx, ry - t * sdy
    return ex * ex + ey * ey


_ESDF_CHUNK_PAIRS = 1 << 18  # (point, segment) pairs per numpy pass (bounds the temporaries)


def _nearest_sq(px, py, owner, first, count, cand, terms):
    """Squared distance of each point to the nearest of its owner's candidate segments
    ``cand[first[owner]:][:count[owner]]``, and every pair (point, segment, squared distance)."""
    per = count[owner]
    ends = np.cumsum(per)
    cuts = np.searchsorted(ends, np.arange(_ESDF_CHUNK_PAIRS, ends[-1], _ESDF_CHUNK_PAIRS))
    bounds = np.unique(np.concatenate([[0], cuts + 1, [len(per)]]).clip(0, len(per)))
    out, points, segs, sqs = [], [], [], []
    for a, b in zip(bounds[:-1], bounds[1:]):  # chunks of whole points
        n = per[a:b]
        starts = np.cumsum(n) - n
        point = np.repeat(np.arange(a, b), n)
        s = cand[np.repeat(first[owner[a:b]] - starts, n) + np.arange(int(n.sum()))]
        sq = _pair_sq_distance(np.repeat(px[a:b], n), np.repeat(py[a:b], n), terms, s)
        out.append(np.minimum.reduceat(sq, starts))
        points.append(point)
        segs.append(s)
        sqs.append(sq)
    return (np.concatenate(out), np.concatenate(points), np.concatenate(segs),
            np.concatenate(sqs))


def _block_major(n_blocks: int, k1: int, k2: int) -> np.ndarray:
    """Grid index ``[n_blocks, k1 // k2, k2]`` along one axis of each node, by (block,
    sub-block, node) of blocks of ``k1`` and sub-blocks of ``k2`` nodes."""
    return (np.arange(n_blocks)[:, None, None] * k1 + np.arange(k1 // k2)[None, :, None] * k2
            + np.arange(k2))


def signed_distance_grid(drivable_area, origin_xy: np.ndarray, shape: tuple[int, int],
                         resolution_m: float) -> np.ndarray:
    """Exact signed distance ``[H, W]`` float32 (negative inside) to the boundary of a shapely
    area at ``origin + res * (j, i)``.

    Same values as ``shapely.distance(area.boundary, points)`` (to float rounding): each point's
    distance is the minimum over boundary segments of one closed form, taken only over segments
    that can hold its nearest boundary point. For a square of points with centre ``c`` at
    distance ``d_c`` and half diagonal ``r``, every point's nearest boundary point lies within
    ``d_c + 2 r`` of ``c`` (triangle inequality). Blocks of ``_ESDF_BLOCK``^2 points keep the
    segments whose bounding box meets that square; sub-blocks of ``_ESDF_SUBBLOCK``^2 points
    measure their centre against the block's list and keep the segments within that disc;
    the points are measured against their sub-block's list. All pairs of a level are one numpy
    computation, so a tile costs a few dozen array operations whatever its size.
    """
    h, w = int(shape[0]), int(shape[1])
    o = np.asarray(origin_xy, np.float64)
    res = float(resolution_m)
    k1, k2 = _ESDF_BLOCK, _ESDF_SUBBLOCK
    m = k1 // k2
    nbi, nbj = -(-h // k1), -(-w // k1)  # blocks on the grid padded to whole blocks
    xs = o[0] + res * np.arange(nbj * k1)
    ys = o[1] + res * np.arange(nbi * k1)
    boundary = drivable_area.boundary
    shapely.prepare(boundary)
    shapely.prepare(drivable_area)
    seg = _boundary_segments(drivable_area)
    terms = _segment_terms(seg)
    # level 1: blocks, candidates by bounding box against the square around the centre
    c1x, c1y = (a.ravel() for a in np.meshgrid(0.5 * (xs[0::k1] + xs[k1 - 1::k1]),
                                               0.5 * (ys[0::k1] + ys[k1 - 1::k1])))
    half = (shapely.distance(boundary, shapely.points(c1x, c1y))
            + res * (k1 - 1) * np.sqrt(2.0) + _ESDF_SLACK_M)[:, None]  # d_c + 2 r
    smin, smax = seg.min(axis=1), seg.max(axis=1)
    near = ((smax[:, 0] >= c1x[:, None] - half) & (smin[:, 0] <= c1x[:, None] + half)
            & (smax[:, 1] >= c1y[:, None] - half) & (smin[:, 1] <= c1y[:, None] + half))
    near[~near.any(1)] = True
    n1 = near.sum(1)
    cand1 = np.nonzero(near)[1]  # block-major
    # level 2: sub-block centres (block row, block col, sub row, sub col) against their block
    off = res * k2 * (np.arange(m) - 0.5 * (m - 1))
    sub = (nbi, nbj, m, m)
    c2x = np.broadcast_to(c1x.reshape(nbi, nbj)[:, :, None, None] + off, sub).reshape(-1)
    c2y = np.broadcast_to(c1y.reshape(nbi, nbj)[:, :, None, None] + off[:, None], sub).reshape(-1)
    dc2, group, s, sq = _nearest_sq(c2x, c2y, np.repeat(np.arange(nbi * nbj), m * m),
                                    np.cumsum(n1) - n1, n1, cand1, terms)
    reach = np.sqrt(dc2) + res * (k2 - 1) * np.sqrt(2.0) + _ESDF_SLACK_M
    keep = sq <= (reach * reach)[group]
    n2 = np.bincount(group[keep], minlength=len(c2x))  # >= 1: the centre's nearest is kept
    # level 3: every point (sub-block-major order) against its sub-block's list
    nodes = (*sub, k2, k2)
    cols = np.broadcast_to(_block_major(nbj, k1, k2)[None, :, None, :, None, :], nodes).reshape(-1)
    rows = np.broadcast_to(_block_major(nbi, k1, k2)[:, None, :, None, :, None], nodes).reshape(-1)
    d_sq = _nearest_sq(xs[cols], ys[rows], np.repeat(np.arange(len(c2x)), k2 * k2),
                       np.cumsum(n2) - n2, n2, s[keep], terms)[0]
    d = np.empty((nbi * k1, nbj * k1))
    d[rows, cols] = np.sqrt(d_sq)
    d = d[:h, :w]
    gx, gy = np.meshgrid(xs[:w], ys[:h])
    inside = shapely.contains_xy(drivable_area, gx, gy)
    return np.where(inside, -d, d).astype(np.float32)
