"""Closed-loop simulator: protocol, determinism, expert replay, reactive IDM agents, rollout io."""

import numpy as np
import pytest
from worlds import LANE_W, StopPlanner, busy_scene, const_speed, road_scene

from diffusearch.baselines import ExpertPlanner, IDMPlanner
from diffusearch.sim import ScenarioTooShort, load_rollout, save_rollout, simulate

N = 20 + 1 + 230


class Recorder:
    """Wraps a planner and keeps every scene it was shown."""

    def __init__(self, inner):
        self.inner, self.scenes = inner, []

    def plan(self, scene):
        self.scenes.append(scene)
        return self.inner.plan(scene)


def test_protocol_shapes_and_no_peeking():
    rec = Recorder(IDMPlanner())
    r = simulate(busy_scene(), rec, agents="idm", duration_s=3.0)
    assert r.ego.shape == (30, 4) and r.plans.shape == (30, 80, 4)
    assert r.agents.num_steps == 30 and len(r.info["planner_runtime_s"]) == 30
    assert len(rec.scenes) == 30
    for i, sc in enumerate(rec.scenes):
        assert sc.current == 20
        assert not sc.ego.valid[0, 21:].any() and not sc.agents.valid[:, 21:].any()
        assert np.all(sc.agents.x[:, 21:] == 0)
        # the history the planner sees is the executed ego, not the log
        np.testing.assert_allclose(sc.ego_state, r.ego[i])
        if i >= 1:
            np.testing.assert_allclose(sc.ego.states()[0, 19], r.ego[i - 1])
    # agents shown = agents recorded in the rollout
    np.testing.assert_allclose(rec.scenes[7].agents.x[:, 20], r.agents.x[:, 7])


def test_deterministic():
    a = simulate(busy_scene(), IDMPlanner(), agents="idm", duration_s=4.0, seed=3)
    b = simulate(busy_scene(), IDMPlanner(), agents="idm", duration_s=4.0, seed=3)
    np.testing.assert_array_equal(a.ego, b.ego)
    np.testing.assert_array_equal(a.agents.x, b.agents.x)
    np.testing.assert_array_equal(a.plans, b.plans)


def test_expert_replay_under_log_agents_reproduces_log():
    # a log with a speed change and a lane change, so tracking is not trivial
    t = np.arange(N) * 0.1
    v = np.clip(10 + 0.8 * (t - 5), 8, 14)
    x = np.concatenate([[0], np.cumsum(v[:-1] * 0.1)]) - 20 * 0.1 * 10
    y = LANE_W / (1 + np.exp(-(t - 10) * 1.2))
    h = np.arctan2(np.gradient(y), np.gradient(x))
    sc = road_scene([const_speed(-20.0, LANE_W, 9.0, N)])
    ego = np.stack([x - x[20], y, h, v], -1)
    from worlds import tracks

    sc = sc.__class__(**{**{f: getattr(sc, f) for f in sc.__slots__},
                         "ego": tracks(ego[None], ids=[-1], length=4.7, width=1.9)})
    r = simulate(sc, ExpertPlanner(), agents="log")
    assert r.ego.shape[0] == 150
    d = r.ego[:, :2] - r.expert[:, :2]
    h = r.expert[:, 2]
    lat = -d[:, 0] * np.sin(h) + d[:, 1] * np.cos(h)
    assert np.hypot(*d.T).max() < 1.0, np.hypot(*d.T).max()  # LQR lag while accelerating
    assert np.abs(lat).max() < 0.3, np.abs(lat).max()
    assert np.abs(r.ego[:, 3] - r.expert[:, 3]).max() < 0.5
    # log agents are replayed exactly
    np.testing.assert_allclose(r.agents.x[0], sc.agents.x[0, 20:170])


def test_idm_agents_brake_for_stopped_ego():
    # ego stands still; a follower 40 m behind at 10 m/s in the same lane
    sc = road_scene([const_speed(-40.0, 0.0, 10.0, N)], ego_v=0.0)
    r_idm = simulate(sc, StopPlanner(), agents="idm", duration_s=15.0)
    r_log = simulate(sc, StopPlanner(), agents="log", duration_s=15.0)
    gap_idm = r_idm.ego[:, 0] - r_idm.agents.x[0] - 0.5 * (4.7 + 4.5)
    assert gap_idm.min() > 0.5  # stopped behind the ego
    assert r_idm.agents.speed[0, -1] < 0.2
    gap_log = r_log.ego[:, 0] - r_log.agents.x[0] - 0.5 * (4.7 + 4.5)
    assert gap_log.min() < -5  # the log agent drives through the ego


