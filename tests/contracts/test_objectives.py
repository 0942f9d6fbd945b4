"""Contract suite run over every registered objective (incl. examples/custom_objective.py).

World: a hand-built straight two-lane road along +x (lanes at y = 0 and y = 3.5 m, 3.5 m wide,
limit 15 m/s), the ego at the origin driving 10 m/s in lane 1.
"""

from __future__ import annotations

import importlib.util
import pathlib
import sys

import numpy as np
import pytest
import shapely
import torch

from diffusearch import objectives as ob
from diffusearch.types import Lane, Map, Prediction, Scene, Tracks

ROOT = pathlib.Path(__file__).resolve().parents[2]
T = 80


def _load_example():
    name = "diffusearch_example_custom_objective"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / "custom_objective.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


_load_example()
NAMES = ob.names()


# ----------------------------------------------------------------------------- tiny world
def _road() -> Map:
    lanes = {}
    xs = np.linspace(-60, 400, 47)
    for k in (0, 1):
        c = np.c_[xs, np.full_like(xs, 3.5 * k)]
        lanes[k + 1] = Lane(id=k + 1, centerline=c, left=c + [0, 1.75], right=c - [0, 1.75],
                            speed_limit_mps=15.0)
    return Map(lanes=lanes, drivable_area=shapely.union_all([ln.polygon() for ln in lanes.values()]))


MAP = _road()


def _tracks(states: np.ndarray) -> Tracks:
    n, t = states.shape[:2]
    return Tracks(ids=np.arange(n) + 1, x=states[..., 0], y=states[..., 1], heading=states[..., 2],
                  speed=states[..., 3], vx=states[..., 3] * np.cos(states[..., 2]),
                  vy=states[..., 3] * np.sin(states[..., 2]), length=np.full(n, 4.7),
                  width=np.full(n, 1.9), agent_type=np.zeros(n, np.int8), valid=np.ones((n, t), bool))


def _line(x0, y0, v, steps, start=0):
    k = np.arange(start, start + steps) * 0.1
    return np.stack([x0 + v * k, np.full(steps, y0), np.zeros(steps), np.full(steps, v)], -1)


def _context(agent_starts):
    """Scene with agents (x0, y0, v) and its context (agents predicted at constant velocity)."""
    hist = 21
    ego = _tracks(_line(-20.0, 0.0, 10.0, hist + T)[None])
    ag = _tracks(np.stack([_line(x - 20 / 10 * v, y, v, hist + T) for x, y, v in agent_starts]))
    scene = Scene(map=MAP, agents=ag, ego=ego, current=hist - 1, route=(1,))
    scene.validate()
    fut = ag.window(hist, hist + T)
    pred = Prediction(ego=ego.window(hist, hist + T).states()[0], agents=fut.states(),
                      agent_ids=fut.ids, agent_size=np.c_[fut.length, fut.width],
                      agent_type=fut.agent_type, agent_valid=fut.valid)
    return ob.planning_context(scene, pred)


# free: traffic far away; busy: a stopped car 50 m ahead in the ego lane
CTX_FREE = _context([(-60.0, 3.5, 10.0), (300.0, 0.0, 10.0)])
CTX_BUSY = _context([(-60.0, 3.5, 10.0), (50.0, 0.0, 0.0)])

IDEAL = _line(0.0, 0.0, 10.0, T, start=1)  # lane-centred, 10 m/s in the band [7.5, 15], no jerk


def _smooth_offset(dy, ramp_s=3.0):
    k = np.arange(1, T + 1) * 0.1
    u = np.clip(k / ramp_s, 0, 1)
    return dy * u * u * (3 - 2 * u)


def _violations():
    off_road = IDEAL.copy()
    off_road[:, 1] -= _smooth_offset(3.5)  # ends 3.5 m right of lane 1: outside the road
    slow = _line(0.0, 0.0, 2.0, T, start=1)
    slow[:, 0] -= np.linspace(0, 0, T)
    jerky = IDEAL.copy()
    k = np.arange(1, T + 1) * 0.1
    jerky[:, 0] += 0.3 * np.sin(2 * np.pi * k / 0.8)  # jerk amplitude 0.3 (2 pi / 0.8)^3 ~ 145
    off_centre = IDEAL.copy()
    off_centre[:, 1] += _smooth_offset(1.2)
    colliding = _line(0.0, 0.0, 10.0, T, start=1)  # runs into the stopped car at x = 50
    return {
        "collision": (CTX_BUSY, colliding),
        "drivable": (CTX_FREE, off_road),
        "progress": (CTX_FREE, slow),
        "comfort": (CTX_FREE, jerky),
        "lane_margin": (CTX_FREE, off_centre),
    }


VIOLATIONS = _violations()


def _violation(name):
    if name in VIOLATIONS:
        return VIOLATIONS[name]
    # an objective this suite does not know: some catalogue entry must violate it
    for ctx, traj in VIOLATIONS.values():
        if ob.breakdown(ob.ObjectiveSet.from_names([name]), ctx, traj[None])[name][0] > 0:
            return ctx, traj
    pytest.fail(f"objective {name!r}: no trajectory of the catalogue violates it")


def _cost(name, ctx, traj):
    return ob.breakdown(ob.ObjectiveSet.from_names([name]), ctx, np.asarray(traj)[None])[name][0]


def _cost64(name, ctx, traj):
    objs = ob.ObjectiveSet.from_names([name]).with_weights(**{name: 1.0})
    loss = ob.guidance_loss(objs, ctx, dtype=torch.float64)
    return loss(torch.tensor(np.asarray(traj)[None], dtype=torch.float64)).item()


