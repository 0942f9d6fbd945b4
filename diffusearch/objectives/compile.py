"""Compile an :class:`ObjectiveSet` into each stage's evaluator.

* :func:`guidance_loss` -- torch, differentiable, batched: ``sum_k w_k O_k`` ``[B]`` (diffusion
  guidance; the model's own agent estimate may replace the context's agents);
* :func:`mcts_reward` -- the fast batched evaluator of the search: ``-sum_k w_k O_k`` ``[B]``
  numpy, under ``torch.no_grad`` and (for large workloads) ``torch.compile``. **This is the
  only place where cost becomes reward.**
* :func:`casadi_cost` -- the symbolic cost inside the refiner's NLP (xp terms compiled from the
  same function, collision and drivable area as smooth hand-written forms);
* :func:`breakdown` -- unweighted cost per term for logs.

Every term is the same registered function in every torch stage, so guidance and reward cannot
drift apart; the CasADi forms are checked against them by the contract suite
(:mod:`diffusearch.objectives.testing`).

Compile policy (process-wide, explicit; :class:`CompilePolicy`). ``mcts_reward(...,
compile=None)`` runs eager until one ObjectiveSet has scored ``after_trajectories`` trajectories
(default 20 000) in calls of at least ``min_batch`` (default 256) trajectories each in this
process, then switches that set to ``torch.compile``; smaller batches always run eager. Small
workloads (tests, a few planning calls) and small batches, where compiling measured no gain
(docs/OBJECTIVES.md), stay eager; a closed-loop run of large batches pays the compile (20-80 s
on the 2-core machine) once. Only when a kernel is actually compiled is dynamo's global
``cache_size_limit`` raised (to at least ``dynamo_cache_size_limit``, default 64); importing this
module or scoring eagerly leaves dynamo alone. Precedence: ``compile=True/False`` of the call,
then env ``DIFFUSEARCH_COMPILE=0/1`` (read at every call: forces it off/on), then the policy.

    objectives.compile_policy()                              # the current policy
    objectives.compile_policy(after_trajectories=0)          # compile from the first large batch
    objectives.compile_policy(objectives.CompilePolicy())    # back to the defaults
    objectives.reset_compile_state()                         # counters to 0 (e.g. per scene)

The per-set counters are process state: a long run's eager/compiled switch depends on what it
scored before; :func:`reset_compile_state` resets them so a test or a run can make it
deterministic (compiled kernels are kept unless ``kernels=True``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import logging
import os
import threading
from typing import Callable

import casadi as ca
import numpy as np
import torch

from diffusearch.objectives.casadi_context import casadi_context
from diffusearch.objectives.context import TorchContext, torch_context
from diffusearch.objectives.registry import Backend, ObjectiveSet
from diffusearch.types import PlanningContext

log = logging.getLogger(__name__)

# the defaults of CompilePolicy (module docstring)
COMPILE_AFTER_TRAJECTORIES = 20_000
COMPILE_MIN_BATCH = 256
DYNAMO_CACHE_SIZE_LIMIT = 64


@dataclasses.dataclass(frozen=True)
class CompilePolicy:
    """When ``mcts_reward(compile=None)`` switches an ObjectiveSet to ``torch.compile``.

    Attributes:
        after_trajectories: trajectories one set must have scored (in calls of at least
            ``min_batch``) in this process before it compiles (0: at its first such call).
        min_batch: smaller calls run eager and are not counted.
        dynamo_cache_size_limit: dynamo's ``cache_size_limit`` is raised to at least this when
            the first kernel is compiled (never before; never lowered).
    """

    after_trajectories: int = COMPILE_AFTER_TRAJECTORIES
    min_batch: int = COMPILE_MIN_BATCH
    dynamo_cache_size_limit: int = DYNAMO_CACHE_SIZE_LIMIT

    def __post_init__(self):
        for name, low in (("after_trajectories", 0), ("min_batch", 1),
                          ("dynamo_cache_size_limit", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise ValueError(f"CompilePolicy.{name}: must be an int >= {low}, got {v!r}")


@contextlib.contextmanager
def torch_threads(n: int | None = 1):
    """Run the block with ``n`` torch intra-op threads (None: leave them), then restore.

    The planning cycle's tensors are small (batch 1 to a few hundred trajectories), where
    more than one thread only adds synchronisation: on the 2-core machine 2 threads
    made a closed-loop planning step take seconds instead of ~0.1 s (docs/MCTS.md,
    "Closed-loop cycle"). Switching costs < 1 us.
    """
    old = torch.get_num_threads()
    if n is None or n == old:
        yield
        return
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _check_input(objs: ObjectiveSet, ego, stage: str):
    ego = torch.as_tensor(ego)
    if ego.dim() != 3 or ego.shape[-1] != 4:
        raise ValueError(f"{stage} {list(objs.names)}: ego must be [B, T, 4], "
                         f"got {tuple(ego.shape)}")
    if ego.shape[1] < 3:
        raise ValueError(f"{stage} {list(objs.names)}: need T >= 3 steps, got {ego.shape[1]}")
    if not torch.isfinite(ego.detach()).all():
        bad = torch.nonzero(~torch.isfinite(ego.detach()).all(-1).all(-1)).flatten()[:5].tolist()
        raise ValueError(f"objective(s) {list(objs.names)} ({stage}): ego trajectory contains "
                         f"NaN or inf (batch items {bad}...)")
    return ego


def _to_local(ego, tctx: TorchContext):
    """Map frame -> the TorchContext's local frame, in float64 before the cast (precision)."""
    dtype = tctx.ego_state0.dtype
    off = torch.zeros(4, dtype=ego.dtype if ego.is_floating_point() else torch.float64,
                      device=ego.device)
    off[:2] = torch.as_tensor(tctx.origin_xy, dtype=off.dtype)
    return (ego - off).to(dtype)


