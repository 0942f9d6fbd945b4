"""The refiner protocol, the lazy name registry and the shared emergency brake.

A refiner turns a joint prediction (ego proposal + agents) into a refined ego plan under an
:class:`~diffusearch.objectives.ObjectiveSet` and a :class:`~diffusearch.types.Budget`::

    refiner = get_refiner("mcts", c_puct=1.5)        # keyword arguments -> MCTSConfig
    refinement = refiner.refine(prediction, context, objectives, budget)

Registration is by module path, so ``names()`` lists refiners whose modules are not written
yet (``get_refiner`` then raises ``ModuleNotFoundError`` naming the module). A registered
class defines a frozen ``Config`` dataclass (its options) and takes ``config`` as its only
constructor argument; ``get_refiner(name, **kw)`` builds ``cls(cls.Config(**kw))``.
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from diffusearch.dynamics import rollout
from diffusearch.geometry import fcl_first_collision
from diffusearch.types import Budget, PlanningContext, Prediction, Refinement, VehicleParams

if TYPE_CHECKING:  # only the type of the objective set is needed here
    from diffusearch.objectives import ObjectiveSet


@runtime_checkable
class Refiner(Protocol):
    """Anything with ``refine(prediction, context, objectives, budget) -> Refinement``."""

    def refine(self, prediction: Prediction, context: PlanningContext,
               objectives: "ObjectiveSet", budget: Budget) -> Refinement:
        """Refine ``prediction.ego`` ([T, 4], map frame, steps 1..T after ``context.ego_state0``).

        Returns a :class:`Refinement` with ``trajectory`` [T, 4], ``actions`` [T, 2] and ``info``
        (at least ``reward``, ``breakdown``, ``time_s``, ``failed``, ``message``).
        """
        ...


_REGISTRY: dict[str, str] = {
    "none": "diffusearch.refiners.none:NoneRefiner",
    "mcts": "diffusearch.refiners.mcts.refiner:MCTSRefiner",
    "casadi": "diffusearch.refiners.casadi_refiner:CasadiRefiner",
    "pluto": "diffusearch.refiners.pluto:PlutoRefiner",
}


def register(name: str, target: str | type, *, overwrite: bool = False) -> None:
    """Register a refiner class (or ``"module:Class"`` path) under ``name``.

    Raises:
        ValueError: ``name`` is taken and ``overwrite`` is False.
    """
    if name in _REGISTRY and not overwrite:
        raise ValueError(f"refiner {name!r} is already registered ({_REGISTRY[name]})")
    if not isinstance(target, str):
        target = f"{target.__module__}:{target.__qualname__}"
    _REGISTRY[name] = target


def names() -> tuple[str, ...]:
    """Registered refiner names (also those whose module may not exist yet)."""
    return tuple(_REGISTRY)


def refiner_class(name: str) -> type:
    """Import and return the class registered as ``name``.

    Raises:
        KeyError: unknown name (the message lists the registered ones).
        ModuleNotFoundError: the registered module does not exist (yet).
    """
    if name not in _REGISTRY:
        raise KeyError(f"unknown refiner {name!r}; registered: {', '.join(_REGISTRY)}")
    module, _, attr = _REGISTRY[name].partition(":")
    return getattr(importlib.import_module(module), attr)


def get_refiner(name: str, **config: Any) -> Refiner:
    """Construct the refiner ``name`` with its ``Config(**config)``.

    Raises:
        KeyError: unknown refiner name.
        TypeError: an option that the refiner's ``Config`` does not have (the message lists them).
    """
    cls = refiner_class(name)
    cfg_type = getattr(cls, "Config", None)
    if cfg_type is None:
        return cls(**config)
    known = {f.name for f in dataclasses.fields(cfg_type)}
    unknown = sorted(set(config) - known)
    if unknown:
        raise TypeError(f"refiner {name!r}: unknown option(s) {unknown}; "
                        f"{cfg_type.__name__} has {sorted(known)}")
    return cls(cfg_type(**config))


# ----------------------------------------------------------------------------- emergency brake
def brake_actions(actions: np.ndarray, decel_mps2: float) -> np.ndarray:
    """Full braking along the plan: acceleration ``-decel_mps2``, the plan's steering. [T, 2]."""
    out = np.array(actions, dtype=np.float64, copy=True)
    out[:, 0] = -abs(decel_mps2)
    return out


def first_collision(trajectory: np.ndarray, context: PlanningContext, horizon_steps: int) -> int:
    """First step (0-based) within ``horizon_steps`` where the ego box overlaps a predicted agent
    (exact, python-fcl via :func:`diffusearch.geometry.fcl_first_collision`), else -1.

    Args:
        trajectory: [T, 4] ego centre states, steps 1..T.
        context: provides ``vehicle``, ``agent_boxes`` [M, T, 5] and ``agent_valid`` [M, T].
        horizon_steps: how many steps to check.
    """
    h = min(horizon_steps, trajectory.shape[0], context.agent_boxes.shape[1])
    if context.agent_boxes.shape[0] == 0 or h <= 0:
        return -1
    ego = ego_boxes(trajectory[:h], context.vehicle)
    return fcl_first_collision(ego, context.agent_boxes[:, :h], context.agent_valid[:, :h])


def ego_boxes(trajectory: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
    """[..., T, 4] centre states -> [..., T, 5] boxes (x, y, heading, length, width)."""
    t = np.asarray(trajectory, np.float64)
    size = np.broadcast_to(np.array([vehicle.length_m, vehicle.width_m]), t.shape[:-1] + (2,))
    return np.concatenate([t[..., :3], size], axis=-1)


def emergency_brake(trajectory: np.ndarray, actions: np.ndarray, context: PlanningContext,
                    horizon_steps: int = 30, decel_mps2: float = 6.0
                    ) -> tuple[np.ndarray, np.ndarray, bool]:
    """Brake if the plan collides with the predicted agents within ``horizon_steps`` and
    braking postpones or avoids that collision.

    Braking cannot help against an agent that closes in from behind or alongside (a faster
    car overtaking, a non-yielding follower, a car merging into the ego's side): it brings
    that collision earlier or leaves it where it is, and costs comfort and progress. So the
    braked plan replaces the plan only when its first predicted collision within the
    horizon comes later than the plan's, or never.

    Args:
        trajectory: [T, 4] plan (centre states, steps 1..T).
        actions: [T, 2] its (acceleration, steering).
        context: ``ego_state0``, ``vehicle`` and the predicted agent boxes.
        horizon_steps: checked horizon (default 30 = 3 s).
        decel_mps2: braking deceleration (positive) [m/s^2], capped by ``vehicle.max_decel_mps2``.
    Returns:
        (trajectory [T, 4], actions [T, 2], braked). Unchanged when there is no collision or
        braking does not postpone it.
    """
    first = first_collision(trajectory, context, horizon_steps)
    if first < 0:
        return trajectory, actions, False
    acts = brake_actions(actions, min(decel_mps2, context.vehicle.max_decel_mps2))
    traj = rollout(np.asarray(context.ego_state0, np.float64)[None], acts[None], context.vehicle,
                   context.dt_s)[0]
    first_braked = first_collision(traj, context, horizon_steps)
    if 0 <= first_braked <= first:
        return trajectory, actions, False
    return traj, acts, True
