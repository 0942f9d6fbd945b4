"""Collision objective (paper eq:guidance_collision).

For every valid agent M and step tau, D = exact signed distance between the ego box and the
agent box (the definition of :func:`diffusearch.geometry.box_signed_distance_torch`: Euclidean
gap when separated, minus the SAT penetration depth when overlapping; computed by the equivalent
closed-form :func:`box_signed_distance_fast`, only for pairs a bounding-circle test cannot rule
out of the sensitivity radius). With u = max(1 - D / r, 0)::

    O = sum_{0<D<r} Psi'(g u) / (#{0<D<r} + eps)  +  sum_{D<=0} Psi'(g u) / (#{D<=0} + eps)

Deviations from the paper's literal equation, for a cost that is >= 0 and exactly 0 when no agent
is within the sensitivity radius:

* Psi'(x) = Psi(x) - 1 = e^x - x - 1 (the paper's Psi(0) = 1 would make an ideal trajectory
  cost 2), continued linearly (C1) beyond x = 10 so that float32 never overflows;
* the first normaliser counts only pairs inside the radius (0 < D < r) rather than every pair
  with D > 0, so far-away agents do not dilute the penalty; touching (D = 0) counts as overlap;
* ``g`` (``CollisionParams.gain``) is the paper's w_collision *inside* Psi; the outer weight of
  the term is the ObjectiveSet weight, like every other term.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import torch

from diffusearch.geometry import box_signed_distance_torch
from diffusearch.objectives._ops import FAR_M, psi1_casadi, psi1_torch
from diffusearch.objectives.registry import ObjectiveParams, objective


@dataclass(frozen=True)
class CollisionParams(ObjectiveParams):
    """Args: radius_m: sensitivity radius r [m]; gain: g inside Psi [-];
    eps: zero-division guard; casadi_sharpness_per_m: smooth-min sharpness k of the CasADi
    disc approximation [1/m]; casadi_count_sharpness_per_m: sigmoid slope of its soft counts;
    ignore_behind: leave out the pairs whose agent follows the ego (:func:`behind`), and an
    agent's pairs from a first contact from behind on (nuPlan does not count those collisions
    against the ego); a departure from the paper's term. The CasADi twin leaves out the
    following pairs only (a smooth mask);
    casadi_behind_sharpness: slope of that test's sigmoids in the CasADi twin [1/m]."""

    radius_m: float = 1.5
    gain: float = 2.0
    eps: float = 1e-6
    casadi_sharpness_per_m: float = 20.0
    casadi_count_sharpness_per_m: float = 20.0
    ignore_behind: bool = False
    casadi_behind_sharpness: float = 50.0

    def validate(self) -> None:
        super().validate()
        if self.radius_m <= 0 or self.gain <= 0 or self.eps <= 0:
            raise ValueError("CollisionParams: radius_m, gain and eps must be > 0")


def _boxes(ego, tctx):
    """Ego boxes ``[B, T, 5]``, agents ``[B|1, M, T, 5]`` (invalid parked far) and validity."""
    b, t = ego.shape[0], ego.shape[1]
    size = tctx.ego_size.to(ego.dtype).expand(b, t, 2)
    ego_boxes = torch.cat([ego[..., :3], size], dim=-1)
    agents = tctx.agent_boxes[..., :t, :].to(ego.dtype)  # [M, T, 5] or [B, M, T, 5]
    valid = tctx.agent_valid[..., :t]
    if agents.shape[-2] < t:
        raise ValueError(f"objective 'collision': agent boxes cover {agents.shape[-2]} steps, "
                         f"the ego trajectory {t}")
    far = torch.tensor([FAR_M, FAR_M, 0.0, 1.0, 1.0], dtype=ego.dtype, device=ego.device)
    agents = torch.where(valid[..., None], agents, far)
    if agents.dim() == 3:
        agents, valid = agents[None], valid[None]
    return ego_boxes, agents, valid


def signed_distances(ego, tctx):
    """Dense ego-vs-agent signed distance ``[B, M, T]`` [m] and validity ``[B|1, M, T]``."""
    ego_boxes, agents, valid = _boxes(ego, tctx)
    return box_signed_distance_torch(ego_boxes[:, None], agents), valid


