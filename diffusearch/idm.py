"""Intelligent Driver Model (IDM), vectorised numpy.

Equations as in nuPlan's IDM agents (``SIM/observation/idm/idm_policy.py``, see
``NUPLAN_METRICS.md`` section 3):

    s*    = s0 + v T + v (v - v_lead) / (2 sqrt(a b))
    s     = max(gap, s0)
    a_idm = a (1 - (v / v0)^4 - (s* / s)^2),   clipped to [-b, a]  (nuPlan)

Here ``gap`` is the bumper-to-bumper distance to the leader [m] (nuPlan's ``gap - l_r``);
``gap = inf`` means "no leader". ``max_decel_mps2`` widens the lower clip (the synthetic
experts brake harder than the comfortable ``b`` when they must).
"""

from __future__ import annotations

import numpy as np


def idm_accel(v, v0, gap, v_lead, s0=1.0, T=1.5, a=1.0, b=2.0,
              max_decel_mps2=None) -> np.ndarray:
    """IDM acceleration [m/s^2], broadcast over all array arguments.

    Args:
        v: [...] own speed [m/s] (>= 0).
        v0: [...] desired speed [m/s] (values < 0.1 are treated as 0.1).
        gap: [...] bumper-to-bumper gap to the leader [m]; ``np.inf`` without a leader.
        v_lead: [...] leader speed along the own heading [m/s] (ignored where gap is inf).
        s0: minimum gap [m].  T: desired time headway [s].
        a: maximum acceleration [m/s^2].  b: comfortable deceleration [m/s^2] (> 0).
        max_decel_mps2: lower clip (positive number); None clips at ``-b`` as nuPlan.
    Returns:
        [...] acceleration [m/s^2] in ``[-max_decel_mps2 or -b, a]``.
    """
    v = np.asarray(v, np.float64)
    v0 = np.maximum(np.asarray(v0, np.float64), 0.1)
    gap = np.asarray(gap, np.float64)
    v_lead = np.where(np.isfinite(gap), np.asarray(v_lead, np.float64), v)
    s0, T, a, b = (np.asarray(p, np.float64) for p in (s0, T, a, b))
    s_star = s0 + v * T + v * (v - v_lead) / (2.0 * np.sqrt(a * b))
    s = np.maximum(gap, s0)
    interaction = np.where(np.isfinite(gap), (np.maximum(s_star, 0.0) / s) ** 2, 0.0)
    acc = a * (1.0 - (v / v0) ** 4 - interaction)
    lo = -b if max_decel_mps2 is None else -np.asarray(max_decel_mps2, np.float64)
    return np.clip(acc, lo, a)
