"""Read any CommonRoad scenario (2020a or 2018b, ``.xml`` or ``.xml.gz``) for ``solve``.

Unlike the benchmark loader (:func:`diffusearch.data.commonroad.read_window`, 2020a only, the
files' planning problems ignored), this reads a user's scenario *with* its planning problems:

* the file is parsed by commonroad-io's ``CommonRoadFileReader`` (it reads 2018b and 2020a);
* the dataset is the folder name (highD / SinD / exiD), else the XML ``source`` attribute or the
  file name, else the benchmark id (``<country>_<map>``, e.g. ``USA_US101``), else the folder;
* the time base: the true step is measured from positions vs speeds
  (:func:`diffusearch.data.timebase.measure_step`); the declared ``timeStepSize`` is kept unless
  the measurement proves it wrong (the highD / SinD conversions declare 0.1 s for 0.2 s / 0.5 s);
* obstacles (dynamic and static) become agents resampled to the package's 10 Hz
  (:func:`diffusearch.data.timebase.resample`); the lanelet network becomes a
  :class:`~diffusearch.types.Map` (:func:`diffusearch.data.commonroad.convert_map`).

Bad input raises :class:`SolveInputError` with one line naming the file and the reason.
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from diffusearch.data.commonroad import convert_map, read_bytes
from diffusearch.data.errors import ScenarioFormatError
from diffusearch.data.stitch import GAP_STEPS
from diffusearch.data.timebase import Samples, measure_step, resample
from diffusearch.dynamics import wrap_angle
from diffusearch.types import DT_S, AgentType, Map, Tracks

SUPPORTED_VERSIONS = ("2018b", "2020a")
KNOWN_DATASETS = ("highD", "SinD", "exiD")
# True steps of the shared conversions (../shared/data/commonroad/README.md), used only when a
# file has too few moving obstacles to measure its own step and declares the known wrong 0.1 s.
KNOWN_TRUE_STEP_S = {"highD": 0.2, "SinD": 0.5, "exiD": 0.2}
ON_ROAD_TOL_M = 0.3  # an initial position this close to a lanelet counts as on the road

_TYPE_MAP = {
    "CAR": AgentType.CAR, "TAXI": AgentType.CAR, "PRIORITY_VEHICLE": AgentType.CAR,
    "UNKNOWN": AgentType.CAR, "TRUCK": AgentType.TRUCK, "BUS": AgentType.BUS,
    "TRAIN": AgentType.BUS, "MOTORCYCLE": AgentType.MOTORCYCLE, "BICYCLE": AgentType.BICYCLE,
    "PEDESTRIAN": AgentType.PEDESTRIAN,
}


class SolveInputError(ValueError):
    """A scenario ``solve`` cannot use; ``str()`` is one line: ``<file>: <reason>``."""

    def __init__(self, path: str | Path, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


@dataclass(frozen=True)
class TimeBase:
    """The scenario's time step: as declared, and as used (repaired when proven wrong).

    Attributes:
        declared_s: the file's ``timeStepSize``.
        true_s: the step used for planning and for the solution.
        note: one line saying how ``true_s`` was decided.
    """

    declared_s: float
    true_s: float
    note: str

    @property
    def repaired(self) -> bool:
        return abs(self.true_s - self.declared_s) > 1e-9


@dataclass(frozen=True)
class ObstacleSamples:
    """The scenario's obstacles, flat samples on the true time base (see :class:`Samples`).

    Attributes:
        ids, agent_type, length, width: [N] per obstacle.
        samples: flat (track row, time [s], state) samples, time = file step x true step.
        static: [N] bool, static obstacles (valid at every time).
        last_time_s: time of the last dynamic-obstacle sample (None without any).
        dt_s: the true step of the samples [s].
    """

    ids: np.ndarray
    agent_type: np.ndarray
    length: np.ndarray
    width: np.ndarray
    samples: Samples
    static: np.ndarray
    last_time_s: float | None
    dt_s: float


@dataclass(frozen=True)
class ScenarioInput:
    """A parsed, validated CommonRoad scenario with its planning problems.

    Attributes:
        path: the source file.
        xml: its decompressed XML text (the repaired copy is written from it).
        version: ``commonRoadVersion`` (2018b or 2020a).
        benchmark_id: the scenario id.
        dataset, dataset_from: the dataset name and where it was read from.
        time_base: declared and used step.
        scenario, problems: commonroad-io ``Scenario`` and ``PlanningProblemSet``.
        map: the lanelet network as a :class:`Map`.
        obstacles: the obstacles on the true time base.
        notes: what the reader did beyond plain conversion (one line each).
    """

    path: Path
    xml: bytes
    version: str
    benchmark_id: str
    dataset: str
    dataset_from: str
    time_base: TimeBase
    scenario: Any
    problems: Any
    map: Map
    obstacles: ObstacleSamples
    notes: tuple[str, ...] = ()

    def agents(self, t0_s: float, columns: int, first_column: int = 0) -> Tracks:
        """Obstacles as [N, columns] 10 Hz tracks; column ``first_column`` is time ``t0_s``."""
        return agent_tracks(self.obstacles, t0_s - first_column * DT_S, columns)


def read_scenario(path: str | Path) -> ScenarioInput:
    """Parse and validate one CommonRoad file (see the module docstring).

    Raises:
        SolveInputError: unreadable, not CommonRoad XML, an unsupported version, no planning
            problem, a goal or an initial state off the map, a shape it cannot use.
    """
    # lazy: commonroad-io takes ~0.7 s to import; only CommonRoad I/O needs it
    from commonroad.common.file_reader import CommonRoadFileReader
    from commonroad.common.util import FileFormat

    path = Path(path)
    if not path.is_file():
        raise SolveInputError(path, "no such file")
    try:
        xml = read_bytes(path)
    except ScenarioFormatError as e:
        raise SolveInputError(path, e.reason) from None
    head = xml[:4000].decode("utf-8", "replace")
    if "<commonRoad" not in head:
        raise SolveInputError(path, "not a CommonRoad XML file (no <commonRoad> root element)")
    ver = re.search(r'commonRoadVersion="([^"]*)"', head)
    version = ver.group(1) if ver else "missing"
    if version not in SUPPORTED_VERSIONS:
        raise SolveInputError(path, f"commonRoadVersion {version!r} is not supported "
                                    f"(supported: {', '.join(SUPPORTED_VERSIONS)})")
    if not xml.rstrip().endswith(b"</commonRoad>"):
        raise SolveInputError(path, "truncated XML (no closing </commonRoad>)")
    try:
        scenario, problems = CommonRoadFileReader(io.BytesIO(xml),
                                                  file_format=FileFormat.XML).open()
    except Exception as e:  # noqa: BLE001 - commonroad-io raises many kinds
        msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise SolveInputError(path, f"commonroad-io could not parse it ({type(e).__name__}"
                                    f"{': ' + msg if msg else ''})") from None
    if not problems.planning_problem_dict:
        raise SolveInputError(path, "no planning problem in the file (nothing to solve)")
    if not scenario.lanelet_network.lanelets:
        raise SolveInputError(path, "no lanelets: the scenario has no road to drive on")
    src = re.search(r'source="([^"]*)"', head)
    dataset, dataset_from = dataset_name(path, src.group(1) if src else "", scenario.scenario_id)
    obstacles_raw = _obstacle_rows(scenario, path)
    time_base = _time_base(obstacles_raw, float(scenario.dt), dataset)
    road = convert_map(scenario.lanelet_network, dataset, name=str(scenario.scenario_id))
    notes = []
    skipped = obstacles_raw["skipped"]
    if skipped:
        notes.append(f"obstacles without a trajectory prediction kept at their initial state "
                     f"only: {skipped}")
    cr = ScenarioInput(path=path, xml=xml, version=version,
                       benchmark_id=str(scenario.scenario_id), dataset=dataset,
                       dataset_from=dataset_from, time_base=time_base, scenario=scenario,
                       problems=problems, map=road,
                       obstacles=_samples(obstacles_raw, time_base.true_s), notes=tuple(notes))
    validate_problems(cr)
    return cr


def dataset_name(path: Path, source: str, scenario_id) -> tuple[str, str]:
    """(dataset, where it came from): folder, source attribute / file name, benchmark id."""
    for part in reversed(path.parts[:-1]):
        for name in KNOWN_DATASETS:
            if part.lower() == name.lower():
                return name, f"folder {part!r}"
    for key, name in (("highd", "highD"), ("sind", "SinD"), ("exid", "exiD")):
        if key in source.lower():
            return name, f"source attribute {source!r}"
        if key in path.name.lower():
            return name, f"file name {path.name!r}"
    country = getattr(scenario_id, "country_id", "") or ""
    map_name = getattr(scenario_id, "map_name", "") or ""
    if map_name and map_name != "Unknown" and country and country != "None":
        return f"{country}_{map_name}", f"benchmark id {str(scenario_id)!r}"
    if path.parent.name:
        return path.parent.name, f"folder {path.parent.name!r}"
    return "unknown", "nothing in the file or its path names one"


def _shape_size(shape, oid: int, path: Path) -> tuple[float, float]:
    """(length, width) of an obstacle shape: rectangle, circle (2 r square), polygon or shape
    group (their bounding box in the shape's own frame)."""
    if hasattr(shape, "radius"):
        return 2.0 * float(shape.radius), 2.0 * float(shape.radius)
    if hasattr(shape, "length") and hasattr(shape, "width"):
        return float(shape.length), float(shape.width)
    geom = getattr(shape, "shapely_object", None)
    if geom is None or geom.is_empty:
        raise SolveInputError(path, f"obstacle {oid}: unsupported shape {type(shape).__name__}")
    x0, y0, x1, y1 = geom.bounds
    return max(x1 - x0, 0.1), max(y1 - y0, 0.1)


def _obstacle_rows(scenario, path: Path) -> dict:
    """Obstacle states on the file's steps: per obstacle (id, type, size, steps, x, y, h, v)."""
    rows, skipped = [], 0
    static_ids = {o.obstacle_id for o in scenario.static_obstacles}
    for o in list(scenario.dynamic_obstacles) + list(scenario.static_obstacles):
        static = o.obstacle_id in static_ids
        states = [o.initial_state]
        traj = getattr(getattr(o, "prediction", None), "trajectory", None)
        if traj is not None:
            states += list(traj.state_list)
        elif not static:
            skipped += 1
        try:
            steps = np.array([int(s.time_step) for s in states], np.int64)
            pos = np.array([np.asarray(s.position, float)[:2] for s in states], float)
        except (AttributeError, TypeError, ValueError) as e:
            raise SolveInputError(path, f"obstacle {o.obstacle_id}: a state has no exact time "
                                        f"step and position ({e})") from None
        head = np.array([_exact(getattr(s, "orientation", None)) for s in states])
        vel = np.array([_exact(getattr(s, "velocity", None)) for s in states])
        order = np.argsort(steps, kind="stable")
        steps, pos, head, vel = steps[order], pos[order], head[order], vel[order]
        if not np.isfinite(pos).all():
            raise SolveInputError(path, f"obstacle {o.obstacle_id}: NaN/inf position")
        length, width = _shape_size(o.obstacle_shape, o.obstacle_id, path)
        name = o.obstacle_type.name
        kind = AgentType.STATIC if static else _TYPE_MAP.get(name, AgentType.STATIC
                                                             if name in _STATIC_TYPES
                                                             else AgentType.CAR)
        rows.append(dict(id=int(o.obstacle_id), type=int(kind), length=length, width=width,
                         static=static, steps=steps, pos=pos, head=head, vel=vel))
    return {"rows": rows, "skipped": skipped}


def _exact(value) -> float:
    """A state field as a float; NaN when missing or not exact (an interval)."""
    try:
        return float(value) if value is not None else np.nan
    except (TypeError, ValueError):
        return np.nan


_STATIC_TYPES = {"PARKED_VEHICLE", "CONSTRUCTION_ZONE", "ROAD_BOUNDARY", "BUILDING", "PILLAR",
                 "MEDIAN_STRIP"}


def _fill_missing(steps: np.ndarray, pos: np.ndarray, head: np.ndarray, vel: np.ndarray,
                  dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Orientation and speed where a file omits them: from the finite-difference motion."""
    if len(steps) > 1:
        t = steps * dt_s
        vx, vy = np.gradient(pos[:, 0], t), np.gradient(pos[:, 1], t)
    else:
        vx = vy = np.zeros(len(steps))
    head = np.where(np.isfinite(head), head, np.arctan2(vy, vx))
    vel = np.where(np.isfinite(vel), vel, np.hypot(vx, vy))
    return head, np.where((vel < 0) & (vel > -0.5), 0.0, vel)


def _time_base(raw: dict, declared: float, dataset: str) -> TimeBase:
    """Measure the true step from the moving obstacles; keep the declared one unless proven
    wrong (see the module docstring)."""
    rows = [r for r in raw["rows"] if not r["static"] and len(r["steps"]) > 1]
    if rows:
        s = 1 + max(int(r["steps"].max()) for r in rows)
        x, y, v = (np.zeros((len(rows), s)) for _ in range(3))
        valid = np.zeros((len(rows), s), bool)
        for i, r in enumerate(rows):
            _, vel = _fill_missing(r["steps"], r["pos"], r["head"], r["vel"], declared)
            x[i, r["steps"]], y[i, r["steps"]] = r["pos"][:, 0], r["pos"][:, 1]
            v[i, r["steps"]], valid[i, r["steps"]] = vel, True
        measured, ratio, n = measure_step(x, y, v, valid, declared)
    else:
        measured, ratio, n = None, float("nan"), 0
    if measured is not None and abs(measured - declared) > 1e-9:
        return TimeBase(declared, measured,
                        f"declared timeStepSize {declared:g} s is wrong: recorded positions "
                        f"advance {ratio:.2f} x (speed x {declared:g} s) over {n} moving "
                        f"step pairs, so the true step is {measured:g} s")
    if measured is not None:
        return TimeBase(declared, declared,
                        f"declared timeStepSize {declared:g} s confirmed by positions vs "
                        f"speeds (ratio {ratio:.2f} over {n} moving step pairs)")
    known = KNOWN_TRUE_STEP_S.get(dataset)
    if known is not None and abs(declared - 0.1) < 1e-9 and abs(known - declared) > 1e-9:
        return TimeBase(declared, known,
                        f"too few moving obstacles to measure the step ({n} pairs); the "
                        f"{dataset} conversions declare 0.1 s for {known:g} s steps "
                        f"(shared data README), so {known:g} s is used")
    why = (f"only {n} moving step pairs" if n < 10
           else f"positions vs speeds give {ratio:.2f} x the declared step, no camera step")
    return TimeBase(declared, declared,
                    f"declared timeStepSize {declared:g} s trusted (cannot be checked: {why})")


def _samples(raw: dict, dt_s: float) -> ObstacleSamples:
    """Flat samples (sorted by track, time) of the obstacles on the true time base."""
    rows = raw["rows"]
    tr, t, x, y, h, v = [], [], [], [], [], []
    last = None
    for i, r in enumerate(rows):
        head, vel = _fill_missing(r["steps"], r["pos"], r["head"], r["vel"], dt_s)
        tt = r["steps"] * dt_s
        tr.append(np.full(len(tt), i))
        t.append(tt)
        x.append(r["pos"][:, 0])
        y.append(r["pos"][:, 1])
        h.append(head)
        v.append(0.0 * vel if r["static"] else vel)
        if not r["static"]:
            last = float(tt.max()) if last is None else max(last, float(tt.max()))
    cat = (lambda a, dtype=float: np.concatenate(a).astype(dtype) if a else np.zeros(0, dtype))
    samples = Samples(track=cat(tr, np.int64), t=cat(t), x=cat(x), y=cat(y), heading=cat(h),
                      speed=cat(v))
    return ObstacleSamples(
        ids=np.array([r["id"] for r in rows], np.int64),
        agent_type=np.array([r["type"] for r in rows], np.int8),
        length=np.array([r["length"] for r in rows], float),
        width=np.array([r["width"] for r in rows], float),
        samples=samples, static=np.array([r["static"] for r in rows], bool), last_time_s=last,
        dt_s=float(dt_s))


def agent_tracks(obs: ObstacleSamples, t0_s: float, columns: int) -> Tracks:
    """Obstacles resampled to 10 Hz: column j is time ``t0_s + j * 0.1`` (invalid where an
    obstacle is not present; static obstacles valid everywhere)."""
    n = obs.ids.shape[0]
    if n == 0:
        return Tracks.empty(columns, DT_S, t0_s)
    s = obs.samples
    shifted = Samples(track=s.track, t=s.t - t0_s, x=s.x, y=s.y, heading=s.heading,
                      speed=s.speed)
    # resample works on times >= 0: shift by a whole number of columns, then cut
    lead = int(np.ceil(max(0.0, -float(shifted.t.min(initial=0.0))) / DT_S)) + 1
    shifted = Samples(track=shifted.track, t=shifted.t + lead * DT_S, x=shifted.x, y=shifted.y,
                      heading=shifted.heading, speed=shifted.speed)
    res = resample(shifted, n, max_gap_s=GAP_STEPS * obs.dt_s, dt_s=DT_S)
    dense = {k: np.zeros((n, columns)) for k in ("x", "y", "heading", "speed", "vx", "vy")}
    valid = np.zeros((n, columns), bool)
    i: Any  # a row: an int, then a numpy integer
    k: Any  # a field name, then a sample index
    for i in range(n):
        o, c, st = int(res["offset"][i]), int(res["count"][i]), int(res["start"][i]) - lead
        cols = np.arange(st, st + c)
        keep = (cols >= 0) & (cols < columns)
        for k in dense:
            dense[k][i, cols[keep]] = res[k][o:o + c][keep]
        valid[i, cols[keep]] = res["valid"][o:o + c][keep]
    for i in np.flatnonzero(obs.static):  # the initial state, at every column
        k = int(np.flatnonzero(s.track == i)[0])
        dense["x"][i], dense["y"][i], dense["heading"][i] = s.x[k], s.y[k], s.heading[k]
        dense["speed"][i] = dense["vx"][i] = dense["vy"][i] = 0.0
        valid[i] = True
    for k in dense:
        dense[k] = np.where(valid, dense[k], 0.0)
    dense["heading"] = wrap_angle(dense["heading"])
    return Tracks(ids=obs.ids.copy(), length=obs.length.copy(), width=obs.width.copy(),
                  agent_type=obs.agent_type.copy(), valid=valid, dt_s=DT_S, t0_s=float(t0_s),
                  **dense)


# ----------------------------------------------------------------------------- validation
def goal_geometries(goal) -> list:
    """shapely geometry of each goal state's position (None where a state has no position)."""
    out = []
    for st in goal.state_list:
        pos = getattr(st, "position", None)
        out.append(None if pos is None else _shapely(pos))
    return out


def _shapely(shape):
    geom = getattr(shape, "shapely_object", None)
    if geom is None and hasattr(shape, "shapes"):
        geom = shapely.union_all([_shapely(s) for s in shape.shapes])
    if geom is None:
        raise ValueError(f"unsupported goal shape {type(shape).__name__}")
    return geom


def validate_problems(cr: ScenarioInput) -> None:
    """Every planning problem's initial state and goal positions must lie on the road."""
    road = cr.map.drivable_area
    for pid, pp in cr.problems.planning_problem_dict.items():
        st = pp.initial_state
        try:
            xy = np.asarray(st.position, float)[:2]
            float(st.orientation), float(st.velocity), int(st.time_step)
        except (AttributeError, TypeError, ValueError):
            raise SolveInputError(cr.path, f"planning problem {pid}: initial state needs an "
                                           "exact position, orientation, velocity and time "
                                           "step") from None
        d = float(road.distance(shapely.Point(*xy)))
        if d > ON_ROAD_TOL_M:
            raise SolveInputError(cr.path, f"planning problem {pid}: initial state at "
                                           f"({xy[0]:.1f}, {xy[1]:.1f}) is off the map "
                                           f"({d:.1f} m from the nearest lanelet)")
        try:
            geoms = goal_geometries(pp.goal)
        except ValueError as e:
            raise SolveInputError(cr.path, f"planning problem {pid}: {e}") from None
        for k, g in enumerate(geoms):
            if g is not None and not g.intersects(road):
                c = g.centroid
                raise SolveInputError(cr.path, f"planning problem {pid}: goal region {k} "
                                               f"around ({c.x:.1f}, {c.y:.1f}) is off the map "
                                               f"({g.distance(road):.1f} m from the nearest "
                                               "lanelet)")
