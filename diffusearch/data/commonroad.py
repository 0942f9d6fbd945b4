"""Read one CommonRoad 2020a XML file (``.xml`` or ``.xml.gz``) into arrays.

:func:`read_window` returns a :class:`RawWindow`: the file's obstacles on its own (declared)
time steps, not yet repaired, plus its lanelet network as a :class:`~diffusearch.types.Map`.
The time-base repair and the 10 Hz resampling live in :mod:`diffusearch.data.timebase`.
"""

from __future__ import annotations

import dataclasses
import gzip
import io
import re
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely

from diffusearch.data.errors import ScenarioFormatError
from diffusearch.types import AgentType, Lane, Map

SUPPORTED_VERSION = "2020a"

# Speed limits used where a lanelet carries no MAX_SPEED sign [m/s] (documented in docs/DATA.md):
# highD / exiD: German motorways, advisory 130 km/h; SinD: urban intersection, 50 km/h.
DEFAULT_SPEED_LIMIT_MPS = {"highD": 130 / 3.6, "exiD": 130 / 3.6, "SinD": 50 / 3.6}
_FALLBACK_SPEED_LIMIT_MPS = 50 / 3.6

_TYPE_MAP = {
    "CAR": AgentType.CAR, "TAXI": AgentType.CAR, "PRIORITY_VEHICLE": AgentType.CAR,
    "UNKNOWN": AgentType.CAR, "TRUCK": AgentType.TRUCK, "BUS": AgentType.BUS,
    "MOTORCYCLE": AgentType.MOTORCYCLE, "BICYCLE": AgentType.BICYCLE,
    "PEDESTRIAN": AgentType.PEDESTRIAN,
}
_NAME_RE = re.compile(r"^(?P<rec>.+)_(?P<cfg>\d+)_T-(?P<last>\d+)$")


@dataclass(frozen=True)
class RawWindow:
    """One scenario file's obstacles on its declared time steps (before any repair).

    Attributes:
        path: source file.
        scenario_id: the benchmark id (file name without suffix).
        recording_id: the recording the window belongs to (``<recording>`` of the file name).
        first_frame: first frame of the window (from the file name), in the file's steps.
        dataset: "highD" | "SinD" | "exiD" | other (from the folder or the XML source).
        dt_declared_s: the file's ``timeStepSize``.
        ids: [N] int64 obstacle ids.
        agent_type: [N] int8 AgentType.
        length, width: [N] box size [m] (circles become squares of side 2 r).
        x, y, heading, speed: [N, S] states on steps 0..S-1 (0 where invalid).
        valid: [N, S] bool.
        map: the lanelet network.
        circles: how many obstacles had circle shapes (turned into squares).
        unmapped_types: obstacle types mapped to CAR for lack of a closer AgentType.
    """

    path: str
    scenario_id: str
    recording_id: str
    first_frame: int
    dataset: str
    dt_declared_s: float
    ids: np.ndarray
    agent_type: np.ndarray
    length: np.ndarray
    width: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    valid: np.ndarray
    map: Map
    circles: int = 0
    unmapped_types: tuple[str, ...] = ()


def parse_name(scenario_id: str, num_steps: int | None = None) -> tuple[str, int, int]:
    """``<recording>_<cfg>_T-<last>`` -> (recording id, first frame, last frame).

    The config part is the map number followed by the first frame (``301053``: map 30, frame
    1053; ``430``: map 43, frame 0). Candidates are the suffixes of ``cfg`` without a leading
    zero that do not exceed the last frame; with ``num_steps`` (states in the file) the one
    closest to ``last - (num_steps - 1)`` wins, else the longest. Raises ValueError on other
    names.
    """
    m = _NAME_RE.match(scenario_id)
    if not m:
        raise ValueError(f"scenario id {scenario_id!r} is not <recording>_<frame>_T-<frame>")
    cfg, last = m["cfg"], int(m["last"])
    cands = [int(cfg[-k:]) for k in range(len(cfg), 0, -1)
             if (cfg[-k:] == "0" or not cfg[-k:].startswith("0")) and int(cfg[-k:]) <= last]
    if not cands:
        return m["rec"], 0, last
    if num_steps is None:
        return m["rec"], cands[0], last
    want = last - (num_steps - 1)
    return m["rec"], min(cands, key=lambda c: abs(c - want)), last


def dataset_of(path: Path, source: str = "") -> str:
    """The dataset name from the parent folder, else from the XML ``source`` attribute."""
    for part in reversed(path.parts[:-1]):
        for name in ("highD", "SinD", "exiD"):
            if part.lower() == name.lower():
                return name
    low = source.lower() + " " + path.name.lower()
    for key, name in (("highd", "highD"), ("sind", "SinD"), ("exid", "exiD")):
        if key in low:
            return name
    return "unknown"


