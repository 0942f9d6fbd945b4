"""Synthetic driving scenarios (the embedded default; no data needed).

``make_scenario(kind, seed, density)`` builds one :class:`~diffusearch.types.Scene` on a
procedural map (:mod:`.maps`) with IDM traffic (:mod:`.traffic`); ``suite(n, seed)`` a varied,
deterministic list. See ``KIND_NOTES`` for what each kind stresses.
"""

from diffusearch.synthetic.scenarios import (CURRENT, CV_COLLIDES, CV_SAFE, DENSITIES,
                                             EXPERT_MAX_DECEL, KIND_NOTES, NUM_STEPS,
                                             SCENARIO_KINDS, make_scenario, scene_problems, suite)

__all__ = ["SCENARIO_KINDS", "DENSITIES", "KIND_NOTES", "CV_COLLIDES", "CV_SAFE", "CURRENT",
           "NUM_STEPS", "EXPERT_MAX_DECEL", "make_scenario", "suite", "scene_problems"]
