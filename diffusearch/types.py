"""Core data model of diffusearch: frozen dataclasses of arrays, SI units, radians.

Shape legend used across the package:
    B  batch (candidate trajectories)       N  agents (tracks)
    T  time steps (10 Hz unless dt_s says)  S  state (see StateIdx)
    P  polyline points                      A  actions

Frames: every array here is in the map (world) frame unless a name says ``local``.
Trajectory state vectors refer to the **box centre** of a vehicle: (x, y, heading, speed).
The kinematic bicycle model in :mod:`diffusearch.dynamics` converts to and from the rear
axle internally, so callers never see rear-axle poses.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Callable

import numpy as np
import shapely

DT_S: float = 0.1  # the package's time base: 10 Hz
HISTORY_STEPS: int = 20  # 2 s of history before the current step
HORIZON_STEPS: int = 80  # 8 s of future after the current step

# Plausibility of the ego's state at the current step (checked by Scene.validate):
EGO_SPEED_MIN_MPS: float = -10.0  # reversing (a simulated ego may roll back when it brakes to a
# stop: the bicycle model has no stop clamp); faster reversing is not plausible driving
EGO_SPEED_MAX_MPS: float = 100.0  # 360 km/h: beyond it a speed is a unit or data error
# The speed field and the velocity vector must agree with the displacement of the positions
# over the last step within max(EGO_SPEED_TOL_MPS, EGO_SPEED_TOL_REL x the displacement speed).
# Generous on purpose: the recordings are noisy (on every possible ego start of the shipped
# data, 294 481 of them, the largest disagreement is under 0.4 m/s).
EGO_SPEED_TOL_MPS: float = 3.0
EGO_SPEED_TOL_REL: float = 0.3


def ego_speed_tolerance(displacement_speed_mps: float) -> float:
    """Largest allowed |speed - displacement speed| [m/s]: max(3 m/s, 30 % of the latter)."""
    return max(EGO_SPEED_TOL_MPS, EGO_SPEED_TOL_REL * abs(float(displacement_speed_mps)))


class StateIdx(enum.IntEnum):
    """Columns of a state vector ``[..., S]`` (S = 4)."""

    X = 0  # [m]
    Y = 1  # [m]
    HEADING = 2  # [rad]
    SPEED = 3  # [m/s], signed along the heading


class AgentType(enum.IntEnum):
    """Kinds of traffic participants (stored as int8 in :class:`Tracks`)."""

    CAR = 0
    TRUCK = 1
    BUS = 2
    MOTORCYCLE = 3
    BICYCLE = 4
    PEDESTRIAN = 5
    STATIC = 6

    @property
    def is_vehicle(self) -> bool:
        """Cars, trucks and buses: what can serve as an ego."""
        return self in (AgentType.CAR, AgentType.TRUCK, AgentType.BUS)


VEHICLE_TYPES = (AgentType.CAR, AgentType.TRUCK, AgentType.BUS)


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Geometry and limits of a vehicle (defaults: a mid-size car)."""

    length_m: float = 4.7
    width_m: float = 1.9
    wheelbase_m: float = 2.8
    rear_axle_to_center_m: float = 1.4  # box centre = rear axle + this along the heading
    max_accel_mps2: float = 3.0
    max_decel_mps2: float = 8.0  # positive number: the strongest braking
    max_steer_rad: float = 0.6
    max_steer_rate_radps: float = 0.7
    max_speed_mps: float = 45.0

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"VehicleParams.{f.name} must be finite and > 0, got {v}")
        if self.rear_axle_to_center_m >= self.length_m / 2:
            raise ValueError("VehicleParams.rear_axle_to_center_m must be < length_m / 2")

    @classmethod
    def from_box(cls, length_m: float, width_m: float) -> "VehicleParams":
        """Scale the default car to a recorded box (wheelbase ~ 0.6 L, as for cars and trucks)."""
        wb = 0.6 * length_m
        return cls(length_m=float(length_m), width_m=float(width_m), wheelbase_m=wb,
                   rear_axle_to_center_m=0.3 * length_m)