def _terms(items: tuple, ego, tctx: TorchContext):
    """Stacked unweighted costs ``[K, B]`` of (name, fn, params) items."""
    return torch.stack([fn(ego, tctx, p) for _, fn, p in items])


def _check_terms(objs: ObjectiveSet, costs, b: int, stage: str) -> None:
    if costs.shape != (len(objs), b):
        raise ValueError(f"{stage}: objective costs have shape {tuple(costs.shape)}, expected "
                         f"{(len(objs), b)} (each term must return [B])")
    ok = torch.isfinite(costs.detach()).all(-1)
    if not ok.all():
        bad = [n for n, o in zip(objs.names, ok.tolist()) if not o]
        raise ValueError(f"objective(s) {bad} ({stage}): returned NaN or inf")


def _items(objs: ObjectiveSet, stage: str) -> tuple:
    objs.require(Backend.TORCH, stage)
    objs.validate()
    return tuple((s.name, s.impl(Backend.TORCH), objs.params[s.name]) for s in objs.specs)


def _weights(objs: ObjectiveSet, like):
    return torch.tensor([objs.weights[n] for n in objs.names], dtype=like.dtype, device=like.device)


def guidance_loss(objs: ObjectiveSet, ctx: PlanningContext | TorchContext, *,
                  dtype=None) -> Callable:
    """Differentiable weighted cost for diffusion guidance.

    Returns ``fn(ego, agent_boxes=None, agent_valid=None) -> [B]`` with ``ego`` a ``[B, T, 4]``
    torch tensor in the map frame (gradients flow to it and to ``agent_boxes``). ``agent_boxes``
    (``[M, T, 5]`` or ``[B, M, T, 5]``, map frame) replaces the context's agents, e.g. with the
    model's own estimate; ``agent_valid`` defaults to the context's when the shapes agree, else
    all valid. Raises ValueError naming the objectives on NaN/inf input or output.
    """
    items = _items(objs, "guidance_loss")
    tctx = ctx if isinstance(ctx, TorchContext) else torch_context(ctx, dtype=dtype)

    def loss(ego, agent_boxes=None, agent_valid=None):
        ego = _check_input(objs, ego, "guidance_loss")
        tc = tctx if agent_boxes is None else tctx.with_agents(agent_boxes, agent_valid)
        costs = _terms(items, _to_local(ego, tc), tc)
        _check_terms(objs, costs, ego.shape[0], "guidance_loss")
        return (_weights(objs, costs)[:, None] * costs).sum(0).to(ego.dtype)

    return loss