# ----------------------------------------------------------------------------- contracts
@pytest.mark.parametrize("name", NAMES)
def test_zero_on_ideal_positive_on_violation(name):
    assert _cost(name, CTX_FREE, IDEAL) == 0.0
    ctx, bad = _violation(name)
    assert _cost(name, ctx, bad) > 0.0


@pytest.mark.parametrize("name", NAMES)
def test_nonnegative_on_random_trajectories(name, rng):
    batch = IDEAL[None] + np.cumsum(rng.normal(0, 0.3, (64, T, 4)), axis=1) * [1, 1, 0.05, 0.5]
    for ctx in (CTX_FREE, CTX_BUSY):
        c = ob.breakdown(ob.ObjectiveSet.from_names([name]), ctx, batch)[name]
        assert np.isfinite(c).all() and (c >= 0).all()


@pytest.mark.parametrize("name", NAMES)
def test_guidance_and_mcts_evaluator_agree(name, rng):
    objs = ob.ObjectiveSet.from_names([name]).with_weights(**{name: 2.5})
    ctx, bad = _violation(name)
    batch = np.stack([IDEAL, bad] + [bad + rng.normal(0, 0.05, bad.shape) for _ in range(6)])
    g = ob.guidance_loss(objs, ctx)(torch.tensor(batch, dtype=torch.float64)).detach().numpy()
    r = ob.mcts_reward(objs, ctx, compile=False)(batch)
    assert (r <= 0).all() and r[1] < 0
    np.testing.assert_allclose(-r, g, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("name", NAMES)
def test_casadi_twin_within_documented_bound(name, rng):
    spec = ob.get(name)
    if ob.Backend.CASADI not in spec.backends:
        pytest.skip(f"{name} has no CasADi twin")
    objs = ob.ObjectiveSet.from_names([name])
    ctx, bad = _violation(name)
    assert ob.casadi_breakdown(objs, CTX_FREE, IDEAL)[name] == pytest.approx(0.0, abs=1e-9)
    for traj in (bad, bad + rng.normal(0, 0.05, bad.shape) * [1, 1, 0, 0]):
        exact = _cost64(name, ctx, traj)
        smooth = ob.casadi_breakdown(objs, ctx, traj)[name]
        assert smooth > 0
        assert abs(smooth - exact) <= spec.casadi_rtol * exact + 1e-6, (name, exact, smooth)


@pytest.mark.parametrize("name", NAMES)
def test_gradients_finite_and_a_step_lowers_the_cost(name):
    objs = ob.ObjectiveSet.from_names([name])
    ctx, bad = _violation(name)
    loss = ob.guidance_loss(objs, ctx, dtype=torch.float64)
    x = torch.tensor(bad[None], dtype=torch.float64, requires_grad=True)
    c0 = loss(x)
    (g,) = torch.autograd.grad(c0.sum(), x)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    lowered = False
    for step in (1e-1, 3e-2, 1e-2, 3e-3, 1e-3):  # a small enough step along -grad
        x1 = x.detach() - step * g / g.norm()
        if loss(x1).item() < c0.item():
            lowered = True
            break
    assert lowered, f"{name}: no step along -grad lowered the cost {c0.item()}"


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_inf_rejected_naming_the_objective(name, bad):
    objs = ob.ObjectiveSet.from_names([name])
    traj = IDEAL.copy()
    traj[5, 1] = bad
    with pytest.raises(ValueError, match=name):
        ob.guidance_loss(objs, CTX_FREE)(torch.tensor(traj[None]))
    with pytest.raises(ValueError, match=name):
        ob.mcts_reward(objs, CTX_FREE, compile=False)(traj[None])
    with pytest.raises(ValueError, match=name):
        ob.breakdown(objs, CTX_FREE, traj[None])


@pytest.mark.parametrize("name", NAMES)
def test_duplicate_name_rejected(name):
    with pytest.raises(ValueError, match=f"'{name}' has already been registered"):
        @ob.objective(name, weight=1.0)
        def again(ego, tctx, p):
            return ego.sum((1, 2)) * 0
    assert ob.get(name).impls[ob.Backend.TORCH].__name__ != "again"


def test_wrong_signature_rejected_at_decoration_naming_the_function():
    with pytest.raises(TypeError, match="two_args"):
        @ob.objective("never_registered_a", weight=1.0)
        def two_args(ego, tctx):
            return ego.sum()
    with pytest.raises(TypeError, match="four_args"):
        @ob.objective("never_registered_b", weight=1.0)
        def four_args(ego, tctx, p, extra):
            return ego.sum()
    assert "never_registered_a" not in ob.names() and "never_registered_b" not in ob.names()
    handle = ob.get("progress")
    with pytest.raises(TypeError, match="casadi_bad"):
        def casadi_bad(ego):
            return ego
        ob.ObjectiveHandle(handle).casadi(casadi_bad)


def test_missing_backend_names_objective_and_backend():
    @ob.objective("torch_only_term", weight=1.0)
    def torch_only_term(ego, tctx, p):
        return ego[..., 3].mean(-1).clamp_min(0) * 0
    try:
        objs = ob.ObjectiveSet.default().including("torch_only_term")
        ob.guidance_loss(objs, CTX_FREE)  # torch stages are fine
        import casadi as ca

        with pytest.raises(ob.BackendMissingError, match="torch_only_term.*casadi"):
            ob.casadi_cost(objs, ca.MX.sym("x", T, 4), None)
    finally:
        ob.unregister("torch_only_term")


@pytest.mark.slow
def test_custom_objective_example_runs():
    """examples/custom_objective.py end to end: guidance, MCTS reward and an IPOPT solve on a
    synthetic scene all use the user's term (main() checks the outcome and returns 0)."""
    assert _load_example().main() == 0
