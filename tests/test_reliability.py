"""Bad input gets a clear error naming the file or field and the reason (issue 17).

Covers: the ego-speed check of ``Scene.validate``; the scene type check; agent sizes; ``Budget``;
the recording cache key; skipped / empty data; ``DiffusionModel.from_pretrained``; the result
store; and the nanobind leak reports at the end of a test session.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from _crxml import scenario_xml, straight_car, write
from diffusearch.data import ScenarioFormatError, load_file, load_recordings, load_scenes
from diffusearch.experiments.store import ResultStore
from diffusearch.types import (EGO_SPEED_MAX_MPS, EGO_SPEED_MIN_MPS, Budget, Scene,
                               check_scene_type, ego_speed_tolerance)
from worlds import const_speed, road_scene, tracks

CURRENT = 20


@pytest.fixture
def cache_dir(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("DIFFUSEARCH_CACHE", str(d))
    return d


# ============================================================== 1. the ego's speed
@functools.lru_cache(maxsize=None)
def _base_scene() -> Scene:
    return road_scene([const_speed(30.0, 3.5, 8.0, 20 + 1 + 100)], steps=20 + 1 + 100,
                      name="speedcheck")


def _ego_scene(true_v: float, speed_field: float | None = None,
               vxy_field: float | None = None) -> Scene:
    """The base scene with the ego moving at ``true_v`` (positions), its speed field at the
    current step set to ``speed_field`` and |vx, vy| to ``vxy_field`` (default: consistent)."""
    sc = _base_scene()
    steps = sc.ego.num_steps
    ego = tracks(const_speed(0.0, 0.0, true_v, steps)[None], ids=[-1], length=4.7, width=1.9)
    if speed_field is not None:
        ego.speed[0, CURRENT] = speed_field
    if vxy_field is not None:
        ego.vx[0, CURRENT] = vxy_field
    return dataclasses.replace(sc, ego=ego)


def test_consistent_ego_speeds_pass():
    for v in (0.0, 0.3, 5.0, 15.9, 40.0, 60.0):
        _ego_scene(v).validate()


@settings(max_examples=60, deadline=None)
@given(st.one_of(st.floats(max_value=EGO_SPEED_MIN_MPS, exclude_max=True, allow_nan=False),
                 st.floats(min_value=EGO_SPEED_MAX_MPS, exclude_min=True, allow_nan=False)))
def test_impossible_ego_speed_is_rejected_naming_scene_and_field(v):
    sc = _ego_scene(10.0, speed_field=v)
    pattern = (r"Scene\(speedcheck\)\.ego\.speed: contains NaN or inf" if math.isinf(v)
               else r"Scene\(speedcheck\)\.ego\.speed: .* impossible")
    with pytest.raises(ValueError, match=pattern):
        sc.validate()


def test_nan_ego_speed_is_rejected_naming_the_field():
    with pytest.raises(ValueError, match=r"Scene\(speedcheck\)\.ego\.speed: contains NaN"):
        _ego_scene(10.0, speed_field=float("nan")).validate()


@settings(max_examples=80, deadline=None)
@given(true_v=st.floats(0.0, 60.0), frac=st.floats(-0.99, 0.99))
def test_speed_within_the_stated_tolerance_passes(true_v, frac):
    d = round(true_v * 0.1, 12) / 0.1  # what the positions give after rounding
    field = max(d + frac * ego_speed_tolerance(d), 0.0)
    _ego_scene(true_v, speed_field=field).validate()


@settings(max_examples=80, deadline=None)
@given(true_v=st.floats(0.0, 60.0), excess=st.floats(1.05, 3.0), sign=st.sampled_from([-1, 1]))
def test_speed_disagreeing_with_positions_is_rejected(true_v, excess, sign):
    off = excess * ego_speed_tolerance(true_v)
    # too fast or too slow, but inside the plausible range (|speed| is compared, so not < 0)
    ok = [f for f in (true_v + sign * off, true_v - sign * off) if 0 <= f <= EGO_SPEED_MAX_MPS]
    field = ok[0]
    with pytest.raises(ValueError, match=r"Scene\(speedcheck\)\.ego\.speed: .* disagrees "
                                         r"with the positions"):
        _ego_scene(true_v, speed_field=field).validate()


def test_velocity_vector_disagreeing_with_positions_is_rejected():
    """The diffusion proposal reads vx, vy (not the speed field): checked the same way."""
    with pytest.raises(ValueError, match=r"ego\.vx, vy: 5\.00 m/s .* disagrees"):
        _ego_scene(20.0, vxy_field=5.0).validate()


def test_tolerance_is_max_of_3_mps_and_30_percent():
    assert ego_speed_tolerance(0.0) == 3.0 and ego_speed_tolerance(5.0) == 3.0
    assert ego_speed_tolerance(20.0) == pytest.approx(6.0)


def test_no_previous_step_checks_the_range_only():
    sc = _ego_scene(10.0, speed_field=30.0)
    valid = sc.ego.valid.copy()
    valid[0, CURRENT - 1] = False
    dataclasses.replace(sc, ego=dataclasses.replace(sc.ego, valid=valid)).validate()
    speed = sc.ego.speed.copy()
    speed[0, 0] = 30.0
    first = dataclasses.replace(sc, ego=dataclasses.replace(sc.ego, speed=speed), current=0)
    first.validate()
    speed[0, 0] = 1e4
    with pytest.raises(ValueError, match=r"ego\.speed: 10000 m/s at the current step \(0\) is "
                                         r"impossible"):
        dataclasses.replace(first, ego=dataclasses.replace(sc.ego, speed=speed)).validate()


@pytest.mark.parametrize("speed", [-5.0, 1e4, 40.0])
def test_plan_rejects_an_ego_speed_the_positions_contradict(speed):
    """The issue's case: -5 / 1e4 m/s planned bit-identically to the valid scene from the
    position-implied speed; now the planner's scene check rejects it."""
    from diffusearch.planner import Planner

    planner = Planner(refiner="none", proposal="constant_velocity")
    planner.plan(_ego_scene(10.0))
    with pytest.raises(ValueError, match=r"Scene\(speedcheck\)\.ego\.speed"):
        planner.plan(_ego_scene(10.0, speed_field=speed))


