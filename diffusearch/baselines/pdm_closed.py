"""PDM-Closed-style planner (``NUPLAN_METRICS.md`` section 4, tuplan_garage's PDMClosedPlanner).

1. Reference path: the route centreline (:func:`reference_path`).
2. Proposals: IDM along the path at target speeds ``fractions x v_limit`` times lateral
   offsets (default 5 x 3 = 15), each over the full horizon.
3. Forward simulation: the first ``score_steps`` (4 s) of every proposal tracked at once by
   the LQR tracker + bicycle (:func:`diffusearch.tracker.track`).
4. Forecast: constant-velocity agents (the present box moved at its velocity).
5. Scoring: :func:`diffusearch.scoring.score_candidates` (variant "pdm").
6. The best proposal is returned over the full 8 s; if every proposal scores 0 (an at-fault
   collision or leaving the road is predicted for all), an emergency brake along the path.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from diffusearch.baselines.idm_planner import idm_rollout, reference_path, target_speed
from diffusearch.scoring import score_candidates
from diffusearch.tracker import track
from diffusearch.types import HORIZON_STEPS, Plan, Scene


def constant_velocity_forecast(scene: Scene, steps: int):
    """Agents' present boxes moved at constant velocity.

    Returns:
        boxes [M, steps, 5], valid [M, steps], speed [M, steps], agent_type [M] for the agents
        observed at the present (steps 1..steps).
    """
    a, c = scene.agents, scene.current
    ok = np.flatnonzero(a.valid[:, c])
    t = scene.dt_s * np.arange(1, steps + 1)
    x = a.x[ok, c][:, None] + a.vx[ok, c][:, None] * t
    y = a.y[ok, c][:, None] + a.vy[ok, c][:, None] * t
    m = ok.size
    boxes = np.stack([x, y, np.repeat(a.heading[ok, c][:, None], steps, 1),
                      np.repeat(a.length[ok][:, None], steps, 1),
                      np.repeat(a.width[ok][:, None], steps, 1)], -1).reshape(m, steps, 5)
    speed = np.repeat(np.hypot(a.vx[ok, c], a.vy[ok, c])[:, None], steps, 1)
    return boxes, np.ones((m, steps), bool), speed, a.agent_type[ok].copy()


def actuators_from_history(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Current acceleration and steering [1] estimated from the last two observed ego samples."""
    h = scene.ego_history(1)
    dt, veh = scene.dt_s, scene.vehicle
    acc = np.clip((h[1, 3] - h[0, 3]) / dt, -veh.max_decel_mps2, veh.max_accel_mps2)
    dpsi = (h[1, 2] - h[0, 2] + np.pi) % (2 * np.pi) - np.pi
    steer = np.arctan(veh.wheelbase_m * dpsi / dt / h[1, 3]) if h[1, 3] > 1.0 else 0.0
    steer = np.clip(steer, -veh.max_steer_rad, veh.max_steer_rad)
    return np.array([acc]), np.array([steer])


def proposal_set(scene: Scene, path, v_limit: float, fractions: np.ndarray,
                 offsets_m: np.ndarray, steps: int) -> np.ndarray:
    """PDM-Closed's proposals: IDM along ``path`` at every ``fractions x v_limit`` target speed
    times every lateral offset ``offsets_m`` (speed-major) -> [K, steps, 4]."""
    vt = np.repeat(np.asarray(fractions, float) * v_limit, np.size(offsets_m))
    off = np.tile(np.asarray(offsets_m, float), np.size(fractions))
    return idm_rollout(scene, path, vt, off, steps=steps, dt_s=scene.dt_s)


def track_from_current(scene: Scene, plans: np.ndarray) -> np.ndarray:
    """Plans [K, T, 4] executed from the current ego state by the LQR tracker, starting from
    the actuator state of the last observed samples -> executed states [K, T, 4]."""
    k, t = plans.shape[:2]
    a0, d0 = actuators_from_history(scene)
    sim = track(np.repeat(scene.ego_state[None], k, 0), plans, scene.vehicle, steps=t,
                dt_s=scene.dt_s, accel0=np.repeat(a0, k), steer0=np.repeat(d0, k))
    return np.asarray(sim.states, float)


class PDMClosedPlanner:
    """Centreline + IDM proposals, tracked, scored by the PDM scorer; best one executed."""

    def __init__(self, speed_fractions=(0.2, 0.4, 0.6, 0.8, 1.0), offsets_m=(-1.0, 0.0, 1.0),
                 horizon: int = HORIZON_STEPS, score_steps: int = 40, brake_mps2: float = 4.0,
                 variant: Literal["pdm", "pluto"] = "pdm"):
        self.fractions = np.asarray(speed_fractions, float)
        self.offsets = np.asarray(offsets_m, float)
        if self.fractions.size == 0 or self.offsets.size == 0:
            raise ValueError("PDMClosedPlanner: speed_fractions and offsets_m must be non-empty")
        self.horizon, self.score_steps = int(horizon), int(score_steps)
        if not 0 < self.score_steps <= self.horizon:
            raise ValueError(f"PDMClosedPlanner.score_steps={score_steps} must be in 1..{horizon}")
        self.brake_mps2, self.variant = float(brake_mps2), variant
        self._paths: dict = {}

    def plan(self, scene: Scene) -> Plan:
        """The best scored proposal (``initial``), or the brake when none scores above 0
        (``emergency_brake``). ``extras``: ``scores`` (tuple: the PDM score of every
        proposal, speed fraction-major), ``best`` (its index), ``target_speed_mps``."""
        # 1. reference path and desired speed
        path = reference_path(scene, cache=self._paths)
        s_e, _ = path.project(scene.ego_state[:2])
        v_lim = target_speed(scene, path, float(s_e))
        # 2. proposals: target speeds x lateral offsets, IDM over the full horizon
        props = proposal_set(scene, path, v_lim, self.fractions, self.offsets, self.horizon)
        # 3. forward-simulate the scored part with the tracker, all proposals at once
        ts = self.score_steps
        sim_states = track_from_current(scene, props[:, :ts])
        # 4. constant-velocity forecast and 5. PDM score
        boxes, valid, speed, types = constant_velocity_forecast(scene, ts)
        res = score_candidates(sim_states, scene, boxes, valid, speed, types, variant=self.variant)
        total = np.asarray(res.total, float)
        best = int(np.argmax(total))
        # 6. the best proposal over 8 s, or the emergency brake
        braked = bool(total[best] <= 0.0)
        traj = self._brake(scene, path) if braked else props[best]
        return Plan(initial=props[best], trajectory=traj, emergency_brake=braked,
                    extras={"scores": tuple(total.tolist()), "best": best,
                            "target_speed_mps": float(v_lim)})

    def _brake(self, scene: Scene, path) -> np.ndarray:
        """Constant deceleration along the path to a stop [H, 4]."""
        dt, v0 = scene.dt_s, max(float(scene.ego_state[3]), 0.0)
        t = dt * np.arange(1, self.horizon + 1)
        v = np.maximum(v0 - self.brake_mps2 * t, 0.0)
        t_stop = v0 / self.brake_mps2
        tc = np.minimum(t, t_stop)
        s = path.project(scene.ego_state[:2])[0] + v0 * tc - 0.5 * self.brake_mps2 * tc**2
        x, y, h = path.pose(s)
        return np.stack([x, y, h, v], -1)
