"""The MCTS tree as preallocated arrays (one row per node; no Python object per node).

Node 0 is the root (the current ego state). A node at depth ``d`` is reached by the actions of
its path for action intervals ``0 .. d-1``; the children of a node are stored contiguously at
``child_start : child_start + child_count``. The arrays are written in place by
:mod:`.search` (the numpy equivalent of mctx's functional tree update) and grow by doubling.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

_FIELDS_1D = {"parent": np.int64, "action": np.int64, "depth": np.int64,
              "child_start": np.int64, "child_count": np.int64, "visits": np.int64,
              "child_visits": np.int64, "value_sum": np.float64, "q": np.float64,
              "init_value": np.float64, "prior": np.float64}


@dataclass(slots=True)
class Tree:
    """Search tree of ``size`` nodes in arrays of capacity ``N``.

    Attributes:
        parent: [N] parent node (-1 for the root).
        action: [N] grid index of the action on the edge into the node (root: the reference
            action that continuity is measured from).
        depth: [N] number of actions from the root.
        child_start, child_count: [N] contiguous children (-1 / 0 while unexpanded).
        visits: [N] N(s, a) of the edge into the node (simulations through it).
        child_visits: [N] sum over the node's children of N (= sum_b N(s, b) in PUCT).
        value_sum: [N] sum of backed-up rewards; Q = value_sum / visits (eq:mcts_backup).
        q: [N] current Q: ``value_sum / visits`` once visited, else ``init_value``.
        init_value: [N] reward of the node's own full-horizon trajectory (evaluated on creation).
        prior: [N] P(s, a) of the edge into the node.
        state: [N, 4] ego centre state at the end of the node's last action interval.
        path: [N, D] grid action index per action interval along the path (-1 beyond depth).
        size: number of nodes in use.
    """

    parent: np.ndarray
    action: np.ndarray
    depth: np.ndarray
    child_start: np.ndarray
    child_count: np.ndarray
    visits: np.ndarray
    child_visits: np.ndarray
    value_sum: np.ndarray
    q: np.ndarray
    init_value: np.ndarray
    prior: np.ndarray
    state: np.ndarray
    path: np.ndarray
    size: int = 0

    @classmethod
    def allocate(cls, capacity: int, max_depth: int) -> "Tree":
        """Empty tree with room for ``capacity`` nodes of depth <= ``max_depth``."""
        arrays: dict[str, Any] = {k: np.zeros(capacity, dt) for k, dt in _FIELDS_1D.items()}
        arrays["child_start"][:] = -1
        return cls(state=np.zeros((capacity, 4)), path=np.full((capacity, max_depth), -1, np.int64),
                   **arrays)

    @property
    def capacity(self) -> int:
        return int(self.parent.shape[0])

    def reserve(self, extra: int) -> None:
        """Grow the arrays (doubling) so that ``extra`` more nodes fit."""
        need = self.size + extra + 1  # one spare row: segment reductions index up to size
        if need <= self.capacity:
            return
        new = max(need, 2 * self.capacity)
        for k in (*_FIELDS_1D, "state", "path"):
            old = getattr(self, k)
            fill = -1 if k in ("child_start", "path") else 0
            arr = np.full((new,) + old.shape[1:], fill, old.dtype)
            arr[: old.shape[0]] = old
            setattr(self, k, arr)

    def children(self, node: int) -> np.ndarray:
        """Indices of the children of ``node`` (empty while unexpanded)."""
        s = int(self.child_start[node])
        return np.arange(s, s + int(self.child_count[node])) if s >= 0 else np.zeros(0, np.int64)

    def principal_variation(self) -> np.ndarray:
        """Nodes from the root following the most-visited child to a leaf.

        Ties (frequent deep in the tree, where counts are small) go to the higher Q, then to the
        higher prior (the proposal's action), so an indifferent search keeps the proposal.
        """
        nodes = [0]
        while self.child_start[nodes[-1]] >= 0:  # sequential axis: tree depth
            c = self.children(nodes[-1])
            best = np.lexsort((-self.prior[c], -self.q[c], -self.visits[c]))[0]
            nodes.append(int(c[best]))
        return np.asarray(nodes)
