"""Loader tests on a few real CommonRoad files (skip visibly without the data)."""

from __future__ import annotations

import gzip
import shutil

import numpy as np
import pytest
import shapely

from _realdata import SUBSET, load_subset, recording, subset_dir
from diffusearch.data import load_recordings, load_scenes, split_of
from diffusearch.data.scenes import draw_scenes
from diffusearch.types import VEHICLE_TYPES

TRUE_STEP = {"highD": 0.2, "SinD": 0.5, "exiD": 0.2}
DATASETS = ("highD", "SinD", "exiD")


def _pairs(tr, vehicles_only=True):
    """Consecutive valid sample pairs of the packed tracks: (mask over pairs, row per pair)."""
    row = tr.row_of_sample()
    m = (row[1:] == row[:-1]) & tr.valid[1:] & tr.valid[:-1]
    if vehicles_only:
        m &= np.isin(tr.agent_type[row[1:]], [int(t) for t in VEHICLE_TYPES])
    return m


@pytest.mark.parametrize("ds", DATASETS)
def test_time_base_repaired_speeds_match_positions(data_dir, ds):
    rec = recording(data_dir, ds)
    assert len(rec.source_files) == len(SUBSET[ds])
    assert rec.info["dt_true_s"] == [TRUE_STEP[ds]]
    note = rec.notes[0]
    assert ("confirmed" in note) if ds == "exiD" else (f"true step [{TRUE_STEP[ds]}]" in note)
    tr = rec.tracks
    m = _pairs(tr)
    fd = np.hypot(np.diff(tr.x), np.diff(tr.y)) / tr.dt_s
    rs = 0.5 * (tr.speed[1:] + tr.speed[:-1])
    m &= rs > 1.0
    assert m.sum() > 1000
    assert np.median(np.abs(fd[m] - rs[m]) / rs[m]) < 0.05


@pytest.mark.parametrize("ds", DATASETS)
def test_seams_are_one_camera_frame_and_tracks_continuous(data_dir, ds):
    rec = recording(data_dir, ds)
    inf = rec.info
    assert inf["seams_measured"] == len(SUBSET[ds]) - 1  # consecutive windows: all measured
    assert inf["seam_gap_median_s"] == pytest.approx(TRUE_STEP[ds] / 5, abs=0.01)
    assert inf["seam_joins"] > 5
    tr = rec.tracks
    m = _pairs(tr)
    jump = np.hypot(np.diff(tr.x), np.diff(tr.y))
    allowed = 1.2 * np.maximum(tr.speed[1:], tr.speed[:-1]) * tr.dt_s + 0.5
    assert np.all(jump[m] <= allowed[m])
    assert (tr.count * tr.dt_s).max() > 15 * TRUE_STEP[ds] / 0.2  # some track spans a seam


@pytest.mark.parametrize("ds", DATASETS)
def test_map_lanes_and_drivable_area(data_dir, ds):
    rec = recording(data_dir, ds)
    m = rec.map
    m.validate()
    assert all(ln.speed_limit_mps and ln.speed_limit_mps > 5 for ln in m.lanes.values())
    if ds == "SinD":
        assert any(ln.in_intersection for ln in m.lanes.values())
    if ds == "highD":
        assert any(ln.adjacent_left is not None for ln in m.lanes.values())
    tr = rec.tracks
    row = tr.row_of_sample()
    veh = tr.valid & np.isin(tr.agent_type[row], [int(t) for t in VEHICLE_TYPES])
    pts = shapely.points(tr.x[veh][::10], tr.y[veh][::10])
    inside = shapely.contains(m.drivable_area, pts)
    assert inside.mean() > 0.9


@pytest.mark.parametrize("ds", DATASETS)
def test_scenes_from_recorded_vehicles(data_dir, ds):
    rec = recording(data_dir, ds)
    scenes = draw_scenes(rec)
    assert len(scenes) >= 5
    assert len({s.name for s in scenes}) == len(scenes)
    routed = 0
    for s in scenes:
        s.validate()
        assert s.dataset == ds and s.current == 20
        ego_id = int(s.ego.ids[0])
        assert ego_id not in s.agents.ids.tolist()
        assert s.ego.agent_type[0] in [int(t) for t in VEHICLE_TYPES]
        states, valid = s.expert(80)
        assert valid.all() and s.ego.valid[0, :21].all()
        assert s.vehicle.length_m == pytest.approx(float(s.ego.length[0]))
        d = np.hypot(s.agents.x - s.ego.x, s.agents.y - s.ego.y)
        both = s.agents.valid & s.ego.valid
        assert np.all(np.any(both & (d <= 80.0), axis=1))
        if s.route:
            routed += 1
            first = s.map.lanes[s.route[0]].polygon()
            x0, y0 = s.ego.x[0, 0], s.ego.y[0, 0]
            assert first.distance(shapely.Point(x0, y0)) < 3.0
    assert routed >= 0.9 * len(scenes)
    # consecutive route lanes follow the lane graph (successor or same-direction neighbour)
    pairs = [(s.map.lanes[a], b) for s in scenes for a, b in zip(s.route[:-1], s.route[1:])]
    linked = [b in ln.successors or b in (ln.adjacent_left, ln.adjacent_right) for ln, b in pairs]
    assert not pairs or np.mean(linked) >= 0.9


def test_load_scenes_filters_and_seed(data_dir, monkeypatch, tmp_path):
    d = subset_dir(data_dir)
    load_subset(data_dir)
    from _realdata import _STATE

    monkeypatch.setenv("DIFFUSEARCH_CACHE", str(_STATE["cache"]))
    a = load_scenes(split=None, data_dir=d, datasets=["highD", "exiD"], max_scenes=10, seed=1)
    b = load_scenes(split=None, data_dir=d, datasets=["highD", "exiD"], max_scenes=10, seed=1)
    c = load_scenes(split=None, data_dir=d, datasets=["highD", "exiD"], max_scenes=10, seed=2)
    assert len(a) == 10 and [s.name for s in a] == [s.name for s in b]
    assert [s.name for s in a] != [s.name for s in c]
    assert {s.dataset for s in a} <= {"highD", "exiD"}
    val = load_scenes(split="val", data_dir=d, max_future_steps=80)
    assert val and all(split_of(s.name.split("/")[0]) == "val" for s in val)
    assert all(s.ego.num_steps <= 101 for s in val)


def test_truncated_real_file_is_skipped_in_scan(data_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("DIFFUSEARCH_CACHE", str(tmp_path / "cache"))
    d = tmp_path / "scan" / "exiD"
    d.mkdir(parents=True)
    names = SUBSET["exiD"]
    for n in names[:2]:
        shutil.copy(data_dir / "exiD" / f"{n}.cr.xml.gz", d)
    raw = gzip.decompress((data_dir / "exiD" / f"{names[2]}.cr.xml.gz").read_bytes())
    (d / f"{names[2]}.cr.xml.gz").write_bytes(gzip.compress(raw[: len(raw) // 2]))
    res = load_recordings(tmp_path / "scan", progress=False)
    assert len(res.packed) == 1 and len(res.packed[0].source_files) == 2
    assert len(res.failures) == 1 and names[2] in res.failures[0].path
    assert "truncated" in res.failures[0].reason
