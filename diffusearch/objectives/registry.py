"""The objective registry: each driving objective is defined once and collected here.

A term written with the array namespace :mod:`diffusearch.objectives.xp` is ONE function that
serves every backend (torch guidance and MCTS reward, the CasADi cost)::

    @dataclass(frozen=True)
    class OverSpeedParams(ObjectiveParams):
        tolerance: float = 0.05

    @objective("over_speed", weight=1.0, params=OverSpeedParams, xp=True)
    def over_speed(ego, ctx, p):    # ego [B, T, 4], ctx fields: docs/OBJECTIVES.md -> [B] >= 0
        v_max = (1.0 + p.tolerance) * ctx.speed_limit_mps   # xp.* functions, arithmetic and
        return xp.mean(xp.square(xp.relu(ego[..., 3] - v_max)), -1)   # indexing only

(examples/custom_objective.py). A torch-only term (``xp=False``, the default) may attach a
hand-written CasADi form with ``@over_speed.casadi``; an xp term may replace its compiled CasADi
form the same way (the exception: terms that need a smooth approximation inside the NLP, e.g.
collision).

Weights and parameters travel in an :class:`ObjectiveSet`, the ONE object that guidance, MCTS
reward and CasADi cost are compiled from (:mod:`diffusearch.objectives.compile`).
"""

from __future__ import annotations

import dataclasses
import enum
import inspect
import math
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Callable, Generic, Mapping, Sequence, TypeVar

from diffusearch.objectives.casadi_context import sym_inputs
from diffusearch.objectives.xp import Sym

# the paper's four terms (section 3.1); ObjectiveSet.default() uses exactly these
PAPER_OBJECTIVES: tuple[str, ...] = ("collision", "drivable", "progress", "comfort")


class Backend(enum.Enum):
    """Where a cost function runs."""

    TORCH = "torch"  # guidance (with grad) and MCTS rewards (under torch.no_grad)
    CASADI = "casadi"  # symbolic cost term inside the refiner's NLP
    NUMPY = "numpy"  # optional twin (not needed by any built-in stage)


class BackendMissingError(LookupError):
    """A stage needs a backend that an objective does not implement."""


