"""Loader tests on small CommonRoad files written here (no real data needed)."""

from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from _crxml import obstacle_xml, scenario_xml, straight_car, write
from diffusearch.data import ScenarioFormatError, draw_scenes, load_file, load_recordings, split_of
from diffusearch.data.commonroad import parse_name
from diffusearch.data.packed import PackedTracks
from diffusearch.data.splits import KNOWN_RECORDINGS, drone_recording


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("DIFFUSEARCH_CACHE", str(d))
    return d


def _fd_speed_error(tr) -> np.ndarray:
    both = tr.valid[:, 1:] & tr.valid[:, :-1]
    fd = np.hypot(np.diff(tr.x, axis=1), np.diff(tr.y, axis=1)) / tr.dt_s
    rec = 0.5 * (tr.speed[:, 1:] + tr.speed[:, :-1])
    m = both & (rec > 1.0)
    return np.abs(fd[m] - rec[m]) / rec[m]


def test_parse_name_splits_map_number_from_first_frame():
    assert parse_name("DEU_LocationAUpper43-1_430_T-75", 76) == ("DEU_LocationAUpper43-1", 0, 75)
    assert parse_name("DEU_LocationAUpper43-1_43301_T-376", 76)[1] == 301
    assert parse_name("DEU_LocationALower30-1_301053_T-1128", 76)[1] == 1053
    assert parse_name("DEU_AachenBrand-1_436166_T-6174", 9)[1] == 6166
    with pytest.raises(ValueError, match="not <recording>"):
        parse_name("no_frames_here")


@pytest.mark.parametrize("declared,true", [(0.1, 0.2), (0.1, 0.5), (0.2, 0.2)])
def test_time_base_is_detected_and_resampled_to_10hz(tmp_path, declared, true):
    cars = [straight_car(101, 0.0, 20.0, 76, true, accel=0.5),
            straight_car(102, 30.0, 25.0, 76, true, y=4.0, accel=-0.5)]
    p = write(tmp_path / "DEU_Test-1_10_T-75.cr.xml.gz", scenario_xml(cars, dt=declared))
    rec = load_file(p)
    assert rec.tracks.dt_s == pytest.approx(0.1)
    assert rec.tracks.num_steps == int(round(75 * true / 0.1)) + 1
    assert np.median(_fd_speed_error(rec.tracks)) < 0.01
    # constant acceleration: x(t) must be reproduced between the recorded samples too
    t = np.arange(rec.tracks.num_steps) * 0.1
    assert np.allclose(rec.tracks.x[0], 20.0 * t + 0.25 * t**2, atol=0.02)
    note = rec.notes[0]
    assert (f"true step [{true}]" in note) if declared != true else ("confirmed" in note)


def test_plain_xml_and_pedestrian_circles(tmp_path):
    ped = obstacle_xml(201, np.linspace(0, 10, 76), np.zeros(76), np.zeros(76), np.full(76, 1.0),
                       kind="pedestrian", length=0.7)
    p = write(tmp_path / "DEU_Test-1_10_T-75.cr.xml", scenario_xml([ped]), gz=False)
    rec = load_file(p)
    assert rec.tracks.length[0] == pytest.approx(0.7) and rec.tracks.width[0] == pytest.approx(0.7)
    assert any("circles" in n for n in rec.notes)
    lane = rec.map.lanes[1]
    assert lane.speed_limit_mps == pytest.approx(27.78) and lane.adjacent_left == 2
    assert np.allclose(lane.centerline[:, 1], 0.0)
    assert rec.map.drivable_area.contains(__import__("shapely").Point(50.0, 3.0))