@dataclass(frozen=True, slots=True)
class Tracks:
    """Recorded or simulated agent states on a common time axis.

    Attributes:
        ids: [N] int64 track ids (unique).
        x, y: [N, T] box-centre position [m].
        heading: [N, T] [rad].
        speed: [N, T] [m/s] (signed along heading; >= 0 for recorded data).
        vx, vy: [N, T] velocity vector in the map frame [m/s].
        length, width: [N] box size [m].
        agent_type: [N] int8 :class:`AgentType` values.
        valid: [N, T] bool, False where the agent is not observed.
        dt_s: time step [s].
        t0_s: time of column 0 [s] (relative to the start of its recording).
    Invalid entries hold 0 (never NaN) so that vectorised code stays finite.
    """

    ids: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length: np.ndarray
    width: np.ndarray
    agent_type: np.ndarray
    valid: np.ndarray
    dt_s: float = DT_S
    t0_s: float = 0.0

    @property
    def num_agents(self) -> int:
        return int(self.ids.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.x.shape[1]) if self.x.ndim == 2 else 0

    def states(self) -> np.ndarray:
        """[N, T, 4] state array (x, y, heading, speed), see :class:`StateIdx`."""
        return np.stack([self.x, self.y, self.heading, self.speed], axis=-1)

    def boxes(self) -> np.ndarray:
        """[N, T, 5] oriented boxes (x, y, heading, length, width)."""
        n, t = self.x.shape
        return np.stack([self.x, self.y, self.heading,
                         np.broadcast_to(self.length[:, None], (n, t)),
                         np.broadcast_to(self.width[:, None], (n, t))], axis=-1)

    def select(self, rows: np.ndarray | slice | list[int]) -> "Tracks":
        """Subset of agents (rows), same time axis."""
        return dataclasses.replace(
            self, **{k: getattr(self, k)[rows] for k in _TRACK_ARRAY_FIELDS})

    def window(self, start: int, stop: int) -> "Tracks":
        """Time columns [start, stop) (padded with invalid entries past the end)."""
        t = self.num_steps
        lo, hi = max(start, 0), min(stop, t)
        out: dict[str, Any] = {}
        for k in _TRACK_TIME_FIELDS:
            a = getattr(self, k)
            pad = np.zeros((a.shape[0], stop - start), dtype=a.dtype)
            if hi > lo:
                pad[:, lo - start:hi - start] = a[:, lo:hi]
            out[k] = pad
        return dataclasses.replace(self, t0_s=self.t0_s + start * self.dt_s, **out)

    def validate(self, where: str = "Tracks") -> None:
        """Raise ValueError naming the field (and the agent) if shapes disagree or values are
        not finite; sizes must be finite and > 0."""
        for k in _TRACK_ARRAY_FIELDS:
            if not isinstance(getattr(self, k), np.ndarray):
                raise TypeError(f"{where}.{k}: must be a numpy array, got "
                                f"{type(getattr(self, k)).__name__}")
        if self.ids.ndim != 1:
            raise ValueError(f"{where}.ids: shape {self.ids.shape}, expected [N]")
        n = self.ids.shape[0]
        t = self.x.shape[1] if self.x.ndim == 2 else -1
        for k in _TRACK_TIME_FIELDS:
            a = getattr(self, k)
            if a.shape != (n, t):
                raise ValueError(f"{where}.{k}: shape {a.shape}, expected {(n, t)}")
            if a.dtype != bool and not np.all(np.isfinite(a)):
                i, j = (int(v[0]) for v in np.nonzero(~np.isfinite(a)))
                raise ValueError(f"{where}.{k}: contains NaN or inf ({self._agent(i)}, "
                                 f"step {j}: {a[i, j]})")
        for k in ("length", "width", "agent_type"):
            a = getattr(self, k)
            if a.shape != (n,):
                raise ValueError(f"{where}.{k}: shape {a.shape}, expected {(n,)}")
        for k in ("length", "width"):
            a = getattr(self, k)
            bad = ~(np.isfinite(a) & (a > 0))
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(f"{where}.{k}: length and width must be finite and > 0; "
                                 f"{self._agent(i)} has {k} {a[i]}")
        if len(np.unique(self.ids)) != n:
            raise ValueError(f"{where}.ids: not unique")
        dt = self.dt_s
        if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating, np.integer)) \
                or not np.isfinite(dt) or dt <= 0:
            raise ValueError(f"{where}.dt_s: must be a finite number > 0, got {dt!r}")

    def _agent(self, row: int) -> str:
        """'agent id <id> (row <row>)' for error messages."""
        return f"agent id {int(self.ids[row])} (row {row})"

    @classmethod
    def empty(cls, num_steps: int, dt_s: float = DT_S, t0_s: float = 0.0) -> "Tracks":
        z = np.zeros((0, num_steps))
        return cls(ids=np.zeros(0, np.int64), x=z, y=z, heading=z, speed=z, vx=z, vy=z,
                   length=np.zeros(0), width=np.zeros(0), agent_type=np.zeros(0, np.int8),
                   valid=np.zeros((0, num_steps), bool), dt_s=dt_s, t0_s=t0_s)

    @classmethod
    def concat(cls, parts: list["Tracks"]) -> "Tracks":
        """Stack agents of tracks that share a time axis."""
        if not parts:
            raise ValueError("Tracks.concat: nothing to concatenate")
        first = parts[0]
        kw: dict[str, Any] = {k: np.concatenate([getattr(p, k) for p in parts])
                              for k in _TRACK_ARRAY_FIELDS}
        return dataclasses.replace(first, **kw)


