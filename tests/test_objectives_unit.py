"""Unit tests of the objective registry's parts: geometry kernels, ESDF lookups, the CasADi
approximations' error bounds, planning_context and ObjectiveSet."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import shapely
import torch

from diffusearch import objectives as ob
from diffusearch.geometry import box_signed_distance_torch, esdf_grid
from diffusearch.objectives._ops import esdf_corners, esdf_lookup_torch, footprint_points_torch
from diffusearch.objectives.casadi_context import cubic_bspline
from diffusearch.objectives.collision import _boxes as collision_boxes
from diffusearch.objectives.collision import (behind, box_signed_distance_fast, casadi_signed_distances,
                                              disc_cover, near_pairs, near_signed_distances,
                                              signed_distances)
from diffusearch.objectives.drivable import violation as drivable_violation
from diffusearch.types import Prediction, Scene
from diffusearch import map_index
from worlds import lane_map, straight_lane, straight_road, tracks


def _random_boxes(rng, n, size_lo=(0.5, 0.3)):
    return np.c_[rng.uniform(-6, 6, (n, 2)), rng.uniform(-np.pi, np.pi, n),
                 rng.uniform(size_lo[0], 7, n), rng.uniform(size_lo[1], 3, n)]


def test_fast_signed_distance_equals_geometry_sat(rng):
    a, b = torch.tensor(_random_boxes(rng, 5_000)), torch.tensor(_random_boxes(rng, 5_000))
    ref = box_signed_distance_torch(a, b)
    assert (ref < 0).any() and (ref > 0).any()
    a.requires_grad_(True)
    fast = box_signed_distance_fast(a, b)
    torch.testing.assert_close(fast, ref, atol=1e-9, rtol=0)
    fast.sum().backward()
    assert torch.isfinite(a.grad).all()


# ----------------------------------------------------------------------------- a tiny world
def _world(limit=15.0, ego_speed=10.0, route=(1,)):
    m = straight_road(x0=-60.0, x1=400.0, speed_limit_mps=limit, linked=False)  # lanes 1, 2
    t = 101
    k = np.arange(t) * 0.1
    ego = np.stack([-20 + ego_speed * k, 0 * k, 0 * k, ego_speed + 0 * k], -1)[None]
    ag = np.stack([np.stack([x + v * k, y + 0 * k, 0 * k, v + 0 * k], -1)
                   for x, y, v in [(10, 0.0, 4.0), (-5, 3.5, 8.0), (40, 3.5, 8.0)]])
    scene = Scene(map=m, agents=tracks(ag, ids=[1, 2, 3]), ego=tracks(ego, ids=[1]), current=20,
                  route=route)
    fut = scene.agents.window(21, 101)
    pred = Prediction(ego=scene.ego.window(21, 101).states()[0], agents=fut.states(),
                      agent_ids=fut.ids, agent_size=np.c_[fut.length, fut.width],
                      agent_type=fut.agent_type, agent_valid=fut.valid)
    return scene, pred


SCENE, PRED = _world()
CTX = ob.planning_context(SCENE, PRED)


def test_sparse_collision_distances_exact_inside_radius(rng):
    tctx = ob.torch_context(CTX, dtype=torch.float64)
    ego = torch.tensor(PRED.ego[None] + rng.normal(0, 1.0, (32, 80, 4)) * [1, 1, 0.1, 0])
    ego = ego - torch.tensor([*tctx.origin_xy, 0, 0])
    dense, _ = signed_distances(ego, tctx)
    near, _ = near_signed_distances(ego, tctx, 1.5)
    inside = dense < 1.5
    assert inside.any() and (~inside).any()
    torch.testing.assert_close(near[inside], dense[inside])
    assert (near[~inside] >= 1.5).all()


def test_shared_agent_prefilter_keeps_every_candidate_in_order(rng):
    """near_pairs with one agent set for the batch (the search's reward) prefilters (agent,
    step) pairs by the batch's bounding box: the same candidates, in the same order, as the
    dense mask over every (trajectory, agent, step)."""
    tctx = ob.torch_context(CTX, dtype=torch.float64)
    ego = torch.tensor(PRED.ego[None] + np.cumsum(rng.normal(0, 0.4, (64, 80, 4)), 1)
                       * [1, 1, 0.02, 0]) - torch.tensor([*tctx.origin_xy, 0, 0])
    bi, mi, ti, d = near_pairs(ego, tctx, 1.5)
    ego_boxes, agents, valid = collision_boxes(ego, tctx)  # agents [1, M, T, 5]
    reach = (1.5 + 0.5 * torch.hypot(agents[..., 3], agents[..., 4])
             + 0.5 * torch.hypot(tctx.ego_size[0], tctx.ego_size[1]))
    dx = ego_boxes[:, None, :, 0] - agents[..., 0]
    dy = ego_boxes[:, None, :, 1] - agents[..., 1]
    dense = (valid & (dx * dx + dy * dy < reach * reach)).nonzero(as_tuple=True)
    assert 0 < bi.numel() < valid.sum() * ego.shape[0]  # some pairs near, most pruned
    for got, want in zip((bi, mi, ti), dense):
        assert torch.equal(got, want)
    # agents given per call (guidance), [M, T] validity, and none at all
    for boxes in (tctx.agent_boxes[None], tctx.agent_boxes[None, :0]):
        valid = torch.ones(boxes.shape[1:3], dtype=torch.bool)
        got = near_pairs(ego[:2], tctx.with_agents(boxes, valid), 1.5)
        # the same agents given per trajectory take the dense form
        want = near_pairs(ego[:2], tctx.with_agents(boxes.expand(2, -1, -1, -1), valid), 1.5)
        assert got[0].numel() == want[0].numel() and (boxes.shape[1] == 0 or got[0].numel())
        for g, w in zip(got, want):
            assert torch.equal(g, w)


def test_drivable_reward_equals_the_dense_footprint_lookup(rng):
    """Without a gradient the drivable term looks up the footprint only where the centre is
    near the edge; the result is the dense lookup's, bit for bit, and with a gradient the
    dense form runs."""
    tctx = ob.torch_context(CTX, dtype=torch.float64)
    ego = torch.tensor(PRED.ego[None] + np.cumsum(rng.normal(0, 0.3, (64, 80, 4)), 1)
                       * [1, 1, 0.03, 0]) - torch.tensor([*tctx.origin_xy, 0, 0])
    pts = footprint_points_torch(ego, tctx.ego_size)
    dense = esdf_lookup_torch(tctx.esdf_quad, tuple(tctx.esdf_values.shape), tctx.esdf_origin,
                              tctx.esdf_inv_res, pts).amax(-1)
    for margin in (0.0, 0.5, 2.0):
        want = (dense + margin).clamp_min(0.0)
        assert (want > 0).any() and (want == 0).any()
        with torch.no_grad():
            assert torch.equal(drivable_violation(ego, tctx, margin), want)
        e = ego.clone().requires_grad_(True)
        got = drivable_violation(e, tctx, margin)
        assert torch.equal(got.detach(), want) and got.requires_grad


def test_torch_esdf_lookup_matches_numpy_grid(rng):
    g = CTX.esdf
    xy = CTX.ego_state0[:2] + rng.uniform(-70, 70, (5000, 2))  # includes points off the grid
    ref = g.lookup(xy)
    v = torch.tensor(g.values, dtype=torch.float64)
    got = esdf_lookup_torch(esdf_corners(v), v.shape, torch.tensor(g.origin_xy),
                            torch.tensor(1 / g.resolution_m), torch.tensor(xy))
    np.testing.assert_allclose(got.numpy(), ref, atol=1e-9)


# ----------------------------------------------------------------------------- CasADi bounds
def test_disc_distance_bound_against_exact(rng):
    """Separated: D - delta_a - delta_b - ln(9)/k <= D_casadi <= D; overlapping: D_casadi < 0."""
    import casadi as ca

    n, k = 400, 20.0
    a = _random_boxes(rng, n, size_lo=(3.0, 1.5))
    b = _random_boxes(rng, n, size_lo=(3.0, 1.5))
    b[:, :2] = a[:, :2] + rng.uniform(-9, 9, (n, 2))
    exact = box_signed_distance_torch(torch.tensor(a), torch.tensor(b)).numpy()

    class C:  # the attributes casadi_signed_distances reads, one agent per "step"
        horizon, max_agents = n, 1

    c = C()
    ego = ca.DM(np.c_[a[:, :3], np.zeros(n)])
    c.ego_size = [ca.DM(a[:, 3]), ca.DM(a[:, 4])]
    c.agent_x, c.agent_y, c.agent_h = ca.DM(b[:, 0]), ca.DM(b[:, 1]), ca.DM(b[:, 2])
    c.agent_len, c.agent_wid = ca.DM(b[:, 3]), ca.DM(b[:, 4])
    approx = np.asarray(ca.evalf(casadi_signed_distances(ego, c, k))).ravel()

    def delta(length, width):
        _, rho = disc_cover(length, width)
        return rho - np.minimum(length / 6, width / 2)

    lower = exact - delta(a[:, 3], a[:, 4]) - delta(b[:, 3], b[:, 4]) - math.log(9) / k
    sep = exact > 0
    assert sep.sum() > 50 and (~sep).sum() > 20
    assert (approx[sep] <= exact[sep] + 1e-9).all()
    assert (approx[sep] >= lower[sep] - 1e-9).all()
    assert (approx[~sep] < 0).all()


def test_esdf_spline_error_bound():
    """Cubic b-spline ESDF vs the exact shapely distance: affine fields exactly, the ESDF within
    one grid cell (documented bound: <= resolution)."""
    h, w = 40, 50
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    lin = 0.3 * jj - 0.7 * ii + 2.0
    q = np.random.default_rng(1).uniform(1, [w - 2, h - 2], (2000, 2))
    got = cubic_bspline(lin.ravel(), (h, w), q[:, 0], q[:, 1])
    np.testing.assert_allclose(got, 0.3 * q[:, 0] - 0.7 * q[:, 1] + 2.0, atol=1e-9)

    area = SCENE.map.drivable_area
    res = 0.25
    g = esdf_grid(area, np.array([20.0, 1.75]), 30.0, res)
    hh, ww = g.values.shape
    pts = np.random.default_rng(2).uniform([8.0, -12.0], [32.0, 15.0], (3000, 2))
    qq = (pts - g.origin_xy) / res
    spline = cubic_bspline(np.asarray(g.values, np.float64).ravel(), (hh, ww), qq[:, 0], qq[:, 1])
    exact = shapely.distance(area.boundary, shapely.points(pts))
    exact = np.where(shapely.contains_xy(area, pts[:, 0], pts[:, 1]), -exact, exact)
    assert np.abs(spline - exact).max() <= res


def test_casadi_cost_is_the_weighted_sum_and_set_values_checks_shapes():
    import casadi as ca

    objs = ob.ObjectiveSet.default().with_weights(collision=3.0, comfort=2.0)
    bad = PRED.ego.copy()  # the ego at 10 m/s runs into the lead car (4 m/s, 13 m gap)
    opti = ca.Opti()
    cctx = ob.casadi_context(opti, CTX, max_agents=2)  # fewer slots than agents: nearest kept
    x = opti.parameter(80, 4)
    vals = cctx.values(CTX)
    assert vals["agent_valid"].shape == (80, 2)
    np.testing.assert_allclose(vals["agent_x"][:, 0], CTX.agent_boxes[0, :, 0])  # the lead car
    f = ca.Function("f", [getattr(cctx, k) for k in vals] + [x], [ob.casadi_cost(objs, x, cctx)])
    total = float(f(*vals.values(), bad))
    parts = ob.casadi_breakdown(objs, CTX, bad, max_agents=2)
    assert parts["collision"] > 0
    assert total == pytest.approx(sum(objs.weights[n] * parts[n] for n in objs.names), rel=1e-9)
    import dataclasses

    other = dataclasses.replace(CTX, esdf=ob.planning_context(SCENE, PRED, esdf_size_m=60.0).esdf)
    with pytest.raises(ValueError, match="ESDF grid"):
        cctx.set_values(opti, other)
    with pytest.raises(ValueError, match="ego_sym"):
        ob.casadi_cost(objs, ca.MX.sym("x", 40, 4), cctx)


# ----------------------------------------------------------------------------- context
def test_planning_context_contents():
    assert CTX.speed_limit_mps == 15.0
    assert CTX.agent_boxes.shape == (3, 80, 5) and CTX.agent_valid.all()
    line = CTX.route_centerline
    assert np.allclose(line[:, 1], 0.0) and line[0, 0] <= CTX.ego_state0[0] <= line[-1, 0]
    x0, x1, y0, y1 = CTX.esdf.extent
    assert x0 + 10 <= CTX.ego_state0[0] <= x1 - 10 and y0 + 10 <= CTX.ego_state0[1] <= y1 - 10
    assert CTX.esdf.lookup(CTX.ego_state0[:2]) < 0  # the ego stands on the road


def test_speed_limit_fallback_and_invalid_agents():
    scene, pred = _world(limit=None, ego_speed=20.0, route=())
    ctx = ob.planning_context(scene, pred, esdf_size_m=40.0)
    assert ctx.speed_limit_mps == pytest.approx(20.0)  # max(50 km/h, current speed)
    scene, pred = _world(limit=None, ego_speed=5.0, route=())
    ctx = ob.planning_context(scene, pred, esdf_size_m=40.0)
    assert ctx.speed_limit_mps == pytest.approx(ob.DEFAULT_SPEED_LIMIT_MPS)
    agents = pred.agents.copy()
    agents[0, 5] = np.nan
    valid = pred.agent_valid.copy()
    valid[1, 7] = False
    bad = Prediction(ego=pred.ego, agents=agents, agent_ids=pred.agent_ids, agent_size=pred.agent_size,
                     agent_type=pred.agent_type, agent_valid=valid)
    ctx = ob.planning_context(scene, bad, esdf_size_m=40.0)
    assert not ctx.agent_valid[0, 5] and not ctx.agent_valid[1, 7]
    assert np.isfinite(ctx.agent_boxes).all() and (ctx.agent_boxes[0, 5] == 0).all()
    with pytest.raises(ValueError, match="agent_valid"):
        ob.planning_context(scene, Prediction(ego=pred.ego, agents=pred.agents,
                                              agent_ids=pred.agent_ids, agent_size=pred.agent_size,
                                              agent_type=pred.agent_type,
                                              agent_valid=pred.agent_valid[:, :10]))


def test_guidance_agent_override_and_gradient_to_agents():
    loss = ob.guidance_loss(ob.ObjectiveSet.default().only("collision"), CTX, dtype=torch.float64)
    ego = torch.tensor(PRED.ego[None] + [0, 7.0, 0, 0])  # the left lane is free at first ...
    base = loss(ego)
    boxes = torch.tensor(PRED.ego[None, :, :3].repeat(1, 0))
    boxes = torch.cat([boxes + torch.tensor([6.0, 7.0, 0]), torch.tensor([4.7, 1.9]).expand(1, 80, 2)],
                      -1).requires_grad_(True)
    over = loss(ego, agent_boxes=boxes)  # ... until the model's own agent estimate puts one there
    assert base.item() == 0.0 and over.item() > 0
    over.sum().backward()
    assert torch.isfinite(boxes.grad).all() and boxes.grad.abs().sum() > 0


def test_reward_is_minus_weighted_cost():
    objs = ob.ObjectiveSet.default().with_weights(collision=7.0, progress=3.0)
    batch = np.stack([PRED.ego, PRED.ego * [1, 1, 1, 0.5], PRED.ego + [0, 3.0, 0, 0]])
    parts = ob.breakdown(objs, CTX, batch)
    expected = -sum(objs.weights[n] * parts[n] for n in objs.names)
    np.testing.assert_allclose(ob.mcts_reward(objs, CTX, compile=False)(batch), expected, rtol=1e-6)
    assert (ob.mcts_reward(objs, CTX, compile=False)(batch) <= 0).all()


# ----------------------------------------------------------------------------- ObjectiveSet
def test_objective_set_derivations_and_errors():
    d = ob.ObjectiveSet.default()
    assert d.names == ("collision", "drivable", "progress", "comfort")
    w = d.weights
    assert w["collision"] > w["drivable"] > 10 * w["progress"] and w["progress"] == w["comfort"]
    assert d.without("comfort").names == ("collision", "drivable", "progress")
    assert d.only("progress", "collision").names == ("collision", "progress")
    assert d.with_weights(progress=2.0).weights["progress"] == 2.0 and d.weights["progress"] == 0.1
    p = d.with_params(collision={"radius_m": 3.0}).params["collision"]
    assert p.radius_m == 3.0 and p.gain == d.params["collision"].gain
    with pytest.raises(KeyError, match="collision"):
        ob.get("colision")
    with pytest.raises(KeyError, match="not in this set"):
        d.only("lane_margin_x")
    with pytest.raises(ValueError, match="finite"):
        d.with_weights(progress=float("nan"))
    with pytest.raises(ValueError, match=">= 0"):
        d.with_weights(collision=-1.0)
    with pytest.raises(TypeError, match="no field"):
        d.with_params(progress={"v_mid": 3.0})
    with pytest.raises(ValueError, match="radius_m"):
        d.with_params(collision={"radius_m": 0.0})
    with pytest.raises(TypeError, match="CollisionParams"):
        d.with_params(collision=ob.ProgressParams())
    with pytest.raises(ValueError, match="duplicate"):
        ob.ObjectiveSet.from_names(["progress", "progress"])


@pytest.mark.slow
def test_compiled_reward_matches_eager():
    """torch.compile'd MCTS evaluator (the fast path, one graph with the candidate pairs' and
    near-edge steps' data-dependent sizes traced) agrees with eager to 1e-5 relative, for the
    collision term alone and the default set, with agents near, and with none at all (empty
    candidate sets)."""
    rng = np.random.default_rng(0)
    batch = PRED.ego[None] + np.cumsum(rng.normal(0, 0.1, (64, 80, 4)), 1) * [1, 1, 0.02, 0.2]
    tctx = ob.torch_context(CTX)
    no_agents = tctx.with_agents(torch.zeros((0, 80, 5)), torch.zeros((0, 80), dtype=bool))
    for objs in (ob.ObjectiveSet.default().only("collision"), ob.ObjectiveSet.default()):
        for ctx in (tctx, no_agents):
            eager = ob.mcts_reward(objs, ctx, compile=False)(batch)
            fast = ob.mcts_reward(objs, ctx, compile=True)(batch)
            if ctx is no_agents and len(objs) == 1:
                assert (eager == 0).all()  # no agent: no collision cost anywhere
            else:
                assert (eager < 0).any()
            np.testing.assert_allclose(fast, eager, rtol=1e-5, atol=1e-6)


def test_collision_overlaps_agree_with_python_fcl(rng):
    """The torch term's overlap test (D <= 0) matches the exact python-fcl check per trajectory."""
    from diffusearch.geometry import fcl_first_collision

    tctx = ob.torch_context(CTX, dtype=torch.float64)
    batch = PRED.ego[None] + np.cumsum(rng.normal(0, 0.4, (24, 80, 4)), 1) * [1, 1, 0.02, 0]
    local = torch.tensor(batch) - torch.tensor([*tctx.origin_xy, 0, 0])
    d, valid = near_signed_distances(local, tctx, 1.5)
    torch_hit = ((d <= 0) & valid).flatten(1).any(1).numpy()
    size = np.broadcast_to([CTX.vehicle.length_m, CTX.vehicle.width_m], (80, 2))
    fcl_hit = np.array([fcl_first_collision(np.c_[e[:, :3], size], CTX.agent_boxes,
                                            CTX.agent_valid) >= 0 for e in batch])
    assert fcl_hit.any() and (~fcl_hit).any()
    np.testing.assert_array_equal(torch_hit, fcl_hit)


