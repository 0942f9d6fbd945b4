"""Expert log replay: the planner that returns the logged ego future (nuPlan's LogFuturePlanner).

It is the only planner the simulator hands the original scene (``wants_log = True``), so it
is a reference for the metrics, not a planner.
"""

from __future__ import annotations

import numpy as np

from diffusearch.types import HORIZON_STEPS, Plan, Scene


class ExpertPlanner:
    """Replays the recorded ego future from the current simulation time."""

    wants_log = True

    def __init__(self, horizon: int = HORIZON_STEPS):
        self.horizon = int(horizon)
        self._log: Scene | None = None

    def set_log(self, scene: Scene) -> None:
        """Receive the original (logged) scene before the simulation starts."""
        self._log = scene

    def plan(self, scene: Scene) -> Plan:
        """Logged ego states at steps 1..H after ``scene``'s present, constant velocity past the log."""
        log = self._log if self._log is not None else scene
        dt = log.dt_s
        col = int(round((scene.ego.t0_s - log.ego.t0_s) / dt)) + scene.current
        w = log.ego.window(col + 1, col + 1 + self.horizon)
        fut, valid = w.states()[0], w.valid[0]
        if not valid.all():
            fut = _extrapolate(fut, valid, log.ego.states()[0, min(col, log.ego.num_steps - 1)], dt)
        return Plan(initial=fut, trajectory=fut, proposal_source="log")


def _extrapolate(fut: np.ndarray, valid: np.ndarray, now: np.ndarray, dt: float) -> np.ndarray:
    """Replace invalid steps [H] after the last valid one by constant-velocity motion."""
    out = fut.copy()
    k = int(valid.argmin()) if not valid.all() else fut.shape[0]  # first invalid
    last = out[k - 1] if k > 0 else now
    n = out.shape[0] - k
    t = dt * np.arange(1, n + 1)
    out[k:, 0] = last[0] + last[3] * np.cos(last[2]) * t
    out[k:, 1] = last[1] + last[3] * np.sin(last[2]) * t
    out[k:, 2], out[k:, 3] = last[2], last[3]
    return out