_TRACK_TIME_FIELDS = ("x", "y", "heading", "speed", "vx", "vy", "valid")
_TRACK_ARRAY_FIELDS = ("ids", "length", "width", "agent_type") + _TRACK_TIME_FIELDS


@dataclass(frozen=True, slots=True)
class Lane:
    """One lane (a CommonRoad lanelet): polylines in driving direction, graph links by lane id."""

    id: int
    centerline: np.ndarray  # [P, 2]
    left: np.ndarray  # [P, 2] left boundary
    right: np.ndarray  # [P, 2] right boundary
    successors: tuple[int, ...] = ()
    predecessors: tuple[int, ...] = ()
    adjacent_left: int | None = None  # same driving direction only
    adjacent_right: int | None = None
    speed_limit_mps: float | None = None
    in_intersection: bool = False

    @property
    def length_m(self) -> float:
        d = np.diff(self.centerline, axis=0)
        return float(np.hypot(d[:, 0], d[:, 1]).sum())

    def heading_error(self, xy: np.ndarray | tuple[float, float], heading: float) -> float:
        """|heading - lane direction| [rad] in [0, pi], the direction taken at the centreline
        point nearest to ``xy`` (central difference)."""
        c = self.centerline
        k = int(np.argmin(np.hypot(*(c - np.asarray(xy)[:2]).T)))
        d = c[min(k + 1, len(c) - 1)] - c[max(k - 1, 0)]
        return abs(float(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - heading)))))

    def polygon(self):
        """shapely Polygon of the lane area (left boundary then reversed right)."""
        ring = np.concatenate([self.left, self.right[::-1]], axis=0)
        poly = shapely.Polygon(ring)
        return poly if poly.is_valid else shapely.make_valid(poly).buffer(0)


@dataclass(frozen=True)
class EsdfGrid:
    """Signed distance to the drivable-area boundary on a regular grid.

    values[i, j] is the signed distance [m] at (origin_x + j * res, origin_y + i * res):
    negative inside the drivable area, positive outside (the cost C of eq:guidance_drivable
    is ``max(values, 0)``).
    """

    origin_xy: np.ndarray  # [2] position of values[0, 0]
    resolution_m: float
    values: np.ndarray  # [H, W] float32

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Vectorised bilinear lookup at points ``[..., 2]`` -> ``[...]`` (clamped at the border)."""
        h, w = self.values.shape
        g = (np.asarray(xy, dtype=np.float64) - self.origin_xy) / self.resolution_m
        gx = np.clip(g[..., 0], 0.0, w - 1.000001)
        gy = np.clip(g[..., 1], 0.0, h - 1.000001)
        j0 = np.floor(gx).astype(np.int64)
        i0 = np.floor(gy).astype(np.int64)
        fx, fy = gx - j0, gy - i0
        v = self.values
        return ((1 - fy) * ((1 - fx) * v[i0, j0] + fx * v[i0, j0 + 1])
                + fy * ((1 - fx) * v[i0 + 1, j0] + fx * v[i0 + 1, j0 + 1]))

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the grid [m]."""
        h, w = self.values.shape
        x0, y0 = self.origin_xy
        return (x0, x0 + (w - 1) * self.resolution_m, y0, y0 + (h - 1) * self.resolution_m)