def box_signed_distance_fast(a, b):
    """Exact signed distance of oriented boxes ``[..., 5]`` (broadcasting) -> ``[...]`` (torch).

    Same definition as :func:`diffusearch.geometry.box_signed_distance_torch` (Euclidean gap when
    separated, minus the SAT penetration depth otherwise; parity tested), with ~5x fewer
    operations: the OBB separating-axis test in closed form, and for separated boxes the minimum
    of the 8 corner-to-box distances (two disjoint convex polygons are closest at a vertex).
    """
    ca, sa = torch.cos(a[..., 2]), torch.sin(a[..., 2])
    cb, sb = torch.cos(b[..., 2]), torch.sin(b[..., 2])
    hla, hwa, hlb, hwb = 0.5 * a[..., 3], 0.5 * a[..., 4], 0.5 * b[..., 3], 0.5 * b[..., 4]
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    cosd, sind = ca * cb + sa * sb, ca * sb - sa * cb  # cos / sin of (heading_b - heading_a)
    ac, as_ = cosd.abs(), sind.abs()
    ua, va = dx * ca + dy * sa, -dx * sa + dy * ca  # centre of b in a's frame
    ub, vb = -(dx * cb + dy * sb), dx * sb - dy * cb  # centre of a in b's frame
    def overlap(h, p, d):  # intersection length of the intervals [-h, h] and [d - p, d + p]
        return torch.minimum(h, d + p) - torch.maximum(-h, d - p)

    ov = torch.minimum(
        torch.minimum(overlap(hla, hlb * ac + hwb * as_, ua),
                      overlap(hwa, hlb * as_ + hwb * ac, va)),
        torch.minimum(overlap(hlb, hla * ac + hwa * as_, ub),
                      overlap(hwb, hla * as_ + hwa * ac, vb)))
    s1 = a.new_tensor([1.0, -1.0, -1.0, 1.0])
    s2 = a.new_tensor([1.0, 1.0, -1.0, -1.0])
    # corners of b in a's frame and of a in b's frame: [..., 4]
    bu = ua[..., None] + (hlb * cosd)[..., None] * s1 - (hwb * sind)[..., None] * s2
    bv = va[..., None] + (hlb * sind)[..., None] * s1 + (hwb * cosd)[..., None] * s2
    au = ub[..., None] + (hla * cosd)[..., None] * s1 + (hwa * sind)[..., None] * s2
    av = vb[..., None] - (hla * sind)[..., None] * s1 + (hwa * cosd)[..., None] * s2
    d_b = ((bu.abs() - hla[..., None]).clamp_min(0).square()
           + (bv.abs() - hwa[..., None]).clamp_min(0).square())
    d_a = ((au.abs() - hlb[..., None]).clamp_min(0).square()
           + (av.abs() - hwb[..., None]).clamp_min(0).square())
    dist = torch.minimum(d_b.amin(-1), d_a.amin(-1)).clamp_min(1e-18).sqrt()
    return torch.where(ov < 0, dist, -ov)


def near_pairs(ego, tctx, radius_m: float):
    """Candidate (batch, agent, step) pairs and their exact signed distance ``d`` [N] [m].

    Every valid pair with D < ``radius_m`` is among the candidates: pairs whose centres are
    farther apart than ``radius_m`` + both half-diagonals cannot be within the radius (D >= centre
    distance - half-diagonals), so the exact distance runs only on the rest (differentiable).
    Returns (bi, mi, ti, d), index tensors [N] and distances [N].
    """
    ego_boxes, agents, valid = _boxes(ego, tctx)
    with torch.no_grad():  # the candidate mask needs no gradient
        reach = (radius_m + 0.5 * torch.hypot(agents[..., 3], agents[..., 4])
                 + 0.5 * torch.hypot(tctx.ego_size[0], tctx.ego_size[1]).to(ego.dtype))
        if agents.shape[0] == 1:  # shared agents: drop the (agent, step) pairs first whose
            # centre is out of reach of the batch's bounding box of ego centres at that step
            mi, ti = _reachable_pairs(ego_boxes, agents[0], valid.expand(agents.shape[:3])[0],
                                      reach[0])
            dx = ego_boxes[:, ti, 0] - agents[0, mi, ti, 0]  # [B, P], P pairs in (m, t) order
            dy = ego_boxes[:, ti, 1] - agents[0, mi, ti, 1]
            r_p = reach[0, mi, ti]
            bi, pi = (dx * dx + dy * dy < r_p * r_p).nonzero(as_tuple=True)
            mi, ti = mi[pi], ti[pi]
        else:
            dx = ego_boxes[:, None, :, 0] - agents[..., 0]  # [B, M, T]
            dy = ego_boxes[:, None, :, 1] - agents[..., 1]
            cand = valid & (dx * dx + dy * dy < reach * reach)
            bi, mi, ti = cand.nonzero(as_tuple=True)
    d = box_signed_distance_fast(ego_boxes[bi, ti],
                                 agents[bi if agents.shape[0] > 1 else 0 * bi, mi, ti])
    return bi, mi, ti, d


