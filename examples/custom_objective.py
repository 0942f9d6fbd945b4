"""A user-defined objective, in its own file, used by every stage without edits elsewhere.

``over_speed`` penalises driving faster than the route's speed limit (plus a tolerance):

    O = mean_tau max(v_tau - (1 + tol) * v_limit, 0)^2      [(m/s)^2]

with v_tau the speed column (state index 3) of the ego trajectory at step tau, v_limit the
scene's speed limit ``ctx.speed_limit_mps`` and tol = ``tolerance`` (default 0.05, in [0, 1)).
It is ONE function written with the array namespace ``objectives.xp``: the same code is the torch
term of the guidance loss and the MCTS reward and, compiled, the CasADi cost of the NLP refiner.
Importing this module registers it; then it is just a name in an ObjectiveSet. Run::

    python examples/custom_objective.py

It prints the term in each stage on a constant-velocity plan and on one that accelerates to
1.3 x the limit, solves a CasADi/IPOPT NLP that brings the speeding plan back under the limit,
and ends with "OK" (exit code 0) or "UNEXPECTED" (exit code 1).
(Keeping to the route's centre line is the library term ``route_keeping``.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffusearch.objectives import ObjectiveParams, ObjectiveSet, objective, xp


@dataclass(frozen=True)
class OverSpeedParams(ObjectiveParams):
    """Args: tolerance: fraction of the speed limit tolerated above it before the cost starts
    [-], in [0, 1)."""

    tolerance: float = 0.05

    def validate(self) -> None:
        super().validate()
        if not 0.0 <= self.tolerance < 1.0:
            raise ValueError(f"OverSpeedParams.tolerance must be in [0, 1), got {self.tolerance}")


@objective("over_speed", weight=1.0, params=OverSpeedParams, xp=True)
def over_speed(ego, ctx, p: OverSpeedParams):
    """Speed above (1 + tolerance) x the speed limit -> [B] >= 0, in (m/s)^2."""
    v_max = (1.0 + p.tolerance) * ctx.speed_limit_mps  # [] (tensor or xp.Sym)
    return xp.mean(xp.square(xp.relu(ego[..., 3] - v_max)), -1)  # ego[..., 3]: speed [B, T]


def main() -> int:
    import casadi as ca
    import torch

    from diffusearch import objectives as ob
    from diffusearch.synthetic import make_scenario
    from diffusearch.types import Prediction

    # 1. a synthetic scene and a constant-velocity joint prediction (stand-in for the model)
    scene = make_scenario("free_road", seed=0)
    s0, t = scene.ego_state, 80
    k = np.arange(1, t + 1)[:, None] * scene.dt_s
    ego_cv = np.c_[s0[0] + s0[3] * np.cos(s0[2]) * k, s0[1] + s0[3] * np.sin(s0[2]) * k,
                   np.full((t, 1), s0[2]), np.full((t, 1), s0[3])]
    a = scene.agents
    cur = scene.current
    ax = a.x[:, cur, None] + a.vx[:, cur, None] * k[:, 0]
    ay = a.y[:, cur, None] + a.vy[:, cur, None] * k[:, 0]
    agents = np.stack([ax, ay, np.repeat(a.heading[:, cur, None], t, 1),
                       np.repeat(a.speed[:, cur, None], t, 1)], -1)
    pred = Prediction(ego=ego_cv, agents=agents, agent_ids=a.ids,
                      agent_size=np.c_[a.length, a.width], agent_type=a.agent_type,
                      agent_valid=np.repeat(a.valid[:, cur, None], t, 1), source="constant_velocity")
    ctx = ob.planning_context(scene, pred)
    limit = float(ctx.speed_limit_mps)

    # 2. the user term joins the paper's four by name; every stage compiles from this one set
    objs = ObjectiveSet.default().including("over_speed").with_params(over_speed={"tolerance": 0.1})
    u = np.clip(k[:, 0] / 3.0, 0, 1)
    speed = s0[3] + (1.3 * limit - s0[3]) * u * u * (3 - 2 * u)  # smoothly up to 1.3 x limit
    fast = ego_cv.copy()  # the constant-velocity plan, accelerating (positions follow the speed)
    fast[:, 0] = s0[0] + np.cos(s0[2]) * np.cumsum(speed) * scene.dt_s
    fast[:, 1] = s0[1] + np.sin(s0[2]) * np.cumsum(speed) * scene.dt_s
    fast[:, 3] = speed
    batch = np.stack([ego_cv, fast])

    # 3. guidance (torch, differentiable)
    x = torch.tensor(batch, dtype=torch.float32, requires_grad=True)
    loss = ob.guidance_loss(objs, ctx)(x)
    loss.sum().backward()
    # 4. MCTS reward (batched, <= 0)
    reward = ob.mcts_reward(objs, ctx, compile=False)(batch)
    # 5. CasADi cost inside an NLP: bring the speeding trajectory back under the limit (a
    #    per-stage set: the term weighted 10 against a weak pull towards the start trajectory)
    opti = ca.Opti()
    cctx = ob.casadi_context(opti, ctx)
    cctx.set_values(opti, ctx)
    traj = opti.variable(t, 4)
    nlp = objs.only("over_speed", "progress").with_weights(over_speed=10.0)
    opti.minimize(ob.casadi_cost(nlp, traj, cctx) + 1e-3 * ca.sumsqr(traj - fast))
    opti.set_initial(traj, fast)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "max_iter": 200})
    sol = opti.solve()
    refined = np.asarray(sol.value(traj))

    parts = ob.breakdown(objs, ctx, np.stack([ego_cv, fast, refined]))
    in_nlp = ob.casadi_breakdown(objs.only("over_speed"), ctx, fast)["over_speed"]
    osp = parts["over_speed"]
    tol = objs.params["over_speed"].tolerance
    print(f"scene {scene.name}: objectives {list(objs.names)}")
    print(f"  speed limit {limit:.2f} m/s, tolerated up to {(1 + tol) * limit:.2f} m/s")
    print(f"  max speed       cv / fast / CasADi-refined fast: {ego_cv[:, 3].max():.2f} / "
          f"{fast[:, 3].max():.2f} / {refined[:, 3].max():.2f} m/s")
    print(f"  guidance loss   cv / fast: {loss[0].item():.4f} / {loss[1].item():.4f}; "
          f"|grad| on fast {x.grad[1].norm().item():.3f}")
    print(f"  MCTS reward     cv / fast: {reward[0]:.4f} / {reward[1]:.4f}")
    print("  over_speed      cv / fast / CasADi-refined fast: "
          + " / ".join(f"{v:.4f}" for v in osp))
    print(f"  over_speed      fast, torch / its CasADi form: {osp[1]:.6f} / {in_nlp:.6f}")
    ok = (osp[1] > 0 and osp[2] < 0.1 * osp[1] and reward[0] > reward[1]
          and abs(in_nlp - osp[1]) <= 1e-4 * osp[1])
    print("OK" if ok else "UNEXPECTED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
