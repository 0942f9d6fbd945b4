"""A user-defined objective, in its own file, used by every stage without edits elsewhere.

``lane_margin`` keeps the ego centre within a lateral margin of the route's centre line:

    O = mean_tau max(d_tau - margin, 0)^2,   d_tau = distance of the ego centre to the polyline

It is ONE function written with the array namespace ``objectives.xp``: the same code is the torch
term of the guidance loss and the MCTS reward and, compiled, the CasADi cost of the NLP refiner.
Importing this module registers it; then it is just a name in an ObjectiveSet::

    python examples/custom_objective.py
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from diffusearch.objectives import ObjectiveParams, ObjectiveSet, objective, xp


@dataclass(frozen=True)
class LaneMarginParams(ObjectiveParams):
    """Args: margin_m: lateral offset tolerated before the cost starts [m]."""

    margin_m: float = 0.5


@objective("lane_margin", weight=1.0, params=LaneMarginParams, xp=True)
def lane_margin(ego, ctx, p: LaneMarginParams):
    """Lateral offset from the route centre line beyond ``margin_m`` -> [B] >= 0, in m^2."""
    start = ctx.route_centerline[:-1]  # [P-1, 2] polyline segments
    seg = ctx.route_centerline[1:] - start
    rx, ry = ego[..., 0:1] - start[:, 0], ego[..., 1:2] - start[:, 1]  # [B, T, P-1]
    along = (rx * seg[:, 0] + ry * seg[:, 1]) / xp.clip(xp.sum(seg * seg, -1), 1e-12)
    t = xp.clip(along, 0.0, 1.0)  # closest point of each segment
    qx, qy = rx - t * seg[:, 0], ry - t * seg[:, 1]
    d = xp.sqrt(xp.amin(qx * qx + qy * qy, -1) + 1e-12)  # [B, T]
    return xp.mean(xp.square(xp.relu(d - p.margin_m)), -1)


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

    # 2. the user term joins the paper's four by name; every stage compiles from this one set
    objs = ObjectiveSet.default().including("lane_margin").with_params(lane_margin={"margin_m": 0.3})
    ramp = 1.5 * np.clip(k[:, 0] / 3.0, 0, 1) ** 2 * (3 - 2 * np.clip(k[:, 0] / 3.0, 0, 1))
    offset = ego_cv.copy()  # drifts smoothly 1.5 m to the left of the constant-velocity path
    offset[:, 0] -= ramp * np.sin(s0[2])
    offset[:, 1] += ramp * np.cos(s0[2])
    batch = np.stack([ego_cv, offset])

    # 3. guidance (torch, differentiable)
    x = torch.tensor(batch, dtype=torch.float32, requires_grad=True)
    loss = ob.guidance_loss(objs, ctx)(x)
    loss.sum().backward()
    # 4. MCTS reward (batched, <= 0)
    reward = ob.mcts_reward(objs, ctx, compile=False)(batch)
    # 5. CasADi cost inside an NLP: pull the offset trajectory back towards the centre line
    opti = ca.Opti()
    cctx = ob.casadi_context(opti, ctx)
    cctx.set_values(opti, ctx)
    traj = opti.variable(t, 4)
    opti.minimize(ob.casadi_cost(objs.only("lane_margin", "progress"), traj, cctx)
                  + 1e-3 * ca.sumsqr(traj - offset))
    opti.set_initial(traj, offset)
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "max_iter": 200})
    sol = opti.solve()
    refined = np.asarray(sol.value(traj))

    parts = ob.breakdown(objs, ctx, np.stack([ego_cv, offset, refined]))
    in_nlp = ob.casadi_breakdown(objs.only("lane_margin"), ctx, offset)["lane_margin"]
    print(f"scene {scene.name}: objectives {list(objs.names)}")
    print(f"  guidance loss   centre / offset: {loss[0].item():.4f} / {loss[1].item():.4f}; "
          f"|grad| on offset {x.grad[1].norm().item():.3f}")
    print(f"  MCTS reward     centre / offset: {reward[0]:.4f} / {reward[1]:.4f}")
    print("  lane_margin     centre / offset / CasADi-refined offset: "
          + " / ".join(f"{v:.4f}" for v in parts["lane_margin"]))
    print(f"  lane_margin     offset, torch / its CasADi form: {parts['lane_margin'][1]:.6f} / "
          f"{in_nlp:.6f}")
    ok = (parts["lane_margin"][2] < 0.1 * parts["lane_margin"][1] and reward[0] > reward[1]
          and abs(in_nlp - parts["lane_margin"][1]) <= 1e-4 * parts["lane_margin"][1])
    print("OK" if ok else "UNEXPECTED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