def test_planning_context_grid_holds_a_motorway_proposal():
    """An 8 s proposal at 30 m/s (240 m) must stay on the ESDF grid, not read clamped borders."""
    from diffusearch.objectives.context import esdf_size_for, planning_context
    from diffusearch.synthetic.maps import straight_road
    from diffusearch.types import Prediction

    assert esdf_size_for(np.zeros(2), np.zeros((80, 2))) == (120.0, 0.25)
    road = straight_road(num_lanes=2, length_m=1200.0)
    from worlds import ego_scene

    sc = ego_scene(road, 1.75, 0.0, 30.0)
    t = np.arange(1, 81) * 0.1
    ego = np.stack([150.0 + 30.0 * t, np.full(80, 1.75), np.zeros(80), np.full(80, 30.0)], -1)
    pred = Prediction(ego=ego, agents=np.zeros((0, 80, 4)), agent_ids=np.zeros(0, np.int64),
                      agent_size=np.zeros((0, 2)), agent_type=np.zeros(0, np.int8),
                      agent_valid=np.zeros((0, 80), bool))
    ctx = planning_context(sc, pred)
    x0, x1, y0, y1 = ctx.esdf.extent
    assert x0 < 150.0 and x1 > ego[-1, 0] + 10.0
    near_edge = np.array([ego[-1, 0] + 0.3, 4.6])  # off the ridge: bilinear is exact there
    exact = -road.map.drivable_area.exterior.distance(shapely.Point(*near_edge))
    assert exact < -0.3
    assert abs(float(ctx.esdf.lookup(near_edge)) - exact) < 0.05


