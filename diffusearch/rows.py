"""Registry of the benchmark's planner rows: ``make_planner(name)``.

Baselines: "expert", "idm", "pdm_closed"; "cv_mcts" is the Planner with a constant-velocity
proposal refined by MCTS (no model needed). Third-party peers (the ``peers`` extra):
"reactive_planner" (commonroad-reactive-planner, :mod:`diffusearch.peers.reactive`).
DiffuSearch rows (paper tables 3 and 4) are built from :class:`diffusearch.planner.Planner`
with the shipped diffusion model:

============================ ========== =========
row                          guidance   refiner
============================ ========== =========
diffusion_only               off        none
diffusion_guidance           on         none
diffusion_mcts               off        mcts
diffusearch                  on         mcts
diffusearch_no_<obj>         on         mcts, objective <obj> removed from guidance and MCTS
diffusearch_paper            on         mcts, the paper's literal settings (below)
<row>_route_set              as <row>   mcts, PDM-Closed's 15 route priors instead of one (below)
<row>_cv_agents              as <row>   mcts, agents ahead also kept at constant velocity (below)
<row>_route_keeping          as <row>   mcts, + the route_keeping objective (below)
diffusearch_margin_1m        on         mcts, drivable margin 1 m instead of CLOSED_LOOP_DRIVABLE_MARGIN_M
diffusearch_half_guidance    on         mcts, guidance at half strength (``GuidanceConfig.weight`` 0.5)
diffusearch_late_guidance    on         mcts, guidance only in the last quarter of denoising (t <= 0.25)
diffusearch_free_agents      on         mcts, the search's agents from the unguided sample (same seed)
diffusearch_free_prior       on         mcts, the search starts from the unguided ego plan (same seed)
diffusearch_two_priors       on         mcts, searches from the guided and the unguided ego plan, best wins
diffusearch_two_priors_late  on         mcts, as ``_two_priors`` with guidance only for t <= 0.25
diffusearch_10_steps         on         mcts, 10 diffusion solver steps, guidance for t <= 0.5 (5 of them)
diffusearch_shipped_schedule on         mcts, as ``diffusearch`` with the shipped guidance range t <= 0.5
diffusearch_route_search     on         mcts, as ``diffusearch``, searched from the route prior as well (below)
diffusearch_compiled         on         mcts, as ``diffusearch`` with the search's reward torch.compile'd
diffusearch_at_fault         on         mcts, as ``diffusearch``, collision term without agents behind (below)
diffusearch_route_choice     on         mcts, as ``diffusearch``, followers left out only when choosing the prior (below)
============================ ========== =========

The closed-loop rows (all but ``diffusion_only`` and ``diffusearch_paper``) use three measured
departures from the library's paper-literal defaults (docs/CLOSED_LOOP.md), and ``diffusearch``
two more: ``CLOSED_LOOP_SAMPLING_STEPS`` diffusion solver steps instead of 10 and guidance only
for t <= ``CLOSED_LOOP_GUIDANCE_T_MAX`` instead of the shipped 0.5 (the variant rows
``diffusearch_<variant>`` keep 10 steps and the shipped range, as they were measured):
``CLOSED_LOOP_DRIVABLE_MARGIN_M`` (the drivable objective starts this far inside the road edge,
in guidance and MCTS alike), ``CLOSED_LOOP_GUIDANCE_ACCEL_CAP_MPS2`` (guidance may not move the
plan's point k steps ahead by more than a * (k dt)^2 / 2) and, for the MCTS rows, a
route-following prior (``PlannerConfig(route_proposal=True)``): IDM along the route's centre
line at the speed limit; the search starts from it when the objectives rate it strictly better
than the diffusion proposal. The ``_route_set`` rows use PDM-Closed's proposal set instead
(``CLOSED_LOOP_ROUTE_SPEED_FRACTIONS`` of the limit times ``CLOSED_LOOP_ROUTE_OFFSETS_M``
beside the centre line). Each row's
options are one :class:`~diffusearch.planner.PlannerConfig` (the guidance cap included, as its
``guidance_config``).

The ``_cv_agents`` rows add to the refiner's world a constant-velocity future of every agent
not behind the ego (``PlannerConfig(cv_agents=True)``): the plan is scored against agents that
do not yield as well as against the joint prediction, which assumes they react.
``diffusearch_route_search`` is ``diffusearch`` whose refiner runs twice, from the diffusion
proposal and from the route prior, with half the simulations each; the higher reward wins
(``PlannerConfig(route_search=True)``): the search can then brake or yield along the lane
instead of only modifying the diffusion plan.
``diffusearch_at_fault`` leaves the agents behind the ego out of the collision term
(``CollisionParams(ignore_behind=True)``, in guidance and MCTS alike): nuPlan does not count a
collision from behind against the ego, while the paper's term makes a plan that slows in front
of a faster follower cost as much as one that drives into the car ahead.
``diffusearch_route_choice`` leaves them out only where the route prior is weighed against the
diffusion proposal (``PlannerConfig(route_choice_ignores_followers=True)``); guidance and the
search keep the paper's term.
The ``_route_keeping`` rows add the registered ``route_keeping`` objective (the ego centre
within ``margin_m`` of the route's centre line, :mod:`diffusearch.objectives.route`) to the
paper's four, in guidance and MCTS alike.

A row whose pieces are missing raises :class:`PlannerUnavailable` (one line: what is missing).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from diffusearch.baselines import ExpertPlanner, IDMPlanner, PDMClosedPlanner
from diffusearch.model import DiffusionModel
from diffusearch.objectives import ObjectiveSet
from diffusearch.peers import PEERS_EXTRA_HINT
from diffusearch.peers.reactive import ReactivePlannerPeer
from diffusearch.planner import Planner, PlannerConfig

BASELINES = ("expert", "idm", "pdm_closed", "cv_mcts")
PEERS = ("reactive_planner",)
CLOSED_LOOP_SAMPLING_STEPS = 5  # the diffusearch row's solver steps (PlannerConfig's default: 10)
CLOSED_LOOP_GUIDANCE_T_MAX = 0.25  # the diffusearch row guides for t <= this (shipped: 0.5)
# the diffusearch row's options; the "as ``diffusearch``" rows add one option to them
_FULL_METHOD: dict[str, Any] = dict(guidance=True, refiner="mcts",
                                    sampling_steps=CLOSED_LOOP_SAMPLING_STEPS,
                                    guidance_options={"t_max": CLOSED_LOOP_GUIDANCE_T_MAX})
# DiffuSearch row -> the options of _diffusearch that make it (the module docstring's table)
_DIFFUSEARCH_OPTIONS: dict[str, dict[str, Any]] = {
    "diffusion_only": dict(guidance=False, refiner="none"),
    "diffusion_guidance": dict(guidance=True, refiner="none"),
    "diffusion_mcts": dict(guidance=False, refiner="mcts"),
    "diffusearch": _FULL_METHOD,
    "diffusearch_paper": dict(guidance=True, refiner="mcts", paper=True),
    "diffusion_mcts_route_set": dict(guidance=False, refiner="mcts", route_set=True),
    "diffusearch_route_set": dict(guidance=True, refiner="mcts", route_set=True),
    "diffusion_mcts_cv_agents": dict(guidance=False, refiner="mcts", cv_agents=True),
    "diffusearch_cv_agents": dict(guidance=True, refiner="mcts", cv_agents=True),
    "diffusion_mcts_route_keeping": dict(guidance=False, refiner="mcts", adding=("route_keeping",)),
    "diffusearch_route_keeping": dict(guidance=True, refiner="mcts", adding=("route_keeping",)),
    "diffusion_mcts_direction": dict(guidance=False, refiner="mcts", adding=("driving_direction",)),
    "diffusearch_direction": dict(guidance=True, refiner="mcts", adding=("driving_direction",)),
    "diffusearch_heading": dict(guidance=True, refiner="mcts", adding=("driving_direction",),
                                params={"driving_direction": {"speed_weighted": False}}),
    "diffusearch_margin_1m": dict(guidance=True, refiner="mcts", margin_m=1.0),
    "diffusearch_half_guidance": dict(guidance=True, refiner="mcts", guidance_options={"weight": 0.5}),
    "diffusearch_late_guidance": dict(guidance=True, refiner="mcts", guidance_options={"t_max": 0.25}),
    "diffusearch_free_agents": dict(guidance=True, refiner="mcts", unguided_sample="world"),
    "diffusearch_free_prior": dict(guidance=True, refiner="mcts", unguided_sample="prior"),
    "diffusearch_two_priors": dict(guidance=True, refiner="mcts", unguided_sample="both"),
    "diffusearch_two_priors_late": dict(guidance=True, refiner="mcts", unguided_sample="both",
                                        guidance_options={"t_max": 0.25}),
    "diffusearch_10_steps": dict(guidance=True, refiner="mcts"),
    "diffusearch_shipped_schedule": dict(guidance=True, refiner="mcts",
                                         sampling_steps=CLOSED_LOOP_SAMPLING_STEPS),
    "diffusearch_route_search": {**_FULL_METHOD, "route_search": True},
    "diffusearch_compiled": {**_FULL_METHOD, "compile_reward": True},
    "diffusearch_at_fault": {**_FULL_METHOD, "params": {"collision": {"ignore_behind": True}}},
    "diffusearch_route_choice": {**_FULL_METHOD, "route_choice_ignores_followers": True},
}
DIFFUSEARCH_ROWS = tuple(_DIFFUSEARCH_OPTIONS)
_ABLATION_PREFIX = "diffusearch_no_"


# In closed loop a planner that has driven off the road must keep planning (the metrics score the
# excursion: DAC = 0); Planner's default refuses an ego > 5 m off the road, which would turn the
# simulation into an error row and drop it from the means.
CLOSED_LOOP_MAX_OFFROAD_M = 1e6
CLOSED_LOOP_DRIVABLE_MARGIN_M = 0.5
CLOSED_LOOP_GUIDANCE_ACCEL_CAP_MPS2 = 2.0
CLOSED_LOOP_ROUTE_SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)  # PDM-Closed's proposal set
CLOSED_LOOP_ROUTE_OFFSETS_M = (-1.0, 0.0, 1.0)


class PlannerUnavailable(RuntimeError):
    """A benchmark row cannot be built here (its module, model or weights are missing)."""


def _expert():
    return ExpertPlanner()


def _idm():
    return IDMPlanner()


def _pdm():
    return PDMClosedPlanner()


def _cv_mcts():
    """The Planner without the model: constant-velocity proposal refined by MCTS."""
    config = PlannerConfig(guidance=False, max_offroad_m=CLOSED_LOOP_MAX_OFFROAD_M)
    return Planner(refiner="mcts", proposal="constant_velocity", config=config)


def _reactive():
    """commonroad-reactive-planner (needs commonroad_rp, commonroad_dc, commonroad_clcs)."""
    try:  # lazy: the peers extra may be absent
        import commonroad_clcs  # noqa: F401 - imported lazily by the peer; fail here, in one line
        import commonroad_dc  # noqa: F401
        import commonroad_rp  # noqa: F401
    except ImportError as e:
        raise PlannerUnavailable(f"{e.name or e} is not installed ({PEERS_EXTRA_HINT})") from None
    return ReactivePlannerPeer()


_REGISTRY: dict[str, Callable[[], object]] = {"expert": _expert, "idm": _idm, "pdm_closed": _pdm,
                                              "cv_mcts": _cv_mcts, "reactive_planner": _reactive}


def _diffusearch(guidance: bool, refiner: str, without: tuple[str, ...] = (),
                 paper: bool = False, route_set: bool = False, cv_agents: bool = False,
                 adding: tuple[str, ...] = (), params: dict[str, dict] | None = None,
                 margin_m: float = CLOSED_LOOP_DRIVABLE_MARGIN_M,
                 guidance_options: dict[str, Any] | None = None,
                 unguided_sample: str | None = None, sampling_steps: int | None = None,
                 route_search: bool = False, compile_reward: bool | None = None,
                 route_choice_ignores_followers: bool = False):
    """A DiffuSearch row: closed-loop settings (module docstring) unless ``paper``;
    ``route_set``: PDM-Closed's proposal set as route priors instead of the centre line;
    ``cv_agents``: constant-velocity hypotheses of the agents ahead in the refiner's world;
    ``adding``: registered objectives added to the paper's four (guidance and MCTS alike);
    ``params``: their parameters ({objective: {field: value}});
    ``margin_m``: the drivable objective's margin inside the road edge (not for ``paper``);
    ``guidance_options``: :class:`~diffusearch.model.guidance.GuidanceConfig` fields replacing
    the shipped guidance's (not for ``paper``); ``unguided_sample``, ``sampling_steps`` (None:
    the default), ``route_search``, ``route_choice_ignores_followers``: see
    :class:`~diffusearch.planner.PlannerConfig`;
    ``compile_reward``: the MCTS refiner's option (None: the process's compile policy)."""
    objectives = ObjectiveSet.default().without(*without).including(*adding)
    if params:
        objectives = objectives.with_params(**params)
    options: dict[str, Any] = dict(guidance=guidance, max_offroad_m=CLOSED_LOOP_MAX_OFFROAD_M,
                                   unguided_sample=unguided_sample)
    if sampling_steps is not None:
        options["sampling_steps"] = sampling_steps
    if not paper:
        if "drivable" in objectives.names:  # the ablation without it has no margin to set
            objectives = objectives.with_params(
                drivable={"margin_m": margin_m})
        if refiner != "none":
            options["route_proposal"] = True
            options["route_search"] = route_search
            options["route_choice_ignores_followers"] = route_choice_ignores_followers
            if route_set:
                options.update(route_speed_fractions=CLOSED_LOOP_ROUTE_SPEED_FRACTIONS,
                               route_offsets_m=CLOSED_LOOP_ROUTE_OFFSETS_M)
            options["cv_agents"] = cv_agents
    try:
        model = DiffusionModel.from_pretrained()
    except Exception as e:  # noqa: BLE001 - a missing model/weights file
        raise PlannerUnavailable(f"DiffusionModel.from_pretrained failed ({type(e).__name__}: {e})")
    if not paper and guidance:
        options["guidance_config"] = dataclasses.replace(
            model.guidance, accel_cap_mps2=CLOSED_LOOP_GUIDANCE_ACCEL_CAP_MPS2,
            **(guidance_options or {}))
    refiner_config = None if compile_reward is None else {"compile_reward": compile_reward}
    return Planner(refiner=refiner, objectives=objectives, proposal="model", model=model,
                   config=PlannerConfig(**options), refiner_config=refiner_config)


def names(include_ablations: bool = True) -> tuple[str, ...]:
    """Every row name (ablations only if the objective registry is importable)."""
    out = list(BASELINES) + list(PEERS) + list(DIFFUSEARCH_ROWS)
    if include_ablations:
        out += [_ABLATION_PREFIX + n for n in ObjectiveSet.default().names]
    return tuple(out)


def make_planner(name: str):
    """A fresh planner for the row ``name``.

    Raises:
        PlannerUnavailable: its pieces (planner module, model, weights) are missing.
        KeyError: unknown row name (the message lists the known ones).
    """
    if name in _REGISTRY:
        return _REGISTRY[name]()
    if name in _DIFFUSEARCH_OPTIONS:
        return _diffusearch(**_DIFFUSEARCH_OPTIONS[name])
    if name.startswith(_ABLATION_PREFIX):
        return _diffusearch(True, "mcts", without=(name[len(_ABLATION_PREFIX):],))
    raise KeyError(f"unknown planner row {name!r}; known: {', '.join(names())}")


def register(name: str, factory: Callable[[], object]) -> None:
    """Add a planner row (``factory()`` -> object with ``plan(scene) -> Plan``)."""
    if name in _REGISTRY or name in DIFFUSEARCH_ROWS or name.startswith(_ABLATION_PREFIX):
        raise ValueError(f"planner row {name!r} is already registered")
    _REGISTRY[name] = factory
