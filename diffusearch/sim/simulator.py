"""Closed-loop simulation per nuPlan's protocol (``NUPLAN_METRICS.md`` section 3).

At 10 Hz, for up to 15 s: at every step ``i`` the planner receives the current
:class:`~diffusearch.types.Scene` (2 s of history: the *executed* ego history and the agents
as observed; every column after the present is invalid, so a planner cannot peek at the
log), returns a :class:`~diffusearch.types.Plan`, and its ``trajectory`` is executed
for one step by the LQR tracker + kinematic bicycle (:func:`diffusearch.tracker.track`,
``steps=1``, carrying acceleration and steering). The agents then advance (log replay or
IDM, :mod:`diffusearch.sim.agents`) seeing the ego of step ``i``. As in nuPlan the history
holds ``(ego_i, agents_i, plan_i)`` for every step and the state propagated after the last
step is discarded.

The ego starts from the logged state (its acceleration and steering estimated from the log);
the logged ego over the same span is the expert. Only a planner with ``wants_log = True``
(the expert baseline) is handed the original scene via ``planner.set_log(scene)``.

Randomness: the simulator itself draws none (tracker, bicycle and the log / IDM agents are
deterministic; ``seed`` is handed to the agents, which draw nothing: an agent model that does
must use a local generator seeded from it). By
default (``reseed_global_rngs=True``) python's ``random``, numpy's global RNG and torch's
global RNG are re-seeded with ``seed * 100003 + step`` before every planning call, so a planner
that draws from those global generators gets reproducible draws per step whatever ran before
it in the process. The shipped planners do not need it (the diffusion sampler and the MCTS use
their own seeded generators); ``reseed_global_rngs=False`` leaves the global generators alone.
"""

from __future__ import annotations

import dataclasses
import random
import sys
import time
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from diffusearch.sim.agents import AGENT_MODES, make_agents
from diffusearch.tracker import track
from diffusearch.types import (HISTORY_STEPS, HORIZON_STEPS, Rollout, Scene, Tracks,
                               check_scene_type)


class ScenarioTooShort(ValueError):
    """The scene's recorded ego future is shorter than the minimum simulation length."""


def available_steps(scene: Scene) -> int:
    """Number of consecutive valid logged ego samples from the current step on (incl. it)."""
    v = scene.ego.valid[0, scene.current:]
    return int(v.argmin()) if not v.all() else int(v.size)


def sim_steps(scene: Scene, duration_s: float = 15.0, min_duration_s: float = 8.0) -> int:
    """Samples T of a simulation: ``duration_s`` where the log allows, else as many as it has.

    nuPlan's 15 s scenario has ~150 samples (the start and 149 propagated states).
    Raises:
        ScenarioTooShort: fewer than ``min_duration_s`` of logged ego future.
    """
    dt = scene.dt_s
    want = int(round(duration_s / dt))
    need = int(round(min(min_duration_s, duration_s) / dt))
    have = available_steps(scene)
    if have < need:
        raise ScenarioTooShort(f"scene {scene.name!r}: {have * dt:.1f} s of logged ego from "
                               f"the current step, need >= {need * dt:.1f} s")
    return min(want, have)