def test_route_keeping_is_the_squared_offset_beyond_the_margin():
    """On the straight route y = 0: zero within 0.5 m, (offset - 0.5)^2 beyond, on every backend
    (guidance loss, MCTS reward, CasADi cost), and opt-in (not in the paper's default set)."""
    assert "route_keeping" not in ob.ObjectiveSet.default().names
    objs = ob.ObjectiveSet.from_names(["route_keeping"])
    base = PRED.ego.copy()
    trajs = np.stack([base + [0, y, 0, 0] for y in (0.0, 0.4, 1.5, -2.5)])
    cost = ob.breakdown(objs, CTX, trajs)["route_keeping"]
    np.testing.assert_allclose(cost, [0.0, 0.0, 1.0, 4.0], atol=1e-6)
    loss = ob.guidance_loss(objs, CTX)(torch.tensor(trajs, dtype=torch.float64)).detach().numpy()
    np.testing.assert_allclose(loss, 10.0 * cost, rtol=1e-6, atol=1e-9)
    reward = ob.mcts_reward(objs, CTX, compile=False)(trajs)
    np.testing.assert_allclose(reward, -10.0 * cost, rtol=1e-6, atol=1e-9)
    assert ob.casadi_breakdown(objs, CTX, trajs[2])["route_keeping"] == pytest.approx(1.0, rel=1e-4)


