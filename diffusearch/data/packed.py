"""Compact storage of long recordings: one run of 10 Hz samples per track.

A stitched drone recording spans ~20 min but each vehicle is visible for ~15 s, so a dense
``[N, T]`` :class:`~diffusearch.types.Tracks` of a whole recording would be mostly padding
(hundreds of MB). :class:`PackedTracks` keeps only each track's own span; dense windows are cut
out on demand with :meth:`PackedTracks.window`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffusearch.types import DT_S, Tracks

SAMPLE_FIELDS = ("x", "y", "heading", "speed", "vx", "vy", "valid")
ROW_FIELDS = ("ids", "agent_type", "length", "width", "start", "count", "offset")


@dataclass(frozen=True)
class PackedTracks:
    """Tracks stored as runs: track i covers steps ``start[i] .. start[i] + count[i] - 1``.

    Attributes:
        ids: [N] int64; agent_type: [N] int8; length, width: [N] [m].
        start: [N] int64 first step (on the recording's 10 Hz axis); count: [N] int64 run length.
        offset: [N] int64 index of the run's first sample in the flat arrays.
        x, y, heading, speed, vx, vy: [K] flat samples (K = sum(count)), map frame, SI units.
        valid: [K] bool (False inside a run where the track was not observed).
        num_steps: length of the recording's time axis; dt_s: step [s].
    """

    ids: np.ndarray
    agent_type: np.ndarray
    length: np.ndarray
    width: np.ndarray
    start: np.ndarray
    count: np.ndarray
    offset: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    valid: np.ndarray
    num_steps: int
    dt_s: float = DT_S

    @property
    def num_agents(self) -> int:
        return int(self.ids.shape[0])

    @property
    def stop(self) -> np.ndarray:
        """[N] one past the last step of each run."""
        return self.start + self.count

    def row_of_sample(self) -> np.ndarray:
        """[K] track row of every flat sample."""
        return np.repeat(np.arange(self.num_agents), self.count)

    def step_of_sample(self) -> np.ndarray:
        """[K] recording step of every flat sample."""
        return np.repeat(self.start - self.offset, self.count) + np.arange(self.valid.shape[0])

    def window(self, start: int, stop: int, rows: np.ndarray | None = None) -> Tracks:
        """Dense :class:`Tracks` of ``rows`` (default: all) over steps [start, stop).

        Rows keep their order; entries outside a run are invalid zeros. ``t0_s`` is
        ``start * dt_s`` (time since the recording start).
        """
        rows = np.arange(self.num_agents) if rows is None else np.asarray(rows, np.int64)
        t = stop - start
        n = rows.shape[0]
        lo = np.clip(self.start[rows], start, stop)
        hi = np.clip(self.stop[rows], start, stop)
        cnt = np.maximum(hi - lo, 0)
        r_idx = np.repeat(np.arange(n), cnt)
        first = np.cumsum(cnt) - cnt
        within = np.arange(int(cnt.sum())) - np.repeat(first, cnt)
        col = np.repeat(lo - start, cnt) + within
        src = np.repeat(self.offset[rows] + lo - self.start[rows], cnt) + within
        out = {}
        for k in SAMPLE_FIELDS:
            a = np.zeros((n, t), dtype=bool if k == "valid" else np.float64)
            a[r_idx, col] = getattr(self, k)[src]
            out[k] = a
        for k in ("x", "y", "heading", "speed", "vx", "vy"):
            out[k][~out["valid"]] = 0.0
        return Tracks(ids=self.ids[rows].copy(), length=self.length[rows].copy(),
                      width=self.width[rows].copy(), agent_type=self.agent_type[rows].copy(),
                      dt_s=self.dt_s, t0_s=start * self.dt_s, **out)

    def to_tracks(self) -> Tracks:
        """The whole recording as dense Tracks (large: use :meth:`window` where possible)."""
        return self.window(0, self.num_steps)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for ``np.savez`` (see :meth:`from_arrays`)."""
        d = {k: getattr(self, k) for k in ROW_FIELDS + SAMPLE_FIELDS}
        d["meta"] = np.array([self.num_steps, self.dt_s])
        return d

    @classmethod
    def from_arrays(cls, d) -> "PackedTracks":
        meta = d["meta"]
        return cls(**{k: np.asarray(d[k]) for k in ROW_FIELDS + SAMPLE_FIELDS},
                   num_steps=int(meta[0]), dt_s=float(meta[1]))

    @classmethod
    def from_tracks(cls, tracks: Tracks) -> "PackedTracks":
        """Pack dense Tracks (each row's run spans its first to last valid step)."""
        v = tracks.valid
        n, t = v.shape
        anyv = v.any(axis=1)
        first = np.where(anyv, v.argmax(axis=1), 0)
        last = np.where(anyv, t - 1 - v[:, ::-1].argmax(axis=1), -1)
        count = np.maximum(last - first + 1, 0).astype(np.int64)
        offset = (np.cumsum(count) - count).astype(np.int64)
        mask = (np.arange(t)[None, :] >= first[:, None]) & (np.arange(t)[None, :] <= last[:, None])
        flat = {k: getattr(tracks, k)[mask] for k in SAMPLE_FIELDS}
        t0 = int(round(tracks.t0_s / tracks.dt_s))
        return cls(ids=tracks.ids.astype(np.int64), agent_type=tracks.agent_type.astype(np.int8),
                   length=tracks.length.astype(float), width=tracks.width.astype(float),
                   start=(first + t0).astype(np.int64), count=count, offset=offset,
                   num_steps=t + t0, dt_s=tracks.dt_s, **flat)