def _two_windows(tmp_path, jump_m: float):
    """Windows 0 and 1 of recording DEU_Test-1 (0.2 s steps, 0.04 s seam gap)."""
    t1 = 75 * 0.2 + 0.04
    w0 = [straight_car(101, 0.0, 20.0, 76, 0.2), straight_car(102, 10.0, 30.0, 76, 0.2, y=4.0)]
    w1 = [straight_car(101, 20.0 * t1, 20.0, 76, 0.2),
          straight_car(102, 10.0 + 30.0 * t1 + jump_m, 30.0, 76, 0.2, y=4.0)]
    d = tmp_path / "data" / "highD"
    write(d / "DEU_Test-1_10_T-75.cr.xml.gz", scenario_xml(w0, bench_id="DEU_Test-1_10_T-75"))
    write(d / "DEU_Test-1_175_T-150.cr.xml.gz", scenario_xml(w1, bench_id="DEU_Test-1_175_T-150"))
    return tmp_path / "data"


def test_stitching_joins_continuous_tracks_and_splits_jumps(tmp_path, cache_dir):
    res = load_recordings(_two_windows(tmp_path, jump_m=40.0), progress=False)
    assert len(res.packed) == 1 and not res.failures
    rec = res.recordings[0]
    tr = rec.tracks
    assert rec.id == "DEU_Test-1" and rec.dataset == "highD"
    ids = sorted(tr.ids.tolist())
    assert ids == [101, 102, 102 + 10_000_000]  # 102 teleports 40 m at the seam: split
    car = tr.select([tr.ids.tolist().index(101)])
    assert car.valid.sum() >= 300  # one track over both windows (30 s)
    steps = np.hypot(np.diff(car.x[0][car.valid[0]]), np.diff(car.y[0][car.valid[0]]))
    assert np.allclose(steps, 2.0, atol=0.01)  # 20 m/s x 0.1 s everywhere, seam included
    assert any("seams" in n and "1 split" in n for n in rec.notes)


def test_bad_files_raise_and_scans_skip_them(tmp_path, cache_dir):
    good = scenario_xml([straight_car(101, 0.0, 20.0, 76, 0.2)])
    d = tmp_path / "scan" / "highD"
    write(d / "DEU_Good-1_10_T-75.cr.xml.gz", good)
    trunc = d / "DEU_Trunc-1_10_T-75.cr.xml.gz"
    trunc.write_bytes(gzip.compress(good.encode())[:300])
    write(d / "DEU_Old-1_10_T-75.cr.xml.gz", good.replace('"2020a"', '"2018b"'))
    nan = scenario_xml([obstacle_xml(101, np.r_[0.0, np.nan, 4.0], np.zeros(3), np.zeros(3),
                                     np.full(3, 20.0))])
    write(d / "DEU_Nan-1_10_T-75.cr.xml.gz", nan)
    with pytest.raises(ScenarioFormatError, match="DEU_Trunc-1.*truncated"):
        load_file(trunc)
    with pytest.raises(ScenarioFormatError, match="DEU_Old-1.*2018b.*2020a"):
        load_file(d / "DEU_Old-1_10_T-75.cr.xml.gz")
    with pytest.raises(ScenarioFormatError, match="DEU_Nan-1.*obstacle 101: NaN"):
        load_file(d / "DEU_Nan-1_10_T-75.cr.xml.gz")
    res = load_recordings(tmp_path / "scan", progress=False)
    assert [r.id for r in res.packed] == ["DEU_Good-1"]
    assert sorted(Path(f.path).name.split("_")[1] for f in res.failures) == ["Nan-1", "Old-1", "Trunc-1"]
    assert "3 files skipped" in res.summary() and "2018b" in res.summary()
    res2 = load_recordings(tmp_path / "scan", progress=False)  # failures come from the cache too
    assert res2.from_cache == 4 and len(res2.failures) == 3


