"""Kinematic bicycle: numpy/torch/CasADi twins agree; trajectory -> actions -> rollout round trip."""

import functools

import numpy as np
import pytest
import torch

from diffusearch.dynamics import (actions_from_trajectory, bicycle_step, center_to_rear,
                                  rear_to_center, rollout)
from diffusearch.synthetic import DENSITIES, SCENARIO_KINDS, make_scenario
from diffusearch.types import VehicleParams

CASES = [(k, d) for k in SCENARIO_KINDS for d in (DENSITIES if k == "dense_lane_change" else ("medium",))]


@functools.lru_cache(maxsize=None)
def _scene(kind, density, seed=0):
    return make_scenario(kind, seed, density)


def _random_inputs(rng, b=64, t=80):
    state0 = np.c_[rng.uniform(-50, 50, (b, 2)), rng.uniform(-np.pi, np.pi, b), rng.uniform(0, 25, b)]
    actions = np.stack([rng.uniform(-9, 4, (b, t)), rng.uniform(-0.7, 0.7, (b, t))], -1)
    return state0, actions


def test_rollout_numpy_and_torch_are_identical(rng):
    state0, actions = _random_inputs(rng)
    veh = VehicleParams()
    out_np = rollout(state0, actions, veh)
    out_t = rollout(torch.tensor(state0), torch.tensor(actions), veh).numpy()
    assert out_np.shape == (64, 80, 4)
    np.testing.assert_allclose(out_t, out_np, rtol=0, atol=1e-9)
    assert (out_np[..., 3] >= 0).all()  # speed clamped at 0 in both


def test_torch_rollout_is_differentiable(rng):
    state0, actions = _random_inputs(rng, b=4, t=20)
    a = torch.tensor(actions, requires_grad=True)
    rollout(torch.tensor(state0), a)[..., :2].sum().backward()
    assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0


def test_casadi_step_matches_numpy(rng):
    import casadi as ca

    sym = ca.MX.sym("s", 6)
    f = ca.Function("f", [sym], list(bicycle_step(*[sym[i] for i in range(6)], wheelbase_m=2.8)))
    for _ in range(20):
        v = np.r_[rng.uniform(-10, 10, 2), rng.uniform(-3, 3), rng.uniform(0, 20),
                  rng.uniform(-8, 3), rng.uniform(-0.6, 0.6)]
        got = np.array([float(o) for o in f(v)])
        want = np.array(bicycle_step(*v, wheelbase_m=2.8))
        np.testing.assert_allclose(got, want, atol=1e-12)


def test_center_rear_conversion_round_trips(rng):
    s = np.c_[rng.normal(size=(10, 2)), rng.uniform(-3, 3, 10), rng.uniform(0, 10, 10)]
    r = center_to_rear(s, 1.4)
    assert np.allclose(np.hypot(*(r[:, :2] - s[:, :2]).T), 1.4)
    np.testing.assert_allclose(rear_to_center(r, 1.4), s, atol=1e-12)


@pytest.mark.parametrize("kind,density", CASES)
def test_expert_round_trip_within_20cm(kind, density):
    """Synthetic expert -> actions_from_trajectory -> rollout reproduces positions over 8 s."""
    scene = _scene(kind, density)
    states = scene.ego.states()[0]
    for start in (scene.current, scene.current + 50, scene.current + 100):
        x0, fut = states[start], states[start + 1:start + 81]
        acts = actions_from_trajectory(x0[None], fut[None], scene.vehicle)
        rec = rollout(x0[None], acts, scene.vehicle)[0]
        err = np.hypot(*(rec[:, :2] - fut[:, :2]).T).max()
        assert err < 0.2, f"{kind} from step {start}: {err:.3f} m"
        assert np.all(np.abs(acts[..., 1]) <= scene.vehicle.max_steer_rad + 1e-12)


def test_round_trip_batched_equals_single():
    scenes = [_scene(k, d) for k, d in CASES[:4]]
    x0 = np.stack([s.ego_state for s in scenes])
    fut = np.stack([s.expert()[0] for s in scenes])
    batched = actions_from_trajectory(x0, fut)
    for i in range(len(scenes)):
        np.testing.assert_allclose(batched[i], actions_from_trajectory(x0[i:i + 1], fut[i:i + 1])[0])


def test_idm_matches_the_formula_and_broadcasts():
    from diffusearch.idm import idm_accel

    v, v0 = np.array([0.0, 5.0, 10.0]), 10.0
    np.testing.assert_allclose(idm_accel(v, v0, np.inf, 0.0), 1.0 * (1 - (v / v0) ** 4))
    # equilibrium: gap = s* with equal speeds and v << v0 -> acceleration ~ 1 - (v/v0)^4 - 1
    s_star = 1.0 + 8.0 * 1.5
    assert idm_accel(8.0, 30.0, s_star, 8.0) == pytest.approx(-(8 / 30) ** 4, abs=1e-12)
    # closing fast on a stopped leader: clipped at -b (nuPlan) or at max_decel_mps2
    assert idm_accel(15.0, 15.0, 5.0, 0.0) == -2.0
    assert idm_accel(15.0, 15.0, 5.0, 0.0, max_decel_mps2=7.0) == -7.0
    # a much faster leader does not cause braking (s* floored at 0)
    assert idm_accel(5.0, 10.0, 3.0, 30.0) == pytest.approx(1 - 0.5 ** 4)
    out = idm_accel(np.full((4, 3), 5.0), np.array([10.0, 20.0, 30.0]), np.full((4, 1), 50.0), 5.0)
    assert out.shape == (4, 3) and np.all(np.diff(out[0]) > 0)
