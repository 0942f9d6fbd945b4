"""Refiners: turn a joint prediction into the executed ego plan (see :mod:`.base`)."""

from diffusearch.refiners.base import Refiner, emergency_brake, first_collision
from diffusearch.refiners.registry import get_refiner, names, refiner_class, register

__all__ = ["Refiner", "emergency_brake", "first_collision", "get_refiner", "names",
           "refiner_class", "register"]
