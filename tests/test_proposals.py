"""Scripted proposals and completion of a model's partial joint prediction."""

import dataclasses

import numpy as np
import pytest

from diffusearch.proposals import (complete_prediction, constant_velocity_prediction,
                                   expert_prediction)

import diffusearch.synthetic  # noqa: E402,F401


@pytest.fixture(scope="module")
def scene():
    from diffusearch.synthetic import make_scenario

    return make_scenario("cut_in", 0)


def test_constant_velocity(scene):
    p = constant_velocity_prediction(scene, steps=30)
    k, a = scene.current, scene.agents
    now = np.flatnonzero(a.valid[:, k])
    assert p.ego.shape == (30, 4) and p.agents.shape == (now.size, 30, 4)
    np.testing.assert_array_equal(p.agent_ids, a.ids[now])
    s0 = scene.ego_state
    heading = np.array([np.cos(s0[2]), np.sin(s0[2])])
    np.testing.assert_allclose(p.ego[-1, :2], s0[:2] + 3.0 * s0[3] * heading)
    np.testing.assert_allclose(p.agents[:, 9, 0], a.x[now, k] + a.vx[now, k] * 1.0)
    dy = np.diff(p.agents[..., 1], axis=1)  # [M, 29] per-step y motion = vy * dt
    np.testing.assert_allclose(dy, np.broadcast_to(0.1 * a.vy[now, k, None], dy.shape), atol=1e-9)


def test_expert_is_the_recording(scene):
    p = expert_prediction(scene)
    ego, valid = scene.expert(80)
    np.testing.assert_allclose(p.ego[valid], ego[valid])
    fut = scene.agents_future(80)
    row = int(np.flatnonzero(scene.agents.ids == p.agent_ids[0])[0])
    np.testing.assert_allclose(p.agents[0][p.agent_valid[0]], fut.states()[row][fut.valid[row]])


def test_expert_fills_an_ended_recording(scene):
    valid = scene.ego.valid.copy()
    valid[0, scene.current + 41:] = False
    short = dataclasses.replace(scene, ego=dataclasses.replace(scene.ego, valid=valid))
    p = expert_prediction(short)
    assert np.all(np.isfinite(p.ego))
    step = p.ego[41:, :2] - p.ego[40:-1, :2]
    np.testing.assert_allclose(np.hypot(*step.T), 0.1 * p.ego[39, 3], rtol=1e-6)


def test_complete_prediction_adds_missing_agents_by_cv(scene):
    full = constant_velocity_prediction(scene)
    assert full.agents.shape[0] >= 3
    keep = np.arange(full.agents.shape[0]) % 2 == 0
    partial = dataclasses.replace(full, agents=full.agents[keep] + 1.0,
                                  agent_ids=full.agent_ids[keep], agent_size=full.agent_size[keep],
                                  agent_type=full.agent_type[keep],
                                  agent_valid=full.agent_valid[keep], source="model")
    done = complete_prediction(scene, partial)
    assert set(done.agent_ids) == set(full.agent_ids) and len(done.agent_ids) == len(full.agent_ids)
    n = int(keep.sum())
    np.testing.assert_array_equal(done.agents[:n], partial.agents)  # the model's agents come first
    added = {i: r for r, i in enumerate(full.agent_ids)}
    for r, i in enumerate(done.agent_ids[n:], start=n):
        np.testing.assert_allclose(done.agents[r], full.agents[added[i]])
    assert done.source == "model"
    assert complete_prediction(scene, done) is done  # nothing missing: unchanged