def test_synthetic_suite_passes_the_checks():
    from diffusearch.synthetic import suite

    for sc in suite(30):
        sc.validate()


def test_real_val_scenes_pass_the_checks(data_dir):
    scenes = load_scenes(split="val", data_dir=data_dir, max_scenes=200)
    assert len(scenes) == 200
    for sc in scenes:
        sc.validate()


# ============================================================== 5. the scene's type
@pytest.mark.parametrize("obj,kind", [({}, "dict"), (None, "NoneType"), ("scene.xml", "str")])
def test_check_scene_type_names_what_was_passed(obj, kind):
    with pytest.raises(TypeError, match=rf"Planner\.plan: scene must be a diffusearch\.types\."
                                        rf"Scene, got {kind}"):
        check_scene_type(obj)
    assert check_scene_type(_base_scene()) is _base_scene()


def test_scene_fields_of_the_wrong_type_are_named():
    with pytest.raises(TypeError, match=r"Scene\(speedcheck\)\.agents: must be a "
                                        r"diffusearch\.types\.Tracks, got dict"):
        dataclasses.replace(_base_scene(), agents={}).validate()
    with pytest.raises(TypeError, match=r"\.map: must be a diffusearch\.types\.Map"):
        dataclasses.replace(_base_scene(), map=None).validate()


@pytest.mark.parametrize("bad", [{}, None, "scene"])
def test_plan_of_a_non_scene_is_a_type_error(bad):
    from diffusearch.planner import Planner
    from diffusearch.sim.simulator import simulate

    with pytest.raises(TypeError, match="scene must be a diffusearch.types.Scene"):
        Planner(refiner="none", proposal="constant_velocity").plan(bad)
    with pytest.raises(TypeError, match="scene must be a diffusearch.types.Scene"):
        simulate(bad, Planner(refiner="none", proposal="constant_velocity"))


# ============================================================== 6. agent sizes
@pytest.mark.parametrize("field,value", [("width", np.inf), ("length", np.nan),
                                         ("width", -1.0)])
def test_bad_agent_size_names_the_agent_not_the_ego(field, value):
    sc = _base_scene()
    a = getattr(sc.agents, field).copy()
    a[0] = value
    bad = dataclasses.replace(sc, agents=dataclasses.replace(sc.agents, **{field: a}))
    with pytest.raises(ValueError, match=rf"Scene\(speedcheck\)\.agents\.{field}: .*agent id "
                                         rf"{int(sc.agents.ids[0])} \(row 0\)") as err:
        bad.validate()
    assert ".ego" not in str(err.value)
    from diffusearch.planner import Planner

    with pytest.raises(ValueError, match=rf"agents\.{field}: .*agent id"):
        Planner(refiner="none", proposal="constant_velocity").plan(bad)


