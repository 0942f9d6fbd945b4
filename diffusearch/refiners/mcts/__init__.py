"""MCTS in (acceleration, steering) action space (paper sec. 3.2)."""

from diffusearch.refiners.mcts.actions import ActionGrid, make_grid, rollout_cumsum
from diffusearch.refiners.mcts.refiner import MCTSConfig, MCTSRefiner
from diffusearch.refiners.mcts.search import SearchResult, search
from diffusearch.refiners.mcts.tree import Tree

__all__ = ["ActionGrid", "MCTSConfig", "MCTSRefiner", "SearchResult", "Tree", "make_grid",
           "rollout_cumsum", "search"]