@dataclass(frozen=True)
class DirectionGrid:
    """Lane driving direction on a regular grid (the layout of :class:`EsdfGrid`).

    values[i, j] is the mean unit direction [2] of the lanes covering the point
    (origin_x + j * res, origin_y + i * res); (0, 0) off the lanes and where the covering lanes
    disagree (an intersection's crossing connectors, the border between opposite lanes).
    """

    origin_xy: np.ndarray  # [2] position of values[0, 0]
    resolution_m: float
    values: np.ndarray  # [H, W, 2] float32


@dataclass(frozen=True)
class Map:
    """Lane graph and drivable area.

    ``drivable_area`` is one shapely geometry (the union of all lane polygons unless the
    source provides more). Derived data (ESDF grids, lane polygons and queries) lives in
    :mod:`diffusearch.map_index`.
    """

    lanes: dict[int, Lane]
    drivable_area: Any  # shapely (Multi)Polygon
    name: str = ""

    def validate(self) -> None:
        for i, ln in self.lanes.items():
            if i != ln.id:
                raise ValueError(f"Map.lanes[{i}]: key differs from lane id {ln.id}")
            for k in ("centerline", "left", "right"):
                a = getattr(ln, k)
                if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 2 or not np.all(np.isfinite(a)):
                    raise ValueError(f"lane {i}.{k}: needs a finite [P>=2, 2] polyline")
            for j in ln.successors + ln.predecessors:
                if j not in self.lanes:
                    raise ValueError(f"lane {i}: links to unknown lane {j}")


@dataclass(frozen=True, slots=True)
class Scene:
    """What the planner sees at one instant (nuPlan-style).

    ``agents`` and ``ego`` share one time axis; column ``current`` is the present. The ego's
    columns before it are its history, the ones after it its recorded future (the expert).
    ``agents`` never contains the ego's own track.
    """

    map: Map
    agents: Tracks  # [N, T]
    ego: Tracks  # [1, T]
    current: int
    route: tuple[int, ...] = ()  # lane ids the ego should follow, in order
    goal_xy: np.ndarray | None = None  # [2] optional goal position
    vehicle: VehicleParams = VehicleParams()
    name: str = ""
    dataset: str = "synthetic"

    @property
    def dt_s(self) -> float:
        return self.ego.dt_s

    @property
    def ego_state(self) -> np.ndarray:
        """[4] current ego state (x, y, heading, speed)."""
        return self.ego.states()[0, self.current]

    def ego_history(self, steps: int = HISTORY_STEPS) -> np.ndarray:
        """[steps + 1, 4] ego states up to and including the present (padded by repetition)."""
        s = self.ego.states()[0]
        idx = np.clip(np.arange(self.current - steps, self.current + 1), 0, None)
        return s[idx]

    def expert(self, steps: int = HORIZON_STEPS) -> tuple[np.ndarray, np.ndarray]:
        """Recorded ego future: ([steps, 4] states, [steps] validity)."""
        w = self.ego.window(self.current + 1, self.current + 1 + steps)
        return w.states()[0], w.valid[0]

    def agents_future(self, steps: int = HORIZON_STEPS) -> Tracks:
        """Recorded agents over the next ``steps`` (ground truth; planners must not use it)."""
        return self.agents.window(self.current + 1, self.current + 1 + steps)

    def validate(self) -> None:
        """Raise ValueError with the field and reason for malformed scenes (TypeError for a
        field of the wrong type).

        Besides shapes and finite values, the ego's current state must be plausible: its
        ``speed`` in [EGO_SPEED_MIN_MPS, EGO_SPEED_MAX_MPS] (-10 .. 100 m/s), and, when the
        ego is also observed one step earlier, its ``speed`` field and the norm of ``vx, vy``
        must each agree with the displacement of its positions over that step within
        :func:`ego_speed_tolerance` (max(3 m/s, 30 %)). The positions are taken as the truth:
        the diffusion proposal reads the position and velocity history, the refiners and the
        constant-velocity proposal the speed field, so a scene where they disagree would be
        planned from two different states.
        """
        where = f"Scene({self.name})"
        for k, typ in (("map", Map), ("agents", Tracks), ("ego", Tracks)):
            if not isinstance(getattr(self, k), typ):
                raise TypeError(f"{where}.{k}: must be a diffusearch.types.{typ.__name__}, "
                                f"got {type(getattr(self, k)).__name__}")
        if isinstance(self.current, bool) or not isinstance(self.current, (int, np.integer)):
            raise TypeError(f"{where}.current: must be an int, got {type(self.current).__name__}")
        self.agents.validate(f"{where}.agents")
        self.ego.validate(f"{where}.ego")
        if self.ego.num_agents != 1:
            raise ValueError(f"{where}.ego: needs exactly 1 track")
        if self.agents.num_agents and self.agents.num_steps != self.ego.num_steps:
            raise ValueError(f"{where}: agents and ego time axes differ")
        if not 0 <= self.current < self.ego.num_steps:
            raise ValueError(f"{where}.current={self.current} outside the time axis")
        if not self.ego.valid[0, self.current]:
            raise ValueError(f"{where}: ego not observed at the current step")
        self._validate_ego_speed(where)
        for lid in self.route:
            if lid not in self.map.lanes:
                raise ValueError(f"{where}.route: unknown lane {lid}")

    def _validate_ego_speed(self, where: str) -> None:
        """The ego's current speed: plausible, and consistent with its last displacement."""
        e, k = self.ego, self.current
        v = float(e.speed[0, k])
        if not EGO_SPEED_MIN_MPS <= v <= EGO_SPEED_MAX_MPS:
            raise ValueError(f"{where}.ego.speed: {v:g} m/s at the current step ({k}) is "
                             f"impossible (allowed {EGO_SPEED_MIN_MPS:g} .. "
                             f"{EGO_SPEED_MAX_MPS:g} m/s)")
        if k == 0 or not e.valid[0, k - 1]:
            return  # no previous position to compare with
        moved = float(np.hypot(e.x[0, k] - e.x[0, k - 1], e.y[0, k] - e.y[0, k - 1]))
        d = moved / e.dt_s
        tol = ego_speed_tolerance(d)
        for name, value in (("speed", abs(v)), ("vx, vy", float(np.hypot(e.vx[0, k],
                                                                           e.vy[0, k])))):
            if abs(value - d) > tol:
                raise ValueError(
                    f"{where}.ego.{name}: {value:.2f} m/s at the current step ({k}) disagrees "
                    f"with the positions, which moved {moved:.2f} m over the last step "
                    f"({d:.2f} m/s); allowed difference max({EGO_SPEED_TOL_MPS:g} m/s, "
                    f"{EGO_SPEED_TOL_REL:.0%}) = {tol:.2f} m/s")