def test_non_finite_agent_state_names_agent_and_step():
    sc = _base_scene()
    x = sc.agents.x.copy()
    x[0, 7] = np.inf
    with pytest.raises(ValueError, match=r"agents\.x: contains NaN or inf \(agent id 10 "
                                         r"\(row 0\), step 7"):
        dataclasses.replace(sc, agents=dataclasses.replace(sc.agents, x=x)).validate()


# ============================================================== 4. Budget
@given(st.integers(max_value=0))
def test_budget_simulations_below_1_is_rejected(n):
    with pytest.raises(ValueError, match=r"Budget\.simulations: must be None or an int >= 1"):
        Budget(simulations=n)


@given(st.one_of(st.floats(allow_nan=True, allow_infinity=True).filter(
    lambda d: not (math.isfinite(d) and d > 0))))
def test_budget_deadline_must_be_finite_and_positive(d):
    with pytest.raises(ValueError, match=r"Budget\.deadline_s: must be None or a finite"):
        Budget(deadline_s=d)


@pytest.mark.parametrize("kw,field", [({"simulations": 2.5}, "simulations"),
                                      ({"simulations": "10"}, "simulations"),
                                      ({"simulations": True}, "simulations"),
                                      ({"deadline_s": "1"}, "deadline_s")])
def test_budget_wrong_types_are_named(kw, field):
    with pytest.raises(TypeError, match=rf"Budget\.{field}"):
        Budget(**kw)


@given(st.one_of(st.none(), st.integers(1, 10**6)),
       st.one_of(st.none(), st.floats(min_value=1e-6, max_value=1e6)))
def test_valid_budgets_are_kept(n, d):
    b = Budget(simulations=n, deadline_s=d)
    assert (b.simulations, b.deadline_s) == (n, d)
    assert Budget(simulations=np.int64(8)).simulations == 8


# ============================================================== 2. recording cache key
def _real_windows(data_dir: Path, n: int = 2) -> list[Path]:
    from _realdata import SUBSET

    return [data_dir / "highD" / f"{name}.cr.xml.gz" for name in SUBSET["highD"][:n]]


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.symlink_to(src)


def test_cache_key_holds_the_path_in_the_data_folder(data_dir, tmp_path, cache_dir):
    files = _real_windows(data_dir)
    root = tmp_path / "data"
    for f in files:
        _link(f, root / "highD" / f.name)
    first = load_recordings(root, progress=False)
    assert first.from_cache == 0 and [r.dataset for r in first.packed] == ["highD"]
    assert load_recordings(root, progress=False).from_cache == 1
    # the same files moved to another dataset folder: a miss, and the new dataset
    shutil.move(root / "highD", root / "exiD")
    moved = load_recordings(root, progress=False)
    assert moved.from_cache == 0 and [r.dataset for r in moved.packed] == ["exiD"]
    # one window renamed to another recording: a miss, two recordings of one window each
    f0 = root / "exiD" / files[0].name
    f0.rename(root / "exiD" / files[0].name.replace("Upper43-1", "Upper43-9"))
    renamed = load_recordings(root, progress=False)
    assert renamed.from_cache == 0
    assert sorted(r.id for r in renamed.packed) == ["DEU_LocationAUpper43-1",
                                                    "DEU_LocationAUpper43-9"]
    assert all(len(r.source_files) == 1 for r in renamed.packed)
    # the whole data folder moved elsewhere (same layout): still a hit, paths point at the new one
    other = tmp_path / "elsewhere" / "data"
    other.parent.mkdir()
    shutil.move(root, other)
    again = load_recordings(other, progress=False)
    assert again.from_cache == 2
    assert all(s.startswith(str(other)) for r in again.packed for s in r.source_files)


def test_file_entry_is_relative_to_the_data_folder(tmp_path):
    from diffusearch.data.cache import file_entry, group_key

    f = write(tmp_path / "d" / "SinD" / "CHN_X-1_1_T-75.cr.xml.gz", "x")
    e = file_entry(f, tmp_path / "d")
    assert e.startswith("SinD/CHN_X-1_1_T-75.cr.xml.gz|SinD|")
    assert group_key([e]) != group_key([e.split("|")[-1]])


# ============================================================== 3. skipped / empty data
def _good(d: Path, name: str = "DEU_Good-1_10_T-75") -> Path:
    cars = [straight_car(101, 0.0, 20.0, 76, 0.2), straight_car(102, 40.0, 20.0, 76, 0.2, y=4.0)]
    return write(d / f"{name}.cr.xml.gz", scenario_xml(cars, bench_id=name))