def _reachable_pairs(ego_boxes, agents, valid, reach):
    """(agent, step) index pairs ``[P]`` (row-major order) of valid agent centres within
    ``reach [M, T]`` of the box spanned by the batch's ego centres ``[B, T]`` at that step: no
    other pair can hold a candidate of :func:`near_pairs`."""
    lo, hi = ego_boxes[..., :2].amin(0), ego_boxes[..., :2].amax(0)  # [T, 2]
    gap = (lo - agents[..., :2]).clamp_min(0) + (agents[..., :2] - hi).clamp_min(0)  # [M, T, 2]
    return (valid & ((gap * gap).sum(-1) < reach * reach)).nonzero(as_tuple=True)


def near_signed_distances(ego, tctx, radius_m: float):
    """Dense ``[B, M, T]`` version of :func:`near_pairs` (exact where < radius, else >= radius)."""
    bi, mi, ti, d = near_pairs(ego, tctx, radius_m)
    _, agents, valid = _boxes(ego, tctx)
    full = ego.new_full((ego.shape[0], agents.shape[1], ego.shape[1]), 2.0 * radius_m + 1.0)
    return full.index_put((bi, mi, ti), d), valid


REAR_AXLE_FRACTION = 0.3  # rear axle behind the box centre by this share of the length


def behind(ego_box, agent_box):
    """Is the agent following the ego? ``[...]`` bool, boxes ``[..., 5]`` (torch): its centre
    is behind the ego's rear axle and within the two half widths of the ego's centre line,
    where nuPlan classes a collision as ACTIVE_REAR, or ACTIVE_LATERAL with the ego in its
    lane: not the ego's fault."""
    c, s = torch.cos(ego_box[..., 2]), torch.sin(ego_box[..., 2])
    rx, ry = agent_box[..., 0] - ego_box[..., 0], agent_box[..., 1] - ego_box[..., 1]
    lon, lat = rx * c + ry * s, -rx * s + ry * c
    return ((lon < -REAR_AXLE_FRACTION * ego_box[..., 3])
            & (lat.abs() < 0.5 * (ego_box[..., 4] + agent_box[..., 4])))


def _follower_pairs(bi, mi, ti, d, follows, b: int, m: int, t: int):
    """Pairs ``[N]`` to leave out: the agent follows the ego (``follows``), or it touched the
    ego first from behind and this step is at or after that contact (nuPlan classes a
    collision by its first contact with the agent and counts it once)."""
    key = bi * m + mi
    hit = d <= 0
    first = torch.full((b * m,), t, dtype=ti.dtype, device=ti.device).scatter_reduce(
        0, key[hit], ti[hit], reduce="amin")
    at_first = hit & (ti == first[key])  # one pair per (trajectory, agent)
    rear = torch.zeros(b * m, dtype=torch.bool, device=ti.device).index_put(
        (key[at_first],), follows[at_first])
    return follows | (rear[key] & (ti >= first[key]))


@objective("collision", weight=100.0, params=CollisionParams, casadi_rtol=1.0)
def collision(ego, tctx, p: CollisionParams):
    """Proximity/overlap penalty against valid agents (eq:guidance_collision) -> [B] >= 0."""
    bi, mi, ti, d = near_pairs(ego, tctx, p.radius_m)  # only these pairs can have D < r
    phi = psi1_torch(p.gain * (1.0 - d / p.radius_m).clamp_min(0.0))
    near = ((d > 0) & (d < p.radius_m)).to(d.dtype)
    hit = (d <= 0).to(d.dtype)
    if p.ignore_behind:
        with torch.no_grad():
            boxes = tctx.agent_boxes
            agent = (boxes[mi, ti] if boxes.dim() == 3 else boxes[bi, mi, ti]).to(ego.dtype)
            ego_box = torch.cat([ego[bi, ti, :3].detach(),
                                 tctx.ego_size.to(ego.dtype).expand(len(bi), 2)], -1)
            keep = (~_follower_pairs(bi, mi, ti, d, behind(ego_box, agent), ego.shape[0],
                                         boxes.shape[-3], ego.shape[1])).to(d.dtype)
        near, hit = near * keep, hit * keep
    z = ego.new_zeros(ego.shape[0])
    near_cost = z.index_add(0, bi, phi * near) / (z.index_add(0, bi, near) + p.eps)
    hit_cost = z.index_add(0, bi, phi * hit) / (z.index_add(0, bi, hit) + p.eps)
    return near_cost + hit_cost


