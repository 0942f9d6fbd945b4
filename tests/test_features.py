"""Ego-centric scene features: shapes, masks, invariance to rigid motions of the scene."""

import numpy as np
import pytest
from worlds import lane_map, straight_lane, toy_scene, tracks, transformed

from diffusearch.scene import features as ft


def test_shapes_and_masks():
    sc = toy_scene(n_agents=5)
    st = ft.featurize(sc)
    st.validate()
    assert st.agents.shape == (33, 21, 7)
    assert st.target.shape == (11, 81, 4)
    assert st.agents_mask.sum() == 6  # ego + 5 neighbours
    assert st.lanes_mask.sum() == 2
    # predicted slots: ego + 5 present, rest masked and zero
    assert st.target_mask[:6].all() and not st.target_mask[6:].any()
    assert np.all(st.target[6:] == 0) and np.all(st.agents[6:] == 0)
    # the ego is at the origin heading +x; its recorded future moves along +x at 10 m/s
    np.testing.assert_allclose(st.target[0, 0], [0, 0, 1, 0], atol=1e-6)
    np.testing.assert_allclose(st.target[0, 80, :2], [80.0, 0.0], atol=1e-4)
    # on-route flag: lane 1 is on the route, lane 2 is not
    on_route = {1: 1.0, 2: 0.0}
    assert sorted(st.lanes_attrs[:2, 2].tolist()) == sorted(on_route.values())
    # neighbours nearest first
    d = np.hypot(st.agents[1:6, -1, 0], st.agents[1:6, -1, 1])
    assert np.all(np.diff(d) >= 0)


def test_missing_steps_are_masked():
    sc = toy_scene(n_agents=3)
    sc.agents.valid[1, sc.current - 5:] = False  # agent row 1 disappears 5 steps before now
    sc.agents.valid[0, sc.current + 40:] = False  # agent row 0 leaves the view in the future
    st = ft.featurize(sc)
    ids = list(st.agent_ids)
    assert 2 not in ids  # not observed now -> not a neighbour
    k = ids.index(1)
    assert st.target_mask[k, :40].all() and not st.target_mask[k, 40:].any()
    assert np.all(st.target[k, 40:] == 0)


def test_no_future_used_for_inputs():
    sc = toy_scene(n_agents=4)
    a = ft.featurize(sc, with_target=False)
    sc.agents.x[:, sc.current + 1:] += 50.0  # change only the future
    b = ft.featurize(sc, with_target=False)
    for name in ("agents", "agents_static", "lanes", "target", "target_mask"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


@pytest.mark.parametrize("angle,shift", [(0.7, (120.0, -35.0)), (-2.5, (-4000.0, 900.0))])
def test_ego_centric_invariance(angle, shift):
    sc = toy_scene(n_agents=6, seed=3)
    a = ft.featurize(sc)
    b = ft.featurize(transformed(sc, angle, np.array(shift)))
    for name in ("agents", "agents_static", "agents_mask", "lanes", "lanes_attrs", "lanes_mask",
                 "target", "target_mask", "agent_ids"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=2e-3, err_msg=name)
    assert not np.allclose(a.origin, b.origin)


def test_to_map_round_trip():
    rng = np.random.default_rng(0)
    origin = np.array([10.0, -3.0, 0.4])
    st = np.c_[rng.normal(size=(20, 2)) * 30, rng.uniform(-3, 3, 20)]
    back = ft.to_map(ft.to_local(st, origin), origin)
    np.testing.assert_allclose(back, st, atol=1e-9)


def test_another_carriageway_is_left_out_of_the_context():
    import dataclasses

    from diffusearch.types import Map, Scene

    def lane(i, y, direction, **links):
        return straight_lane(i, y, -100.0, 300.0, speed_limit_mps=None, forward=direction > 0,
                             **links)

    # ego carriageway: lanes 1-2 (+x); the other carriageway: lanes 3-4 (-x), no link between them
    lanes = {1: lane(1, 0.0, 1, adjacent_left=2), 2: lane(2, 3.5, 1, adjacent_right=1),
             3: lane(3, 12.0, -1, adjacent_right=4), 4: lane(4, 15.5, -1, adjacent_left=3)}
    m = lane_map(lanes)
    T, cur = 101, 20
    t = (np.arange(T) - cur) * 0.1

    def cv(ids, x0, y0, v):  # along +x (heading 0) or, for v < 0, along -x (heading pi) at |v|
        x0, y0, v = (np.array(a, float)[:, None] for a in (x0, y0, v))
        st = np.stack(np.broadcast_arrays(x0 + v * t, y0, np.where(v < 0, np.pi, 0.0), np.abs(v)),
                      -1)
        return tracks(st, ids=ids, length=4.5, width=1.8)

    ego = cv([0], [0.0], [0.0], [25.0])
    # 1: same carriageway; 2: oncoming on the other carriageway; 3: between them, on no lane
    agents = cv([1, 2, 3], [30.0, 40.0, 10.0], [3.5, 12.0, 7.5], [25.0, -25.0, 0.0])
    sc = Scene(map=m, agents=agents, ego=ego, current=cur, route=(1,), name="two-way")
    st = ft.featurize(sc)
    kept = set(st.agent_ids[st.agents_mask].tolist()) - {-1}
    assert kept == {1, 3}
    assert st.lanes_mask.sum() == 2
    assert (st.lanes[st.lanes_mask][:, :, 6] > 0.99).all()  # only +x lanes remain
    # the same lanes linked into one network: nothing is cut
    linked = {**lanes, 2: dataclasses.replace(lanes[2], adjacent_left=3)}
    m2 = Map(lanes=linked, drivable_area=m.drivable_area)
    st2 = ft.featurize(dataclasses.replace(sc, map=m2))
    assert set(st2.agent_ids[st2.agents_mask].tolist()) - {-1} == {1, 2, 3}
    assert st2.lanes_mask.sum() == 4
