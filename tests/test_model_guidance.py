"""Objective guidance: on lowers the guided objective vs off on a collision scene (fixed seed)."""

import numpy as np
import pytest
import torch

from diffusearch import objectives as ob
from diffusearch.model import DiffusionModel, GuidanceConfig
from diffusearch.model.guidance import guide_x0, local_to_map_states

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def stopped_scene():
    from diffusearch.synthetic import make_scenario

    return make_scenario("stopped_vehicle", 0)


def test_local_to_map_states_speed_and_heading():
    # straight line along the local x axis at 2 m per step, frame rotated by 90 degrees
    local = torch.zeros(1, 1, 5, 4)
    local[..., 0] = torch.arange(5) * 2.0
    local[..., 2] = 1.0
    origin = torch.tensor([[10.0, 5.0, np.pi / 2]])
    s = local_to_map_states(local, origin, dt_s=0.1)[0, 0]
    torch.testing.assert_close(s[:, 0], torch.full((4,), 10.0), atol=1e-5, rtol=0)
    torch.testing.assert_close(s[:, 1], 5.0 + 2.0 * torch.arange(1, 5).float(), atol=1e-5, rtol=0)
    torch.testing.assert_close(s[:, 2], torch.full((4,), np.pi / 2), atol=1e-5, rtol=0)
    torch.testing.assert_close(s[:, 3], torch.full((4,), 20.0), atol=1e-4, rtol=0)


def test_guide_x0_moves_only_the_ego_and_lowers_cost():
    x0 = torch.zeros(1, 3, 81, 4)
    x0[..., 0] = torch.arange(81) * 1.0
    x0[..., 2] = 1.0
    x0[:, 1, :, 0] += 0.5  # a neighbour right on top of the ego path
    target = torch.tensor([[5.0, 0.5]])  # cost: squared distance of the ego to a point line y=0.5

    def cost(ego, boxes):
        assert boxes.shape[1:] == (2, 80, 5) and boxes.shape[0] == ego.shape[0]
        return ((ego[..., 1] - target[:, 1:]) ** 2).sum(-1)

    cfg = GuidanceConfig(weight=0.2, iterations=3, max_step_m=1.0)
    out = guide_x0(x0, lambda x: x, torch.zeros(1, 3), torch.ones(1, 2, 2), cost, cfg,
                   torch.ones(4))
    torch.testing.assert_close(out[:, 1:], x0[:, 1:])  # neighbours untouched
    torch.testing.assert_close(out[:, 0, 0], x0[:, 0, 0])  # current state pinned
    ego0 = local_to_map_states(x0, torch.zeros(1, 3))[:, 0]
    ego1 = local_to_map_states(out, torch.zeros(1, 3))[:, 0]
    assert float(cost(ego1, torch.zeros(1, 2, 80, 5))) < 0.5 * float(cost(ego0, torch.zeros(1, 2, 80, 5)))


def test_guidance_lowers_objective_on_collision_scene(stopped_scene):
    """On the first synthetic conflict scene whose unguided proposal has a positive objective
    (a well-trained model already stops for some of them), guidance must lower it."""
    from diffusearch.synthetic import make_scenario

    m = DiffusionModel.from_pretrained()
    objs = ob.ObjectiveSet.default()
    cands = [stopped_scene] + [make_scenario(k, s) for k in ("stopped_vehicle", "lead_brake",
                                                             "cut_in", "pedestrian_crossing")
                               for s in range(1, 4)]
    found = None
    for sc in cands:
        off = m.propose(sc, guidance=False, seed=0)
        ctx = ob.planning_context(sc, off)
        off_cost = float(ob.guidance_loss(objs, ctx)(torch.as_tensor(off.ego[None]))[0])
        if off_cost > 1e-3:
            found = (sc, off, ctx, off_cost)
            break
    assert found is not None, "no conflict scene with a positive unguided objective"
    sc, off, ctx, off_cost = found
    on = m.propose(sc, objectives=objs, guidance=True, seed=0, context=ctx)
    on_cost = float(ob.guidance_loss(objs, ctx)(torch.as_tensor(on.ego[None]))[0])
    assert on_cost < off_cost, (sc.name, on_cost, off_cost)
    # guidance off is the plain model: same seed, same sample
    again = m.propose(sc, guidance=False, seed=0)
    np.testing.assert_array_equal(again.ego, off.ego)
    # a zero weight is the same as off
    m0 = DiffusionModel(m.net, m.schedule, m.sampler, GuidanceConfig(weight=0.0))
    np.testing.assert_array_equal(m0.propose(sc, guidance=True, seed=0).ego, off.ego)