def _no_trajectories(d: Path) -> Path:
    xml = scenario_xml([straight_car(101, 0.0, 20.0, 76, 0.2)], bench_id="DEU_NoTraj-1_10_T-75")
    return write(d / "DEU_NoTraj-1_10_T-75.cr.xml.gz",
                 re.sub(r"<trajectory>.*?</trajectory>", "", xml))


def test_file_without_trajectories_or_obstacles_is_rejected_with_a_reason(tmp_path):
    p = _no_trajectories(tmp_path)
    with pytest.raises(ScenarioFormatError, match=r"DEU_NoTraj-1.*none of its 1 dynamic "
                                                  r"obstacles has a trajectory"):
        load_file(p)
    empty = write(tmp_path / "DEU_Empty-1_10_T-75.cr.xml.gz", scenario_xml([]))
    with pytest.raises(ScenarioFormatError, match=r"DEU_Empty-1.*no dynamic obstacles"):
        load_file(empty)


def test_load_scenes_warns_naming_skipped_files(tmp_path, cache_dir):
    d = tmp_path / "scan" / "highD"
    _good(d)
    trunc = d / "DEU_Trunc-1_10_T-75.cr.xml.gz"
    trunc.write_bytes((d / "DEU_Good-1_10_T-75.cr.xml.gz").read_bytes()[:300])
    _no_trajectories(d)
    for attempt in range(2):  # the second run reads the failures from the cache
        with pytest.warns(UserWarning, match=r"skipped 2 of 3 files") as rec:
            scenes = load_scenes(split=None, data_dir=tmp_path / "scan", future_steps=30,
                                 max_future_steps=30, min_travel_m=0.0)
        msg = str(rec[0].message)
        assert str(trunc) in msg and "truncated" in msg
        assert "DEU_NoTraj-1" in msg and "has a trajectory" in msg
        assert scenes and {s.name.split("/")[0] for s in scenes} == {"DEU_Good-1"}


def test_no_warning_when_nothing_is_skipped(tmp_path, cache_dir, recwarn):
    _good(tmp_path / "scan" / "highD")
    assert load_scenes(split=None, data_dir=tmp_path / "scan", future_steps=30,
                       max_future_steps=30, min_travel_m=0.0)
    assert not [w for w in recwarn if "skipped" in str(w.message)]


def test_empty_or_missing_data_folder_is_an_error_naming_it(tmp_path, cache_dir):
    empty = tmp_path / "empty"
    (empty / "highD").mkdir(parents=True)
    (empty / "highD" / "notes.txt").write_text("not a scenario")
    with pytest.raises(FileNotFoundError, match=rf"{re.escape(str(empty))}: no CommonRoad files"):
        load_scenes(split=None, data_dir=empty)
    with pytest.raises(FileNotFoundError, match=rf"{re.escape(str(empty / 'highD'))}: no "):
        load_recordings(empty, datasets=["highD"], progress=False)
    with pytest.raises(FileNotFoundError, match=rf"{re.escape(str(tmp_path / 'nope'))} does not "
                                                r"exist"):
        load_scenes(split=None, data_dir=tmp_path / "nope")


# ============================================================== 7. model weights
WEIGHTS = Path(__file__).resolve().parents[1] / "diffusearch" / "model" / "weights"


@pytest.fixture
def weights_copy(tmp_path):
    d = tmp_path / "weights"
    shutil.copytree(WEIGHTS, d)
    return d


def _load(d):
    from diffusearch.model import DiffusionModel

    return DiffusionModel.from_pretrained(d)


def _edit_config(d: Path, fn) -> Path:
    cf = d / "config.json"
    cfg = json.loads(cf.read_text())
    fn(cfg)
    cf.write_text(json.dumps(cfg))
    return cf


def test_shipped_weights_copy_loads(weights_copy):
    m = _load(weights_copy)
    assert m.schedule.beta_max == 20.0


