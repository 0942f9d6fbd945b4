"""Stitch the windows of one drone recording into one 10 Hz log (:class:`PackedRecording`).

Steps (each one logged into ``notes``):
1. measure every window's true time step (:func:`~diffusearch.data.timebase.measure_step`);
2. place windows on one clock: window k+1 starts where window k ends plus the seam gap measured
   from the obstacles present at both ends (distance / speed; one raw camera frame on these
   files), else at its file-name frame times the step;
3. join samples by obstacle id, but split a track (new id) where two consecutive samples are
   physically implausible (jump > 1.2 x speed x gap + 3 m, a gap > 1.6 steps, or a size/type
   change);
4. resample to 10 Hz (:func:`~diffusearch.data.timebase.resample`).
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from diffusearch.data.commonroad import RawWindow
from diffusearch.data.packed import PackedTracks
from diffusearch.data.timebase import MIN_SPEED_MPS, Samples, measure_step, resample
from diffusearch.types import DT_S, Map, Recording

JUMP_SLACK_M = 3.0  # a joined pair may be this much farther apart than its speed allows
SPEED_SLACK = 1.2
GAP_STEPS = 1.6  # consecutive samples farther apart (in true steps) start a new track
SPLIT_ID_BASE = 10_000_000  # split segment s of track id i gets id i + s * SPLIT_ID_BASE


@dataclass(frozen=True)
class PackedRecording:
    """A stitched recording with compact tracks (materialise with :meth:`to_recording`)."""

    id: str
    dataset: str
    map: Map
    tracks: PackedTracks
    source_files: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    info: dict = field(default_factory=dict)  # numbers for docs/DATA.md (json-serialisable)

    def to_recording(self) -> Recording:
        """The :class:`~diffusearch.types.Recording` with dense [N, T] tracks."""
        return Recording(id=self.id, dataset=self.dataset, map=self.map,
                         tracks=self.tracks.to_tracks(), source_files=self.source_files,
                         notes=self.notes)


def _window_steps(windows: list[RawWindow]) -> tuple[list[float], list[str], dict]:
    """True step per window and notes on the repair."""
    measured = [measure_step(w.x, w.y, w.speed, w.valid, w.dt_declared_s) for w in windows]
    known = [m[0] for m in measured if m[0] is not None]
    majority = Counter(known).most_common(1)[0][0] if known else None
    steps, notes = [], []
    fixed = undetermined = 0
    for w, (dt, _, _) in zip(windows, measured):
        use = dt if dt is not None else (majority if majority is not None else w.dt_declared_s)
        undetermined += dt is None
        fixed += abs(use - w.dt_declared_s) > 1e-9
        steps.append(use)
    ratios = [m[1] for m in measured if np.isfinite(m[1])]
    decl = sorted({w.dt_declared_s for w in windows})
    true = sorted(set(steps))
    ratio_txt = f"{np.median(ratios):.3f}" if ratios else "n/a"
    if fixed:
        notes.append(f"time base: declared step {decl} s but positions advance {ratio_txt} x "
                     f"speed x declared step; used true step {true} s in {fixed}/{len(windows)} "
                     f"windows")
    else:
        notes.append(f"time base: declared step {decl} s confirmed by positions vs speeds "
                     f"(ratio {ratio_txt})")
    if undetermined:
        notes.append(f"time base: {undetermined} windows had too few moving obstacles to "
                     f"measure; used the recording's majority step")
    info = {"dt_declared_s": decl, "dt_true_s": true,
            "step_ratio": float(np.median(ratios)) if ratios else None,
            "windows_retimed": fixed}
    return steps, notes, info


def _seam_gap(a: RawWindow, b: RawWindow, max_gap_s: float) -> float | None:
    """Time between a's last step and b's first [s], from the moving obstacles present at both
    ends: median of distance / speed over the pairs whose value is in [0, max_gap_s] (a reused
    id or a jump gives an outlier, which is ignored); None without such a pair."""
    ia = {int(i): r for r, i in enumerate(a.ids) if a.valid[r, -1]}
    pairs = [(ia[int(i)], r) for r, i in enumerate(b.ids) if int(i) in ia and b.valid[r, 0]]
    if not pairs:
        return None
    ra, rb = np.array(pairs).T
    d = np.hypot(b.x[rb, 0] - a.x[ra, -1], b.y[rb, 0] - a.y[ra, -1])
    v = 0.5 * (a.speed[ra, -1] + b.speed[rb, 0])
    moving = v > MIN_SPEED_MPS
    g = d[moving] / v[moving]
    g = g[g <= max_gap_s]
    return float(np.median(g)) if g.size else None


def _window_times(windows: list[RawWindow], steps: list[float]):
    """Start time [s] of each window on the recording clock, and seam notes."""
    starts = [windows[0].first_frame * steps[0]]
    measured_gaps, nominal = [], 0
    for k in range(1, len(windows)):
        a, b = windows[k - 1], windows[k]
        end_a = starts[-1] + (a.x.shape[1] - 1) * steps[k - 1]
        by_name = b.first_frame * steps[k]
        gap = _seam_gap(a, b, max_gap_s=steps[k])
        if gap is not None and abs(end_a + gap - by_name) < 2 * steps[k]:
            starts.append(end_a + gap)
            measured_gaps.append(gap)
        else:
            starts.append(max(by_name, end_a + 1e-3))
            nominal += 1
    return starts, measured_gaps, nominal


def stitch(windows: list[RawWindow]) -> PackedRecording:
    """Stitch windows of one recording (any order) into a 10 Hz :class:`PackedRecording`."""
    windows = sorted(windows, key=lambda w: w.first_frame)
    rec_id, dataset = windows[0].recording_id, windows[0].dataset
    steps, notes, info = _window_steps(windows)
    starts, gaps, nominal = _window_times(windows, steps)
    # 1. flat samples keyed by (obstacle id, time)
    parts = []
    for k, (w, t0, dt) in enumerate(zip(windows, starts, steps)):
        r, c = np.nonzero(w.valid)
        parts.append(dict(id=w.ids[r], t=t0 + c * dt, x=w.x[r, c], y=w.y[r, c],
                          heading=w.heading[r, c], speed=w.speed[r, c], win=np.full(r.shape, k),
                          length=w.length[r], width=w.width[r], type=w.agent_type[r],
                          dt=np.full(r.shape, dt)))
    s = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    order = np.lexsort((s["t"], s["id"]))
    s = {key: a[order] for key, a in s.items()}
    # 2. split where consecutive samples of one id are implausible
    same = s["id"][1:] == s["id"][:-1]
    gap_t = np.diff(s["t"])
    jump = np.hypot(np.diff(s["x"]), np.diff(s["y"]))
    allowed = SPEED_SLACK * np.maximum(s["speed"][1:], s["speed"][:-1]) * gap_t + JUMP_SLACK_M
    size_change = (np.abs(np.diff(s["length"])) > 0.2) | (np.abs(np.diff(s["width"])) > 0.2) | (
        np.diff(s["type"]) != 0)
    too_far = jump > allowed
    too_late = gap_t > GAP_STEPS * np.maximum(s["dt"][1:], s["dt"][:-1]) + 1e-6
    brk = same & (too_far | too_late | size_change)
    seam = s["win"][1:] != s["win"][:-1]
    seg = np.r_[0, np.cumsum(brk | ~same)]  # segment index of every sample
    breaks_so_far = np.r_[0, np.cumsum(brk)]  # non-decreasing
    new_id = np.r_[True, ~same]
    seg_in_id = breaks_so_far - np.maximum.accumulate(np.where(new_id, breaks_so_far, 0))
    seg_ids = s["id"] + seg_in_id * SPLIT_ID_BASE
    n_seg = int(seg[-1]) + 1
    first_of = np.r_[0, np.nonzero(np.diff(seg))[0] + 1]
    # 3. resample to 10 Hz
    dt_max = max(steps)
    res = resample(Samples(track=seg, t=s["t"], x=s["x"], y=s["y"], heading=s["heading"],
                           speed=s["speed"]), n_seg, max_gap_s=GAP_STEPS * dt_max, dt_s=DT_S)
    keep = res["count"] > 0
    samples_keep = np.repeat(keep, res["count"])
    count = res["count"][keep]
    packed = PackedTracks(
        ids=seg_ids[first_of][keep].astype(np.int64), agent_type=s["type"][first_of][keep],
        length=s["length"][first_of][keep], width=s["width"][first_of][keep],
        start=res["start"][keep], count=count, offset=(np.cumsum(count) - count).astype(np.int64),
        num_steps=int((res["start"][keep] + count).max(initial=0)), dt_s=DT_S,
        **{k: res[k][samples_keep] for k in ("x", "y", "heading", "speed", "vx", "vy", "valid")})
    # 4. notes
    n_seams = len(windows) - 1
    notes.append(f"stitched {len(windows)} windows: {len(gaps)} seams placed by the measured gap "
                 f"(median {np.median(gaps) if gaps else float('nan'):.3f} s), {nominal} by the "
                 f"file-name frame (not consecutive or no shared moving obstacle)")
    implausible = same & (too_far | size_change)
    split_seam = int((implausible & seam).sum())
    split_gap = int((same & too_late & ~implausible).sum())
    split_in = int((implausible & ~seam).sum())
    joined = int((same & seam & ~brk).sum())
    notes.append(f"seams: {joined} track continuations joined; {split_seam} split (new id) as "
                 f"physically implausible (jump > {SPEED_SLACK} x speed x gap + {JUMP_SLACK_M} m, "
                 f"or size/type change); {split_gap} split across missing data (gap > "
                 f"{GAP_STEPS} steps); {split_in} implausible jumps inside windows split")
    notes.append(f"resampled to {1 / DT_S:.0f} Hz: positions cubic Hermite (recorded velocity "
                 f"tangents), speed linear, heading linear in the unwrapped angle")
    circles = sum(w.circles for w in windows)
    if circles:
        notes.append(f"{circles} obstacle shapes were circles (pedestrians): boxes of side 2 r")
    unmapped = sorted({t for w in windows for t in w.unmapped_types})
    if unmapped:
        notes.append(f"obstacle types {unmapped} mapped to CAR")
    lane_sets = {tuple(sorted(w.map.lanes)) for w in windows}
    if len(lane_sets) > 1:
        notes.append(f"windows carry {len(lane_sets)} different lanelet networks; using the first")
    info.update(windows=len(windows), seams=n_seams, seams_measured=len(gaps), seams_by_name=nominal,
                seam_gap_median_s=float(np.median(gaps)) if gaps else None,
                seam_joins=joined, seam_splits=split_seam, gap_splits=split_gap, inner_splits=split_in,
                circles=circles, duration_s=packed.num_steps * DT_S)
    return PackedRecording(id=rec_id, dataset=dataset, map=windows[0].map, tracks=packed,
                           source_files=tuple(w.path for w in windows), notes=tuple(notes),
                           info=info)


def single_window(window: RawWindow) -> PackedRecording:
    """One file on its own (time-base repaired and resampled), as a recording."""
    rec = stitch([window])
    return dataclasses.replace(rec, id=window.scenario_id)
