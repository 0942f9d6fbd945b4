"""ESDF of the drivable area: bilinear lookup vs exact shapely signed distance."""

import numpy as np
import pytest
import shapely

from diffusearch import geometry, map_index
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


def test_cut_lane_ends_are_the_map_edge_not_a_tapering_lane():
    road = straight_road(3).map  # three lanes stopping together at x = 1200
    assert sorted(map_index.cut_lane_ends(road)) == sorted(
        i for i, ln in road.lanes.items() if not ln.successors)
    ramp = on_ramp().map  # the acceleration lane ends beside lanes that go on
    ends = {i for i, ln in ramp.lanes.items() if not ln.successors}
    taper = [i for i in ends if ramp.lanes[i].centerline[-1, 0] < 1000.0]
    assert taper and not set(taper) & set(map_index.cut_lane_ends(ramp))
    assert set(map_index.cut_lane_ends(ramp)) == ends - set(taper)


def test_esdf_continues_the_road_past_a_cut_end_only():
    m = straight_road(3).map  # lanes y = 0, 3.5, 7 (3.5 m wide), ending at x = 1200
    past_end = np.array([[1250.0, 3.5], [1300.0, 0.0]])
    beside_end = np.array([[1250.0, 12.0]])  # past the end but beside the road
    beside_road = np.array([[1100.0, 12.0]])
    for centre in ((1200.0, 3.0), (1250.0, 3.0)):
        opened = map_index.esdf(m, np.array(centre), size_m=240.0, resolution_m=0.5)
        closed = map_index.esdf(m, np.array(centre), size_m=240.0, resolution_m=0.5,
                                open_ends=False)
        assert np.all(opened.lookup(past_end) < -1.0)  # inside the continued road
        assert np.all(closed.lookup(past_end) > 40.0)  # the recorded area ends at x = 1200
        for xy in (beside_end, beside_road):  # the road's sides stay where they are
            assert opened.lookup(xy)[0] == pytest.approx(12.0 - 8.75, abs=0.4)
    ramp = on_ramp().map
    taper = next(ln for ln in ramp.lanes.values()
                 if not ln.successors and ln.centerline[-1, 0] < 1000.0)
    after = taper.centerline[-1] + np.array([30.0, 0.0])  # straight on from the taper's end
    g = map_index.esdf(ramp, after, size_m=120.0, resolution_m=0.25)
    assert g.lookup(after[None])[0] > 0.5  # not continued: the ego must merge


@pytest.mark.parametrize("name", sorted(MAPS))
@pytest.mark.parametrize("shape,res,offset", [((121, 121), 0.25, (0.0, 0.0)),
                                              ((37, 53), 0.5, (-30.0, 40.0)),
                                              ((1, 1), 0.25, (3.0, 1.0)),
                                              ((17, 200), 0.4, (0.0, 60.0))])
def test_signed_distance_grid_is_exact_at_every_node(name, shape, res, offset, monkeypatch):
    """The pruned, chunked kernel gives shapely's signed distance at every node, for grids
    that are no whole number of blocks, far off the road, and in small numpy passes."""
    monkeypatch.setattr(geometry, "_ESDF_CHUNK_PAIRS", 5_000)
    area = MAPS[name]().map.drivable_area
    origin = np.asarray(CENTERS[name]) + np.asarray(offset) - 0.5 * res * np.asarray(shape[::-1])
    got = geometry.signed_distance_grid(area, origin, shape, res)
    assert got.shape == shape and got.dtype == np.float32
    jj, ii = np.meshgrid(np.arange(shape[1]), np.arange(shape[0]))
    nodes = np.c_[origin[0] + res * jj.ravel(), origin[1] + res * ii.ravel()]
    np.testing.assert_allclose(got.ravel(), _exact(area, nodes), atol=1e-5)