# ----------------------------------------------------------------------------- CasADi twin
def disc_cover(length, width, n: int = 3):
    """Offsets [n] along the heading and radius of n discs covering a box (numpy or MX)."""
    offs = [(-0.5 + (i + 0.5) / n) * length for i in range(n)]
    radius = ((length / (2 * n)) ** 2 + (width / 2) ** 2) ** 0.5
    return offs, radius


def casadi_signed_distances(ego, cctx, k: float):
    """Smooth conservative ego-agent distance ``[T, M]`` MX from 3 + 3 covering discs.

    Bound (separated boxes): ``D - delta_ego - delta_agent - ln(9) / k <= D_casadi <= D`` with
    ``delta = rho - min(L / 6, W / 2)``, ``rho = sqrt((L / 6)^2 + (W / 2)^2)``; overlapping boxes
    always give ``D_casadi < 0``.
    """
    t, m = cctx.horizon, cctx.max_agents
    ones_m = ca.DM.ones(1, m)
    eo, er = disc_cover(cctx.ego_size[0], cctx.ego_size[1])
    ao, ar = disc_cover(cctx.agent_len, cctx.agent_wid)  # MX [T, M] each
    ac, as_ = ca.cos(cctx.agent_h), ca.sin(cctx.agent_h)
    ec, es = ca.cos(ego[:, 2]), ca.sin(ego[:, 2])
    terms = []
    for oe in eo:
        ex = ca.mtimes(ego[:, 0] + oe * ec, ones_m)  # [T, M]
        ey = ca.mtimes(ego[:, 1] + oe * es, ones_m)
        for oa in ao:
            dx = ex - (cctx.agent_x + oa * ac)
            dy = ey - (cctx.agent_y + oa * as_)
            terms.append(ca.sqrt(dx * dx + dy * dy + 1e-9) - er - ar)
    mn = terms[0]
    for tt in terms[1:]:
        mn = ca.fmin(mn, tt)
    acc = 0
    for tt in terms:
        acc = acc + ca.exp(-k * (tt - mn))
    del t
    return mn - ca.log(acc) / k


@collision.casadi
def _collision_casadi(ego, cctx, p: CollisionParams):
    """Smooth twin: disc distances, sigmoid soft counts (same normalisation as the torch term)."""
    d = casadi_signed_distances(ego, cctx, p.casadi_sharpness_per_m)  # [T, M]
    valid = cctx.agent_valid
    phi = psi1_casadi(p.gain * ca.fmax(1.0 - d / p.radius_m, 0.0))
    ks = p.casadi_count_sharpness_per_m
    if p.ignore_behind:  # soft "not following", as `behind`
        ones_m = ca.DM.ones(1, cctx.max_agents)
        ec = ca.mtimes(ca.cos(ego[:, 2]), ones_m)  # [T, M]
        es = ca.mtimes(ca.sin(ego[:, 2]), ones_m)
        rx = cctx.agent_x - ca.mtimes(ego[:, 0], ones_m)
        ry = cctx.agent_y - ca.mtimes(ego[:, 1], ones_m)
        lon, lat = rx * ec + ry * es, -rx * es + ry * ec
        k = p.casadi_behind_sharpness
        follows = (_sigmoid(-k * (lon + REAR_AXLE_FRACTION * cctx.ego_size[0]))
                   * _sigmoid(k * (0.5 * (cctx.ego_size[1] + cctx.agent_wid) - ca.fabs(lat))))
        valid = valid * (1.0 - follows)
    w_near = valid * _sigmoid(ks * d) * _sigmoid(ks * (p.radius_m - d))
    w_hit = valid * _sigmoid(-ks * d)
    return (ca.sum1(ca.sum2(w_near * phi)) / (ca.sum1(ca.sum2(w_near)) + p.eps)
            + ca.sum1(ca.sum2(w_hit * phi)) / (ca.sum1(ca.sum2(w_hit)) + p.eps))


def _sigmoid(x):
    return 0.5 * (1.0 + ca.tanh(0.5 * x))