def test_with_prediction_equals_a_context_built_from_it():
    """Giving the cycle's context a new prediction is the same as building one from it."""
    from diffusearch.proposals import constant_velocity_prediction
    moved = dataclasses.replace(PRED, ego=PRED.ego + [30.0, 0.0, 0.0, 0.0],
                                agents=PRED.agents[:2], agent_ids=PRED.agent_ids[:2],
                                agent_size=PRED.agent_size[:2], agent_type=PRED.agent_type[:2],
                                agent_valid=PRED.agent_valid[:2])
    base = ob.planning_context(SCENE, constant_velocity_prediction(SCENE))
    for res in (None, 1.0):
        got = ob.with_prediction(base, moved, esdf_resolution_m=res)
        want = ob.planning_context(SCENE, moved, esdf_resolution_m=res)
        for f in ("ego_state0", "agent_boxes", "agent_valid", "route_centerline"):
            np.testing.assert_array_equal(getattr(got, f), getattr(want, f))
        assert got.speed_limit_mps == want.speed_limit_mps
        np.testing.assert_array_equal(got.esdf.values, want.esdf.values)
        np.testing.assert_array_equal(got.esdf.origin_xy, want.esdf.origin_xy)
    with pytest.raises(ValueError, match="no scene"):
        ob.with_prediction(dataclasses.replace(base, scene=None), moved)