def test_cache_is_keyed_by_content_and_pickle_free(tmp_path, cache_dir):
    data = _two_windows(tmp_path, jump_m=0.0)
    a = load_recordings(data, progress=False)
    b = load_recordings(data, progress=False)
    assert a.from_cache == 0 and b.from_cache == 1
    pa, pb = a.packed[0].tracks, b.packed[0].tracks
    for k in ("ids", "x", "y", "heading", "speed", "valid", "start", "count"):
        assert np.array_equal(getattr(pa, k), getattr(pb, k)), k
    assert b.packed[0].notes == a.packed[0].notes
    assert sorted(a.packed[0].map.lanes) == sorted(b.packed[0].map.lanes)
    assert b.packed[0].map.drivable_area.equals(a.packed[0].map.drivable_area)
    suffixes = {p.suffix for p in cache_dir.rglob("*") if p.is_file()}
    assert suffixes <= {".npz", ".json", ".wkb"}
    for p in cache_dir.rglob("*.npz"):
        np.load(p, allow_pickle=False)  # raises if anything needed pickle
    f = next(data.rglob("DEU_Test-1_10_T-75*"))
    f.write_bytes(gzip.compress(gzip.decompress(f.read_bytes()).replace(b"20.0</exact>", b"20.5</exact>", 1)))
    assert load_recordings(data, progress=False).from_cache == 0  # content changed: miss


def test_packed_window_matches_dense(tmp_path, cache_dir):
    rec = load_recordings(_two_windows(tmp_path, jump_m=40.0), progress=False).packed[0]
    dense = rec.tracks.to_tracks()
    w = rec.tracks.window(100, 200)
    assert np.array_equal(w.x, dense.x[:, 100:200]) and np.array_equal(w.valid, dense.valid[:, 100:200])
    again = PackedTracks.from_tracks(dense)
    assert np.array_equal(again.window(0, dense.num_steps).x, dense.x)


def test_scenes_remove_ego_keep_near_agents_and_route(tmp_path, cache_dir):
    t = np.arange(151) * 0.2  # 30 s at 0.2 s
    lc_y = np.clip((t - 10.0) / 4.0, 0.0, 1.0) * 4.0  # lane change from lane 1 to lane 2
    cars = [obstacle_xml(101, 10.0 * t, lc_y, np.zeros_like(t), np.full_like(t, 10.0)),
            straight_car(102, 20.0, 10.0, 151, 0.2),  # 20 m ahead: kept
            straight_car(103, 1500.0, 10.0, 151, 0.2)]  # far away: dropped
    write(tmp_path / "d" / "DEU_Test-1_10_T-150.cr.xml.gz", scenario_xml(cars, bench_id="DEU_Test-1_10_T-150"))
    rec = load_recordings(tmp_path / "d", progress=False).packed[0]
    scenes = [s for s in draw_scenes(rec, stride_s=5.0) if "ego101" in s.name]
    assert len(scenes) >= 3 and len({s.name for s in scenes}) == len(scenes)
    for s in scenes:
        s.validate()
        assert 101 not in s.agents.ids.tolist() and 103 not in s.agents.ids.tolist()
        assert 102 in s.agents.ids.tolist()
        assert s.expert(80)[1].all() and s.ego.valid[0, : s.current + 1].all()
        assert s.vehicle.length_m == pytest.approx(4.5)
    changing = [s for s in scenes if s.current + 0 <= 100 + 40]
    assert any(s.route[:2] == (1, 2) for s in changing)


def test_splits_whole_recordings_deterministic():
    assert split_of("DEU_LocationALower30-1") == split_of("DEU_LocationAUpper30-1")
    assert split_of("DEU_LocationBLower1-1") == split_of("DEU_LocationBUpper1-1")
    for ds, keys in KNOWN_RECORDINGS.items():
        sides = {split_of({"highD": f"DEU_Location{k[6]}Lower{k[7:]}-1", "SinD": f"CHN_SIND-{k[5:]}",
                           "exiD": "DEU_AachenBrand-1"}[ds]) for k in keys}
        assert "val" in sides and (ds == "exiD" or "train" in sides)
    assert drone_recording("CHN_SIND-834") == ("SinD", "SinD-834")
    assert split_of("anything-else") in ("train", "val")
