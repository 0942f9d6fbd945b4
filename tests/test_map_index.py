"""ESDF of the drivable area: bilinear lookup vs exact shapely signed distance."""

import numpy as np
import pytest
import shapely

from diffusearch import map_index
from diffusearch.synthetic.maps import curve_road, intersection, on_ramp, straight_road

MAPS = {"straight": lambda: straight_road(3), "curve": lambda: curve_road(2, 60.0, 1.4),
        "on_ramp": lambda: on_ramp(), "intersection": lambda: intersection()}
CENTERS = {"straight": (100.0, 3.0), "curve": (190.0, 30.0), "on_ramp": (160.0, -4.0),
           "intersection": (0.0, 0.0)}


def _exact(area, xy):
    pts = shapely.points(xy[:, 0], xy[:, 1])
    d = shapely.distance(area.boundary, pts)
    return np.where(shapely.contains_xy(area, xy[:, 0], xy[:, 1]), -d, d)


@pytest.mark.parametrize("name", sorted(MAPS))
@pytest.mark.parametrize("res", [0.5, 0.25])
def test_lookup_error_within_resolution_bound(name, res, rng):
    m = MAPS[name]().map
    grid = map_index.esdf(m, np.array(CENTERS[name]), size_m=40.0, resolution_m=res)
    x0, x1, y0, y1 = grid.extent
    xy = np.c_[rng.uniform(x0, x1, 4000), rng.uniform(y0, y1, 4000)]
    err = np.abs(grid.lookup(xy) - _exact(m.drivable_area, xy))
    # signed distance is 1-Lipschitz; bilinear weights average corner values that lie within
    # res / sqrt(2) (weighted) of the point -> |error| <= res / sqrt(2)
    assert err.max() <= res / np.sqrt(2) + 1e-4, err.max()
    assert np.median(err) < 0.1 * res
    # the sign is right wherever the point is farther than the bound from the boundary
    exact = _exact(m.drivable_area, xy)
    far = np.abs(exact) > res
    assert np.array_equal(np.sign(grid.lookup(xy[far])), np.sign(exact[far]))


def test_grid_nodes_are_exact_and_grid_is_cached():
    m = straight_road(2).map
    g = map_index.esdf(m, np.array([50.0, 2.0]), size_m=20.0, resolution_m=0.5)
    again = map_index.esdf(m, np.array([50.1, 2.1]), size_m=20.0, resolution_m=0.5)
    assert again is g  # snapped + cached
    h, w = g.values.shape
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    nodes = np.c_[g.origin_xy[0] + jj.ravel() * g.resolution_m, g.origin_xy[1] + ii.ravel() * g.resolution_m]
    np.testing.assert_allclose(g.lookup(nodes), _exact(m.drivable_area, nodes), atol=1e-5)
    # a 2-lane road spans y in [-1.75, 5.25]: y = 1.5 is 3.25 m inside, y = 6.25 is 1 m outside
    np.testing.assert_allclose(g.lookup(np.array([[50.0, 1.5], [50.0, 6.25]])), [-3.25, 1.0], atol=1e-5)


@pytest.mark.parametrize("size,res", [(40.0, 0.5), (30.0, 0.4)])  # tiled / direct (7.5/0.4)
def test_grid_is_exact_after_the_ego_moves(size, res):
    """map_index.esdf reuses cached tiles for a shifted centre; every node stays exact."""
    m = curve_road(2, 60.0, 1.4).map
    for cx in (150.0, 150.0 + size / 4, 150.0 + size / 2):  # snapped centres one step apart
        g = map_index.esdf(m, np.array([cx, 25.0]), size_m=size, resolution_m=res)
        h, w = g.values.shape
        assert h == w == int(np.ceil(size / res)) + 1
        jj, ii = np.meshgrid(np.arange(w), np.arange(h))
        nodes = np.c_[g.origin_xy[0] + jj.ravel() * res, g.origin_xy[1] + ii.ravel() * res]
        np.testing.assert_allclose(g.values.ravel(), _exact(m.drivable_area, nodes), atol=1e-5)
    tiles = [k for k in map_index.derived(m) if k[0] == "esdf_tile"]
    assert len(tiles) == (4 * 6 if size / 4 / res == round(size / 4 / res) else 0)