@dataclass(frozen=True)
class ObjectiveParams:
    """Base of every objective's parameters: a frozen dataclass of thresholds (units in names).

    ``validate`` checks that every float/int field is finite; subclasses add their own rules
    by overriding it and calling ``super().validate()``.
    """

    def validate(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isfinite(v):
                raise ValueError(f"{type(self).__name__}.{f.name} must be finite, got {v}")

    def replace(self, **changes: Any) -> "ObjectiveParams":
        """Copy with some fields changed (unknown fields raise TypeError naming them)."""
        known = {f.name for f in dataclasses.fields(self)}
        bad = sorted(set(changes) - known)
        if bad:
            raise TypeError(f"{type(self).__name__} has no field(s) {bad}; fields: {sorted(known)}")
        out = dataclasses.replace(self, **changes)
        out.validate()
        return out


P = TypeVar("P", bound=ObjectiveParams)


@dataclass(frozen=True)
class ObjectiveSpec(Generic[P]):
    """One registered objective: its name, default weight, parameter type and backends.

    ``impls`` is mutable only through the handle's ``.casadi`` / ``.numpy`` decorators.
    """

    name: str
    default_weight: float
    params_type: type[ObjectiveParams]
    impls: dict  # {Backend: callable}
    doc: str = ""
    casadi_rtol: float = 1e-6  # documented |casadi - torch| <= rtol * torch bound (contract suite)
    xp: bool = False  # the torch function is written with objectives.xp (one form for all)

    @property
    def casadi_compiled(self) -> bool:
        """Whether the CasADi form is the xp function itself (no hand-written override)."""
        return getattr(self.impls.get(Backend.CASADI), "xp_compiled", False)

    def impl(self, backend: Backend, stage: str = "") -> Callable[..., Any]:
        """The implementation for ``backend`` or :class:`BackendMissingError` naming both."""
        fn = self.impls.get(backend)
        if fn is None:
            where = f" (needed by {stage})" if stage else ""
            raise BackendMissingError(
                f"objective {self.name!r} has no {backend.value} backend{where}; attach one with "
                f"@{self.name}.{backend.value} or leave the term out of this stage's ObjectiveSet "
                f"(ObjectiveSet.without({self.name!r}))")
        return fn

    @property
    def backends(self) -> tuple[Backend, ...]:
        return tuple(b for b in Backend if b in self.impls)


_REGISTRY: dict[str, ObjectiveSpec] = {}


def _check_signature(fn: Callable[..., Any], what: str) -> None:
    """A cost function takes exactly three positional arguments (trajectory, context, params)."""
    name = getattr(fn, "__qualname__", repr(fn))
    mod = getattr(fn, "__module__", "?")
    if not callable(fn):
        raise TypeError(f"{what}: {name!r} is not callable")
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError) as e:  # builtins without signature
        raise TypeError(f"{what}: cannot inspect the signature of {mod}.{name}: {e}") from e
    pos = [p for p in sig.parameters.values()
           if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    required_kw = [p for p in sig.parameters.values()
                   if p.kind == p.KEYWORD_ONLY and p.default is p.empty]
    var = any(p.kind == p.VAR_POSITIONAL for p in sig.parameters.values())
    required_pos = [p for p in pos if p.default is p.empty]
    if required_kw or len(required_pos) > 3 or (len(pos) < 3 and not var):
        raise TypeError(
            f"{what}: {mod}.{name}{sig} must take exactly (ego, ctx, params) -- three positional "
            f"arguments: the ego trajectory, the context and the objective's parameters")


class ObjectiveHandle(Generic[P]):
    """What :func:`objective` returns: callable like the torch function, plus backend decorators."""

    def __init__(self, spec: ObjectiveSpec):
        self.spec = spec
        self.__doc__ = spec.doc
        self.__name__ = spec.name

    def _attach(self, backend: Backend, fn: Callable[..., Any]) -> Callable[..., Any]:
        _check_signature(fn, f"@{self.spec.name}.{backend.value}")
        old = self.spec.impls.get(backend)
        if old is not None and not getattr(old, "xp_compiled", False):
            raise ValueError(f"objective {self.spec.name!r} already has a {backend.value} backend")
        self.spec.impls[backend] = fn
        return fn

    def casadi(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """Decorator: attach a hand-written CasADi form ``(ego [T,4] MX, cctx: CasadiContext,
        params) -> MX scalar >= 0`` (replaces the compiled form of an xp term)."""
        return self._attach(Backend.CASADI, fn)

    def numpy(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """Decorator: attach a numpy twin ``(ego [B,T,4], ctx, params) -> [B]`` (optional)."""
        return self._attach(Backend.NUMPY, fn)

    def __call__(self, ego, tctx, params=None):
        """Evaluate the torch cost ``[B]`` (default params when ``params`` is None)."""
        p = self.spec.params_type() if params is None else params
        return self.spec.impls[Backend.TORCH](ego, tctx, p)

    def __repr__(self) -> str:
        return f"<objective {self.spec.name!r} backends={[b.value for b in self.spec.backends]}>"


def objective(name: str, *, weight: float, params: type = ObjectiveParams,
              casadi_rtol: float = 1e-6, xp: bool = False
              ) -> Callable[[Callable[..., Any]], ObjectiveHandle]:
    """Register a cost ``fn(ego [B,T,4], ctx, params) -> [B] >= 0`` under ``name``.

    Args:
        name: unique objective name (ValueError if already registered).
        weight: default weight in ``sum_k w_k * O_k`` (finite, >= 0).
        params: an :class:`ObjectiveParams` frozen-dataclass subclass; its defaults are the
            term's default parameters.
        casadi_rtol: documented relative error of the CasADi form against the torch term (the
            contract suite checks it on its test trajectories; 1e-6 = an exact form).
        xp: ``fn`` computes only with :mod:`diffusearch.objectives.xp`: it is also compiled into
            the term's CasADi form (B = 1, same layout and frame); no ``.casadi`` twin needed.
    Raises:
        TypeError: wrong signature (raised at decoration time, naming the function) or bad params.
        ValueError: duplicate name or invalid weight.
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"objective name must be an identifier string, got {name!r}")
    if not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight >= 0):
        raise ValueError(f"objective {name!r}: weight must be finite and >= 0, got {weight!r}")
    if not (isinstance(params, type) and issubclass(params, ObjectiveParams)
            and dataclasses.is_dataclass(params)):
        raise TypeError(f"objective {name!r}: params must be an ObjectiveParams dataclass "
                        f"subclass, got {params!r}")

    def deco(fn: Callable[..., Any]) -> ObjectiveHandle:
        _check_signature(fn, f"@objective({name!r})")
        impls = {Backend.TORCH: fn}
        if xp:
            impls[Backend.CASADI] = _compiled_casadi(name, fn)
        spec: ObjectiveSpec[Any] = ObjectiveSpec(
            name=name, default_weight=float(weight), params_type=params, impls=impls,
            doc=inspect.getdoc(fn) or "", casadi_rtol=float(casadi_rtol), xp=bool(xp))
        register(spec)
        return ObjectiveHandle(spec)

    return deco


def _compiled_casadi(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    """The CasADi form of an xp term: ``fn`` on :class:`~diffusearch.objectives.xp.Sym` inputs."""

    def casadi_form(ego, cctx, p):
        try:
            out = fn(*sym_inputs(ego, cctx), p)
        except (AttributeError, TypeError) as e:
            raise TypeError(f"objective {name!r} (xp=True) failed on CasADi inputs: {e}; use "
                            f"only xp functions, arithmetic and indexing (docs/OBJECTIVES.md)"
                            ) from e
        if not isinstance(out, Sym) or out.shape != (1,):
            got = out.shape if isinstance(out, Sym) else type(out).__name__
            raise TypeError(f"objective {name!r} (xp=True): on CasADi inputs it must return "
                            f"xp arrays of shape [B] = (1,), got {got}; use only xp functions, "
                            f"arithmetic and indexing")
        return out.mx

    # a marker attribute on the function (read with getattr)
    casadi_form.xp_compiled = True  # type: ignore[attr-defined]
    casadi_form.__qualname__ = f"{getattr(fn, '__qualname__', name)}.casadi_form"
    return casadi_form


def register(spec: ObjectiveSpec) -> None:
    """Add a spec to the registry (ValueError on a duplicate name)."""
    if spec.name in _REGISTRY:
        old = _REGISTRY[spec.name].impls.get(Backend.TORCH)
        where = f" (by {getattr(old, '__module__', '?')}.{getattr(old, '__qualname__', '?')})"
        raise ValueError(f"objective {spec.name!r} has already been registered{where}")
    _REGISTRY[spec.name] = spec


def unregister(name: str) -> None:
    """Remove an objective (for tests and interactive re-definition)."""
    get(name)
    del _REGISTRY[name]


def get(name: str) -> ObjectiveSpec:
    """The spec registered as ``name``; KeyError listing the registered names."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown objective {name!r}; registered: {sorted(_REGISTRY)}") from None


def names() -> tuple[str, ...]:
    """Registered objective names, in registration order."""
    return tuple(_REGISTRY)


def _coerce_params(spec: ObjectiveSpec, value: Any) -> ObjectiveParams:
    if isinstance(value, spec.params_type):
        value.validate()
        return value
    if isinstance(value, Mapping):
        return spec.params_type().replace(**value)
    raise TypeError(f"objective {spec.name!r}: params must be a {spec.params_type.__name__} or a "
                    f"dict of its fields, got {type(value).__name__}")


@dataclass(frozen=True)
class ObjectiveSet:
    """The weighted objectives one stage optimises: names, weights and parameters.

    Every consumer (guidance, MCTS reward, CasADi cost, logs) receives one of these; the
    per-stage switches of the paper's ablations are simply different sets, e.g.
    ``ObjectiveSet.default().without("comfort")`` or ``.only("collision", "drivable")``.

    Attributes:
        specs: the active terms in a fixed order.
        weights: {name: w >= 0} (read-only mapping).
        params: {name: ObjectiveParams} (read-only mapping).
    """

    specs: tuple[ObjectiveSpec, ...]
    weights: Mapping[str, float]
    params: Mapping[str, ObjectiveParams]

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_names(cls, names: Sequence[str], *, weights: Mapping[str, float] | None = None,
                   params: Mapping[str, Any] | None = None) -> "ObjectiveSet":
        """Set of the registered objectives ``names`` (default weights/params unless given)."""
        if isinstance(names, str):
            names = (names,)
        if len(set(names)) != len(names):
            raise ValueError(f"ObjectiveSet: duplicate names in {list(names)}")
        specs = tuple(get(n) for n in names)
        w = {s.name: s.default_weight for s in specs}
        p = {s.name: s.params_type() for s in specs}
        out = cls(specs=specs, weights=MappingProxyType(w), params=MappingProxyType(p))
        if weights:
            out = out.with_weights(**weights)
        if params:
            out = out.with_params(**params)
        return out

    @classmethod
    def default(cls) -> "ObjectiveSet":
        """The paper's four terms (collision, drivable, progress, comfort), default weights."""
        return cls.from_names(PAPER_OBJECTIVES)

    @classmethod
    def all_registered(cls) -> "ObjectiveSet":
        """Every registered objective (including user terms), default weights."""
        return cls.from_names(names())

    # ------------------------------------------------------------------ queries
    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.specs)

    def __len__(self) -> int:
        return len(self.specs)

    def __contains__(self, name: object) -> bool:
        return name in self.weights

    def require(self, backend: Backend, stage: str = "") -> None:
        """Raise :class:`BackendMissingError` if any term lacks ``backend`` (names both)."""
        for s in self.specs:
            s.impl(backend, stage)

    def key(self) -> tuple:
        """Hashable identity (names, weights, params): used to cache compiled evaluators."""
        return tuple((s.name, self.weights[s.name], self.params[s.name]) for s in self.specs)

    def __hash__(self) -> int:
        return hash(self.key())

    # ------------------------------------------------------------------ derived sets
    def _check_known(self, names: Sequence[str], what: str) -> None:
        bad = [n for n in names if n not in self.weights]
        if bad:
            raise KeyError(f"ObjectiveSet.{what}: {bad} not in this set {list(self.names)} "
                           f"(registered: {sorted(_REGISTRY)})")

    def without(self, *names: str) -> "ObjectiveSet":
        """The set minus some terms (KeyError for names not in the set)."""
        self._check_known(names, "without")
        keep = tuple(s for s in self.specs if s.name not in names)
        return ObjectiveSet(keep, MappingProxyType({s.name: self.weights[s.name] for s in keep}),
                            MappingProxyType({s.name: self.params[s.name] for s in keep}))

    def only(self, *names: str) -> "ObjectiveSet":
        """The subset of some terms, in the set's order (KeyError for names not in the set)."""
        self._check_known(names, "only")
        return self.without(*[n for n in self.names if n not in names])

    def including(self, *names: str) -> "ObjectiveSet":
        """The set plus registered terms (default weight/params); existing names are kept."""
        new = [n for n in names if n not in self.weights]
        other = ObjectiveSet.from_names(new)
        return ObjectiveSet(self.specs + other.specs,
                            MappingProxyType({**self.weights, **other.weights}),
                            MappingProxyType({**self.params, **other.params}))

    def with_weights(self, **weights: float) -> "ObjectiveSet":
        """Copy with some weights changed (finite, >= 0)."""
        self._check_known(list(weights), "with_weights")
        for n, v in weights.items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"ObjectiveSet.with_weights: weight of {n!r} must be finite and "
                                 f">= 0, got {v!r}")
        w = {**self.weights, **{n: float(v) for n, v in weights.items()}}
        return dataclasses.replace(self, weights=MappingProxyType(w))

    def with_params(self, **params: Any) -> "ObjectiveSet":
        """Copy with some terms' params replaced (an instance or a dict of field overrides)."""
        self._check_known(list(params), "with_params")
        specs = {s.name: s for s in self.specs}
        p = dict(self.params)
        for n, v in params.items():
            if isinstance(v, Mapping):
                p[n] = self.params[n].replace(**v)
            else:
                p[n] = _coerce_params(specs[n], v)
        return dataclasses.replace(self, params=MappingProxyType(p))

    def validate(self) -> None:
        """Check weights and params (raises naming the term)."""
        for s in self.specs:
            w = self.weights[s.name]
            if not (math.isfinite(w) and w >= 0):
                raise ValueError(f"ObjectiveSet: weight of {s.name!r} must be finite >= 0, got {w}")
            if not isinstance(self.params[s.name], s.params_type):
                raise TypeError(f"ObjectiveSet: params of {s.name!r} must be "
                                f"{s.params_type.__name__}")
            self.params[s.name].validate()

    def __repr__(self) -> str:
        return "ObjectiveSet(" + ", ".join(f"{n}={self.weights[n]:g}" for n in self.names) + ")"