def test_truncated_safetensors_names_the_file(weights_copy):
    wf = weights_copy / "diffusion_model.safetensors"
    wf.write_bytes(wf.read_bytes()[: wf.stat().st_size // 2])
    with pytest.raises(ValueError, match=rf"{re.escape(str(wf))}: not a readable safetensors"):
        _load(weights_copy)


def test_config_without_model_names_file_and_field(weights_copy):
    cf = _edit_config(weights_copy, lambda c: c.pop("model"))
    with pytest.raises(ValueError, match=rf"{re.escape(str(cf))}: field 'model' is missing"):
        _load(weights_copy)


def test_invalid_json_names_the_file(weights_copy):
    cf = weights_copy / "config.json"
    cf.write_text(cf.read_text()[:100])
    with pytest.raises(ValueError, match=rf"{re.escape(str(cf))}: not a readable JSON file"):
        _load(weights_copy)


@pytest.mark.parametrize("section,field,value", [
    ("schedule", "beta_max", -5), ("schedule", "beta_min", -1.0), ("schedule", "t_min", 0.0),
    ("schedule", "beta_max", "big"), ("sampler", "steps", 0), ("model", "d_model", 0),
    ("guidance", "no_such_option", 1)])
def test_invalid_config_values_fail_at_load_naming_the_field(weights_copy, section, field, value):
    cf = _edit_config(weights_copy, lambda c: c[section].__setitem__(field, value))
    with pytest.raises(ValueError, match=rf"{re.escape(str(cf))}: field '{section}"):
        _load(weights_copy)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_weights_fail_at_load_naming_the_tensor(weights_copy, bad):
    from safetensors.torch import load_file, save_file

    wf = weights_copy / "diffusion_model.safetensors"
    state = load_file(str(wf))
    name = next(k for k, v in state.items() if v.is_floating_point() and v.numel() > 1)
    state[name].view(-1)[0] = bad
    save_file(state, str(wf), metadata={"format": "pt"})
    with pytest.raises(ValueError, match=rf"{re.escape(str(wf))}: tensor '{re.escape(name)}' "
                                         r"has 1 NaN or inf"):
        _load(weights_copy)


# ============================================================== 8. result store
_json = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False)
                     | st.text(max_size=5),
                     lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=4), c,
                                                                         max_size=3),
                     max_leaves=8)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(junk=st.lists(_json.filter(lambda v: not (isinstance(v, dict)
                                                 and isinstance(v.get("key"), str))),
                     min_size=1, max_size=4))
def test_store_skips_rows_without_a_key_and_resumes(junk):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "r.jsonl"
        good = [{"key": "a|log|s|0", "error": None}, {"key": "b|log|s|0", "error": "X: y"}]
        lines = [json.dumps(good[0])] + [json.dumps(j) for j in junk] + ["{garbage"]
        path.write_text("\n".join(lines + [json.dumps(good[1])]) + "\n")
        store = ResultStore(path)
        assert store.rows() == good
        assert store.done_keys() == {"a|log|s|0", "b|log|s|0"}
        assert store.done_keys(include_errors=False) == {"a|log|s|0"}
        assert [r["key"] for r in store.latest()] == ["a|log|s|0", "b|log|s|0"]
        store.append({"key": "c|log|s|0", "error": None})
        assert len(store.rows()) == 3


def test_store_warning_names_file_line_and_reason(tmp_path, capsys):
    path = tmp_path / "r.jsonl"
    path.write_text('{"planner": "x"}\n[1, 2]\n7\n{"key": "k"}\n')
    assert [r["key"] for r in ResultStore(path).rows()] == ["k"]
    out = capsys.readouterr().out
    assert f"{path}:1: skipping row with no 'key'" in out
    assert f"{path}:2: skipping row that is a JSON list" in out
    assert f"{path}:3: skipping row that is a JSON int" in out


# ============================================================== 10. nanobind leak reports
def test_nanobind_leak_reports_are_filtered_at_the_end_of_a_session(tmp_path):
    """A session that leaks pycrcc objects ends without nanobind's report; other output at
    exit still shows."""
    pytest.importorskip("commonroad_dc.pycrcc")
    shutil.copy(Path(__file__).with_name("conftest.py"), tmp_path / "conftest.py")
    (tmp_path / "test_leaky.py").write_text(
        "import atexit, builtins, sys\n"
        "import commonroad_dc.pycrcc as pycrcc\n"
        "atexit.register(lambda: print('other output at exit', file=sys.stderr))\n"
        "class Holder: pass\n"
        "def test_leak():\n"
        "    h = Holder(); h.me = h; h.obj = pycrcc.RectOBB(1, 1, 0, 0, 0)\n"
        "    c = pycrcc.CollisionChecker(); c.add_collision_object(h.obj); h.c = c\n"
        "    builtins._diffusearch_leak = h\n")
    env = {k: v for k, v in os.environ.items() if k != "DIFFUSEARCH_SHOW_NANOBIND_LEAKS"}
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "test_leaky.py"]
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, env=env,
                          timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "1 passed" in done.stdout
    assert "other output at exit" in done.stderr
    assert "nanobind" not in done.stderr and "leaked" not in done.stderr
    shown = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120,
                           env={**env, "DIFFUSEARCH_SHOW_NANOBIND_LEAKS": "1"})
    assert "nanobind: leaked" in shown.stderr  # the leak is real: only the report is hidden
