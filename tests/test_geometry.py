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
