"""objectives.xp (one term definition for torch and CasADi) and objectives.testing.check."""

from __future__ import annotations

import dataclasses
import importlib.util
import pathlib
import sys

import casadi as ca
import numpy as np
import pytest
import torch

from diffusearch import objectives as ob
from diffusearch.objectives import testing, xp
from diffusearch.objectives.xp import Sym


def _load_example():
    """examples/custom_objective.py (registers over_speed; the contract suite loads it alike)."""
    name = "diffusearch_example_custom_objective"
    if name not in sys.modules:
        path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "custom_objective.py"
        spec = importlib.util.spec_from_file_location(name, path)
        sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules[name])
    return sys.modules[name]


def _num(s: Sym) -> np.ndarray:
    return np.asarray(ca.evalf(s.mx), np.float64).ravel().reshape(s.shape)


A = np.random.default_rng(0).normal(size=(1, 7, 4))
B = np.random.default_rng(1).normal(size=(5,))


@pytest.mark.parametrize("expr", [
    lambda m, a, b: a[..., 0:1] - b,  # broadcasting to [1, 7, 5]
    lambda m, a, b: 2.0 - a[:, 2:-1] * 3 / (1 + m.square(a[:, 2:-1])),
    lambda m, a, b: a[..., None] * b,
    lambda m, a, b: -a[0, ::2, 1] ** 2,
    lambda m, a, b: m.sum(a[..., 0:1] - b, 1),
    lambda m, a, b: m.mean(a[..., 0:1] - b, -1),
    lambda m, a, b: m.amin(a[..., 0:1] - b, -1),
    lambda m, a, b: m.amax(a[..., 0:1] * b, 1),
    lambda m, a, b: m.clip(a, -0.5, 0.2) + m.relu(-a) + m.clip(a, 0.1) + m.clip(a, None, 0.1),
    lambda m, a, b: m.minimum(a[..., 0:1], 0.1) * m.maximum(a[..., 1:2], b),
    lambda m, a, b: m.abs(a) + m.sqrt(m.abs(a)) + m.exp(a) + m.log(1 + m.abs(a)) + m.tanh(a),
    lambda m, a, b: m.cos(a) * m.sin(a),
    lambda m, a, b: m.with_current(a[..., :2], b[:2]),
    lambda m, a, b: m.with_current(a[..., 2], b[3]),
])
def test_sym_matches_torch(expr):
    """Every op of the namespace gives the same values on torch tensors and CasADi Syms."""
    ref = expr(xp, torch.tensor(A), torch.tensor(B)).numpy()
    got = expr(xp, Sym.of(ca.DM(A[0]), A.shape), Sym.const(B))
    assert got.shape == ref.shape
    np.testing.assert_allclose(_num(got), ref, rtol=1e-12, atol=1e-12)


def test_sym_shapes_and_errors():
    s = Sym.of(ca.MX.sym("x", 80, 4), (1, 80, 4))
    assert s[..., 0].shape == (1, 80) and s[:, 1:].shape == (1, 79, 4)
    assert xp.sum(s, 1).shape == (1, 4) and xp.amin(s[..., :2] - Sym.const(np.ones((9, 1, 1, 2))),
                                                    -1).shape == (9, 1, 80)
    with pytest.raises(ValueError):
        s + Sym.const(np.ones(3))  # not broadcastable
    with pytest.raises(ValueError):
        Sym(ca.MX.sym("y", 3), (2, 2))


def _shifted(ctx, dx: float, dy: float):
    """The same world translated by (dx, dy) (map frame far from the origin)."""
    boxes = np.asarray(ctx.agent_boxes, np.float64).copy()
    boxes[..., :2] += [dx, dy]
    return dataclasses.replace(
        ctx, ego_state0=np.asarray(ctx.ego_state0) + [dx, dy, 0, 0], agent_boxes=boxes,
        route_centerline=np.asarray(ctx.route_centerline) + [dx, dy],
        esdf=dataclasses.replace(ctx.esdf, origin_xy=np.asarray(ctx.esdf.origin_xy) + [dx, dy]))


def test_casadi_form_is_in_the_ego_local_frame_like_torch():
    """An xp term sees the same frame on both backends: translating the world changes neither.

    route_keeping (library) on the off-centre case, over_speed (the example) on the fast one."""
    _load_example()
    objs = ob.ObjectiveSet.from_names(["progress", "comfort", "route_keeping", "over_speed"])
    for kind in ("off_centre", "jerky", "slow", "fast"):
        ctx, traj = testing.violations()[kind]
        far, traj_far = _shifted(ctx, 1500.0, -700.0), traj + [1500.0, -700.0, 0, 0]
        here = ob.casadi_breakdown(objs, ctx, traj)
        there = ob.casadi_breakdown(objs, far, traj_far)
        torch_there = ob.breakdown(objs, far, traj_far[None])
        for n in objs.names:
            assert there[n] == pytest.approx(here[n], rel=1e-9, abs=1e-12), (kind, n)
            assert there[n] == pytest.approx(float(torch_there[n][0]), rel=1e-3, abs=1e-6)
        if kind == "off_centre":
            assert here["route_keeping"] > 0 and here["over_speed"] == 0
        if kind == "fast":
            assert here["over_speed"] > 0 and here["route_keeping"] == 0


