"""nuPlan ``ego_is_comfortable``: six Savitzky-Golay smoothed series and their bounds.

Spec NUPLAN_METRICS.md section 2.8 (``MU/state_extractors.py``); batched over leading axes.
"""

from __future__ import annotations

from typing import cast

import numpy as np
from scipy.signal import savgol_filter

# (min, max), strict: min < value < max at every sample
COMFORT_BOUNDS: dict[str, tuple[float, float]] = {
    "lon_accel": (-4.05, 2.40),  # [m/s^2]
    "lat_accel": (-4.89, 4.89),  # [m/s^2]
    "jerk": (-8.37, 8.37),  # [m/s^3]
    "lon_jerk": (-4.13, 4.13),  # [m/s^3]
    "yaw_rate": (-0.95, 0.95),  # [rad/s]
    "yaw_accel": (-1.93, 1.93),  # [rad/s^2]
}
_DECIMALS = 8


def phase_unwrap(heading: np.ndarray) -> np.ndarray:
    """nuPlan ``phase_unwrap`` along the last axis: psi - 2 pi * cumsum(round(dpsi / 2 pi))."""
    h = np.asarray(heading, np.float64)
    adj = np.cumsum(np.round(np.diff(h, axis=-1) / (2 * np.pi)), axis=-1)
    adj = np.concatenate([np.zeros(h.shape[:-1] + (1,)), adj], axis=-1)
    return h - 2 * np.pi * adj


def _sg(y: np.ndarray, window: int, poly: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    """savgol_filter along the last axis with the window clipped to the series length."""
    n = y.shape[-1]
    w = min(window, n)
    if w <= poly:  # too short to fit: nuPlan raises; a constant series is the honest stand-in
        return np.zeros_like(y) if deriv else y.copy()
    return savgol_filter(y, window_length=w, polyorder=poly, deriv=deriv, delta=delta, axis=-1)


def comfort_series(lon_accel: np.ndarray, lat_accel: np.ndarray, accel_mag: np.ndarray,
                   heading: np.ndarray, dt_s: float, accel_window: int = 8,
                   jerk_window: int = 15, yaw_window: int = 5) -> dict[str, np.ndarray]:
    """The six comfort series ``[..., N]`` (each already smoothed and rounded as nuPlan does).

    Args:
        lon_accel: [..., N] longitudinal acceleration [m/s^2] (CLS: centre a_c.x).
        lat_accel: [..., N] lateral acceleration [m/s^2].
        accel_mag: [..., N] |rear-axle acceleration| [m/s^2] (for the jerk series).
        heading: [..., N] rear-axle heading [rad].
        dt_s: mean sample spacing [s].
        accel_window, jerk_window, yaw_window: SG windows (nuPlan 8, 15, 5; PDM: N, N, 5).
    """
    def acc(a):
        return np.round(_sg(np.asarray(a, np.float64), accel_window, 2), _DECIMALS)

    lon, lat, mag = acc(lon_accel), acc(lat_accel), acc(accel_mag)
    psi = phase_unwrap(heading)
    return {
        "lon_accel": lon,
        "lat_accel": lat,
        "jerk": np.round(_sg(mag, jerk_window, 2, 1, dt_s), _DECIMALS),
        "lon_jerk": np.round(_sg(lon, jerk_window, 2, 1, dt_s), _DECIMALS),
        "yaw_rate": np.round(_sg(psi, yaw_window, 2, 1, dt_s), _DECIMALS),
        "yaw_accel": np.round(_sg(psi, yaw_window, 3, 2, dt_s), _DECIMALS),
    }


def within_bounds(series: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """{name: [...] bool}: the series lies strictly inside its bound at every sample."""
    return {k: cast(np.ndarray, ((v > COMFORT_BOUNDS[k][0]) & (v < COMFORT_BOUNDS[k][1])).all(-1))
            for k, v in series.items()}
