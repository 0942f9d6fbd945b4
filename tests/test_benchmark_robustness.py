"""Benchmark runner under faults: the --out lock, CLI values, a worker killed inside a
simulation, a per-simulation timeout, and pool workers that die with the benchmark's process.

The planner rows below are registered at import; the spawned pool workers get them by name
(this module is importable there: pytest puts tests/ on sys.path, which spawn passes on).
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from worlds import busy_scene, road_scene

from diffusearch.experiments import decision
from diffusearch import rows as reg
from diffusearch.experiments.benchmark import (
    Job,
    RunConfig,
    add_arguments,
    out_lock,
    run,
    run_jobs,
    run_on_scenes,
)
from diffusearch.experiments.store import ResultStore

CFG = RunConfig(duration_s=2.0, min_duration_s=2.0)
TESTS = Path(__file__).resolve().parent
PIDFILE_ENV = "DIFFUSEARCH_TEST_PIDFILE"  # the hanging planner writes its process id there


class _KillsItself:
    """IDM, except on a scene named ``kill*``: SIGKILLs its own process at the first step."""

    def __init__(self):
        from diffusearch.baselines import IDMPlanner

        self._idm = IDMPlanner()

    def plan(self, scene):
        if scene.name.startswith("kill"):
            os.kill(os.getpid(), signal.SIGKILL)
        return self._idm.plan(scene)


class _Hangs(_KillsItself):
    """IDM, except on a scene named ``slow*``: writes its pid to $PIDFILE_ENV, then sleeps."""

    def plan(self, scene):
        if scene.name.startswith("slow"):
            if os.environ.get(PIDFILE_ENV):
                Path(os.environ[PIDFILE_ENV]).write_text(str(os.getpid()))
            time.sleep(120)
        return self._idm.plan(scene)


for _name, _factory in (("test_kills_itself", _KillsItself), ("test_hangs", _Hangs)):
    try:
        reg.register(_name, _factory)
    except ValueError:
        pass  # registered already (this module imported twice: pytest and a worker)


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie waiting to be reaped counts as dead)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _wait_for(cond, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.1)
    return cond()


def _parser(module=None) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="diffusearch x")
    (module.add_arguments if module else add_arguments)(p)
    return p


# ----------------------------------------------------------------------------- 1. --out lock
@pytest.mark.skipif(sys.platform == "win32", reason="fcntl lock (POSIX)")
def test_second_run_on_one_out_folder_stops_naming_the_holder_and_a_dead_holder_blocks_nothing(
        tmp_path):
    out = tmp_path / "bench"
    code = ("import sys, time\nfrom diffusearch.experiments.benchmark import out_lock\n"
            "with out_lock(sys.argv[1]):\n    print('locked', flush=True)\n    time.sleep(120)\n")
    holder = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE,
                              text=True)
    scenes = [road_scene([], name="lock_a")]
    kw = {"workers": 0, "duration_s": 2.0, "referee": False, "progress": False}
    try:
        assert holder.stdout.readline().strip() == "locked"
        held = rf"{re.escape(str(out))} is in use by another benchmark run \(pid {holder.pid}\)"
        with pytest.raises(SystemExit, match=held):
            run_on_scenes(scenes, "expert", "log", out, **kw)
        with pytest.raises(SystemExit, match=held):  # --resume does not get past it either
            run_on_scenes(scenes, "expert", "log", out, resume=True, **kw)
        args = _parser(decision).parse_args(  # decide stops before it loads a scene
            ["--split", "synthetic", "--per-dataset", "1", "--hard", "0", "--workers", "0",
             "--duration", "2", "--out", str(out), "--no-progress"])
        with pytest.raises(SystemExit, match=held):
            decision.run(args)
        assert not (out / "results.jsonl").exists()
    finally:
        holder.kill()
        holder.wait()
    # killed by SIGKILL: its .lock (naming it) stays behind, and the OS lock went with it
    assert (out / ".lock").read_text().strip() == str(holder.pid)
    with out_lock(out):  # re-entrant in one process (decide holds it around run_on_scenes)
        _, _, rows, stats = run_on_scenes(scenes, "expert", "log", out, **kw)
    assert stats["done"] == 1 and rows[0]["error"] is None and rows[0]["score"] is not None
    assert (out / ".lock").read_text().strip() == str(os.getpid())
    assert run_on_scenes(scenes, "expert", "log", out, resume=True, **kw)[3]["skipped"] == 1


# ----------------------------------------------------------------------------- 2. CLI values
_BAD_BENCHMARK = [
    (["--max-scenarios", "0"], "--max-scenarios: must be >= 1 (leave it out for no limit)"),
    (["--max-scenarios", "-1"], "--max-scenarios: must be >= 1"),
    (["--agents", "nope"], "--agents: expected agent modes from log, idm"),
    (["--agents", ""], "--agents: expected agent modes"),
    (["--duration", "0"], "--duration: expected seconds > 0"),
    (["--duration", "-5"], "--duration: expected seconds > 0"),
    (["--duration", "nan"], "--duration: expected seconds > 0"),
    (["--planners", ""], "--planners: no planner row"),
    (["--planners", "nope,zzz"], "--planners: unknown planner row(s) 'nope', 'zzz'"),
    (["--planners", "expert,nope"], "--planners: unknown planner row(s) 'nope'"),
    (["--workers", "-3"], "--workers: expected N >= 0"),
    (["--workers", "two"], "--workers: expected N >= 0"),
    (["--sim-timeout", "0"], "--sim-timeout: expected seconds > 0"),
]
_BAD_DECIDE = [
    (["--per-dataset", "0"], "--per-dataset: must be >= 1"),
    (["--hard", "-1"], "--hard: must be >= 0"),
    (["--workers", "-3"], "--workers: expected N >= 0"),
    (["--planners", ""], "--planners: no planner row"),
    (["--agents", "nope"], "--agents: expected agent modes"),
    (["--duration", "-5"], "--duration: expected seconds > 0"),
]


@pytest.mark.parametrize("module,argv,message",
                         [(None, a, m) for a, m in _BAD_BENCHMARK]
                         + [(decision, a, m) for a, m in _BAD_DECIDE])
def test_bad_cli_value_exits_with_one_clear_line(module, argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        _parser(module).parse_args(argv)
    assert e.value.code != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("diffusearch x: error: argument ") and message in err[-1], err


def test_cli_defaults_are_explicit_and_good_values_parse():
    a = _parser().parse_args([])
    assert a.max_scenarios is None and a.sim_timeout is None and a.workers == 1
    a = _parser().parse_args(["--max-scenarios", "3", "--workers", "ray", "--sim-timeout", "2.5",
                              "--planners", "expert, idm", "--agents", "idm"])
    assert (a.max_scenarios, a.workers, a.sim_timeout) == (3, "ray", 2.5)
    d = _parser(decision).parse_args(["--hard", "0"])
    assert d.hard == 0 and d.workers == 2 and d.per_dataset == decision.PER_DATASET


def test_bad_values_from_the_library_stop_before_any_work(tmp_path):
    out = tmp_path / "never"
    scenes = [road_scene([], name="lib_a")]
    for kw, message in [({"planners": ""}, "no planner row"),
                        ({"planners": "nope"}, "unknown planner row"),
                        ({"agents": "nope"}, "expected agent modes"),
                        ({"duration_s": 0.0}, "--duration"),
                        ({"workers": -3}, "--workers"),
                        ({"workers": 0, "sim_timeout": 5.0}, "--sim-timeout needs a process pool")]:
        call = {"planners": "expert", "agents": "log", "workers": 0, **kw}
        with pytest.raises(SystemExit, match=re.escape(message)):
            run_on_scenes(scenes, call.pop("planners"), call.pop("agents"), out, referee=False,
                          progress=False, **call)
    args = _parser().parse_args(["--split", "synthetic", "--workers", "0", "--sim-timeout", "5",
                                 "--out", str(out)])
    with pytest.raises(SystemExit, match="--sim-timeout needs a process pool"):
        run(args)
    with pytest.raises(ValueError, match="sim_timeout needs a process pool"):
        run_jobs([Job("expert", "log", 0, "lib_a")], scenes, ResultStore(tmp_path / "r.jsonl"),
                 CFG, workers=0, progress=False, sim_timeout=5.0)
    assert not out.exists()


# ----------------------------------------------------------------------------- 3. worker death
def test_worker_killed_inside_a_simulation_is_an_error_row_and_the_run_goes_on(tmp_path):
    scenes = [road_scene([], name="ok_a"), busy_scene("kill_me")]
    jobs = [Job("expert", "log", 0, "ok_a"), Job("test_kills_itself", "log", 1, "kill_me"),
            Job("expert", "log", 1, "kill_me"), Job("test_kills_itself", "log", 0, "ok_a")]
    store = ResultStore(tmp_path / "r.jsonl")
    st = run_jobs(jobs, scenes, store, CFG, workers=1, progress=False)
    assert st["done"] == 4 and st["errors"] == 1
    rows = {r["key"]: r for r in ResultStore(store.path).rows()}
    assert sorted(rows) == sorted(j.key for j in jobs)  # the row computed before is kept
    bad = rows[jobs[1].key]
    assert "worker process" in bad["error"] and "died" in bad["error"], bad["error"]
    assert "exit code -9" in bad["error"] and "SIGKILL" in bad["error"], bad["error"]
    assert bad["score"] is None and bad["metrics"] == {} and bad["dataset"] == "synthetic"
    for j in jobs[:1] + jobs[2:]:  # before and after the death, on both scenes
        assert rows[j.key]["error"] is None and rows[j.key]["score"] is not None, rows[j.key]


# ----------------------------------------------------------------------------- 4. timeout
def test_simulation_over_the_timeout_is_an_error_row_its_worker_killed(tmp_path, monkeypatch):
    pid_file = tmp_path / "hung.pid"
    monkeypatch.setenv(PIDFILE_ENV, str(pid_file))
    scenes = [road_scene([], name="slow_a"), road_scene([], name="ok_b")]
    jobs = [Job("test_hangs", "log", 0, "slow_a"), Job("expert", "log", 1, "ok_b")]
    store = ResultStore(tmp_path / "r.jsonl")
    timeout = 5.0  # > 2 x a cold worker's first 2 s simulation (imports) on a loaded 2-core CPU
    t0 = time.monotonic()
    st = run_jobs(jobs, scenes, store, CFG, workers=1, progress=False, sim_timeout=timeout)
    assert time.monotonic() - t0 < 120  # not the planner's 120 s sleep
    assert st["done"] == 2 and st["errors"] == 1
    rows = {r["key"]: r for r in store.rows()}
    hung = rows[jobs[0].key]
    assert hung["error"].startswith("SimulationTimeout: timed out after 5 s"), hung["error"]
    assert timeout <= hung["runtime_s"] < timeout + 5 and hung["score"] is None
    assert rows[jobs[1].key]["error"] is None and rows[jobs[1].key]["score"] is not None
    assert not _alive(int(pid_file.read_text()))  # the hung worker was killed


# ----------------------------------------------------------------------------- 5. orphans
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_pool_workers_die_with_the_benchmark_process(tmp_path):
    pid_file = tmp_path / "worker.pid"
    code = (f"import sys\nsys.path.insert(0, {str(TESTS)!r})\n"
            "import test_benchmark_robustness as t\n"
            "from diffusearch.experiments.benchmark import Job, run_jobs\n"
            "from diffusearch.experiments.store import ResultStore\n"
            "run_jobs([Job('test_hangs', 'log', 0, 'slow_c')], [t.road_scene([], name='slow_c')],"
            f" ResultStore({str(tmp_path / 'r.jsonl')!r}), t.CFG, workers=1, progress=False)\n")
    with open(tmp_path / "main.err", "w") as err:
        main = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL,
                                stderr=err, env={**os.environ, PIDFILE_ENV: str(pid_file)})
    kids: list[int] = []
    try:
        assert _wait_for(lambda: pid_file.is_file() and pid_file.read_text(), 90), \
            (tmp_path / "main.err").read_text()
        worker = int(pid_file.read_text())
        kids = _children(main.pid)  # the pool worker and multiprocessing's resource tracker
        assert worker in kids and _alive(worker)
        main.kill()  # kill -9 of the benchmark's process
        main.wait()
        assert _wait_for(lambda: not any(_alive(k) for k in kids), 10), \
            [k for k in kids if _alive(k)]
    finally:
        if main.poll() is None:
            main.kill()
            main.wait()
        for k in kids:  # a failed check leaves no process of ours behind
            if _alive(k):
                os.kill(k, signal.SIGKILL)