def test_route_centerline_never_runs_backwards_through_a_lane_change():
    """A route that changes into the adjacent lane continues on it from beside the previous
    lane's end: no segment of the polyline points back along the road."""
    from worlds import straight_lane, lane_map

    short = straight_lane(1, y=0.0, x0=-60.0, x1=100.0)
    beside = straight_lane(2, y=3.5, x0=-60.0, x1=400.0)
    short = dataclasses.replace(short, adjacent_left=2)
    scene = dataclasses.replace(SCENE, map=lane_map({1: short, 2: beside}), route=(1, 2))
    line = ob.planning_context(scene, PRED).route_centerline
    assert np.all(np.diff(line[:, 0]) >= 0)  # forward only (one lateral step at x = 100)
    assert line[-1, 1] == pytest.approx(3.5) and line[-1, 0] > 150  # on into the new lane


def _two_way_scene(y_ego: float, heading: float, speed: float):
    """A two-way road (lane 1 along +x at y = 0, lane 2 along -x at y = 3.5) and the ego alone."""
    road = lane_map([straight_lane(1, 0.0, -60.0, 300.0),
                     straight_lane(2, 3.5, -60.0, 300.0, forward=False)])
    k = np.arange(101) * 0.1 - 2.0
    ego = np.stack([speed * np.cos(heading) * k, y_ego + speed * np.sin(heading) * k,
                    np.full_like(k, heading), np.full_like(k, speed)], -1)[None]
    scene = Scene(map=road, agents=tracks(np.zeros((0, 101, 4))), ego=tracks(ego, ids=[1]),
                  current=20)
    pred = Prediction(ego=ego[0, 21:], agents=np.zeros((0, 80, 4)), agent_ids=np.zeros(0, int),
                      agent_size=np.zeros((0, 2)), agent_type=np.zeros(0, np.int8),
                      agent_valid=np.zeros((0, 80), bool))
    return scene, ob.planning_context(scene, pred), pred.ego


