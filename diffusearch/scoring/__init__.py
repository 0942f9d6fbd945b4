"""Candidate scoring for planners: the PDM-Closed scorer and PLUTO's variant.

Used by :mod:`diffusearch.baselines.pdm_closed` and :mod:`diffusearch.refiners.pluto`; built
on the metric predicates of :mod:`diffusearch.metrics` (collision, comfort, map).
"""

from diffusearch.scoring.pdm import VARIANTS, ScoreResult, ScorerVariant, score_candidates

__all__ = ["VARIANTS", "ScoreResult", "ScorerVariant", "score_candidates"]
