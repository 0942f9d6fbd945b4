"""The refiner protocol and the emergency brake that the planner runs after every refiner.

A refiner turns a joint prediction (ego proposal + agents) into a refined ego plan under an
:class:`~diffusearch.objectives.ObjectiveSet` and a :class:`~diffusearch.types.Budget`; the
name registry is :mod:`diffusearch.refiners.registry`.

Every registered refiner is built the same way: a class with a frozen ``Config`` dataclass
(:class:`RefinerConfig`: its options, ``validate()`` raising ValueError naming the field) and
``__init__(self, config=None, **overrides)``, which builds its config with :func:`make_config`
(defaults, then the overrides; validated).
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Protocol, TypeVar, runtime_checkable

import numpy as np

from diffusearch.dynamics import rollout
from diffusearch.geometry import fcl_first_collision
from diffusearch.objectives import ObjectiveSet
from diffusearch.types import Budget, PlanningContext, Prediction, Refinement, VehicleParams


@runtime_checkable
class Refiner(Protocol):
    """Anything with ``refine(prediction, context, objectives, budget) -> Refinement``."""

    def refine(self, prediction: Prediction, context: PlanningContext,
               objectives: ObjectiveSet, budget: Budget) -> Refinement:
        """Refine ``prediction.ego`` ([T, 4], map frame, steps 1..T after ``context.ego_state0``).

        Returns a :class:`Refinement`: ``trajectory`` [T, 4], ``actions`` [T, 2], ``reward``,
        ``breakdown``, ``time_s``, ``status`` (:class:`~diffusearch.types.RefineStatus`),
        ``message`` and refiner-specific ``extras``.
        """
        ...


@runtime_checkable
class RefinerConfig(Protocol):
    """A refiner's options: a frozen dataclass whose ``validate()`` raises ValueError naming
    the field that is out of range."""

    def validate(self) -> None:
        ...


class _DataclassConfig(Protocol):
    """For the checker: what :func:`make_config` needs of ``cfg_type`` (a dataclass with
    ``validate``)."""

    __dataclass_fields__: ClassVar[dict[str, dataclasses.Field[Any]]]

    def validate(self) -> None:
        ...


C = TypeVar("C", bound=_DataclassConfig)


def make_config(cfg_type: type[C], config: C | None = None, overrides: dict[str, Any] | None = None,
                owner: str = "") -> C:
    """The validated ``cfg_type`` of a refiner: ``config`` (None: the defaults) with
    ``overrides`` (field -> value) replaced.

    Raises:
        TypeError: ``config`` is not a ``cfg_type``.
        ValueError: an override that ``cfg_type`` has no field for ("unknown config fields"),
            or a value out of range (``cfg_type.validate``).
    """
    owner = owner or cfg_type.__name__
    if config is None:
        config = cfg_type()
    elif not isinstance(config, cfg_type):
        raise TypeError(f"{owner}: config must be a {cfg_type.__name__}, "
                        f"got {type(config).__name__}")
    if overrides:
        unknown = set(overrides) - {f.name for f in dataclasses.fields(cfg_type)}
        if unknown:
            raise ValueError(f"{owner}: unknown config fields {sorted(unknown)}")
        config = dataclasses.replace(config, **overrides)
    config.validate()
    return config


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
