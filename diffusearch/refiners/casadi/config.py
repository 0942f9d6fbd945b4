"""Configuration of the CasADi refiner (:class:`CasadiConfig`)."""

from __future__ import annotations

from dataclasses import dataclass

SOLVERS = ("ipopt", "fatrop", "sqpmethod")
HESSIANS = ("exact", "limited-memory")
FORMS = ("penalty", "slack")
ESDF_MODELS = ("linear", "spline")
COMFORT_MODELS = ("inputs", "exact")


@dataclass(frozen=True, slots=True)
class CasadiConfig:
    """Configuration of :class:`~diffusearch.refiners.casadi.CasadiRefiner` (validated in its
    constructor). :mod:`diffusearch.refiners.casadi.ocp` describes the problem; the defaults
    are the measured choices of docs/CONSISTENCY.md.

    Attributes:
        horizon_steps: T, 10 Hz steps of the trajectory (must match the proposal's).
        substeps: k, 0.1 s Euler steps per shooting interval (N = T / k intervals; the actions
            ramp linearly over an interval).
        check_every: collision and drivable area are evaluated every this many steps.
        agent_slots: agents per checked step in the collision term: those whose boxes come
            closest to the proposal's or the warm start's ego box at that step (within
            ``agent_search_m``).
        agent_search_m: agents whose box-to-box gap at the proposal exceeds this are left out.
        esdf_model: "linear" (the ESDF linearised at the proposal's footprint points) or
            "spline" (a cubic B-spline over the problem's own grid: global, slower).
        form: "penalty" (collision and drivable area as smooth penalties) or "slack"
            (constraints relaxed by penalised slacks; needs ``check_every == substeps``).
        comfort_model: "inputs" (the rear axle's jerk from each interval's node and inputs) or
            "exact" (the shared term's third differences of the centre positions).
        ramp_m, ramp_speed_mps: widths of the smooth max(., 0) in the collision and drivable
            penalties (and the box edges) [m] and in the progress term [m/s].
        solver: "ipopt", "fatrop" (interior point on the stage structure) or "sqpmethod"
            (SQP with the qrqp QP solver).
        hessian: "exact" or "limited-memory" (L-BFGS).
        proposal_weight: weight of the mean squared lateral offset from the proposal's path
            (along its normal at the same step) [1/m^2].
        speed_weight: weight of the mean squared speed difference to the proposal [s^2/m^2].
        rate_weight: weight of the mean squared normalised input rates (jerk / max_jerk_mps3,
            steering rate in rad/s) [-].
        cost_scale_floor: the objective is divided by its value at the warm start, but by no
            less than this.
        min_improvement: the solution replaces the proposal only if it lowers the shared
            objective by more than this fraction (and 1e-9 absolute).
        max_jerk_mps3: bound on |da/dt| [m/s^3] (the steering-rate bound is the vehicle's).
        max_iter: the solver's iteration limit: the result depends on it, not on time (a
            ``Budget.deadline_s`` still stops a solve early).
        tol, acceptable_tol, acceptable_iter: convergence tolerance (on the objective divided
            by its start value) and the "acceptable" stop after this many iterations below
            ``acceptable_tol``.
        mu_init: initial barrier parameter (monotone strategy: the warm start is good).
        solver_options: extra options of the solver (IPOPT's or fatrop's) as (name, value)
            pairs (override the defaults).
        brake_factors: when the proposal collides, its path driven at these fractions of its
            speed (reached over 2 s) are candidate warm starts besides the proposal; the best
            on the shared objective starts the solve (() = the proposal only).
        jit: compile the problem's functions to C (gcc): ~1/3 less solve time, ~1 min more
            construction.
        max_agents, esdf_size_m, esdf_resolution_m: what the registered CasADi twins of the
            *other* terms (a user term) see: the ``max_agents`` agents nearest to the ego's
            start and the context's ESDF resampled onto a grid of this side and resolution
            (same centre; scaled by 2 or 4 for a larger context grid); the same grid serves
            ``esdf_model="spline"``.
    """

    horizon_steps: int = 80
    substeps: int = 2
    check_every: int = 2
    agent_slots: int = 2
    agent_search_m: float = 20.0
    esdf_model: str = "linear"
    form: str = "penalty"
    comfort_model: str = "inputs"
    ramp_m: float = 0.05
    ramp_speed_mps: float = 0.1
    solver: str = "ipopt"
    hessian: str = "exact"
    proposal_weight: float = 30.0
    speed_weight: float = 0.3
    rate_weight: float = 0.1
    cost_scale_floor: float = 1e-4
    min_improvement: float = 1e-6
    max_jerk_mps3: float = 8.0
    max_iter: int = 100
    tol: float = 1e-4
    acceptable_tol: float = 1e-3
    acceptable_iter: int = 5
    mu_init: float = 1e-3
    solver_options: tuple = ()
    jit: bool = False
    brake_factors: tuple = (0.5, 0.0)
    max_agents: int = 10
    esdf_size_m: float = 120.0
    esdf_resolution_m: float = 1.0

    @property
    def nlp_dt_s(self) -> float:
        """Length of one shooting interval [s]."""
        return 0.1 * self.substeps

    def validate(self) -> None:
        """Raise ValueError naming the field if a value is out of range."""
        if self.substeps < 1 or self.horizon_steps < 1 or self.horizon_steps % self.substeps:
            raise ValueError(f"CasadiConfig: horizon_steps={self.horizon_steps} must be a positive "
                             f"multiple of substeps={self.substeps}")
        for name in ("check_every", "agent_slots", "max_agents", "max_iter", "acceptable_iter"):
            if getattr(self, name) < 1:
                raise ValueError(f"CasadiConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("agent_search_m", "ramp_m", "ramp_speed_mps", "cost_scale_floor",
                     "max_jerk_mps3", "tol", "acceptable_tol", "mu_init", "esdf_size_m",
                     "esdf_resolution_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"CasadiConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("proposal_weight", "speed_weight", "rate_weight", "min_improvement"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"CasadiConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name, allowed in (("solver", SOLVERS), ("hessian", HESSIANS), ("form", FORMS),
                              ("esdf_model", ESDF_MODELS), ("comfort_model", COMFORT_MODELS)):
            if getattr(self, name) not in allowed:
                raise ValueError(f"CasadiConfig.{name} must be one of {allowed}, "
                                 f"got {getattr(self, name)!r}")
        if self.form == "slack" and self.check_every != self.substeps:
            raise ValueError("CasadiConfig: form='slack' needs check_every == substeps")
        if not all(isinstance(o, (tuple, list)) and len(o) == 2 for o in self.solver_options):
            raise ValueError("CasadiConfig.solver_options must be (name, value) pairs")
