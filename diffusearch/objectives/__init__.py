"""One objective registry, compiled into torch guidance, MCTS rewards and CasADi costs.

Public API::

    objs = ObjectiveSet.default()                  # collision, drivable, progress, comfort
    ctx = planning_context(scene, prediction)      # once per planning cycle
    loss = guidance_loss(objs, ctx)(ego_torch)     # [B] >= 0, differentiable
    reward = mcts_reward(objs, ctx)(ego)           # [B] numpy <= 0 (the only sign flip)
    cctx = casadi_context(opti, ctx); cctx.set_values(opti, ctx)
    opti.minimize(casadi_cost(objs, X, cctx))      # X: [T, 4] MX
    breakdown(objs, ctx, ego)                      # {name: [B]} unweighted

New terms: decorate ``fn(ego [B,T,4], ctx, params) -> [B]`` with
``@objective(name, weight=..., params=..., xp=True)`` and write it once with the array
namespace :mod:`~diffusearch.objectives.xp` (torch and compiled CasADi; see the ``over_speed``
term in examples/custom_objective.py), or write a torch cost (``xp=False``) and attach
``@fn.casadi``. Terms register when their module is imported.
"""

from diffusearch.objectives import xp
from diffusearch.objectives.registry import (PAPER_OBJECTIVES, Backend, BackendMissingError,
                                             ObjectiveHandle, ObjectiveParams, ObjectiveSet,
                                             ObjectiveSpec, get, names, objective, register,
                                             unregister)
from diffusearch.objectives.context import (DEFAULT_SPEED_LIMIT_MPS, TorchContext,
                                            planning_context, torch_context, with_prediction)
from diffusearch.objectives.casadi_context import (CasadiContext, SymContext, casadi_context,
                                                   sym_inputs)
from diffusearch.objectives.compile import (CompilePolicy, breakdown, casadi_breakdown,
                                            casadi_cost, compile_policy, guidance_loss,
                                            mcts_reward, reset_compile_state,
                                            scored_trajectories, torch_threads)

# the paper's four terms register on import (order = registration order)
from diffusearch.objectives.collision import CollisionParams  # noqa: E402
from diffusearch.objectives.drivable import DrivableParams  # noqa: E402
from diffusearch.objectives.progress import ProgressParams  # noqa: E402
from diffusearch.objectives.comfort import ComfortParams  # noqa: E402
# opt-in terms (not in ObjectiveSet.default())
from diffusearch.objectives.route import RouteKeepingParams  # noqa: E402
from diffusearch.objectives.direction import DrivingDirectionParams  # noqa: E402

__all__ = [
    "PAPER_OBJECTIVES", "Backend", "BackendMissingError", "ObjectiveHandle", "ObjectiveParams",
    "ObjectiveSet", "ObjectiveSpec", "get", "names", "objective", "register", "unregister",
    "DEFAULT_SPEED_LIMIT_MPS", "TorchContext", "planning_context", "torch_context",
    "with_prediction",
    "CasadiContext", "SymContext", "casadi_context", "sym_inputs", "xp", "breakdown",
    "casadi_breakdown", "casadi_cost", "guidance_loss", "mcts_reward", "torch_threads",
    "CompilePolicy", "compile_policy", "reset_compile_state", "scored_trajectories",
    "CollisionParams", "DrivableParams", "ProgressParams", "ComfortParams", "RouteKeepingParams",
    "DrivingDirectionParams",
]
