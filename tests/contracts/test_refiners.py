"""Contract suite run over every registered refiner (``refiners.names()``).

A refiner whose module does not exist yet is skipped with the reason. Every refiner must:
return finite [T, 4] / [T, 2] arrays whose actions reproduce the trajectory through the
kinematic bicycle model and stay within the vehicle limits, fill the common typed fields,
be deterministic, and honour a wall-clock deadline.
"""

import dataclasses
import time
from types import MappingProxyType

import numpy as np
import pytest

from diffusearch import refiners
from diffusearch.dynamics import rollout
from diffusearch.types import Budget, Refinement, RefineStatus

from diffusearch import objectives  # noqa: E402
import diffusearch.synthetic  # noqa: E402,F401

COMMON_FIELDS = {"reward": float, "time_s": float, "failed": bool, "message": str,
                 "status": RefineStatus}
# violations this suite found, reported to the refiner's owner; non-strict xfail, so a fix
# shows up as XPASS and the entry can go
KNOWN_VIOLATIONS: dict[tuple[str, str], str] = {}  # (test, refiner) -> reason, marked xfail


def _known(request, name: str) -> None:
    reason = KNOWN_VIOLATIONS.get((request.node.originalname, name))
    if reason:
        request.applymarker(pytest.mark.xfail(reason=reason, strict=False))


pytestmark = pytest.mark.usefixtures("batch1_torch")  # see tests/conftest.py


@pytest.fixture(scope="module")
def case():
    """A stopped-vehicle scene: CV ego proposal (collides) + recorded agents, 1 m ESDF."""
    from diffusearch.proposals import constant_velocity_prediction, expert_prediction
    from diffusearch.synthetic import make_scenario

    scene = make_scenario("stopped_vehicle", 1)
    pred = dataclasses.replace(expert_prediction(scene),
                               ego=constant_velocity_prediction(scene).ego, source="cv+recorded")
    return scene, pred, objectives.planning_context(scene, pred, esdf_resolution_m=1.0)


def _make(name: str):
    return refiners.get_refiner(name)


@pytest.fixture(scope="module")
def results(case):
    """One default-budget refinement per refiner (computed once, shared by the checks)."""
    return {}


def _refined(name, case, results) -> Refinement:
    if name not in results:
        _, pred, ctx = case
        results[name] = _make(name).refine(pred, ctx, objectives.ObjectiveSet.default(), Budget())
    return results[name]


@pytest.mark.parametrize("name", refiners.names())
def test_shapes_limits_and_dynamics(name, case, results):
    _, pred, ctx = case
    out = _refined(name, case, results)
    assert isinstance(out, Refinement)
    t = pred.ego.shape[0]
    assert out.trajectory.shape == (t, 4) and out.actions.shape == (t, 2)
    assert np.all(np.isfinite(out.trajectory)) and np.all(np.isfinite(out.actions))
    v = ctx.vehicle
    assert np.all(out.actions[:, 0] >= -v.max_decel_mps2 - 1e-6)
    assert np.all(out.actions[:, 0] <= v.max_accel_mps2 + 1e-6)
    assert np.all(np.abs(out.actions[:, 1]) <= v.max_steer_rad + 1e-6)
    replay = rollout(ctx.ego_state0[None], out.actions[None], v, ctx.dt_s)[0]
    err = np.linalg.norm(replay[:, :2] - out.trajectory[:, :2], axis=1).max()
    assert err <= 0.5, f"{name}: actions do not reproduce the trajectory (max {err:.2f} m)"


@pytest.mark.parametrize("name", refiners.names())
def test_common_fields(name, case, results):
    out = _refined(name, case, results)
    for key, typ in COMMON_FIELDS.items():
        value = getattr(out, key)
        ok = isinstance(value, typ) or (typ is float and np.isscalar(value))
        assert ok, (name, key, value)
    assert out.reward <= 0.0 and out.time_s >= 0.0
    assert isinstance(out.breakdown, MappingProxyType) and isinstance(out.extras, MappingProxyType)
    with pytest.raises(TypeError):
        out.extras["x"] = 1  # read-only
    with pytest.raises(dataclasses.FrozenInstanceError):
        out.reward = 0.0


@pytest.mark.parametrize("name", refiners.names())
def test_deterministic(name, case, results):
    _, pred, ctx = case
    first = _refined(name, case, results)
    again = _make(name).refine(pred, ctx, objectives.ObjectiveSet.default(), Budget())
    np.testing.assert_allclose(again.trajectory, first.trajectory, atol=1e-9)


@pytest.mark.parametrize("name", refiners.names())
def test_deadline(name, case, request):
    _known(request, name)
    _, pred, ctx = case
    refiner = _make(name)
    deadline_s = 0.3
    # one-time set-up of a fresh refiner and process (lazy imports, first torch ops, solver
    # construction) is not part of the anytime guarantee: warm up on a tiny budget first
    refiner.refine(pred, ctx, objectives.ObjectiveSet.default(), Budget(simulations=4, deadline_s=0.05))
    t0 = time.perf_counter()
    out = refiner.refine(pred, ctx, objectives.ObjectiveSet.default(),
                         Budget(simulations=None, deadline_s=deadline_s))
    elapsed = time.perf_counter() - t0
    assert np.all(np.isfinite(out.trajectory))
    # with no simulation budget only the deadline stops the refiner; how closely it keeps the
    # deadline is a performance figure, measured by benchmarks/bench_deadline.py (docs/MCTS.md),
    # not asserted here: this checks that it stops at all, even on a starved CPU
    assert elapsed <= 10 * deadline_s, f"{name}: {elapsed:.3f} s for a {deadline_s} s deadline"