def read_bytes(path: Path) -> bytes:
    """Decompressed XML text of ``path`` (gzip detected by magic bytes)."""
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise ScenarioFormatError(path, f"cannot read: {e}") from e
    if raw[:2] == b"\x1f\x8b":
        try:
            return gzip.decompress(raw)
        except (EOFError, OSError, zlib.error) as e:
            raise ScenarioFormatError(path, f"truncated or corrupt gzip ({e})") from e
    return raw


def read_window(path: str | Path) -> RawWindow:
    """Parse one CommonRoad 2020a file. Raises ScenarioFormatError naming file and reason."""
    # lazy: commonroad-io takes ~0.7 s to import; only CommonRoad I/O needs it
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.util import FileFormat

    path = Path(path)
    xml = read_bytes(path)
    head = xml[:2000].decode("utf-8", "replace")
    ver = re.search(r'commonRoadVersion="([^"]*)"', head)
    if "<commonRoad" not in head:
        raise ScenarioFormatError(path, "not a CommonRoad XML file (no <commonRoad> root)")
    if not ver or ver.group(1) != SUPPORTED_VERSION:
        got = ver.group(1) if ver else "missing"
        raise ScenarioFormatError(path, f"commonRoadVersion {got!r}, expected {SUPPORTED_VERSION!r}")
    if not xml.rstrip().endswith(b"</commonRoad>"):
        raise ScenarioFormatError(path, "truncated XML (no closing </commonRoad>)")
    try:
        scenario, _ = CommonRoadFileReader(io.BytesIO(xml), file_format=FileFormat.XML).open()
    except Exception as e:  # noqa: BLE001 - commonroad-io raises many kinds
        raise ScenarioFormatError(path, f"commonroad-io could not parse it: {type(e).__name__}: {e}") from e
    src = re.search(r'source="([^"]*)"', head)
    dataset = dataset_of(path, src.group(1) if src else "")
    sid = str(scenario.scenario_id)
    stem = path.name.split(".")[0]
    arrays, circles, unmapped = _obstacle_arrays(scenario.dynamic_obstacles, path)
    n_obs = arrays["ids"].size
    if n_obs == 0:
        raise ScenarioFormatError(path, "no dynamic obstacles: nothing to replay")
    if not (arrays["valid"].sum(axis=1) > 1).any():
        raise ScenarioFormatError(path, f"none of its {n_obs} dynamic obstacles has a trajectory "
                                        "(initial states only): nothing to replay")
    n_steps = arrays["x"].shape[1]
    try:
        rec, first, _ = parse_name(stem, n_steps)
    except ValueError:
        try:
            rec, first, _ = parse_name(sid, n_steps)
        except ValueError:
            rec, first = stem, 0
    lane_map = convert_map(scenario.lanelet_network, dataset, name=rec)
    return RawWindow(path=str(path), scenario_id=sid, recording_id=rec, first_frame=first,
                     dataset=dataset, dt_declared_s=float(scenario.dt), map=lane_map,
                     circles=circles, unmapped_types=unmapped, **arrays)


