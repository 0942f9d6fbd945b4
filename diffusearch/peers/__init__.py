"""Third-party CommonRoad tools as peers and referees (the ``peers`` extra).

- :mod:`diffusearch.peers.bridge`: our ``Map``/boxes -> CommonRoad lanelet networks and
  pycrcc collision objects.
- :mod:`diffusearch.peers.referee`: commonroad-drivability-checker as an independent
  referee of collisions and road compliance for closed-loop rollouts.
- :mod:`diffusearch.peers.reactive`: commonroad-reactive-planner (sampling-based Frenet
  planner) wrapped as a planner of our closed loop.
"""

import importlib.util

PEERS_EXTRA_HINT = "install the peers extra: pip install -e '.[peers]'"


def missing_extra(module: str) -> str | None:
    """One-line reason why a peer cannot run (its package is missing), or None."""
    if importlib.util.find_spec(module) is None:
        return f"{module} is not installed ({PEERS_EXTRA_HINT})"
    return None