def breakdown(objs: ObjectiveSet, ctx: PlanningContext | TorchContext,
              ego) -> dict[str, np.ndarray]:
    """Unweighted cost per term ``{name: [B] float64}`` of ``ego`` ``[B, T, 4]`` (map frame)."""
    items = _items(objs, "breakdown")
    tctx = ctx if isinstance(ctx, TorchContext) else torch_context(ctx)
    with torch.inference_mode():
        e = _check_input(objs, ego, "breakdown")
        costs = _terms(items, _to_local(e, tctx), tctx)
        _check_terms(objs, costs, e.shape[0], "breakdown")
    c = costs.double().cpu().numpy()
    return {n: c[k] for k, n in enumerate(objs.names)}


# ----------------------------------------------------------------------------- MCTS reward
_COMPILED: dict = {}  # ObjectiveSet.key() -> compiled _terms (or None after a failed compile)
_SCORED: dict = {}  # ObjectiveSet.key() -> trajectories scored so far (calls >= min_batch)
_LOCK = threading.Lock()
_POLICY = CompilePolicy()


def compile_policy(policy: CompilePolicy | None = None, **changes) -> CompilePolicy:
    """The process's compile policy (module docstring); with arguments, set it first.

    Args:
        policy: the new policy (None: the current one).
        changes: fields of :class:`CompilePolicy` to replace (``after_trajectories=0``).
    Returns:
        The policy in force after the call.
    """
    global _POLICY
    if policy is not None and not isinstance(policy, CompilePolicy):
        raise TypeError(f"compile_policy: needs a CompilePolicy, got {type(policy).__name__}")
    with _LOCK:
        new = policy if policy is not None else _POLICY
        if changes:
            new = dataclasses.replace(new, **changes)
        _POLICY = new
        return new


def reset_compile_state(kernels: bool = False) -> None:
    """Reset every set's scored-trajectory counter to 0 (so the eager/compiled switch no longer
    depends on what this process scored before); ``kernels``: also drop the compiled kernels
    and the record of failed compiles (the next compile starts from scratch)."""
    with _LOCK:
        _SCORED.clear()
        if kernels:
            _COMPILED.clear()


def scored_trajectories(objs: ObjectiveSet) -> int:
    """Trajectories ``objs`` has scored towards the policy's ``after_trajectories``."""
    with _LOCK:
        return _SCORED.get(objs.key(), 0)


def _compile_wanted(key: tuple, batch: int, compile: bool | None) -> bool:
    env = os.environ.get("DIFFUSEARCH_COMPILE")
    if compile is None and env in ("0", "1"):
        compile = env == "1"
    if compile is not None:
        return compile
    with _LOCK:
        policy = _POLICY
        if batch < policy.min_batch:
            return False
        _SCORED[key] = _SCORED.get(key, 0) + batch
        return _SCORED[key] >= policy.after_trajectories


def _compiled_terms(key: tuple, items: tuple):
    """The torch.compile'd ``_terms`` for this set (None if compiling failed: stay eager)."""
    if key not in _COMPILED:
        try:
            import torch._dynamo  # lazy: ~2.5 s to import, only once compiling starts

            # compiling is switched on: dynamo's (global) cache limit as the policy asks
            limit = _POLICY.dynamo_cache_size_limit
            torch._dynamo.config.cache_size_limit = max(torch._dynamo.config.cache_size_limit,
                                                        limit)
            compiled = torch.compile(functools.partial(_terms, items), dynamic=True)

            def run(ego, tctx, _compiled=compiled):
                # nonzero's data-dependent size traced into the graph (one graph per set
                # instead of a graph break at every candidate-pair or near-edge lookup)
                with torch._dynamo.config.patch(capture_dynamic_output_shape_ops=True):
                    return _compiled(ego, tctx)

            _COMPILED[key] = run
        except Exception as e:  # pragma: no cover - platform without a compiler
            log.warning("torch.compile unavailable (%s); MCTS reward stays eager", e)
            _COMPILED[key] = None
    return _COMPILED[key]


