"""Procedural road maps for the synthetic scenarios, as :class:`~diffusearch.types.Map`.

Every road is built from a dense reference polyline (:class:`RefPath`, 0.5 m spacing) and
lateral offsets ``d`` [m] (positive to the left of the driving direction). A lane is the band
``[d - w/2, d + w/2]`` over an arc-length range ``[s0, s1]`` of its reference, so neighbouring
lanes share boundary points exactly and the drivable area (the union of lane polygons) has no
slivers. The same reference paths drive the synthetic traffic (:mod:`.traffic`), which is why
the builders return a :class:`Layout` (map + reference paths + metadata), not a bare ``Map``.

Builders: :func:`straight_road`, :func:`on_ramp`, :func:`intersection`, :func:`curve_road`.
Lane ids: ``100 * segment + lane index`` on roads (lane 0 is the rightmost).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely

from diffusearch.types import Lane, Map

LANE_WIDTH_M = 3.5
_DS = 0.5  # reference spacing [m]
_LANE_DS = 1.0  # lane polyline spacing [m]


@dataclass(frozen=True)
class RefPath:
    """Dense reference polyline with arc length and unwrapped heading.

    Attributes:
        xy: [P, 2] points [m].  s: [P] arc length [m].  heading: [P] unwrapped [rad].
        curvature: [P] d heading / d s [1/m].
    """

    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray

    @classmethod
    def from_points(cls, pts: np.ndarray) -> "RefPath":
        """Resample a polyline ``[P, 2]`` at 0.5 m."""
        pts = np.asarray(pts, np.float64)
        seg = np.hypot(*np.diff(pts, axis=0).T)
        keep = np.r_[True, seg > 1e-9]
        pts = pts[keep]
        s_raw = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
        s = np.linspace(0.0, s_raw[-1], max(int(np.ceil(s_raw[-1] / _DS)) + 1, 2))
        xy = np.stack([np.interp(s, s_raw, pts[:, 0]), np.interp(s, s_raw, pts[:, 1])], -1)
        d = np.gradient(xy, s, axis=0)
        heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        return cls(xy=xy, s=s, heading=heading, curvature=np.gradient(heading, s))

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def smoothed(self, sigma_m: float) -> "RefPath":
        """Gaussian-smoothed copy (endpoints kept): turns curvature jumps into ramps, so that a
        vehicle following it needs a finite steering rate."""
        n = max(int(round(3 * sigma_m / _DS)), 1)
        k = np.exp(-0.5 * (np.arange(-n, n + 1) * _DS / sigma_m) ** 2)
        k /= k.sum()
        xy = self.xy
        pad = np.vstack([2 * xy[0] - xy[n:0:-1], xy, 2 * xy[-1] - xy[-2:-n - 2:-1]])  # odd reflection
        sm = np.stack([np.convolve(pad[:, i], k, mode="valid") for i in range(2)], -1)
        return RefPath.from_points(sm)

    def pose(self, s, d=0.0):
        """Points offset by ``d`` [m] to the left at arc lengths ``s`` (any shape, clamped).

        Returns ``(xy [..., 2], heading [...], curvature [...])`` of the reference at ``s``.
        """
        s = np.asarray(s, np.float64)
        h = np.interp(s, self.s, self.heading)
        x = np.interp(s, self.s, self.xy[:, 0]) - np.sin(h) * d
        y = np.interp(s, self.s, self.xy[:, 1]) + np.cos(h) * d
        return np.stack([x, y], -1), h, np.interp(s, self.s, self.curvature)


@dataclass(frozen=True)
class Layout:
    """A synthetic map plus what the traffic simulation needs.

    Attributes:
        map: the :class:`~diffusearch.types.Map`.
        paths: {name: RefPath} reference lines (road references, intersection routes).
        lane_width_m: lane width [m].
        info: builder-specific numbers (e.g. ``num_lanes``, ``accel_lane_s`` ...).
    """

    map: Map
    paths: dict[str, RefPath]
    lane_width_m: float = LANE_WIDTH_M
    info: dict = field(default_factory=dict)


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0)  # quintic, C2


def offset_lane(lane_id: int, ref: RefPath, s0: float, s1: float, d_center, *,
                width_m: float = LANE_WIDTH_M, speed_limit_mps: float | None = None,
                in_intersection: bool = False, **links) -> Lane:
    """Lane over ``[s0, s1]`` of ``ref`` at offset ``d_center`` (a float or a function of s)."""
    n = max(int(np.ceil((s1 - s0) / _LANE_DS)) + 1, 2)
    s = np.linspace(s0, s1, n)
    d = np.broadcast_to(d_center(s) if callable(d_center) else np.float64(d_center), s.shape)
    half = 0.5 * width_m
    return Lane(id=lane_id, centerline=ref.pose(s, d)[0], left=ref.pose(s, d + half)[0],
                right=ref.pose(s, d - half)[0], speed_limit_mps=speed_limit_mps,
                in_intersection=in_intersection, **links)


def _road_lanes(ref: RefPath, cuts: list[float], num_lanes: int, width_m: float,
                speed_limit_mps: float, first_segment: int = 0) -> dict[int, Lane]:
    """Parallel lanes on ``ref``, split at the arc lengths ``cuts`` into linked segments."""
    lanes = {}
    nseg = len(cuts) - 1
    for g in range(nseg):
        for k in range(num_lanes):
            lid = 100 * (first_segment + g) + k
            lanes[lid] = offset_lane(
                lid, ref, cuts[g], cuts[g + 1], k * width_m, width_m=width_m,
                speed_limit_mps=speed_limit_mps,
                successors=(lid + 100,) if g + 1 < nseg else (),
                predecessors=(lid - 100,) if g > 0 else (),
                adjacent_left=lid + 1 if k + 1 < num_lanes else None,
                adjacent_right=lid - 1 if k > 0 else None)
    return lanes


def _make_map(lanes: dict[int, Lane], name: str) -> Map:
    area = shapely.union_all([ln.polygon() for ln in lanes.values()])
    m = Map(lanes=lanes, drivable_area=area, name=name)
    m.validate()
    return m


def straight_road(num_lanes: int = 3, length_m: float = 1200.0, *, speed_limit_mps: float = 25.0,
                  segment_m: float = 200.0, width_m: float = LANE_WIDTH_M) -> Layout:
    """Straight one-way road along +x from x = 0, ``num_lanes`` lanes (lane 0 at y = 0)."""
    ref = RefPath.from_points(np.array([[0.0, 0.0], [length_m, 0.0]]))
    cuts = list(np.arange(0.0, length_m, segment_m)) + [length_m]
    lanes = _road_lanes(ref, cuts, num_lanes, width_m, speed_limit_mps)
    return Layout(_make_map(lanes, f"straight_{num_lanes}"), {"road": ref}, width_m,
                  {"num_lanes": num_lanes, "segment_m": segment_m})


def curve_road(num_lanes: int = 2, radius_m: float = 150.0, angle_rad: float = np.pi / 2, *,
               lead_in_m: float = 150.0, lead_out_m: float = 700.0,
               speed_limit_mps: float = 15.0, width_m: float = LANE_WIDTH_M) -> Layout:
    """Straight, constant-radius arc (left turn if ``angle_rad`` > 0), straight.

    ``radius_m`` is the radius of the reference (lane 0 centreline); segments: lead-in, arc,
    lead-out.
    """
    arc_len = abs(angle_rad) * radius_m
    sgn = np.sign(angle_rad)
    t = np.linspace(0.0, abs(angle_rad), max(int(arc_len / 0.25), 8))
    arc = np.stack([radius_m * np.sin(t) + lead_in_m, sgn * radius_m * (1 - np.cos(t))], -1)
    end = arc[-1]
    h = angle_rad
    out = end + lead_out_m * np.array([np.cos(h), np.sin(h)])
    ref = RefPath.from_points(np.vstack([[0.0, 0.0], arc, out]))
    cuts = [0.0, lead_in_m, lead_in_m + arc_len, ref.length_m]
    lanes = _road_lanes(ref, cuts, num_lanes, width_m, speed_limit_mps)
    return Layout(_make_map(lanes, f"curve_{num_lanes}"), {"road": ref}, width_m,
                  {"num_lanes": num_lanes, "radius_m": radius_m, "angle_rad": angle_rad,
                   "arc_s": (lead_in_m, lead_in_m + arc_len)})


def ramp_offset(s, ramp_start_s: float, accel_start_s: float, width_m: float = LANE_WIDTH_M,
                ramp_offset_m: float = 15.0):
    """Lateral offset [m] of the on-ramp centreline (on the main-road reference) at ``s``."""
    u = (np.asarray(s, np.float64) - ramp_start_s) / (accel_start_s - ramp_start_s)
    return -width_m - ramp_offset_m * (1.0 - _smoothstep(u))


def on_ramp(num_lanes: int = 2, length_m: float = 1200.0, *, ramp_start_s: float = 0.0,
            accel_start_s: float = 160.0, accel_end_s: float = 330.0,
            speed_limit_mps: float = 25.0, width_m: float = LANE_WIDTH_M) -> Layout:
    """Main road along +x with an on-ramp joining from the right into an acceleration lane.

    Lanes: main road segments 0.. (ids ``100 g + k``), ramp ``9000`` (s in [ramp_start,
    accel_start]),
    acceleration lane ``9001`` (adjacent right of main lane 0 in segment 1, which spans it).
    """
    ref = RefPath.from_points(np.array([[0.0, 0.0], [length_m, 0.0]]))
    cuts = [0.0, accel_start_s, accel_end_s] + list(np.arange(accel_end_s + 200.0, length_m, 200.0))
    cuts = cuts + [length_m]
    lanes = _road_lanes(ref, cuts, num_lanes, width_m, speed_limit_mps)
    ramp = offset_lane(9000, ref, ramp_start_s, accel_start_s,
                       lambda s: ramp_offset(s, ramp_start_s, accel_start_s, width_m),
                       width_m=width_m, speed_limit_mps=speed_limit_mps, successors=(9001,))
    acc = offset_lane(9001, ref, accel_start_s, accel_end_s, -width_m, width_m=width_m,
                      speed_limit_mps=speed_limit_mps, predecessors=(9000,), adjacent_left=100)
    lanes[9000], lanes[9001] = ramp, acc
    lanes[100] = dataclasses.replace(lanes[100], adjacent_right=9001)
    return Layout(_make_map(lanes, "on_ramp"), {"road": ref}, width_m,
                  {"num_lanes": num_lanes, "ramp_start_s": ramp_start_s,
                   "accel_start_s": accel_start_s, "accel_end_s": accel_end_s})


# ----------------------------------------------------------------------------- intersection
_ARMS = {"S": -np.pi / 2, "E": 0.0, "N": np.pi / 2, "W": np.pi}  # direction of the arm from centre


def _arm_points(arm: str, inner_m: float, outer_m: float, incoming: bool, width_m: float):
    """Centreline [2, 2] of the incoming (towards the centre) or outgoing lane of an arm."""
    a = _ARMS[arm]
    u = np.array([np.cos(a), np.sin(a)])  # outward
    right_of_outward = np.array([u[1], -u[0]])
    lat = -0.5 * width_m * right_of_outward if incoming else 0.5 * width_m * right_of_outward
    far, near = lat + outer_m * u, lat + inner_m * u
    return np.stack([far, near]) if incoming else np.stack([near, far])


def _connector(p0, h0, p1, h1, n: int = 60):
    """Cubic Hermite curve between two poses (circular-ish for 90 deg turns) [n, 2]."""
    dist = np.hypot(*(p1 - p0))
    turn = abs((h1 - h0 + np.pi) % (2 * np.pi) - np.pi)
    k = dist * (0.5523 / 2 ** 0.5 if turn > 1.0 else 1.0 / 3.0)  # 0.5523 R: quarter-circle Bezier
    c0 = p0 + k * np.array([np.cos(h0), np.sin(h0)])
    c1 = p1 - k * np.array([np.cos(h1), np.sin(h1)])
    t = np.linspace(0.0, 1.0, n)[:, None]
    u = 1 - t
    return u ** 3 * p0 + 3 * u ** 2 * t * c0 + 3 * u * t * t * c1 + t ** 3 * p1


def intersection(arm_length_m: float = 150.0, inner_m: float = 10.0, *,
                 speed_limit_mps: float = 13.9, width_m: float = LANE_WIDTH_M) -> Layout:
    """4-way intersection, one lane per direction and arm, right-hand traffic.

    Lanes: incoming ``10 * arm_index + 1``, outgoing ``10 * arm_index + 2`` (arms S, E, N, W =
    0..3); connectors ``1000 + 100 * from + 10 * to`` (``in_intersection=True``) for the left,
    straight and right movements. Paths: ``"S->W"`` etc. (incoming + connector + outgoing).
    """
    arms = list(_ARMS)
    lanes: dict[int, Lane] = {}
    center_pts = {}
    ref_cache = {}
    for i, arm in enumerate(arms):
        for incoming in (True, False):
            pts = _arm_points(arm, inner_m, inner_m + arm_length_m, incoming, width_m)
            center_pts[(arm, incoming)] = pts
            lid = 10 * i + (1 if incoming else 2)
            ref = RefPath.from_points(pts)
            ref_cache[lid] = ref
    paths = {}
    for i, a in enumerate(arms):
        for j, b in enumerate(arms):
            if a == b:
                continue
            pin, pout = center_pts[(a, True)], center_pts[(b, False)]
            h0 = np.arctan2(*(pin[1] - pin[0])[::-1])
            h1 = np.arctan2(*(pout[1] - pout[0])[::-1])
            conn = _connector(pin[1], h0, pout[0], h1)
            cid = 1000 + 100 * i + 10 * j
            cref = RefPath.from_points(conn)
            lanes[cid] = offset_lane(cid, cref, 0.0, cref.length_m, 0.0, width_m=width_m,
                                     speed_limit_mps=speed_limit_mps, in_intersection=True,
                                     successors=(10 * j + 2,), predecessors=(10 * i + 1,))
            route = RefPath.from_points(np.vstack([pin[:1], conn, pout[1:]]))
            paths[f"{a}->{b}"] = route.smoothed(1.5)  # curvature ramps in and out of the turn
    for i, arm in enumerate(arms):
        for incoming in (True, False):
            lid = 10 * i + (1 if incoming else 2)
            ref = ref_cache[lid]
            conns = tuple(1000 + 100 * (i if incoming else j) + 10 * (j if incoming else i)
                          for j in range(4) if j != i)
            links: dict[str, Any] = {"successors": conns} if incoming else {"predecessors": conns}
            lanes[lid] = offset_lane(lid, ref, 0.0, ref.length_m, 0.0, width_m=width_m,
                                     speed_limit_mps=speed_limit_mps, **links)
    return Layout(_make_map(lanes, "intersection"), paths, width_m,
                  {"inner_m": inner_m, "arm_length_m": arm_length_m,
                   "stop_s": arm_length_m})  # arc length of the stop line on every path