def check_scene_type(obj: Any, where: str = "Planner.plan") -> "Scene":
    """``obj`` if it is a :class:`Scene`, else a TypeError saying what was passed instead
    (a dict, None, a path...). Call it before ``obj.validate()`` on caller input."""
    if isinstance(obj, Scene):
        return obj
    hint = ""
    if isinstance(obj, (str, bytes)) or hasattr(obj, "__fspath__"):
        hint = " (a path? load scenes with diffusearch.data.load_scenes)"
    elif isinstance(obj, dict):
        hint = " (build a Scene, e.g. diffusearch.synthetic.make_scenario)"
    raise TypeError(f"{where}: scene must be a diffusearch.types.Scene, got "
                    f"{type(obj).__name__}{hint}")


@dataclass(frozen=True)
class Recording:
    """A stitched log of one drone recording, from which many scenes (ego, start) are drawn."""

    id: str
    dataset: str  # "highD" | "SinD" | "exiD" | "synthetic"
    map: Map
    tracks: Tracks  # [N, T] all agents at 10 Hz
    source_files: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()  # what the loader repaired


# Extension-point aliases (see STYLE.md, principle 3)
TransitionFn = Callable[..., Any]
CostFn = Callable[..., Any]


# ----------------------------------------------------------------------------- planning I/O
@dataclass(frozen=True)
class Prediction:
    """A joint prediction (the diffusion proposal): the ego plan and the agents' futures.

    All in the map frame, steps 1..T after the scene's current step at ``dt_s``.
    """

    ego: np.ndarray  # [T, 4] ego centre states (x, y, heading, speed)
    agents: np.ndarray  # [M, T, 4] predicted agent centre states
    agent_ids: np.ndarray  # [M] track ids (from Scene.agents.ids)
    agent_size: np.ndarray  # [M, 2] (length, width) [m]
    agent_type: np.ndarray  # [M] int8 AgentType
    agent_valid: np.ndarray  # [M, T] bool
    dt_s: float = DT_S
    source: str = ""  # "model", "expert", "constant_velocity", ...

    def agent_boxes(self) -> np.ndarray:
        """[M, T, 5] predicted agent boxes."""
        m, t = self.agents.shape[:2]
        size = np.broadcast_to(self.agent_size[:, None, :], (m, t, 2))
        return np.concatenate([self.agents[..., :3], size], axis=-1)


