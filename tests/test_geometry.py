import numpy as np
import torch

from diffusearch.geometry import (box_signed_distance, box_signed_distance_torch, fcl_collide,
                                  fcl_distance)


def _random_boxes(rng, n):
    return np.c_[rng.uniform(-6, 6, (n, 2)), rng.uniform(-np.pi, np.pi, n),
                 rng.uniform(0.5, 7, n), rng.uniform(0.3, 3, n)]


def test_sat_agrees_with_fcl_on_10k_pairs(rng):
    a, b = _random_boxes(rng, 10_000), _random_boxes(rng, 10_000)
    sd = box_signed_distance(a, b)
    hit = np.array([fcl_collide(x, y) for x, y in zip(a, b)])
    assert hit.any() and (~hit).any()
    np.testing.assert_array_equal(sd <= 0, hit)
    sep = ~hit
    d_fcl = np.array([fcl_distance(x, y) for x, y in zip(a[sep], b[sep])])
    np.testing.assert_allclose(sd[sep], d_fcl, atol=1e-6)


def test_torch_twin_matches_numpy_and_has_gradients(rng):
    a, b = _random_boxes(rng, 500), _random_boxes(rng, 500)
    ta = torch.tensor(a, requires_grad=True)
    st = box_signed_distance_torch(ta, torch.tensor(b))
    np.testing.assert_allclose(st.detach().numpy(), box_signed_distance(a, b), atol=1e-9)
    st.sum().backward()
    assert torch.isfinite(ta.grad).all()


def test_corner_order_is_fl_rl_rr_fr():
    from diffusearch.geometry import box_corners

    c = box_corners(np.array([1.0, 2.0, 0.0, 4.0, 2.0]))
    np.testing.assert_allclose(c, [[3, 3], [-1, 3], [-1, 1], [3, 1]])
    c90 = box_corners(np.array([0.0, 0.0, np.pi / 2, 4.0, 2.0]))
    np.testing.assert_allclose(c90[0], [-1, 2], atol=1e-12)  # front-left of a north-facing box


def test_signed_distance_is_symmetric_and_rigid_invariant(rng):
    a, b = _random_boxes(rng, 2000), _random_boxes(rng, 2000)
    d = box_signed_distance(a, b)
    np.testing.assert_allclose(d, box_signed_distance(b, a), atol=1e-9)
    th, t = 0.7, np.array([13.0, -4.0])
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])

    def move(x):
        return np.c_[x[:, :2] @ rot.T + t, x[:, 2] + th, x[:, 3:]]

    np.testing.assert_allclose(box_signed_distance(move(a), move(b)), d, atol=1e-9)


def test_fcl_first_collision_matches_sat(rng):
    from diffusearch.geometry import fcl_first_collision

    hits = 0
    for _ in range(40):
        t = 30
        ego = np.c_[np.linspace(0, 30, t), np.zeros(t), np.zeros(t), np.full(t, 4.7), np.full(t, 1.9)]
        agents = np.stack([np.c_[rng.uniform(0, 30) + rng.uniform(-1, 1) * np.arange(t),
                                 rng.uniform(-6, 6) + rng.uniform(-0.3, 0.3) * np.arange(t),
                                 np.full(t, rng.uniform(-np.pi, np.pi)), np.full(t, 4.5), np.full(t, 1.8)]
                                for _ in range(3)])
        valid = rng.random((3, t)) > 0.2
        sd = box_signed_distance(ego[None], agents)
        coll = ((sd <= 0) & valid).any(0)
        want = int(np.argmax(coll)) if coll.any() else -1
        assert fcl_first_collision(ego, agents, valid) == want
        hits += want >= 0
    assert 5 < hits < 40  # both outcomes exercised
