"""CasADi refiner: the proposal refined by an optimal-control problem in the vehicle's inputs.

Registered as ``"casadi"`` (``get_refiner("casadi", **config)``); :mod:`.ocp` describes the
problem, :mod:`.world` the per-call numbers, :mod:`.refiner` the call itself, and
docs/CONSISTENCY.md the measurements behind the defaults of :class:`CasadiConfig`.
"""

from diffusearch.refiners.casadi.config import CasadiConfig
from diffusearch.refiners.casadi.refiner import CasadiRefiner

__all__ = ["CasadiConfig", "CasadiRefiner"]