@dataclass(frozen=True)
class PlanningContext:
    """Everything an objective needs about the world, in the map frame (numpy).

    Built once per planning call by :func:`diffusearch.objectives.planning_context` and
    shared by guidance, the MCTS reward and the CasADi cost.
    """

    ego_state0: np.ndarray  # [4] current ego centre state
    vehicle: VehicleParams
    agent_boxes: np.ndarray  # [M, T, 5] predicted agent boxes at steps 1..T
    agent_valid: np.ndarray  # [M, T] bool
    esdf: EsdfGrid  # drivable-area signed distance around the ego
    speed_limit_mps: float  # limit on the ego's route here
    route_centerline: np.ndarray  # [P, 2] centre polyline of the ego's route lanes
    dt_s: float = DT_S
    lane_direction: DirectionGrid | None = None  # the map's lane directions (whole map)
    scene: Scene | None = None  # the source scene (for user objectives; may be None)


@dataclass(frozen=True)
class Budget:
    """Compute budget of a refiner: a number of simulations and/or a wall-clock deadline."""

    simulations: int | None = 256
    deadline_s: float | None = None

    def __post_init__(self):
        s, d = self.simulations, self.deadline_s
        if s is not None:
            if isinstance(s, bool) or not isinstance(s, (int, np.integer)):
                raise TypeError(f"Budget.simulations: must be None or an int >= 1, got "
                                f"{type(s).__name__} {s!r}")
            if s < 1:
                raise ValueError(f"Budget.simulations: must be None or an int >= 1, got {s}")
        if d is not None:
            if isinstance(d, bool) or not isinstance(d, (int, float, np.integer, np.floating)):
                raise TypeError(f"Budget.deadline_s: must be None or a finite number of seconds "
                                f"> 0, got {type(d).__name__} {d!r}")
            if not (np.isfinite(d) and d > 0):
                raise ValueError(f"Budget.deadline_s: must be None or a finite number of seconds "
                                 f"> 0, got {d}")


class RefineStatus(enum.Enum):
    """How a refinement ended (:attr:`Refinement.status`).

    OK: the refiner ran and returns its own result (better than the proposal on its objective).
    KEPT_PROPOSAL: the refiner ran and found nothing better: the plan is the proposal (or, for
        the MCTS, possibly the proposal's bicycle replay).
    SKIPPED: no refinement was attempted: the proposal is the plan (the identity refiner, a
        proposal whose objective is already 0, a planner deadline with no time left to refine).
    FAILED: the refiner could not refine (an error, a solver that did not converge or ran out
        of time); ``message`` says why. The plan is the proposal or what the refiner fell back
        on (see the refiner's docstring).
    """

    OK = "ok"
    KEPT_PROPOSAL = "kept_proposal"
    SKIPPED = "skipped"
    FAILED = "failed"


_EMPTY: Mapping[str, Any] = MappingProxyType({})


def _readonly(mapping: Mapping | None) -> Mapping:
    """A read-only copy of ``mapping`` (the empty proxy for None or an empty one)."""
    if not mapping:
        return _EMPTY
    return MappingProxyType(dict(mapping))


def _plain(value: Any) -> Any:
    """``value`` with every read-only mapping in it (nested too) as a dict (pickle and deepcopy
    cannot copy a ``MappingProxyType``)."""
    if isinstance(value, MappingProxyType):
        return {k: _plain(v) for k, v in value.items()}
    return value


class _ReadOnlyMappings:
    """Pickling (and deepcopy) of a frozen dataclass whose mappings are read-only proxies:
    rebuilt through ``__init__``, which makes them read-only again."""

    def __reduce__(self):
        return (type(self), tuple(_plain(getattr(self, f.name))
                                  for f in dataclasses.fields(self)))