def test_idm_agents_ignore_ego_in_other_lane_and_follow_log_speed():
    sc = road_scene([const_speed(-40.0, LANE_W, 10.0, N)], ego_v=0.0)
    r = simulate(sc, StopPlanner(), agents="idm", duration_s=8.0)
    np.testing.assert_allclose(r.agents.speed[0], 10.0, atol=0.05)
    np.testing.assert_allclose(r.agents.y[0], LANE_W, atol=1e-6)


def test_too_short_and_bad_input():
    valid = np.zeros((1, N), bool)
    sc = road_scene([])
    short = sc.__class__(**{**{f: getattr(sc, f) for f in sc.__slots__},
                            "ego": sc.ego.window(0, 20 + 50)})
    with pytest.raises(ScenarioTooShort, match="need >= 8.0 s"):
        simulate(short, StopPlanner())
    with pytest.raises(ValueError, match="unknown agent mode"):
        simulate(sc, StopPlanner(), agents="smart")
    del valid

    class Bad:
        def plan(self, scene):
            return np.zeros((80, 3))

    with pytest.raises(ValueError, match="shape"):
        simulate(sc, Bad(), duration_s=1.0)


def test_rollout_roundtrip(tmp_path):
    r = simulate(busy_scene(), IDMPlanner(), agents="idm", duration_s=2.0)
    p = save_rollout(r, tmp_path / "run1.npz")
    assert p.exists() and p.with_suffix(".json").exists()
    q = load_rollout(tmp_path / "run1")
    for k in ("ego", "ego_accel", "ego_steer", "expert", "expert_valid", "plans"):
        np.testing.assert_array_equal(getattr(q, k), getattr(r, k))
    for k in ("x", "y", "heading", "speed", "valid", "ids", "agent_type"):
        np.testing.assert_array_equal(getattr(q.agents, k), getattr(r.agents, k))
    assert q.info == r.info and q.route == r.route and q.vehicle == r.vehicle
    assert set(q.map.lanes) == set(r.map.lanes)
    np.testing.assert_array_equal(q.map.lanes[1].centerline, r.map.lanes[1].centerline)
    assert q.map.drivable_area.equals(r.map.drivable_area)
    with np.load(p, allow_pickle=False) as z:  # no pickled objects inside
        assert all(z[k].dtype != object for k in z.files)
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        load_rollout(tmp_path / "missing")


@pytest.mark.slow
def test_diffusearch_planner_runs_in_closed_loop():
    """The Planner with the diffusion model (random weights: no trained file needed) in the loop."""
    import torch

    import diffusearch.model as model_mod
    import diffusearch.planner as planner_mod

    torch.set_num_threads(1)
    pl = planner_mod.Planner(model=model_mod.DiffusionModel(), refiner="none", guidance=False,
                             proposal="model")
    a = simulate(busy_scene(), pl, agents="idm", duration_s=0.5, seed=1)
    b = simulate(busy_scene(), pl, agents="idm", duration_s=0.5, seed=1)
    assert a.ego.shape == (5, 4) and np.all(np.isfinite(a.plans))
    np.testing.assert_array_equal(a.ego, b.ego)  # seeded per step: reproducible


def test_real_scene_expert_replay_and_idm_agents(data_dir):
    """On a recorded val scene: the expert under log agents tracks its log, the ego does not
    depend on the agent mode, and IDM agents start where they were recorded."""
    from diffusearch.experiments.scenes import benchmark_scenes

    scenes, _ = benchmark_scenes("val", datasets=["exiD"], data_dir=data_dir, max_per_dataset=1)
    assert scenes, "no exiD val scene"
    sc = scenes[0]
    r = simulate(sc, ExpertPlanner(), agents="log")
    assert r.ego.shape[0] >= 80
    assert np.hypot(*(r.ego[:, :2] - r.expert[:, :2]).T).max() < 1.5
    ri = simulate(sc, ExpertPlanner(), agents="idm")
    np.testing.assert_allclose(ri.ego, r.ego)  # the expert ignores the agents
    c = sc.current
    moved = ri.agents.valid[:, 0]
    np.testing.assert_allclose(ri.agents.x[moved, 0], sc.agents.x[moved, c], atol=0.3)
    assert ri.info["idm_agents"] >= 1
