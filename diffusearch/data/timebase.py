"""Time-base repair: detect a file's true step from positions vs speeds; resample to 10 Hz.

The declared ``timeStepSize`` of the highD and SinD conversions is wrong (0.1 s where the
recorded positions advance 2x / 5x what the recorded speeds give over 0.1 s). The true step is
measured per file as ``median(|p[k+1] - p[k]|) / mean(v[k], v[k+1])`` over moving obstacles and
snapped to a nearby common camera step. Tracks are then resampled to the package's 10 Hz:
positions by cubic Hermite interpolation (tangents = the recorded velocity vectors where they
agree with the finite-difference velocity, else the finite difference), speed linearly,
heading linearly along the shortest angle (the unwrapped angle).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffusearch.dynamics import wrap_angle
from diffusearch.types import DT_S

NICE_STEPS_S = (0.02, 0.04, 0.05, 0.08, 0.1, 0.2, 0.25, 0.4, 0.5, 1.0)
MIN_SPEED_MPS = 2.0  # obstacles slower than this do not vote on the time step
_EPS_S = 1e-6


def measure_step(x, y, speed, valid, dt_declared_s: float) -> tuple[float | None, float, int]:
    """Measure the true time step of a window from ``[N, S]`` states.

    Returns:
        (true step [s] snapped to :data:`NICE_STEPS_S`, or None if too few moving obstacles
        or no nice step within 3 %; the raw ratio distance / (speed * declared step);
        number of voting step pairs).
    """
    pair = valid[:, 1:] & valid[:, :-1]
    d = np.hypot(np.diff(x, axis=1), np.diff(y, axis=1))
    v = 0.5 * (speed[:, 1:] + speed[:, :-1])
    use = pair & (v > MIN_SPEED_MPS)
    n = int(use.sum())
    if n < 10:
        return None, float("nan"), n
    ratio = float(np.median(d[use] / v[use])) / dt_declared_s
    measured = ratio * dt_declared_s
    nice = np.asarray(NICE_STEPS_S)
    k = int(np.argmin(np.abs(np.log(nice / measured))))
    return (float(nice[k]) if abs(nice[k] / measured - 1) < 0.03 else None), ratio, n


@dataclass(frozen=True)
class Samples:
    """Irregular samples of many tracks, flat and sorted by (track, time).

    Attributes:
        track: [K] int64 track row (non-decreasing); t: [K] time [s] (increasing per track).
        x, y, heading, speed: [K] recorded states.
    """

    track: np.ndarray
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray


def _tangents(s: Samples) -> tuple[np.ndarray, np.ndarray]:
    """[K] velocity tangents (vx, vy): recorded velocity where plausible, else finite difference."""
    k = s.track.shape[0]
    same_prev = np.r_[False, s.track[1:] == s.track[:-1]]
    same_next = np.r_[s.track[:-1] == s.track[1:], False]
    ip = np.where(same_prev, np.arange(k) - 1, np.arange(k))
    inx = np.where(same_next, np.arange(k) + 1, np.arange(k))
    dt = s.t[inx] - s.t[ip]
    ok = dt > _EPS_S
    fx = np.where(ok, (s.x[inx] - s.x[ip]) / np.where(ok, dt, 1.0), 0.0)
    fy = np.where(ok, (s.y[inx] - s.y[ip]) / np.where(ok, dt, 1.0), 0.0)
    rx, ry = s.speed * np.cos(s.heading), s.speed * np.sin(s.heading)
    agree = np.hypot(rx - fx, ry - fy) <= 0.25 * np.hypot(fx, fy) + 0.5
    return np.where(agree, rx, fx), np.where(agree, ry, fy)


def resample(s: Samples, num_tracks: int, max_gap_s: float, dt_s: float = DT_S):
    """Resample flat irregular samples to a regular grid ``n * dt_s``.

    A grid time is valid when it coincides with a sample or lies between two consecutive
    samples of its track that are at most ``max_gap_s`` apart.

    Returns:
        dict with ``start`` [num_tracks] first grid step, ``count`` [num_tracks], ``offset``,
        and flat [G] arrays ``x, y, heading, speed, vx, vy, valid``.
    """
    k = s.track.shape[0]
    first_idx = np.searchsorted(s.track, np.arange(num_tracks), side="left")
    last_idx = np.searchsorted(s.track, np.arange(num_tracks), side="right") - 1
    has = last_idx >= first_idx
    t_first = np.where(has, s.t[np.minimum(first_idx, k - 1)], 0.0)
    t_last = np.where(has, s.t[np.maximum(last_idx, 0)], -1.0)
    n0 = np.ceil(t_first / dt_s - _EPS_S).astype(np.int64)
    n1 = np.floor(t_last / dt_s + _EPS_S).astype(np.int64)
    count = np.where(has, np.maximum(n1 - n0 + 1, 0), 0).astype(np.int64)
    offset = np.cumsum(count) - count
    g_track = np.repeat(np.arange(num_tracks), count)
    g_n = np.repeat(n0 - offset, count) + np.arange(int(count.sum()))
    g_t = g_n * dt_s
    # locate the sample at or before each grid time within its own track
    span = float(max(s.t.max(initial=0.0), g_t.max(initial=0.0))) + 10.0
    key_s = s.track * span + s.t
    key_g = g_track * span + g_t
    j = np.searchsorted(key_s, key_g + _EPS_S, side="right") - 1
    j = np.clip(j, first_idx[g_track], last_idx[g_track])
    j1 = np.minimum(j + 1, last_idx[g_track])
    h = s.t[j1] - s.t[j]
    exact = np.abs(g_t - s.t[j]) <= _EPS_S
    valid = exact | ((j1 > j) & (h <= max_gap_s + _EPS_S) & (g_t >= s.t[j]) & (g_t <= s.t[j1] + _EPS_S))
    u = np.where(exact | (h <= _EPS_S), 0.0, (g_t - s.t[j]) / np.where(h > _EPS_S, h, 1.0))
    u = np.clip(u, 0.0, 1.0)
    mx, my = _tangents(s)
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    x = h00 * s.x[j] + h10 * h * mx[j] + h01 * s.x[j1] + h11 * h * mx[j1]
    y = h00 * s.y[j] + h10 * h * my[j] + h01 * s.y[j1] + h11 * h * my[j1]
    # derivative of the Hermite curve = the velocity vector of the interpolated motion
    d00, d10 = 6 * u**2 - 6 * u, 3 * u**2 - 4 * u + 1
    d01, d11 = -6 * u**2 + 6 * u, 3 * u**2 - 2 * u
    hs = np.where(h > _EPS_S, h, 1.0)
    vx = np.where(exact, mx[j], (d00 * s.x[j] + d01 * s.x[j1]) / hs + d10 * mx[j] + d11 * mx[j1])
    vy = np.where(exact, my[j], (d00 * s.y[j] + d01 * s.y[j1]) / hs + d10 * my[j] + d11 * my[j1])
    speed = (1 - u) * s.speed[j] + u * s.speed[j1]
    heading = wrap_angle(s.heading[j] + u * wrap_angle(s.heading[j1] - s.heading[j]))
    out = {"x": x, "y": y, "heading": heading, "speed": speed, "vx": vx, "vy": vy}
    for name in out:
        out[name] = np.where(valid, out[name], 0.0)
    out.update(valid=valid, start=n0.astype(np.int64), count=count, offset=offset.astype(np.int64))
    return out