@dataclass(frozen=True)
class Refinement(_ReadOnlyMappings):
    """What a refiner returns: the refined ego plan, its actions and typed diagnostics.

    Attributes:
        trajectory: [T, 4] refined ego centre states, steps 1..T.
        actions: [T, 2] (acceleration, steering) that produce it.
        reward: the shared objective's MCTS reward of ``trajectory`` (<= 0); NaN: not scored.
        breakdown: {objective: unweighted cost} of ``trajectory`` (empty: not reported).
        time_s: wall time of the ``refine`` call [s].
        status: how it ended (:class:`RefineStatus`).
        message: why it failed or what it did instead (free text; "" when nothing to say).
        extras: refiner-specific diagnostics (keys documented in each refiner's ``refine``).
    Mappings are stored read-only. Refiners do not brake: the planner's emergency-brake stage
    follows them.
    """

    trajectory: np.ndarray
    actions: np.ndarray
    reward: float = float("nan")
    breakdown: Mapping[str, float] = field(default_factory=lambda: _EMPTY)
    time_s: float = 0.0
    status: RefineStatus = RefineStatus.OK
    message: str = ""
    extras: Mapping[str, object] = field(default_factory=lambda: _EMPTY)

    def __post_init__(self):
        if not isinstance(self.status, RefineStatus):
            raise TypeError(f"Refinement.status: must be a RefineStatus, got {self.status!r}")
        object.__setattr__(self, "breakdown", _readonly(self.breakdown))
        object.__setattr__(self, "extras", _readonly(self.extras))

    @property
    def failed(self) -> bool:
        """``status is RefineStatus.FAILED``."""
        return self.status is RefineStatus.FAILED


@dataclass(frozen=True)
class Plan(_ReadOnlyMappings):
    """Output of a planning cycle.

    Attributes:
        initial: [T, 4] the ego proposal the plan started from.
        trajectory: [T, 4] the executed plan: what the planner commits to (the tracker follows
            it in closed loop).
        prediction: the joint prediction (None for planners without one).
        timings_s: {stage: wall time [s]} in stage order (``Planner``: proposal, context,
            refine, emergency_brake; empty for planners without stages).
        time_s: wall time of the whole cycle [s] (NaN: not measured).
        emergency_brake: the plan is a braking manoeuvre that replaced the planner's plan.
        reward: the shared objective's MCTS reward of ``trajectory`` (NaN: not scored).
        breakdown: {objective: unweighted cost} of ``trajectory`` (empty: not scored).
        proposal_source: where ``initial`` came from ("model", "constant_velocity", "log",
            ... ; "+route" when a route prior replaced the diffusion proposal).
        refinement: the refiner's result (None for planners without a refiner).
        extras: planner-specific diagnostics (e.g. PDM-Closed's ``scores``, ``best``,
            ``target_speed_mps``; documented by each planner).
    Mappings are stored read-only.
    """

    initial: np.ndarray
    trajectory: np.ndarray
    prediction: Prediction | None = None
    timings_s: Mapping[str, float] = field(default_factory=lambda: _EMPTY)
    time_s: float = float("nan")
    emergency_brake: bool = False
    reward: float = float("nan")
    breakdown: Mapping[str, float] = field(default_factory=lambda: _EMPTY)
    proposal_source: str = ""
    refinement: Refinement | None = None
    extras: Mapping[str, object] = field(default_factory=lambda: _EMPTY)

    def __post_init__(self):
        for name in ("timings_s", "breakdown", "extras"):
            object.__setattr__(self, name, _readonly(getattr(self, name)))


@dataclass(frozen=True)
class Rollout:
    """A finished closed-loop simulation: what the metrics score and the renderer draws.

    Index 0 of every time axis is the simulation start (the scene's current step).
    """

    scene_name: str
    dataset: str
    map: Map
    vehicle: VehicleParams
    ego: np.ndarray  # [T, 4] executed ego centre states
    ego_accel: np.ndarray  # [T] executed longitudinal acceleration [m/s^2]
    ego_steer: np.ndarray  # [T] executed steering angle [rad]
    agents: Tracks  # [N, T] agents as simulated (log replay or IDM)
    expert: np.ndarray  # [T, 4] logged ego over the same span
    expert_valid: np.ndarray  # [T] bool
    route: tuple[int, ...] = ()
    dt_s: float = DT_S
    plans: np.ndarray | None = None  # [T, H, 4] the planner's trajectory at each step
    info: dict = field(default_factory=dict)  # planner, agent mode, seed, runtimes, errors
