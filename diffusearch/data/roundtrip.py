"""Motion round trip on recorded vehicles: trajectory -> actions -> kinematic bicycle rollout.

For an ego scene, ``dynamics.actions_from_trajectory`` inverts the recorded 8 s future into
(acceleration, steering) and ``dynamics.rollout`` replays them from the current state; the
error is the largest box-centre position deviation over the horizon.
"""

from __future__ import annotations

import numpy as np

from diffusearch.dynamics import actions_from_trajectory, rollout
from diffusearch.types import HORIZON_STEPS, Scene


def roundtrip_error(scene: Scene, steps: int = HORIZON_STEPS) -> float:
    """Max position error [m] of the bicycle replay of the ego's recorded future."""
    traj, valid = scene.expert(steps)
    if not valid.all():
        raise ValueError(f"scene {scene.name}: expert not observed for {steps} steps")
    s0 = scene.ego_state[None]
    acts = actions_from_trajectory(s0, traj[None], scene.vehicle, scene.dt_s)
    roll = rollout(s0, acts, scene.vehicle, scene.dt_s)[0]
    return float(np.hypot(*(roll[:, :2] - traj[:, :2]).T).max())


def roundtrip_errors(scenes: list[Scene], steps: int = HORIZON_STEPS) -> np.ndarray:
    """[len(scenes)] max position errors [m] (see :func:`roundtrip_error`)."""
    return np.array([roundtrip_error(s, steps) for s in scenes])


def summarize(errors: np.ndarray, tol_m: float = 0.2) -> dict[str, float]:
    """median / p90 / max [m] and the share within ``tol_m``."""
    e = np.asarray(errors, float)
    return {"n": int(e.size), "median_m": float(np.median(e)), "p90_m": float(np.percentile(e, 90)),
            "max_m": float(e.max()), "share_within": float(np.mean(e <= tol_m)), "tol_m": tol_m}
