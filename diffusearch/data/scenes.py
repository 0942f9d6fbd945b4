"""Scenes from recordings: an ego is a recorded vehicle, its recorded future the expert.

For every car / truck / bus observed without a break for at least ``history + 1 + future``
steps (2 s + 8 s), a scene starts every ``stride_s`` seconds of its track. The scene's time axis
runs from ``current - history`` to ``current + max_future_steps`` (cut at the recording end), so
a 15 s closed loop with an 8 s horizon fits when the recording allows. The ego's own track is
removed from the agents; agents are kept if they come within ``radius_m`` of the ego at some
step of the window. The route is the lane sequence the recorded ego path is map-matched to,
extended ahead along successors. (The files' planning-problem vehicle is never the ego: see
``/work/shared/data/commonroad/README.md``.)
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from diffusearch.data.loader import load_recordings
from diffusearch.data.paths import default_data_dir
from diffusearch.data.route import match_route
from diffusearch.data.splits import split_of
from diffusearch.data.stitch import PackedRecording
from diffusearch.data.packed import PackedTracks
from diffusearch.types import HISTORY_STEPS, HORIZON_STEPS, VEHICLE_TYPES, Recording, Scene, VehicleParams


MIN_TRAVEL_M = 5.0  # an ego must move this far over its 10 s (history + future)


@dataclass(frozen=True)
class SceneSpec:
    """Where a scene is cut: recording, ego track row and current step (recording axis)."""

    recording: str
    row: int
    ego_id: int
    current: int


def _valid_runs(tracks: PackedTracks, row: int) -> list[tuple[int, int]]:
    """Maximal [start, stop) runs of valid steps of one track (recording steps)."""
    o, c, s = int(tracks.offset[row]), int(tracks.count[row]), int(tracks.start[row])
    v = np.r_[False, tracks.valid[o:o + c], False].astype(np.int8)
    d = np.diff(v)
    return [(s + int(a), s + int(b)) for a, b in zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0])]


def scene_specs(rec: PackedRecording, future_steps: int = HORIZON_STEPS,
                history_steps: int = HISTORY_STEPS, stride_s: float = 5.0,
                min_travel_m: float = MIN_TRAVEL_M) -> list[SceneSpec]:
    """Every (ego, current step) of a recording with full history and ``future_steps``.

    Egos are cars, trucks and buses; a start is kept if the ego travels at least
    ``min_travel_m`` over history + future (drops parked vehicles; 0 keeps all).
    """
    tr = rec.tracks
    stride = max(1, int(round(stride_s / tr.dt_s)))
    need = history_steps + 1 + future_steps
    vehicle = np.isin(tr.agent_type, [int(t) for t in VEHICLE_TYPES]) & (tr.count >= need)
    out = []
    for row in np.nonzero(vehicle)[0]:
        o, c, s0 = int(tr.offset[row]), int(tr.count[row]), int(tr.start[row])
        step = np.hypot(np.diff(tr.x[o:o + c]), np.diff(tr.y[o:o + c]))
        arc = np.r_[0.0, np.cumsum(step)]  # [c] path length along the run [m]
        for a, b in _valid_runs(tr, int(row)):
            cur = np.arange(a + history_steps, b - future_steps, stride)
            if cur.size == 0:
                continue
            travel = arc[cur + future_steps - s0] - arc[cur - history_steps - s0]
            out += [SceneSpec(rec.id, int(row), int(tr.ids[row]), int(k))
                    for k in cur[travel >= min_travel_m]]
    return out


def build_scene(rec: PackedRecording, spec: SceneSpec, max_future_steps: int = 230,
                history_steps: int = HISTORY_STEPS, radius_m: float = 80.0,
                route_ahead_m: float = 200.0) -> Scene:
    """Cut one :class:`Scene` out of a packed recording (see the module docstring)."""
    tr = rec.tracks
    lo = spec.current - history_steps
    hi = min(spec.current + 1 + max_future_steps, tr.num_steps)
    ego = tr.window(lo, hi, np.array([spec.row]))
    overlap = (tr.start < hi) & (tr.stop > lo)
    overlap[spec.row] = False
    cand = np.nonzero(overlap)[0]
    agents = tr.window(lo, hi, cand)
    both = agents.valid & ego.valid
    d2 = (agents.x - ego.x) ** 2 + (agents.y - ego.y) ** 2
    near = np.any(both & (d2 <= radius_m**2), axis=1)
    agents = agents.select(np.nonzero(near)[0])
    cur = spec.current - lo
    route = match_route(rec.map, ego.states()[0], ego.valid[0], ahead_m=route_ahead_m)
    return Scene(map=rec.map, agents=agents, ego=ego, current=cur, route=route,
                 vehicle=VehicleParams.from_box(float(tr.length[spec.row]), float(tr.width[spec.row])),
                 name=f"{rec.id}/ego{spec.ego_id}/t{spec.current}", dataset=rec.dataset)


def draw_scenes(recording: Recording | PackedRecording, future_steps: int = HORIZON_STEPS,
                max_future_steps: int = 230, history_steps: int = HISTORY_STEPS,
                stride_s: float = 5.0, radius_m: float = 80.0, route_ahead_m: float = 200.0,
                max_scenes: int | None = None, seed: int = 0,
                min_travel_m: float = MIN_TRAVEL_M) -> list[Scene]:
    """All scenes of one recording (ego visible >= history + 1 + future steps).

    Args:
        recording: a dense :class:`Recording` or a :class:`PackedRecording`.
        future_steps: future the ego must be observed for (expert length, 80 = 8 s).
        max_future_steps: time axis kept after the current step when the recording allows.
        stride_s: spacing of start times along one ego track [s].
        radius_m: keep agents that come this close to the ego at some step.
        max_scenes: draw at most this many (uniformly, by ``seed``).
        min_travel_m: drop starts where the ego moves less than this over its 10 s.
    """
    rec = recording if isinstance(recording, PackedRecording) else _pack(recording)
    specs = scene_specs(rec, future_steps, history_steps, stride_s, min_travel_m)
    if max_scenes is not None and len(specs) > max_scenes:
        pick = np.sort(np.random.default_rng(seed).choice(len(specs), max_scenes, replace=False))
        specs = [specs[i] for i in pick]
    return [build_scene(rec, s, max_future_steps, history_steps, radius_m, route_ahead_m)
            for s in specs]


def _pack(recording: Recording) -> PackedRecording:
    return PackedRecording(id=recording.id, dataset=recording.dataset, map=recording.map,
                           tracks=PackedTracks.from_tracks(recording.tracks),
                           source_files=recording.source_files, notes=recording.notes)


def _warn_skipped(failures, n_files: int, data_dir, show: int = 20) -> None:
    """One warning naming the files the scan skipped and why."""
    lines = [f"{f.path}: {f.reason}" for f in failures[:show]]
    if len(failures) > show:
        lines.append(f"... and {len(failures) - show} more (see load_recordings().failures)")
    msg = (f"load_scenes: skipped {len(failures)} of {n_files} files under "
           f"{default_data_dir(data_dir)} (unusable):\n  " + "\n  ".join(lines))
    warnings.warn(msg, UserWarning, stacklevel=3)


def load_scenes(split: str | None = "val", datasets=None, data_dir=None,
                max_scenes: int | None = None, future_steps: int = HORIZON_STEPS,
                max_future_steps: int = 230, seed: int = 0, stride_s: float = 5.0,
                radius_m: float = 80.0, min_travel_m: float = MIN_TRAVEL_M, cache: bool = True,
                progress: bool = False) -> list[Scene]:
    """Scenes of the real recordings (fast after the first call: the recordings are cached).

    Args:
        split: "train", "val", or None for both (whole recordings, see
            :func:`diffusearch.data.splits.split_of`).
        datasets: e.g. ``["highD", "SinD"]`` (default all three).
        max_scenes: at most this many, drawn uniformly over all eligible (ego, start) pairs
            with ``seed``; the order is deterministic (dataset, recording, current, ego).
        future_steps, max_future_steps, stride_s, radius_m, min_travel_m: see
            :func:`draw_scenes`.
    Returns:
        Scenes with ``dataset`` in {"highD", "SinD", "exiD"} and unique names.
    Raises:
        FileNotFoundError: the data folder (or a ``datasets`` sub-folder) is missing or holds no
            CommonRoad file.
    Warns:
        UserWarning naming every skipped (unusable) file and the reason.
    """
    if split not in (None, "train", "val"):
        raise ValueError(f"split must be 'train', 'val' or None, got {split!r}")
    res = load_recordings(data_dir=data_dir, datasets=datasets, cache=cache, progress=progress)
    if res.failures:
        _warn_skipped(res.failures, res.files, data_dir)
    recs = sorted((r for r in res.packed if split is None or split_of(r.id) == split),
                  key=lambda r: (r.dataset, r.id))
    specs = [(r, s) for r in recs
             for s in scene_specs(r, future_steps, stride_s=stride_s, min_travel_m=min_travel_m)]
    if max_scenes is not None and len(specs) > max_scenes:
        pick = np.sort(np.random.default_rng(seed).choice(len(specs), max_scenes, replace=False))
        specs = [specs[i] for i in pick]
    return [build_scene(r, s, max_future_steps, radius_m=radius_m) for r, s in specs]