def _obstacle_arrays(obstacles, path: Path):
    """Dynamic obstacles -> dict of [N] and [N, S] arrays on the declared steps."""
    rows = []
    circles, unmapped = 0, set()
    for o in obstacles:
        states = [o.initial_state]
        traj = getattr(o.prediction, "trajectory", None)
        if traj is not None:
            states += list(traj.state_list)
        steps = np.array([s.time_step for s in states], np.int64)
        try:
            pos = np.array([np.asarray(s.position, float)[:2] for s in states], float)
            head = np.array([float(s.orientation) for s in states])
            vel = np.array([float(s.velocity) for s in states])
        except (AttributeError, TypeError, ValueError) as e:
            raise ScenarioFormatError(path, f"obstacle {o.obstacle_id}: state lacks position/"
                                            f"orientation/velocity ({e})") from e
        bad = ~(np.isfinite(pos).all(1) & np.isfinite(head) & np.isfinite(vel))
        if bad.any():
            raise ScenarioFormatError(path, f"obstacle {o.obstacle_id}: NaN/inf state at "
                                            f"time step {int(steps[bad][0])}")
        vel = np.where((vel < 0) & (vel > -0.5), 0.0, vel)  # recorded -0.00x m/s: speed >= 0
        shape = o.obstacle_shape
        if hasattr(shape, "radius"):
            circles += 1
            length = width = 2.0 * float(shape.radius)
        elif hasattr(shape, "length"):
            length, width = float(shape.length), float(shape.width)
        else:
            raise ScenarioFormatError(path, f"obstacle {o.obstacle_id}: unsupported shape "
                                            f"{type(shape).__name__}")
        if not (np.isfinite(length) and np.isfinite(width) and length > 0 and width > 0):
            raise ScenarioFormatError(path, f"obstacle {o.obstacle_id}: bad shape size")
        name = o.obstacle_type.name
        if name not in _TYPE_MAP:
            unmapped.add(name)
        rows.append((o.obstacle_id, _TYPE_MAP.get(name, AgentType.CAR), length, width,
                     steps, pos, head, vel))
    n = len(rows)
    s = 1 + max((int(r[4].max()) for r in rows), default=0)
    out = {k: np.zeros((n, s)) for k in ("x", "y", "heading", "speed")}
    out["valid"] = np.zeros((n, s), bool)
    for i, (_, _, _, _, steps, pos, head, vel) in enumerate(rows):
        out["x"][i, steps], out["y"][i, steps] = pos[:, 0], pos[:, 1]
        out["heading"][i, steps], out["speed"][i, steps] = head, vel
        out["valid"][i, steps] = True
    out["ids"] = np.array([r[0] for r in rows], np.int64)
    out["agent_type"] = np.array([int(r[1]) for r in rows], np.int8)
    out["length"] = np.array([r[2] for r in rows], float)
    out["width"] = np.array([r[3] for r in rows], float)
    return out, circles, tuple(sorted(unmapped))


def convert_map(network, dataset: str, name: str = "") -> Map:
    """A commonroad-io LaneletNetwork -> :class:`Map` (see module docs of the loader).

    Centre line = mean of the left and right boundaries; adjacency only for same-direction
    neighbours; speed limit from MAX_SPEED signs (value in m/s) else the dataset default;
    ``in_intersection`` for lanelets listed as successors of an intersection incoming.
    """
    limits = {}
    for sign in network.traffic_signs:
        for el in sign.traffic_sign_elements:
            if el.traffic_sign_element_id.name == "MAX_SPEED" and el.additional_values:
                try:
                    limits[sign.traffic_sign_id] = float(el.additional_values[0])
                except ValueError:
                    pass
    inside = set()
    for inter in network.intersections:
        for inc in inter.incomings:
            inside |= set(inc.successors_right) | set(inc.successors_straight) | set(inc.successors_left)
    default = DEFAULT_SPEED_LIMIT_MPS.get(dataset, _FALLBACK_SPEED_LIMIT_MPS)
    lanes = {}
    for ll in network.lanelets:
        left = np.asarray(ll.left_vertices, float)[:, :2]
        right = np.asarray(ll.right_vertices, float)[:, :2]
        if left.shape != right.shape:  # resample the shorter one by arc length
            right = _resample_polyline(right, len(left))
        sl = [limits[i] for i in ll.traffic_signs if i in limits]
        lanes[ll.lanelet_id] = Lane(
            id=ll.lanelet_id, centerline=0.5 * (left + right), left=left, right=right,
            successors=tuple(ll.successor), predecessors=tuple(ll.predecessor),
            adjacent_left=ll.adj_left if ll.adj_left_same_direction else None,
            adjacent_right=ll.adj_right if ll.adj_right_same_direction else None,
            speed_limit_mps=min(sl) if sl else default,
            in_intersection=ll.lanelet_id in inside)
    ids = set(lanes)
    lanes = {i: _drop_dangling(ln, ids) for i, ln in lanes.items()}
    polys = [ln.polygon() for ln in lanes.values()]
    area = shapely.union_all([p.buffer(0.02) for p in polys]) if polys else shapely.Polygon()
    return Map(lanes=lanes, drivable_area=area, name=name)


def _drop_dangling(ln: Lane, ids: set) -> Lane:
    succ = tuple(j for j in ln.successors if j in ids)
    pred = tuple(j for j in ln.predecessors if j in ids)
    adj_l = ln.adjacent_left if ln.adjacent_left in ids else None
    adj_r = ln.adjacent_right if ln.adjacent_right in ids else None
    return dataclasses.replace(ln, successors=succ, predecessors=pred,
                               adjacent_left=adj_l, adjacent_right=adj_r)


def _resample_polyline(pts: np.ndarray, n: int) -> np.ndarray:
    """[P, 2] polyline -> [n, 2] points equally spaced in arc length."""
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    u = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(u, s, pts[:, 0]), np.interp(u, s, pts[:, 1])], axis=1)