def mcts_reward(objs: ObjectiveSet, ctx: PlanningContext | TorchContext, *,
                compile: bool | None = None, num_threads: int | None = 1) -> Callable:
    """Fast batched reward of the search: ``fn(ego [B, T, 4] numpy|torch) -> [B] numpy <= 0``.

    Reward = ``-sum_k w_k O_k`` (the one place where the sign flips). Evaluated under
    ``torch.no_grad`` in float32 in the ego-local frame. ``compile``: True/False forces
    ``torch.compile`` on/off; None (default) follows env ``DIFFUSEARCH_COMPILE``, else the
    process's :func:`compile_policy` (default: compiles once this set has scored 20 000
    trajectories in calls of >= 256; smaller batches always run eager). A failing compile
    logs a warning and falls back to eager. ``num_threads``: torch threads while scoring
    (:func:`torch_threads`; None leaves the caller's setting).
    """
    items = _items(objs, "mcts_reward")
    key = objs.key()
    tctx = ctx if isinstance(ctx, TorchContext) else torch_context(ctx)
    w = _weights(objs, tctx.ego_state0)

    def reward(ego) -> np.ndarray:
        # no_grad rather than inference_mode: dynamo's guards on numpy constants converted inside
        # geometry (torch.as_tensor(_CORNER_SIGNS)) fail under inference_mode (torch 2.13)
        with torch.no_grad(), torch_threads(num_threads):
            e = _check_input(objs, torch.as_tensor(ego), "mcts_reward")
            local = _to_local(e, tctx)
            fn = None
            if _compile_wanted(key, e.shape[0], compile):
                fn = _compiled_terms(key, items)
            costs = None
            if fn is not None:
                try:
                    costs = fn(local, tctx)
                except Exception as ex:  # compiler failure at first call: fall back for good
                    log.warning("compiled MCTS reward failed (%s); falling back to eager", ex)
                    _COMPILED[key] = None
            if costs is None:
                costs = _terms(items, local, tctx)
            _check_terms(objs, costs, e.shape[0], "mcts_reward")
            return (-(w[:, None] * costs).sum(0)).double().cpu().numpy()

    return reward


# ----------------------------------------------------------------------------- CasADi
def casadi_cost(objs: ObjectiveSet, ego_sym, cctx):
    """Weighted symbolic cost ``sum_k w_k O_k`` (MX scalar) of ``ego_sym`` ``[T, 4]`` (map frame).

    Raises :class:`~diffusearch.objectives.registry.BackendMissingError` naming the objective
    when a term has no CasADi form.
    """
    objs.require(Backend.CASADI, "casadi_cost")
    objs.validate()
    if ego_sym.shape != (cctx.horizon, 4):
        raise ValueError(f"casadi_cost: ego_sym must be [{cctx.horizon}, 4], got {ego_sym.shape}")
    total = 0
    for s in objs.specs:
        w = objs.weights[s.name]
        if w:
            total = total + w * s.impl(Backend.CASADI)(ego_sym, cctx, objs.params[s.name])
    return total


def casadi_breakdown(objs: ObjectiveSet, ctx: PlanningContext, ego: np.ndarray, **cctx_kw
                     ) -> dict[str, float]:
    """Numeric value of each term's CasADi form at ``ego`` ``[T, 4]`` (unweighted; tests, logs)."""
    objs.require(Backend.CASADI, "casadi_breakdown")
    opti = ca.Opti()
    cctx = casadi_context(opti, ctx, **cctx_kw)
    x = opti.parameter(cctx.horizon, 4)
    vals = cctx.values(ctx)
    args = [getattr(cctx, k) for k in vals] + [x]
    nums = list(vals.values()) + [np.asarray(ego, np.float64)[:cctx.horizon]]
    out = {}
    for s in objs.specs:
        expr = s.impl(Backend.CASADI)(x, cctx, objs.params[s.name])
        out[s.name] = float(ca.Function("f", args, [expr])(*nums))
    return out
