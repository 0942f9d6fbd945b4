"""Contract suite run over every registered objective (incl. examples/custom_objective.py).

The checks live in :mod:`diffusearch.objectives.testing` (users run them on their own terms with
``testing.check(name)``); this suite runs each check on each registered term, plus the
registry's own contracts. World: testing's straight two-lane road.
"""

from __future__ import annotations

import importlib.util
import pathlib
import sys

import pytest

from diffusearch import objectives as ob
from diffusearch.objectives import testing

ROOT = pathlib.Path(__file__).resolve().parents[2]
T = testing.T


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
CTX_FREE = testing.contexts()[0]


# ----------------------------------------------------------------------------- contracts
@pytest.mark.parametrize("check", testing.CHECKS)
@pytest.mark.parametrize("name", NAMES)
def test_contract(name, check):
    if not testing.check(name, checks=(check,)):
        pytest.skip(f"{name} has no CasADi form")


def test_single_definition_terms_have_a_compiled_casadi_form():
    """progress, comfort, route_keeping and the example's over_speed are one xp function each;
    collision and drivable keep hand-written smooth CasADi forms (the exception)."""
    for name in ("progress", "comfort", "route_keeping", "over_speed"):
        spec = ob.get(name)
        assert spec.xp and spec.casadi_compiled, name
    for name in ("collision", "drivable"):
        spec = ob.get(name)
        assert not spec.xp and ob.Backend.CASADI in spec.backends and not spec.casadi_compiled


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
