"""The DiffuSearch planner: guided joint diffusion proposal -> MCTS refinement -> emergency brake.

    planner = Planner(refiner="mcts", proposal="model")     # or Planner.from_pretrained()
    plan = planner.plan(scene)                   # Plan(initial, trajectory, prediction, ...)
    Planner(config=PlannerConfig(route_proposal=True, seed=3), refiner="mcts")  # the same options

The planner's options are one frozen, validated :class:`PlannerConfig` (``planner.config``);
keyword arguments of ``Planner(...)`` are a convenience that builds (or overrides) it.

``objectives`` (the refiner's reward) and ``guidance_objectives`` (the diffusion guidance;
default: the same set, as in the paper) are independent ``ObjectiveSet`` s, so a user objective
registered with ``@objectives.objective`` is used by both once it is in the set.

Bad input (documented behaviour):
* a scene without agents plans normally (empty prediction of agents);
* not a ``Scene`` -> ``TypeError``; a non-finite ego state, or an ego speed that its positions
  contradict -> ``ValueError`` naming the field (from ``Scene.validate``);
* an ego farther than ``max_offroad_m`` from the drivable area, or a map without drivable
  area -> ``ValueError("... ego outside the map ...")``;
* a proposal with a wrong shape or non-finite values -> ``ValueError`` naming the source.
Nothing loops without a budget: the refiner stops at ``budget.simulations`` or the deadline.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from typing import Any, Callable, Sequence

import numpy as np
import shapely

from diffusearch import objectives as obj
from diffusearch.baselines.idm_planner import reference_path, target_speed
from diffusearch.baselines.pdm_closed import proposal_set, track_from_current
from diffusearch.model import DiffusionModel
from diffusearch.model.guidance import GuidanceConfig
from diffusearch.objectives import ObjectiveSet
from diffusearch.proposals import (complete_prediction, constant_velocity_prediction,
                                   expert_prediction, with_constant_velocity_agents)
from diffusearch.refiners.base import Refiner, RefinerConfig, emergency_brake
from diffusearch.refiners.none import NoneRefiner
from diffusearch.refiners.registry import get_refiner, refiner_class
from diffusearch.types import (HORIZON_STEPS, Budget, Plan, PlanningContext, Prediction,
                               Refinement, Scene, check_scene_type)

ProposalFn = Callable[[Scene], Prediction]
_SCRIPTED = {"constant_velocity": constant_velocity_prediction, "expert": expert_prediction}


def _objective_set(objs):
    if objs is None:
        return ObjectiveSet.default()
    if isinstance(objs, ObjectiveSet):
        return objs
    return ObjectiveSet.from_names(list(objs))


EMERGENCY_RESERVE_S = 0.005  # [s] of a deadline kept for the emergency-brake check
MIN_REFINE_S = 0.002  # [s] less than this left of a deadline: no refinement
PROPOSAL_SHARE = 0.6  # of a deadline, after which the diffusion solver stops (anytime)


def _check_positive(name: str, value, allow_inf: bool = False) -> None:
    """ValueError naming the Planner option unless ``value`` is a number > 0 (NaN never is;
    inf only where ``allow_inf``: it switches that check off explicitly)."""
    ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not (ok and value > 0 and (allow_inf or np.isfinite(value))):
        kind = "a number > 0 (inf: no limit)" if allow_inf else "a finite number > 0"
        raise ValueError(f"Planner.{name}: must be {kind}, got {value!r}")


def _floats(value) -> tuple[float, ...]:
    return tuple(float(x) for x in np.asarray(value, np.float64).reshape(-1))


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    """The :class:`Planner`'s options (validated on construction; errors name ``Planner.<option>``).

    Attributes:
        guidance: apply the objective guidance while sampling the diffusion proposal.
        budget: simulations of the refiner and/or a deadline for the whole ``plan()``: the
            refiner gets what the proposal and the context left of it (see
            ``Planner._refine_budget``). Needs ``simulations`` or ``deadline_s``.
        seed: diffusion noise seed and the refiner's ``seed`` option (if it has one and the
            refiner config is given as a dict).
        sampling_steps: diffusion solver steps (int >= 1).
        esdf_resolution_m: grid spacing of the drivable-area ESDF in the context [m].
        emergency_horizon_s, emergency_decel_mps2: the emergency brake, the one brake stage,
            run after every refiner (refiners do not brake).
        max_offroad_m: largest distance of the current ego position from the drivable area
            (inf: no check).
        num_threads: torch intra-op threads during ``plan`` (restored afterwards; None leaves
            the caller's). 1 by default: the cycle is batch-1 / small-batch work, where two
            threads stalled it to seconds per cycle on the 2-core machine (docs/MCTS.md).
        cv_agents: the refiner's context also holds a constant-velocity future of every
            observed agent not behind the ego (:func:`proposals.with_constant_velocity_agents`),
            so the plan is checked against agents that do not yield as well.
        route_proposal: also propose the route's centre line driven by IDM (the PDM-Closed
            prior); the refiner starts from whichever proposal the shared objectives rate
            best (the diffusion proposal on ties).
        route_speed_fractions, route_offsets_m: the route proposals (with ``route_proposal``):
            IDM target speeds as fractions of the route's speed limit (each in (0, 2]) times
            lateral offsets of the centre line [m] (left > 0), as PDM-Closed's proposal set;
            default one, the centre line at the limit. Stored as tuples of floats.
        route_search: with ``route_proposal``, the refiner runs from the diffusion proposal
            AND from the best route proposal, each with an equal share of the budget, and the
            plan with the higher reward wins (ties keep the diffusion one); False: it runs
            once, from whichever of the two the objectives rate best.
        route_choice_ignores_followers: with ``route_proposal``, the choice between the
            diffusion and the route proposal leaves agents that follow the ego out of the
            collision term (``CollisionParams(ignore_behind=True)``); the search keeps the
            objectives as they are.
        guidance_config: the model's guidance settings for this planner (None: those shipped
            with the weights).
        unguided_sample: with guidance and the model, also draw the unguided sample (same
            seed) and give the refiner its agents ("world": the search's agents are not the
            ones predicted around the guided ego plan) or its ego plan ("prior": the search
            starts from the unguided plan among the guided agents) or both ego plans as
            priors ("both": the refiner runs from each among the guided agents with half of
            the budget, and the plan with the higher reward wins; ties keep the guided one);
            None: the guided sample only (the paper).
    """

    guidance: bool = True
    budget: Budget = Budget()
    seed: int = 0
    sampling_steps: int = 10
    esdf_resolution_m: float = 0.25
    emergency_horizon_s: float = 3.0
    emergency_decel_mps2: float = 6.0
    max_offroad_m: float = 5.0
    num_threads: int | None = 1
    cv_agents: bool = False
    route_proposal: bool = False
    route_speed_fractions: tuple[float, ...] = (1.0,)
    route_offsets_m: tuple[float, ...] = (0.0,)
    route_search: bool = False
    route_choice_ignores_followers: bool = False
    guidance_config: GuidanceConfig | None = None
    unguided_sample: str | None = None

    def __post_init__(self):
        if self.unguided_sample not in (None, "world", "prior", "both"):
            raise ValueError(f"Planner.unguided_sample: must be None, 'world', 'prior' or "
                             f"'both', got "
                             f"{self.unguided_sample!r}")
        b = self.budget
        if b.simulations is None and b.deadline_s is None:
            raise ValueError("Planner.budget: needs simulations or deadline_s "
                             "(else it never stops)")
        for name in ("max_offroad_m", "esdf_resolution_m", "emergency_horizon_s",
                     "emergency_decel_mps2"):
            _check_positive(name, getattr(self, name), allow_inf=name == "max_offroad_m")
        steps = self.sampling_steps
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
            raise ValueError(f"Planner.sampling_steps: must be an int >= 1, got {steps!r}")
        fractions = np.asarray(self.route_speed_fractions, np.float64).reshape(-1)
        offsets = np.asarray(self.route_offsets_m, np.float64).reshape(-1)
        if (fractions.size == 0 or offsets.size == 0 or not np.all(np.isfinite(offsets))
                or not np.all((fractions > 0) & (fractions <= 2))):
            raise ValueError("Planner.route_speed_fractions / route_offsets_m: need at least one "
                             "speed fraction in (0, 2] and one finite offset, got "
                             f"{self.route_speed_fractions!r} / {self.route_offsets_m!r}")
        object.__setattr__(self, "route_speed_fractions", _floats(fractions))
        object.__setattr__(self, "route_offsets_m", _floats(offsets))


_OPTIONS = frozenset(f.name for f in dataclasses.fields(PlannerConfig))


class Planner:
    """``plan(scene) -> Plan``: proposal, context, refinement, emergency brake.

    Args:
        refiner: registered refiner name (``refiners.names()``) or a :class:`Refiner` object.
        objectives: refiner objective set (``ObjectiveSet``, list of names, or None = default).
        proposal: "model" (the shipped ``DiffusionModel``), "constant_velocity", "expert"
            (recorded future; tests only) or a callable ``scene -> Prediction``.
        config: the options (:class:`PlannerConfig`; default ``PlannerConfig()``).
        refiner_config: the refiner's ``Config``: a dict of its options (its ``seed``, if it
            has one, defaults to ``config.seed``) or a ``Config`` instance (used as given).
            Only with a refiner name.
        guidance_objectives: guidance objective set (None = same as ``objectives``).
        model: a loaded ``DiffusionModel`` (default: loaded on first use for proposal="model").
        **options: :class:`PlannerConfig` fields, a convenience: they build the config, or
            override the fields of ``config`` (``Planner(refiner="mcts", route_proposal=True)``).

    The options are read only through ``self.config`` (frozen: build a new planner, or use
    ``dataclasses.replace(planner.config, ...)``, to change them).
    """

    def __init__(self, refiner: str | Refiner = "mcts",
                 objectives: ObjectiveSet | Sequence[str] | None = None,
                 proposal: str | ProposalFn = "model", *, config: PlannerConfig | None = None,
                 refiner_config: Mapping[str, Any] | RefinerConfig | None = None,
                 guidance_objectives=None,
                 model: DiffusionModel | None = None, **options):
        if not (callable(proposal) or proposal in ("model", *_SCRIPTED)):
            raise ValueError(f"Planner.proposal: {proposal!r}; expected 'model', "
                             f"{', '.join(map(repr, _SCRIPTED))} or a callable scene -> Prediction")
        unknown = sorted(set(options) - _OPTIONS)
        if unknown:
            raise TypeError(f"Planner: unknown option(s) {unknown}; PlannerConfig has "
                            f"{sorted(_OPTIONS)}")
        if config is not None and not isinstance(config, PlannerConfig):
            raise TypeError(f"Planner.config: needs a PlannerConfig, got {type(config).__name__}")
        base = config if config is not None else PlannerConfig()
        self.config: PlannerConfig = (dataclasses.replace(base, **options) if options
                                      else base)
        self.objectives = _objective_set(objectives)
        self.guidance_objectives = (self.objectives if guidance_objectives is None
                                    else _objective_set(guidance_objectives))
        self.proposal, self.model = proposal, model
        self._paths: dict = {}
        self.refiner = self._make_refiner(refiner, refiner_config, self.config.seed)

    @classmethod
    def from_pretrained(cls, path=None, **kw) -> "Planner":
        """Planner with the shipped (or ``path``) diffusion checkpoint; ``kw`` as ``__init__``."""
        return cls(proposal="model", model=DiffusionModel.from_pretrained(path), **kw)

    @staticmethod
    def _make_refiner(refiner, cfg, seed: int) -> Refiner:
        if not isinstance(refiner, str):
            return refiner
        if cfg is None or isinstance(cfg, Mapping):
            cfg = dict(cfg or {})
            cfg_type = getattr(refiner_class(refiner), "Config", None)
            if cfg_type is not None and "seed" in {f.name for f in dataclasses.fields(cfg_type)}:
                cfg.setdefault("seed", seed)
        return get_refiner(refiner, cfg)

    # ------------------------------------------------------------------ the planning cycle
    def plan(self, scene: Scene) -> Plan:
        """One planning cycle (see the module docstring for errors on bad input)."""
        with obj.torch_threads(self.config.num_threads):
            return self._plan(scene)

    def _plan(self, scene: Scene) -> Plan:
        clock, cfg = _Clock(), self.config
        self.check_scene(scene)
        # 1. Proposal: guided joint diffusion (or a scripted one); unpredicted agents by CV.
        #    The cycle's one context is built here when guidance needs it: route, speed limit
        #    and an ESDF around a constant-velocity stand-in (guidance puts in the model's
        #    own agent estimates)
        base = (obj.planning_context(scene, constant_velocity_prediction(scene))
                if self.proposal == "model" and cfg.guidance else None)
        deadline = self._proposal_deadline(clock)
        prediction = complete_prediction(scene, self.propose(scene, deadline, context=base))
        free_ego = None
        if base is not None and cfg.unguided_sample:
            prediction, free_ego = self._with_unguided(scene, prediction, cfg.unguided_sample,
                                                       deadline)
        clock.lap("proposal")
        # 2. Context: the prediction's agent boxes and an ESDF around its ego plan, shared by
        #    all objectives of the refiner
        world = with_constant_velocity_agents(scene, prediction) if cfg.cv_agents else prediction
        ctx = (obj.with_prediction(base, world, esdf_resolution_m=cfg.esdf_resolution_m)
               if base is not None
               else obj.planning_context(scene, world, esdf_resolution_m=cfg.esdf_resolution_m))
        priors = [prediction] + ([] if free_ego is None else [free_ego])
        if cfg.route_proposal:
            route, route_better = self._best_route(scene, prediction, ctx)
            if cfg.route_search:
                priors.append(route)
            elif route_better:
                priors[0] = route
        clock.lap("context")
        # 3. Refine: search around the proposal(s) with the SAME objectives as a reward, in what
        #    is left of the deadline (which covers the whole cycle)
        prediction, ref = self._refine_priors(priors, ctx, clock)
        clock.lap("refine")
        # 4. Emergency brake (the only brake stage) if the plan collides with the predicted
        #    agents soon and braking postpones or avoids it
        traj, _, braked = emergency_brake(ref.trajectory, ref.actions, ctx,
                                          int(round(cfg.emergency_horizon_s / ctx.dt_s)),
                                          cfg.emergency_decel_mps2)
        clock.lap("emergency_brake")
        parts = obj.breakdown(self.objectives, ctx, traj[None])
        scored = not (braked or np.isnan(ref.reward))
        return Plan(initial=prediction.ego, trajectory=traj, prediction=prediction,
                    timings_s=clock.laps, time_s=clock.total(), emergency_brake=braked,
                    reward=(float(ref.reward) if scored
                            else float(obj.mcts_reward(self.objectives, ctx)(traj[None])[0])),
                    breakdown={k: float(np.asarray(v).reshape(-1)[0]) for k, v in parts.items()},
                    proposal_source=prediction.source, refinement=ref)

    def _proposal_deadline(self, clock: "_Clock") -> float | None:
        """When the model's solver must stop: after :data:`PROPOSAL_SHARE` of the cycle's
        deadline, so the context, the refiner and the brake check get the rest (None without
        a deadline)."""
        d = self.config.budget.deadline_s
        return None if d is None else clock.t0 + PROPOSAL_SHARE * d

    def _refine_priors(self, priors: list[Prediction], ctx,
                       clock: "_Clock") -> tuple[Prediction, Refinement]:
        """Refine from each prior with an equal share of what is left of the budget (the
        simulations, and the deadline's rest at the start of each); the refinement with the
        highest reward wins, the first prior on ties."""
        n = len(priors)
        best: tuple[Prediction, Refinement] | None = None
        for i, prior in enumerate(priors):
            budget = self._refine_budget(clock.total(), share=1.0 / (n - i))
            if budget is not None and budget.simulations is not None:
                budget = dataclasses.replace(budget, simulations=-(-budget.simulations // n))
            refiner = self.refiner if budget is not None else NoneRefiner()
            ref = refiner.refine(prior, ctx, self.objectives, budget or self.config.budget)
            if best is None or ref.reward > best[1].reward:
                best = (prior, ref)
        assert best is not None  # priors is never empty
        return best

    def _refine_budget(self, elapsed_s: float, share: float = 1.0) -> Budget | None:
        """The refiner's budget after ``elapsed_s`` of the cycle; None: no time is left.

        ``Budget.deadline_s`` bounds the whole ``plan()``: the model's solver stops at the
        deadline (anytime, :meth:`_proposal_deadline`), the context is not interruptible, and
        the refiner gets the rest minus :data:`EMERGENCY_RESERVE_S` for the brake check; with
        less than :data:`MIN_REFINE_S` left the proposal is the plan.
        """
        b = self.config.budget
        if b.deadline_s is None:
            return b
        left = share * (b.deadline_s - elapsed_s - EMERGENCY_RESERVE_S)
        if left < MIN_REFINE_S:
            return None
        return Budget(simulations=b.simulations, deadline_s=left)

    def _with_unguided(self, scene: Scene, guided: Prediction, part: str,
                       deadline: float | None) -> tuple[Prediction, Prediction | None]:
        """The prediction to refine and a second prior (``PlannerConfig.unguided_sample``),
        from the unguided sample drawn with the same seed and the same solver ``deadline``:
        ``guided`` with its agents ("world") or its ego plan ("prior"), or ``guided`` and,
        as the second prior, the unguided ego plan among the guided agents ("both")."""
        cfg, model = self.config, self.model
        if model is None:  # propose() has loaded it before this is called
            raise RuntimeError("Planner.unguided_sample: no diffusion model loaded")
        free = complete_prediction(scene, model.propose(
            scene, objectives=self.guidance_objectives, guidance=False, seed=cfg.seed,
            steps=cfg.sampling_steps, deadline=deadline))
        if part == "world":
            return dataclasses.replace(free, ego=guided.ego,
                                       source=guided.source + "+free_agents"), None
        free_ego = dataclasses.replace(guided, ego=free.ego, source=guided.source + "+free_ego")
        return (guided, free_ego) if part == "both" else (free_ego, None)

    def _best_route(self, scene: Scene, prediction: Prediction,
                    ctx) -> tuple[Prediction, bool]:
        """The best route-following proposal (as ``prediction`` with its ego plan) and whether
        the shared objectives rate it strictly better than the diffusion proposal.

        The route proposals are IDM along the route's centre line (at each of
        ``route_speed_fractions`` of the speed limit and each of ``route_offsets_m`` beside it),
        executed from the current state by the LQR tracker (as PDM-Closed scores its
        proposals), so they start where the ego is instead of jumping onto the centre line.
        """
        path = reference_path(scene, cache=self._paths)
        v = target_speed(scene, path, float(path.project(scene.ego_state[:2])[0]))
        lines = proposal_set(scene, path, v, np.asarray(self.config.route_speed_fractions),
                             np.asarray(self.config.route_offsets_m), prediction.ego.shape[0])
        routes = track_from_current(scene, lines)
        choice = self.objectives
        if self.config.route_choice_ignores_followers and "collision" in choice.names:
            choice = choice.with_params(collision={"ignore_behind": True})
        reward = obj.mcts_reward(choice, ctx)(np.concatenate([prediction.ego[None], routes]))
        best = int(np.argmax(reward[1:]))
        route = dataclasses.replace(prediction, ego=routes[best],
                                    source=prediction.source + "+route")
        return route, bool(reward[1 + best] > reward[0] + 1e-6)

    def check_scene(self, scene: Scene) -> None:
        """Raise ValueError for a malformed scene, a non-finite ego state or an off-map ego."""
        check_scene_type(scene, "Planner.plan")
        scene.validate()
        xy = np.asarray(scene.ego_state[:2], np.float64)
        area = scene.map.drivable_area
        if area is None or area.is_empty:
            raise ValueError(f"Scene({scene.name}): ego outside the map "
                             "(the map has no drivable area)")
        shapely.prepare(area)
        if not shapely.contains_xy(area, xy[0], xy[1]):
            d = float(area.distance(shapely.Point(xy)))
            if d > self.config.max_offroad_m:
                raise ValueError(f"Scene({scene.name}): ego outside the map: {d:.1f} m from the "
                                 f"drivable area (max_offroad_m={self.config.max_offroad_m})")

    def propose(self, scene: Scene, deadline: float | None = None,
                context: PlanningContext | None = None) -> Prediction:
        """Stage 1: the joint prediction from the configured proposal source (validated).

        ``deadline`` (``time.perf_counter()`` time) stops the model's solver early; scripted
        and callable sources ignore it. ``context``: the guidance context (None: the model
        builds one from a constant-velocity stand-in)."""
        if callable(self.proposal):
            pred = self.proposal(scene)
        elif self.proposal == "model":
            if self.model is None:
                self.model = DiffusionModel.from_pretrained()
            cfg = self.config
            pred = self.model.propose(scene, objectives=self.guidance_objectives,
                                      guidance=cfg.guidance, seed=cfg.seed,
                                      steps=cfg.sampling_steps,
                                      guidance_config=cfg.guidance_config, deadline=deadline,
                                      context=context)
        else:
            pred = _SCRIPTED[self.proposal](scene, HORIZON_STEPS)
        ego = np.asarray(pred.ego)
        if ego.ndim != 2 or ego.shape[1] != 4 or not np.all(np.isfinite(ego)):
            raise ValueError(f"Planner: proposal {pred.source or self.proposal!r} gave an ego plan "
                             f"of shape {ego.shape} (needs finite [T, 4])")
        return pred


class _Clock:
    """Lap timer for ``Plan.timings_s``."""

    def __init__(self):
        self.t0 = self.last = time.perf_counter()
        self.laps: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps[name], self.last = now - self.last, now

    def total(self) -> float:
        return time.perf_counter() - self.t0
