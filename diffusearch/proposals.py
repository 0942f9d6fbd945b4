"""Proposals without a learned model, and completion of a model's joint prediction.

* :func:`constant_velocity_prediction`: ego and agents keep their current velocity.
* :func:`expert_prediction`: the recorded ego future and the recorded agents' futures
  (ground truth; for tests and upper bounds only, a planner must not see it).
* :func:`complete_prediction`: agents the model did not predict (it predicts up to 10
  neighbours) are added with constant velocity, so the refiner's context has every agent
  that is observed now.

All predictions cover steps 1..``steps`` after ``scene.current`` in the map frame.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from diffusearch.types import HORIZON_STEPS, Prediction, Scene


def _current_agents(scene: Scene) -> np.ndarray:
    """Rows of ``scene.agents`` observed at the current step."""
    if scene.agents.num_agents == 0:
        return np.zeros(0, np.int64)
    return np.flatnonzero(scene.agents.valid[:, scene.current])


def _cv_agents(scene: Scene, rows: np.ndarray, steps: int) -> np.ndarray:
    """[len(rows), steps, 4] constant-velocity futures of ``scene.agents`` rows (map vx, vy)."""
    a, k = scene.agents, scene.current
    t = scene.dt_s * np.arange(1, steps + 1)
    x = a.x[rows, k, None] + a.vx[rows, k, None] * t
    y = a.y[rows, k, None] + a.vy[rows, k, None] * t
    h = np.broadcast_to(a.heading[rows, k, None], x.shape)
    v = np.broadcast_to(np.hypot(a.vx[rows, k], a.vy[rows, k])[:, None], x.shape)
    return np.stack([x, y, h, v], axis=-1)


def _cv_ego(state: np.ndarray, steps: int, dt_s: float) -> np.ndarray:
    """[steps, 4] ego keeping heading and speed from ``state`` [4]."""
    t = dt_s * np.arange(1, steps + 1)
    x0, y0, h, v = state
    return np.stack([x0 + v * np.cos(h) * t, y0 + v * np.sin(h) * t,
                     np.full_like(t, h), np.full_like(t, v)], axis=-1)


def _agent_meta(scene: Scene, rows: np.ndarray) -> dict:
    a = scene.agents
    if a.num_agents == 0:
        return dict(agent_ids=np.zeros(0, np.int64), agent_size=np.zeros((0, 2)),
                    agent_type=np.zeros(0, np.int8))
    return dict(agent_ids=a.ids[rows], agent_size=np.stack([a.length[rows], a.width[rows]], -1),
                agent_type=a.agent_type[rows])


def _check_state(scene: Scene) -> np.ndarray:
    s = np.asarray(scene.ego_state, np.float64)
    if not np.all(np.isfinite(s)):
        raise ValueError(f"Scene({scene.name}): ego state at the current step is not finite: {s}")
    return s


def constant_velocity_prediction(scene: Scene, steps: int = HORIZON_STEPS) -> Prediction:
    """Every agent observed now, and the ego, keep their current velocity for ``steps``.

    Returns:
        Prediction with ``ego`` [steps, 4], ``agents`` [M, steps, 4] (M = agents valid now),
        ``agent_valid`` all True, ``source="constant_velocity"``.
    """
    rows = _current_agents(scene)
    agents = _cv_agents(scene, rows, steps) if rows.size else np.zeros((0, steps, 4))
    return Prediction(ego=_cv_ego(_check_state(scene), steps, scene.dt_s), agents=agents,
                      agent_valid=np.ones(agents.shape[:2], bool), dt_s=scene.dt_s,
                      source="constant_velocity", **_agent_meta(scene, rows))


def expert_prediction(scene: Scene, steps: int = HORIZON_STEPS) -> Prediction:
    """The recorded futures (test use): ego expert and the agents observed now.

    Steps where the ego's recording has ended are filled by constant velocity from its last
    recorded state; agents keep their recorded validity.
    """
    s0 = _check_state(scene)
    ego, valid = scene.expert(steps)
    ego = ego.copy()
    if not valid.all():
        last = int(np.flatnonzero(valid)[-1]) if valid.any() else -1
        anchor = ego[last] if last >= 0 else s0
        ego[last + 1:] = _cv_ego(anchor, steps - last - 1, scene.dt_s)
    rows = _current_agents(scene)
    if rows.size:
        fut = scene.agents_future(steps).select(rows)
        agents, agent_valid = fut.states(), fut.valid.copy()
    else:
        agents, agent_valid = np.zeros((0, steps, 4)), np.zeros((0, steps), bool)
    return Prediction(ego=ego, agents=agents, agent_valid=agent_valid, dt_s=scene.dt_s,
                      source="expert", **_agent_meta(scene, rows))


def complete_prediction(scene: Scene, prediction: Prediction) -> Prediction:
    """Add the agents observed now that ``prediction`` lacks, with constant velocity.

    Agents are matched by track id; the prediction's own agents come first, unchanged.
    """
    rows = _current_agents(scene)
    if rows.size == 0:
        return prediction
    missing = rows[~np.isin(scene.agents.ids[rows], prediction.agent_ids)]
    if missing.size == 0:
        return prediction
    steps = prediction.ego.shape[0]
    meta = _agent_meta(scene, missing)
    return dataclasses.replace(
        prediction,
        agents=np.concatenate([prediction.agents.reshape(-1, steps, 4),
                               _cv_agents(scene, missing, steps)]),
        agent_ids=np.concatenate([prediction.agent_ids, meta["agent_ids"]]),
        agent_size=np.concatenate([prediction.agent_size.reshape(-1, 2), meta["agent_size"]]),
        agent_type=np.concatenate([prediction.agent_type, meta["agent_type"]]).astype(np.int8),
        agent_valid=np.concatenate([prediction.agent_valid.reshape(-1, steps),
                                    np.ones((missing.size, steps), bool)]))


def with_constant_velocity_agents(scene: Scene, prediction: Prediction,
                                  behind_m: float = 0.0) -> Prediction:
    """``prediction`` plus a constant-velocity hypothesis of every agent observed now that is
    not behind the ego (its centre more than ``behind_m`` behind the ego's front bumper).

    The planning context then holds both futures of such an agent: the joint prediction's
    (which reacts to the ego's plan) and the one where it keeps its velocity (it does not
    yield). Agents behind are left to the prediction: a faster car behind is the follower's
    to avoid. The extra hypotheses share the agent's id.
    """
    rows = _current_agents(scene)
    if rows.size == 0:
        return prediction
    s0 = _check_state(scene)
    a, k = scene.agents, scene.current
    lon = (a.x[rows, k] - s0[0]) * np.cos(s0[2]) + (a.y[rows, k] - s0[1]) * np.sin(s0[2])
    rows = rows[lon > 0.5 * scene.vehicle.length_m - behind_m]
    if rows.size == 0:
        return prediction
    steps = prediction.ego.shape[0]
    meta = _agent_meta(scene, rows)
    return dataclasses.replace(
        prediction,
        agents=np.concatenate([prediction.agents.reshape(-1, steps, 4),
                               _cv_agents(scene, rows, steps)]),
        agent_ids=np.concatenate([prediction.agent_ids, meta["agent_ids"]]),
        agent_size=np.concatenate([prediction.agent_size.reshape(-1, 2), meta["agent_size"]]),
        agent_type=np.concatenate([prediction.agent_type, meta["agent_type"]]).astype(np.int8),
        agent_valid=np.concatenate([prediction.agent_valid.reshape(-1, steps),
                                    np.ones((rows.size, steps), bool)]))
