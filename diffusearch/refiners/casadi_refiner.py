"""The CasADi refiner (registered as ``"casadi"``): see :mod:`diffusearch.refiners.casadi`.

This module keeps the import path of the registry (``diffusearch.refiners.casadi_refiner``).
"""

from diffusearch.refiners.casadi import CasadiConfig, CasadiRefiner

__all__ = ["CasadiConfig", "CasadiRefiner"]