def test_sym_context_has_the_torch_context_layout():
    """Same field names, shapes and frame on both backends (route resampled on CasADi)."""
    ctx = testing.contexts()[1]
    tctx = ob.torch_context(ctx, dtype=torch.float64)
    opti = ca.Opti()
    cctx = ob.casadi_context(opti, ctx)
    ego_sym = ca.MX.sym("ego", cctx.horizon, 4)
    ego, sctx = ob.sym_inputs(ego_sym, cctx)
    assert ego.shape == (1, cctx.horizon, 4)
    vals = cctx.values(ctx)
    args = [getattr(cctx, k) for k in vals]
    for f in ("ego_state0", "ego_size", "agent_boxes", "agent_valid", "speed_limit_mps"):
        s, t = getattr(sctx, f), getattr(tctx, f)
        assert s.shape == tuple(t.shape), f
        got = np.asarray(ca.Function("f", args, [s.mx])(*vals.values())).ravel().reshape(s.shape)
        want = t.double().numpy()
        if f == "agent_boxes":  # invalid entries differ (parked far vs zeroed)
            got, want = got[tctx.agent_valid.numpy()], want[tctx.agent_valid.numpy()]
        np.testing.assert_allclose(got, want, atol=1e-9, err_msg=f)
    assert sctx.dt_s == tctx.dt_s and sctx.route_centerline.shape == (cctx.route_points, 2)


# ----------------------------------------------------------------------------- testing.check
@pytest.mark.parametrize("name", ob.PAPER_OBJECTIVES)
def test_check_passes_for_the_builtin_terms(name):
    assert testing.check(name) == testing.CHECKS


@pytest.fixture
def term():
    """Register terms for one test, unregister them afterwards."""
    made = []

    def make(name, fn, **kw):
        ob.objective(name, weight=1.0, **kw)(fn)
        made.append(name)
        return ob.get(name)

    yield make
    for n in made:
        ob.unregister(n)


def _speeding(ego, ctx, p):  # a correct xp term: speed above 12 m/s, squared
    return xp.mean(xp.square(xp.relu(ego[..., 3] - 12.0)), -1)


def test_check_passes_for_a_correct_user_term(term):
    term("t_speeding", _speeding, xp=True)
    cases = {"fast": (testing.contexts()[0], testing.line(0.0, 0.0, 14.0, testing.T, start=1))}
    assert testing.check("t_speeding", cases=cases) == testing.CHECKS


@pytest.mark.parametrize("fn, failing", [
    (lambda ego, ctx, p: xp.mean(ego[..., 3] - 12.0, -1), "zero_on_ideal"),
    (lambda ego, ctx, p: _speeding(ego, ctx, p) * 0.0, "positive_on_violation"),
    (lambda ego, ctx, p: _speeding(ego, ctx, p) + xp.mean(xp.minimum(ego[..., 1], 0.0), -1),
     "finite_nonnegative"),
    (lambda ego, ctx, p: _speeding(ego, ctx, p) * ego[..., 3].mean().detach() / 14.0,
     "batch_consistent"),
    (lambda ego, ctx, p: _speeding(ego, ctx, p) + xp.mean(xp.sqrt(xp.square(ego[..., 2])), -1),
     "gradient"),  # |heading| as sqrt(h^2): NaN gradient at h = 0
])
def test_check_fails_naming_the_check(term, fn, failing):
    """Each broken term passes the checks before its flaw and fails the one that finds it."""
    term("t_broken", fn)
    fast = {"fast": (testing.contexts()[0], testing.line(0.0, 0.0, 14.0, testing.T, start=1))}
    with pytest.raises(AssertionError, match=f"'t_broken' failed check '{failing}'"):
        testing.check("t_broken", cases=fast)


def test_check_fails_on_a_wrong_casadi_override(term):
    spec = term("t_twin", _speeding, xp=True)

    def wrong(ego, cctx, p):  # twice the torch value
        return 2.0 * ca.sum1(ca.fmax(ego[:, 3] - 12.0, 0) ** 2) / cctx.horizon
    ob.ObjectiveHandle(spec).casadi(wrong)
    assert not spec.casadi_compiled
    fast = {"fast": (testing.contexts()[0], testing.line(0.0, 0.0, 14.0, testing.T, start=1))}
    with pytest.raises(AssertionError, match="'t_twin' failed check 'casadi_parity'"):
        testing.check("t_twin", cases=fast)
    with pytest.raises(ValueError, match="already has a casadi backend"):
        ob.ObjectiveHandle(spec).casadi(wrong)  # a hand-written form is replaced only once


def test_xp_term_with_torch_only_code_names_the_term(term):
    term("t_torchy", lambda ego, ctx, p: ego[..., 3].mean(-1).clamp_min(0.0), xp=True)
    with pytest.raises(TypeError, match="'t_torchy' .xp=True"):
        ob.casadi_breakdown(ob.ObjectiveSet.from_names(["t_torchy"]), testing.contexts()[0],
                            testing.IDEAL)
    with pytest.raises(KeyError, match="no_such_check"):
        testing.check("t_torchy", checks=("no_such_check",))