def seed_global_rngs(seed: int) -> None:
    """Seed python, numpy and (if imported) torch global generators for one planning call
    (``simulate(reseed_global_rngs=True)``, the module docstring)."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(seed)


def _blas_one_thread():
    """Context limiting BLAS to 1 thread (small matrices; 2 threads on a 2-core CPU made
    the tracker's 80x80 solves ~25x slower)."""
    return threadpool_limits(limits=1, user_api="blas")


def _log_actuators(scene: Scene) -> tuple[float, float]:
    """Acceleration [m/s^2] and steering [rad] of the logged ego at the current step."""
    s, v, c, dt = scene.ego.states()[0], scene.ego.valid[0], scene.current, scene.dt_s
    veh = scene.vehicle
    if c + 1 < s.shape[0] and v[c + 1]:
        accel = (s[c + 1, 3] - s[c, 3]) / dt
        dpsi = (s[c + 1, 2] - s[c, 2] + np.pi) % (2 * np.pi) - np.pi
        speed = max(abs(s[c, 3]), 1e-6)
        steer = np.arctan(veh.wheelbase_m * dpsi / dt / speed) if speed > 1.0 else 0.0
    else:
        accel, steer = 0.0, 0.0
    return (float(np.clip(accel, -veh.max_decel_mps2, veh.max_accel_mps2)),
            float(np.clip(steer, -veh.max_steer_rad, veh.max_steer_rad)))


class _Buffer:
    """Mutable time-axis buffer of the simulated world (columns = the scene's time axis).

    Columns up to the scene's current step hold the log; column ``current + i`` is filled
    when the simulation reaches step ``i``; later columns stay invalid (zeros).
    """

    def __init__(self, scene: Scene, steps: int, horizon: int):
        c = scene.current
        self.t = c + steps + horizon + 1
        self.ego = scene.ego.window(0, self.t)
        self.agents = scene.agents.window(0, self.t)
        for tr in (self.ego, self.agents):
            for k in ("x", "y", "heading", "speed", "vx", "vy", "valid"):
                getattr(tr, k)[:, c + 1:] = 0  # the future is unknown until simulated

    def set_ego(self, col: int, state: np.ndarray) -> None:
        e = self.ego
        e.x[0, col], e.y[0, col], e.heading[0, col], e.speed[0, col] = state
        e.vx[0, col] = state[3] * np.cos(state[2])
        e.vy[0, col] = state[3] * np.sin(state[2])
        e.valid[0, col] = True

    def set_agents(self, col: int, st) -> None:
        a = self.agents
        a.x[:, col], a.y[:, col], a.heading[:, col], a.speed[:, col] = st.x, st.y, st.heading, st.speed
        a.vx[:, col] = st.speed * np.cos(st.heading)
        a.vy[:, col] = st.speed * np.sin(st.heading)
        a.valid[:, col] = st.valid
        for k in ("x", "y", "heading", "speed", "vx", "vy"):
            getattr(a, k)[~st.valid, col] = 0.0


def observe(scene: Scene, buf: _Buffer, col: int, history: int = HISTORY_STEPS,
            horizon: int = HORIZON_STEPS) -> Scene:
    """The planner's view at buffer column ``col``: ``history`` past steps, ``horizon`` invalid ones."""
    lo, hi = col - history, col + horizon + 1
    return dataclasses.replace(scene, ego=buf.ego.window(lo, hi), agents=buf.agents.window(lo, hi),
                               current=history)


def _check_plan(plan: Any, scene_name: str, step: int) -> np.ndarray:
    traj = np.asarray(getattr(plan, "trajectory", plan), dtype=np.float64)
    if traj.ndim != 2 or traj.shape[1] != 4 or traj.shape[0] < 1:
        raise ValueError(f"planner returned Plan.trajectory of shape {traj.shape} at step {step} "
                         f"of {scene_name!r}; expected [T, 4]")
    if not np.all(np.isfinite(traj)):
        raise ValueError(f"planner returned a non-finite Plan.trajectory at step {step} of {scene_name!r}")
    return traj


def _fit_horizon(traj: np.ndarray, horizon: int) -> np.ndarray:
    """Truncate or pad (holding the last state) a plan to ``horizon`` steps."""
    if traj.shape[0] >= horizon:
        return traj[:horizon]
    return np.concatenate([traj, np.repeat(traj[-1:], horizon - traj.shape[0], 0)], 0)


def simulate(scene: Scene, planner, agents: str = "log", duration_s: float = 15.0,
             seed: int = 0, min_duration_s: float = 8.0, planner_name: str | None = None,
             horizon: int = HORIZON_STEPS, reseed_global_rngs: bool = True) -> Rollout:
    """Run one closed-loop simulation of ``planner`` on ``scene``.

    Args:
        scene: the scenario; its current step is the start, its logged ego future the expert.
        planner: any object with ``plan(scene) -> Plan``.
        agents: "log" (non-reactive, CLS-NR) or "idm" (reactive, CLS-R).
        duration_s: wanted length [s] (15 in nuPlan); shorter if the log ends earlier.
        seed: the simulation's seed: the agents' and, with ``reseed_global_rngs``, the
            global generators' before every planning call (``seed * 100003 + step``).
        min_duration_s: a scene with less logged ego future raises :class:`ScenarioTooShort`.
        planner_name: recorded in ``Rollout.info`` (default: the planner's class name).
        horizon: steps of each stored plan (``Rollout.plans`` is ``[T, horizon, 4]``).
        reseed_global_rngs: re-seed python's ``random``, numpy's and torch's global RNGs
            before every planning call, so planners that draw from global RNGs get
            reproducible draws per step (the module docstring); False leaves them alone.
    Returns:
        A :class:`~diffusearch.types.Rollout` of T samples (index 0 = the start).
    """
    with _blas_one_thread():
        return _simulate(scene, planner, agents, duration_s, seed, min_duration_s,
                         planner_name, horizon, reseed_global_rngs)


def _simulate(scene, planner, agents, duration_s, seed, min_duration_s, planner_name, horizon,
              reseed_global_rngs=True):
    if agents not in AGENT_MODES:
        raise ValueError(f"agents={agents!r}: unknown agent mode, expected one of {AGENT_MODES}")
    check_scene_type(scene, "simulate")
    scene.validate()
    steps = sim_steps(scene, duration_s, min_duration_s)
    c, veh, dt = scene.current, scene.vehicle, scene.dt_s
    buf = _Buffer(scene, steps, horizon)
    world = make_agents(agents, scene, steps, seed)
    if getattr(planner, "wants_log", False):
        planner.set_log(scene)
    ego = np.zeros((steps, 4))
    acc, steer = np.zeros(steps), np.zeros(steps)
    plans = np.zeros((steps, horizon, 4), np.float32)
    runtime = np.zeros(steps)
    state = scene.ego_state.astype(np.float64)
    a0, d0 = _log_actuators(scene)
    ego_lw = (veh.length_m, veh.width_m)
    t_start = time.perf_counter()
    for i in range(steps):
        # 1. record the world at step i (ego and agents) and show it to the planner
        ego[i], acc[i], steer[i] = state, a0, d0
        buf.set_ego(c + i, state)
        buf.set_agents(c + i, world.states(i))
        obs = observe(scene, buf, c + i, horizon=horizon)
        if reseed_global_rngs:
            seed_global_rngs(seed * 100003 + i)
        t0 = time.perf_counter()
        plan = planner.plan(obs)
        runtime[i] = time.perf_counter() - t0
        traj = _check_plan(plan, scene.name, i)
        plans[i] = _fit_horizon(traj, horizon)
        if i == steps - 1:
            break  # nuPlan discards the state propagated after the last sample
        # 2. execute one step of the plan: LQR tracker + kinematic bicycle
        res = track(state[None], traj[None], veh, steps=1, dt_s=dt,
                    accel0=np.array([a0]), steer0=np.array([d0]))
        next_state = np.asarray(res.states, np.float64)[0, 0]
        a0, d0 = float(np.asarray(res.accel)[0, 0]), float(np.asarray(res.steer)[0, 0])
        # 3. agents advance seeing the ego of step i
        world.step(i, state, ego_lw)
        state = next_state
    wall = time.perf_counter() - t_start
    expert_w = scene.ego.window(c, c + steps)
    info = {
        "planner": planner_name or type(planner).__name__,
        "agents": agents, "seed": int(seed), "steps": int(steps),
        "duration_s": float((steps - 1) * dt), "start_step": int(c),
        "planner_runtime_s": runtime.tolist(), "sim_wall_s": float(wall),
        **world.info,
    }
    return Rollout(
        scene_name=scene.name, dataset=scene.dataset, map=scene.map, vehicle=veh,
        ego=ego, ego_accel=acc, ego_steer=steer,
        agents=buf.agents.window(c, c + steps), expert=expert_w.states()[0],
        expert_valid=expert_w.valid[0].copy(), route=tuple(scene.route), dt_s=dt,
        plans=plans, info=info)


def rollout_scene(rollout: Rollout, t: int = 0, base: Scene | None = None) -> Scene:
    """A :class:`Scene` view of a rollout (time axis = the rollout's, current = ``t``) for drawing."""
    n = rollout.ego.shape[0]
    e = rollout.ego
    ego = Tracks(ids=np.array([-1]), x=e[None, :, 0], y=e[None, :, 1], heading=e[None, :, 2],
                 speed=e[None, :, 3], vx=(e[:, 3] * np.cos(e[:, 2]))[None],
                 vy=(e[:, 3] * np.sin(e[:, 2]))[None], length=np.array([rollout.vehicle.length_m]),
                 width=np.array([rollout.vehicle.width_m]), agent_type=np.zeros(1, np.int8),
                 valid=np.ones((1, n), bool), dt_s=rollout.dt_s, t0_s=rollout.agents.t0_s)
    kw: dict[str, Any] = dict(
        map=rollout.map, agents=rollout.agents, ego=ego, current=int(t), route=rollout.route,
        vehicle=rollout.vehicle, name=rollout.scene_name, dataset=rollout.dataset)
    if base is not None:
        kw["goal_xy"] = base.goal_xy
    return Scene(**kw)