def test_lane_direction_grid_is_the_lane_direction_and_zero_where_lanes_disagree():
    scene, ctx, _ = _two_way_scene(0.0, 0.0, 10.0)
    g = map_index.lane_direction(scene.map)
    assert ctx.lane_direction is g  # one grid per map, shared by every cycle's context

    def at(x, y):
        i, j = np.round((np.array([y, x]) - g.origin_xy[::-1]) / g.resolution_m).astype(int)
        return g.values[i, j]

    np.testing.assert_allclose(at(100.0, 0.5), [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(at(100.0, 3.0), [-1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(at(100.0, 6.0), [0.0, 0.0])  # off the lanes (the grid border)
    both_ways = lane_map([straight_lane(1, 0.0, -60.0, 300.0),  # one street, two directions
                          straight_lane(2, 0.0, -60.0, 300.0, forward=False)])
    assert not np.abs(map_index.lane_direction(both_ways).values).any()


@pytest.mark.parametrize("y, heading, speed, expected", [
    (0.0, 0.0, 10.0, 0.0),        # with its lane
    (3.5, 0.0, 10.0, 10.0),       # along +x in the lane driven towards -x: 10 m/s against it
    (3.5, np.pi, 10.0, 0.0),      # the same lane the right way
    (3.5, 0.0, 0.0, 0.0),         # standing in it
    (0.0, np.pi, 6.0, 6.0),       # lane 1 the wrong way
])
def test_driving_direction_is_the_speed_against_the_lane(y, heading, speed, expected):
    _, ctx, ego = _two_way_scene(y, heading, speed)
    objs = ob.ObjectiveSet.from_names(["driving_direction"])
    assert "driving_direction" not in ob.ObjectiveSet.default().names
    trajs = ego[None, :40]  # 4 s: the ego stays inside the lane it starts in
    cost = ob.breakdown(objs, ctx, trajs)["driving_direction"]
    np.testing.assert_allclose(cost, [expected], atol=1e-4)
    x = torch.tensor(trajs, dtype=torch.float64)
    np.testing.assert_allclose(ob.guidance_loss(objs, ctx)(x).detach().numpy(), 20.0 * cost,
                               rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(ob.mcts_reward(objs, ctx, compile=False)(trajs), -20.0 * cost,
                               rtol=1e-6, atol=1e-9)


def test_driving_direction_has_no_casadi_form_and_says_so():
    import casadi as ca
    objs = ob.ObjectiveSet.default().including("driving_direction")
    with pytest.raises(ob.BackendMissingError, match="driving_direction.*casadi"):
        ob.casadi_cost(objs, ca.MX.sym("x", 80, 4), None)


def test_driving_direction_heading_form_is_not_escaped_by_stopping():
    """speed_weighted=False: the share of steps headed against the lane, standing or not."""
    objs = ob.ObjectiveSet.from_names(["driving_direction"]).with_params(
        driving_direction={"speed_weighted": False})
    for speed in (10.0, 0.0):
        _, ctx, ego = _two_way_scene(3.5, 0.0, speed)
        cost = ob.breakdown(objs, ctx, ego[None, :40])["driving_direction"]
        np.testing.assert_allclose(cost, [1.0], atol=1e-4)
    _, ctx, ego = _two_way_scene(3.5, np.pi / 2, 5.0)  # across the lane: not against it
    assert ob.breakdown(objs, ctx, ego[None, :5])["driving_direction"][0] == pytest.approx(0.0, abs=1e-6)


# ----------------------------------------------------------------------------- followers
def _lane_prediction(agents_xv):
    """PRED with its agents replaced by cars driving along y = 0 from ``(x0, v)`` each."""
    k = np.arange(1, 81) * 0.1
    agents = np.stack([np.stack([x0 + v * k, 0 * k, 0 * k, v + 0 * k], -1) for x0, v in agents_xv])
    n = len(agents_xv)
    return dataclasses.replace(PRED, agents=agents, agent_ids=np.arange(1, n + 1),
                               agent_size=np.repeat(PRED.agent_size[:1], n, 0),
                               agent_type=np.repeat(PRED.agent_type[:1], n, 0),
                               agent_valid=np.ones((n, 80), bool))


def _ego_at(speed):
    x0 = SCENE.ego_state[0]
    k = np.arange(1, 81) * 0.1
    return np.stack([x0 + speed * k, 0 * k, 0 * k, speed + 0 * k], -1)


def test_behind_is_a_follower_in_the_ego_lane():
    ego = torch.tensor([[0.0, 0.0, 0.3, 4.5, 1.9]]).expand(5, 5)
    c, s = math.cos(0.3), math.sin(0.3)
    rel = [(-6.0, 0.0), (-6.0, 1.5), (-6.0, 3.5), (-1.0, 0.0), (6.0, 0.0)]  # (lon, lat)
    agents = torch.tensor([[lo * c - la * s, lo * s + la * c, 0.3, 4.5, 1.9] for lo, la in rel])
    assert behind(ego, agents).tolist() == [True, True, False, False, False]


def test_collision_without_followers_leaves_out_a_rear_end_only():
    """A faster car from behind runs into (and through) a slow ego plan: the paper's term
    prices it, ``ignore_behind`` leaves out every pair of it, from the approach to the pass;
    a car ahead that the ego runs into costs the same with and without the option (while it
    is not behind the ego after the contact)."""
    paper = ob.ObjectiveSet.from_names(["collision"])
    at_fault = paper.with_params(collision={"ignore_behind": True})
    x0 = SCENE.ego_state[0]
    follower = ob.planning_context(SCENE, _lane_prediction([(x0 - 12.0, 10.0)]))
    slow = _ego_at(5.0)[None]
    assert ob.breakdown(paper, follower, slow)["collision"][0] > 1.0
    assert ob.breakdown(at_fault, follower, slow)["collision"][0] == 0.0
    leader = ob.planning_context(SCENE, _lane_prediction([(x0 + 40.0, 5.0)]))
    fast = _ego_at(10.0)[None]
    want = ob.breakdown(paper, leader, fast)["collision"][0]
    assert want > 1.0 and ob.breakdown(at_fault, leader, fast)["collision"][0] == want
    # both at once: only the leader's pairs count (the paper's term averages in the follower)
    both = ob.planning_context(SCENE, _lane_prediction([(x0 + 40.0, 5.0), (x0 - 30.0, 25.0)]))
    assert ob.breakdown(at_fault, both, fast)["collision"][0] == pytest.approx(want, rel=1e-6)
    assert ob.breakdown(paper, both, fast)["collision"][0] != pytest.approx(want, rel=1e-3)
    # the CasADi twin leaves out the tailgating pairs (a follower 1 m behind, no contact)
    close = ob.planning_context(SCENE, _lane_prediction([(x0 - 5.6, 5.0)]))
    plan = _ego_at(5.0)
    assert ob.casadi_breakdown(paper, close, plan)["collision"] > 0.1
    assert ob.casadi_breakdown(at_fault, close, plan)["collision"] < \
        0.1 * ob.casadi_breakdown(paper, close, plan)["collision"]
