"""``diffusearch benchmark``: many closed-loop simulations (planner x scenario x agent mode).

Runs on a local process pool (default; torch 1 thread per worker), in-process
(``--workers 0``) or on Ray (``--workers ray``: ``ray.init(address=--ray-address)`` joins an
existing cluster, otherwise a local one is started), so the same command scales past one
machine. Every finished simulation is appended to ``<out>/results.jsonl``
(:class:`~diffusearch.experiments.store.ResultStore`); ``--resume`` skips what is there, and a
simulation that raises is recorded with its error while the run goes on. At the end the
tables (CLS-NR / CLS-R per dataset, hard split, metric breakdown) are written to
``<out>/tables.md``, ``cls.csv`` and ``breakdown.csv``.

Faults: one run at a time owns ``<out>`` (an OS lock on ``<out>/.lock``, :func:`out_lock`; a
second run on the same folder exits naming the holder's pid, a dead holder's lock is free). A
pool worker that dies inside a simulation (killed, out of memory, a crash in native code) turns
that simulation into an error row and is replaced; ``--sim-timeout S`` does the same for a
simulation running longer than S s (the worker is killed; a process pool or Ray). Pool workers
die with the benchmark's process (``PR_SET_PDEATHSIG`` on Linux, else a parent watch).

With ``--referee`` (default) every rollout is also checked by commonroad-drivability-checker
(:func:`diffusearch.peers.referee.referee_rollout`): the row gets ``referee`` (first collision /
off-road step, build and check times) beside ``ours`` (the same facts from our metrics), and
``referee.md`` / ``referee.csv`` hold the agreement table (:mod:`diffusearch.experiments.agreement`).
Without the ``peers`` extra the referee is skipped with a one-line note.

Example::

    diffusearch benchmark --planners expert,idm,pdm_closed --agents log,idm --split val \
        --max-scenarios 10 --workers 2 --out out/bench
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import ctypes
import dataclasses
import json
import math
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Generator
from multiprocessing.connection import wait as wait_any
from multiprocessing.reduction import ForkingPickler
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from diffusearch.metrics import evaluate, scenario_score
from diffusearch.peers import missing_extra
from diffusearch.peers.referee import referee_rollout
from diffusearch.provenance import code_version
from diffusearch.experiments import agreement, tables
from diffusearch import rows as reg
from diffusearch.sim.agents import AGENT_MODES
from diffusearch.rows import make_planner
from diffusearch.sim.rollout_io import load_rollout, save_rollout
from diffusearch.experiments.scenes import DATASETS, benchmark_scenes, hard_reason
from diffusearch.sim.simulator import _blas_one_thread, simulate
from diffusearch.experiments.store import ResultStore, job_key, rollout_path
from diffusearch.types import Scene


@dataclasses.dataclass(frozen=True, slots=True)
class Job:
    """One simulation: planner row x scene (index into the scene list) x agent mode."""

    planner: str
    agents: str
    scene_index: int
    scenario: str
    seed: int = 0

    @property
    def key(self) -> str:
        return job_key(self.planner, self.agents, self.scenario, self.seed)


@dataclasses.dataclass(frozen=True, slots=True)
class RunConfig:
    """Simulation options shared by all jobs."""

    duration_s: float = 15.0
    min_duration_s: float = 8.0
    rollout_dir: str | None = None  # save every rollout here (npz + json) if set
    referee: bool = False  # check every rollout with commonroad-drivability-checker
    code: str = ""  # the commit the simulations run (recorded in every row)


# ----------------------------------------------------------------------------- one simulation
_PLANNERS: dict[str, object] = {}  # per worker process: planners are built once
_SCENES: list[Scene] = []
_HARD: list[str | None] = []


_ONE_THREAD = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}


def _init_worker(scenes: list[Scene], hard: list[str | None]) -> None:
    """Process-pool initializer: one torch thread, and the scene list once per worker."""
    global _SCENES, _HARD
    for k, v in _ONE_THREAD.items():
        os.environ.setdefault(k, v)
    torch.set_num_threads(1)
    _SCENES, _HARD = scenes, hard


def _finite(x):
    """JSON-safe metric values (NaN -> None, inf -> +-1e308)."""
    if isinstance(x, float):
        if math.isnan(x):
            return None
        if math.isinf(x):
            return 1e308 if x > 0 else -1e308
    return x


def run_job(job: Job, scene: Scene, hard: str | None, cfg: RunConfig) -> dict:
    """Simulate and score one job (BLAS on 1 thread); never raises (errors go into the row)."""
    with _blas_one_thread():
        return _run_job(job, scene, hard, cfg)


def _run_job(job: Job, scene: Scene, hard: str | None, cfg: RunConfig) -> dict:
    row: dict[str, Any] = {"key": job.key, "planner": job.planner, "agents": job.agents,
           "scenario": job.scenario, "dataset": scene.dataset, "hard": hard, "seed": job.seed,
           "metrics": {}, "score": None, "error": None, "traceback": None, "code": cfg.code}
    t0 = time.perf_counter()
    try:
        if job.planner not in _PLANNERS:
            _PLANNERS[job.planner] = make_planner(job.planner)
        ro = simulate(scene, _PLANNERS[job.planner], agents=job.agents,
                      duration_s=cfg.duration_s, seed=job.seed,
                      min_duration_s=cfg.min_duration_s, planner_name=job.planner)
        rep = evaluate(ro)
        m = rep.scores
        row["ours"] = _our_facts(rep)
        if cfg.referee:
            try:
                row["referee"] = _referee(ro)
            except Exception as e:  # noqa: BLE001 - the referee's failure is not the planner's
                row["referee_error"] = f"{type(e).__name__}: {e}"
        row["metrics"] = {k: _finite(float(v)) for k, v in m.items()}
        row["score"] = _finite(float(m["score"])) if "score" in m else None
        if row["score"] is None:
            row["score"] = _finite(float(scenario_score(m)))
        rt = ro.info["planner_runtime_s"]
        row.update(steps=ro.info["steps"], duration_s=ro.info["duration_s"],
                   planner_ms_mean=1e3 * sum(rt) / len(rt), planner_ms_max=1e3 * max(rt),
                   planner_ms_median=steady_median_ms(rt))
        if cfg.rollout_dir:
            save_rollout(ro, rollout_path(cfg.rollout_dir, job.key))
    except Exception as e:  # noqa: BLE001 - recorded, the run goes on
        row["error"] = f"{type(e).__name__}: {e}"
        row["traceback"] = traceback.format_exc(limit=8)
    row["runtime_s"] = time.perf_counter() - t0
    return row


def _our_facts(rep) -> dict:
    """What our metrics say about collisions and the drivable area (for the referee table)."""
    d, s = rep.details, rep.scores
    fault = d.get("at_fault_steps") or []
    return {"first_collision_step": d.get("first_collision_step"),
            "first_at_fault_step": int(min(fault)) if fault else None,
            "collisions": d.get("collisions", []),
            "drivable_area_compliance": float(s["drivable_area_compliance"]),
            "first_dac_violation_step": d.get("first_violation_step"),
            "max_dac_violation_m": _finite(float(d.get("max_violation_m", 0.0)))}


def rescore_store(out: Path, progress: bool = True) -> dict:
    """Score every simulation in ``<out>/results.jsonl`` again, from its saved rollout, with the
    current metrics (the simulations are not rerun): ``metrics``, ``score`` and ``ours`` are
    replaced and ``scored`` names the commit. A row whose rollout cannot be read keeps its
    scores and gets ``rescore_error``; error rows are kept as they are. The previous file is
    kept as ``results.before_rescore.jsonl``. Returns counts (rescored, changed, failed)."""
    store = ResultStore(out / "results.jsonl")
    rows, code = store.rows(), code_version()
    counts = {"rescored": 0, "changed": 0, "failed": 0}
    for row in tqdm(rows, desc="rescoring", unit="sim", disable=not progress):
        if row.get("error"):
            continue
        try:
            rep = evaluate(load_rollout(rollout_path(out / "rollouts", row["key"])))
        except Exception as e:  # noqa: BLE001 - recorded, the others are rescored
            row["rescore_error"] = f"{type(e).__name__}: {e}"
            counts["failed"] += 1
            continue
        metrics = {k: _finite(float(v)) for k, v in rep.scores.items()}
        counts["changed"] += metrics != row.get("metrics")
        row.update(metrics=metrics, score=metrics["score"], ours=_our_facts(rep), scored=code)
        row.pop("rescore_error", None)
        counts["rescored"] += 1
    store.rewrite(rows, backup="results.before_rescore.jsonl")
    return counts


def _referee(ro) -> dict:
    """commonroad-drivability-checker verdict of one rollout (JSON-able)."""
    r = referee_rollout(ro)
    return {"first_collision_step": r.first_collision_step,
            "first_offroad_step": r.first_offroad_step, "build_s": r.build_s, "check_s": r.check_s}


def referee_unavailable() -> str | None:
    """One line naming the missing extra, or None when the referee can run."""
    return missing_extra("commonroad_dc")


def _pool_job(job: Job, cfg: RunConfig) -> dict:
    return run_job(job, _SCENES[job.scene_index], _HARD[job.scene_index], cfg)


# ----------------------------------------------------------------------------- executors
def _run_serial(jobs, scenes, hard, cfg) -> Generator[dict, None, None]:
    _init_worker(scenes, hard)
    for j in jobs:
        yield _pool_job(j, cfg)


def steady_median_ms(runtime_s) -> float:
    """Median planner time per step [ms] of ``runtime_s`` [s] after the first step (which
    carries a scene's map work and any compile); the first alone if it is the only one."""
    rt = list(runtime_s)
    return 1e3 * float(np.median(rt[1:] if len(rt) > 1 else rt))


def _error_row(job: Job, scene: Scene, hard: str | None, error: str, runtime_s: float) -> dict:
    """The row of a simulation that gave no row of its own (its worker died or timed out)."""
    return {"key": job.key, "planner": job.planner, "agents": job.agents,
            "scenario": job.scenario, "dataset": scene.dataset, "hard": hard, "seed": job.seed,
            "metrics": {}, "score": None, "error": error, "traceback": None,
            "runtime_s": runtime_s}


def _die_with_parent(parent_pid: int) -> None:
    """Make this worker die when the benchmark's process does (even by ``kill -9``).

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` (sent when the parent's thread that started the
    worker ends). Elsewhere, or if prctl fails: a daemon thread that polls the parent's pid.
    """
    watch = True
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            watch = libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) != 0  # 1 = PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before the prctl took effect
        os._exit(1)
    if watch:
        def _poll() -> None:
            while os.getppid() == parent_pid:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=_poll, name="parent-watch", daemon=True).start()


def _registered_rows(needed: set[str]) -> dict[str, bytes]:
    """Planner rows registered in this process (``planners.register``), each factory pickled
    by name for the spawned workers; a note for those that cannot be sent."""
    rows = {}
    for name, factory in reg._REGISTRY.items():
        try:
            rows[name] = bytes(ForkingPickler.dumps(factory))
        except Exception:  # noqa: BLE001 - a lambda or local class: the workers lack the row
            if name in needed:
                print(f"planner row {name!r}: its factory cannot be sent to the pool workers "
                      "(define it at module level, or use --workers 0)")
    return rows


def _register_rows(rows: dict[str, bytes]) -> None:
    """Register the rows of :func:`_registered_rows` that this worker lacks."""
    for name, blob in rows.items():
        if name not in reg._REGISTRY:
            try:  # its module may not import here: then its jobs say "unknown planner row"
                reg.register(name, ForkingPickler.loads(blob))
            except Exception:  # noqa: BLE001, S110
                pass


def _worker_main(conn, parent_pid: int) -> None:
    """One pool worker: receive (scenes, hard, rows, cfg), then Jobs; answer each with
    ("started", None) and ("row", row); None ends."""
    _die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C: the parent stops (and kills) us
    try:
        scenes, hard, rows, cfg = conn.recv()
    except (EOFError, OSError):
        return
    _init_worker(scenes, hard)

    _register_rows(rows)
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        conn.send(("started", None))
        conn.send(("row", _pool_job(job, cfg)))


def _exit_text(code: int | None) -> str:
    if code is None:
        return "exit code unknown"
    if code < 0:
        try:
            return f"exit code {code}, {signal.Signals(-code).name}"
        except ValueError:
            pass
    return f"exit code {code}"


class _Worker:
    """A pool worker process, its pipe and the job it runs.

    The scenes go through this pipe, not the process's spawn arguments: a child that dies
    while starting then fails the send (its end closes) instead of blocking the parent's write.
    """

    def __init__(self, ctx, payload: bytes):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, os.getpid()),
                                name="benchmark-worker")
        self.proc.start()
        child.close()
        self.job: Job | None = None
        self.started: float | None = None  # monotonic time the worker began the job
        self.given = 0.0
        with contextlib.suppress(OSError):  # died already: poll() tells
            self.conn.send_bytes(payload)

    def give(self, job: Job | None) -> None:
        self.job, self.started, self.given = job, None, time.monotonic()
        if job is not None:
            with contextlib.suppress(OSError):
                self.conn.send(job)

    def poll(self):
        """("row", row), ("died", None) or None (still running); notes when the job started."""
        while True:
            try:
                if not self.conn.poll():
                    break
                kind, value = self.conn.recv()
            except (EOFError, OSError):
                return "died", None
            if kind == "row":
                return "row", value
            self.started = time.monotonic()
        return ("died", None) if not self.proc.is_alive() else None

    def stop(self, kill: bool) -> None:
        if kill:
            self.proc.kill()
        else:
            with contextlib.suppress(OSError):
                self.conn.send(None)
        self.proc.join(timeout=10.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join()
        self.conn.close()


class _JobQueue:
    """The jobs still to run, handed out slowest row first (longest processing time first, so
    the last jobs of a parallel run are short ones and no worker idles long at the end).

    Every row's first job goes first (the ETA sees each row early); then a row's cost is the
    mean ``runtime_s`` of its finished jobs, a row with none finished yet counting as the
    slowest. Ties keep the given order (scene-major within a row)."""

    def __init__(self, jobs):
        self._rows: dict[str, collections.deque] = {}
        for j in jobs:
            self._rows.setdefault(j.planner, collections.deque()).append(j)
        self._time: dict[str, list[float]] = {}  # row -> [sum of runtime_s, finished jobs]
        self._started: set[str] = set()

    def __len__(self) -> int:
        return sum(len(q) for q in self._rows.values())

    def _cost(self, row: str) -> float:
        total, n = self._time.get(row, (0.0, 0))
        return total / n if n else math.inf

    def pop(self) -> Job:
        """The next job (IndexError when none is left)."""
        live = [r for r, q in self._rows.items() if q]
        if not live:
            raise IndexError("no jobs left")
        row = max(live, key=lambda r: (r not in self._started, self._cost(r)))  # first of ties
        self._started.add(row)
        return self._rows[row].popleft()

    def push_front(self, job: Job) -> None:
        """Run ``job`` next among its row's jobs (a job whose worker died before it began)."""
        self._rows.setdefault(job.planner, collections.deque()).appendleft(job)

    def finished(self, row: dict) -> None:
        """Learn from a finished job's row (its ``runtime_s``)."""
        rt = row.get("runtime_s")
        if isinstance(rt, (int, float)) and math.isfinite(rt) and rt >= 0:
            acc = self._time.setdefault(row["planner"], [0.0, 0])
            acc[0] += float(rt)
            acc[1] += 1


def _run_pool(jobs, scenes, hard, cfg, workers: int,
              sim_timeout: float | None = None) -> Generator[dict, None, None]:
    """``workers`` spawned processes, one job at a time each.

    A worker that dies inside a simulation gives that simulation an error row ("the worker
    process died") and is replaced; one that runs a simulation longer than ``sim_timeout`` s is
    killed and replaced, the simulation recorded as timed out. The other workers go on. A job
    whose worker died before starting it is run again; workers that keep dying before they start
    a simulation stop the run (RuntimeError).
    """
    for k, v in _ONE_THREAD.items():  # read by the workers' numpy / torch at import
        os.environ.setdefault(k, v)
    ctx = mp.get_context("spawn")
    todo = _JobQueue(jobs)
    payload = bytes(ForkingPickler.dumps(
        (scenes, hard, _registered_rows({j.planner for j in jobs}), cfg)))
    pool = [_Worker(ctx, payload) for _ in range(min(workers, len(todo)))]
    failed_starts = 0  # workers in a row that died before starting their job
    clean = False
    try:
        for w in pool:
            w.give(todo.pop())
        while any(w.job is not None for w in pool):
            busy = [w for w in pool if w.job is not None]
            timeout = None
            if sim_timeout is not None:
                ends = [w.started + sim_timeout for w in busy if w.started is not None]
                timeout = max(0.0, min(ends) - time.monotonic()) + 0.01 if ends else 1.0
            wait_any([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout)
            for i, w in enumerate(pool):
                if w.job is None:
                    continue
                job, got = w.job, w.poll()
                ran = time.monotonic() - (w.started or w.given)
                if got is None and (sim_timeout is None or w.started is None
                                    or ran < sim_timeout):
                    continue  # still running
                if got is not None and got[0] == "row":
                    failed_starts = 0
                    todo.finished(got[1])
                    w.give(todo.pop() if todo else None)
                    yield got[1]
                    continue
                if got is None:  # over time
                    w.stop(kill=True)
                    row = _error_row(job, scenes[job.scene_index], hard[job.scene_index],
                                     f"SimulationTimeout: timed out after {sim_timeout:g} s "
                                     "(the worker process was killed and replaced)", ran)
                else:  # died
                    w.proc.join(timeout=5.0)
                    code = w.proc.exitcode
                    w.stop(kill=True)
                    if w.started is None:  # before the job began: run it on the next worker
                        failed_starts += 1
                        if failed_starts >= 3:
                            raise RuntimeError(f"benchmark pool workers die before they start a "
                                               f"simulation ({_exit_text(code)}); see their "
                                               "error output above")
                        todo.push_front(job)
                        row = None
                    else:
                        failed_starts = 0
                        row = _error_row(job, scenes[job.scene_index], hard[job.scene_index],
                                         f"WorkerDied: the worker process running this "
                                         f"simulation died ({_exit_text(code)}); it was replaced "
                                         "and the run went on", ran)
                w.job = None
                if todo:
                    pool[i] = _Worker(ctx, payload)
                    pool[i].give(todo.pop())
                if row is not None:
                    yield row
        clean = True
    finally:
        for w in pool:  # a run cut short (error, Ctrl-C): the busy workers are killed
            if not w.conn.closed:
                w.stop(kill=not clean and w.job is not None)


def _ray_remote():
    import ray  # lazy: the ray extra

    @ray.remote(num_cpus=1)
    def _ray_job(job: Job, scenes_ref, hard, cfg: RunConfig, rows: dict[str, bytes]) -> dict:
        _init_worker([], [])
        _register_rows(rows)
        return run_job(job, scenes_ref[job.scene_index], hard[job.scene_index], cfg)

    @ray.remote(num_cpus=1)
    def _ray_warm() -> int:
        _init_worker([], [])  # this module (and torch) imported: the worker is warm
        return os.getpid()

    return _ray_job, _ray_warm


def _run_ray(jobs, scenes, hard, cfg, address: str | None, num_cpus: int | None,
             sim_timeout: float | None = None) -> Generator[dict, None, None]:
    """Rows of ``jobs`` run as Ray tasks, as they finish.

    At most as many tasks as the cluster has CPUs are in flight, so a task runs from its
    submission (with a timeout the workers are warmed first, so their imports do not count);
    one running longer than ``sim_timeout`` s is cancelled (``force=True`` kills its worker)
    and recorded as timed out, and a task whose worker died or raised becomes an error row;
    the other tasks go on.
    """
    import ray  # lazy: the ray extra

    started = False
    if not ray.is_initialized():
        env = {"env_vars": {**_ONE_THREAD,
                            "PYTHONPATH": os.pathsep.join(
                                [str(Path(__file__).resolve().parents[2]),
                                 os.environ.get("PYTHONPATH", "")])}}
        if address:
            ray.init(address=address, runtime_env=env, log_to_driver=False)
        else:
            ray.init(num_cpus=num_cpus or os.cpu_count(), runtime_env=env,
                     include_dashboard=False, log_to_driver=False)
        started = True
    try:
        remote, warm = _ray_remote()
        scenes_ref = ray.put(scenes)
        rows = ray.put(_registered_rows({j.planner for j in jobs}))
        capacity = max(1, int(ray.cluster_resources().get("CPU", 1)))
        if sim_timeout is not None:  # a cold worker's imports must not count as the job's time
            ray.get([warm.remote() for _ in range(min(capacity, len(jobs)))])
        queue = _JobQueue(jobs)
        running: dict = {}  # ObjectRef -> (job, submit time)
        while queue or running:
            while queue and len(running) < capacity:
                j = queue.pop()
                running[remote.remote(j, scenes_ref, hard, cfg, rows)] = (j, time.perf_counter())
            wait_s = None
            if sim_timeout is not None:
                first_end = min(t + sim_timeout for _, t in running.values())
                wait_s = max(0.0, first_end - time.perf_counter())
            done, _ = ray.wait(list(running), num_returns=1, timeout=wait_s)
            for ref in done:
                j, t = running.pop(ref)
                try:
                    row = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 -- a failed task is a row, not the end
                    yield _error_row(j, scenes[j.scene_index], hard[j.scene_index],
                                     f"RayTaskFailed: {type(exc).__name__}: {exc}"[:500],
                                     time.perf_counter() - t)
                    continue
                queue.finished(row)
                yield row
            if sim_timeout is None:
                continue
            now = time.perf_counter()
            for ref, (j, t) in list(running.items()):
                if now - t >= sim_timeout:
                    ray.cancel(ref, force=True)
                    running.pop(ref)
                    yield _error_row(j, scenes[j.scene_index], hard[j.scene_index],
                                     f"SimulationTimeout: timed out after {sim_timeout:g} s "
                                     "(Ray task cancelled)", now - t)
    finally:
        if started:
            ray.shutdown()


def run_jobs(jobs: list[Job], scenes: list[Scene], store: ResultStore, cfg: RunConfig,
             workers: int | str = 1, ray_address: str | None = None, progress: bool = True,
             hard: list[str | None] | None = None, sim_timeout: float | None = None) -> dict:
    """Run ``jobs`` (skipping keys already in ``store``) and stream rows into it.

    Args:
        workers: 0 = in this process, N = local process pool, "ray" = Ray.
        sim_timeout: seconds one simulation may run (None: no limit); a longer one becomes an
            error row and its worker is killed. Needs the process pool (workers >= 1) or Ray.
    Returns:
        {"done": n simulations run now, "errors": n, "wall_s": s, "sims_per_min": rate}.
    """
    if sim_timeout is not None:
        if not (isinstance(sim_timeout, (int, float)) and math.isfinite(sim_timeout)
                and sim_timeout > 0):
            raise ValueError(f"sim_timeout={sim_timeout!r}: expected a number of seconds > 0")
        if workers != "ray" and int(workers) <= 0:
            raise ValueError(f"sim_timeout needs a process pool (workers >= 1) or Ray, not "
                             f"workers={workers!r}: a simulation in this process cannot be "
                             "stopped from outside")
    if hard is None:
        hard = [hard_reason(s, cfg.duration_s) for s in scenes]
    have = store.done_keys()
    todo = [j for j in jobs if j.key not in have]
    t0 = time.perf_counter()
    if workers == "ray":
        it = _run_ray(todo, scenes, hard, cfg, ray_address, None, sim_timeout)
    elif int(workers) <= 0:
        it = _run_serial(todo, scenes, hard, cfg)
    else:
        it = _run_pool(todo, scenes, hard, cfg, int(workers), sim_timeout)
    n = errors = 0
    bar = tqdm(total=len(todo), desc="simulations", unit="sim", disable=not progress,
               dynamic_ncols=True, mininterval=1.0)
    try:
        for row in it:
            store.append(row)
            n += 1
            errors += bool(row["error"])
            bar.update(1)
            bar.set_postfix(errors=errors)
    finally:
        it.close()  # a run cut short stops its workers now
        bar.close()
    wall = time.perf_counter() - t0
    return {"done": n, "skipped": len(jobs) - len(todo), "errors": errors, "wall_s": wall,
            "sims_per_min": 60.0 * n / wall if wall > 0 and n else 0.0}


# ----------------------------------------------------------------------------- the --out lock
_HELD: dict[str, list] = {}  # resolved output folder -> [lock fd, depth] held by this process


@contextlib.contextmanager
def out_lock(out):
    """Own the output folder ``out`` while the block runs: an exclusive ``fcntl.flock`` on
    ``<out>/.lock``, which holds this process's pid.

    The OS drops the lock when the holder's process ends, however it ends, so a ``.lock`` left
    by a dead run blocks nothing. Re-entrant within one process (``decide`` holds it around
    :func:`run_on_scenes`). Without ``fcntl`` (not POSIX) there is no lock.

    Raises:
        SystemExit: another live process holds the lock (the message names the folder and the
            holder's pid).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    key = str(out.resolve())
    try:
        import fcntl  # POSIX only (None elsewhere: no lock)
    except ImportError:
        fcntl = None
    if key in _HELD or fcntl is None:
        if key in _HELD:
            _HELD[key][1] += 1
        try:
            yield
        finally:
            if key in _HELD:
                _HELD[key][1] -= 1
        return
    fd = os.open(out / ".lock", os.O_RDWR | os.O_CREAT, 0o644)  # not inherited by workers
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
        os.close(fd)
        raise SystemExit(f"{out} is in use by another benchmark run (pid {holder}): wait for "
                         "it to end, or pass another --out") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _HELD[key] = [fd, 1]
    try:
        yield
    finally:
        del _HELD[key]
        os.close(fd)  # releases the lock


# ----------------------------------------------------------------------------- CLI values
def _int_at_least(lo: int, hint: str = ""):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number >= {lo}, got {text!r}")
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}{hint}, got {v}")
        return v

    return parse


def _seconds(text: str) -> float:
    """A duration in seconds: finite and > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}")
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected seconds > 0, got {text!r}")
    return v


def _workers(text) -> int | str:
    """'ray' or a number of local processes >= 0."""
    if str(text).strip() == "ray":
        return "ray"
    try:
        v = int(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected N >= 0 (0: in this process) or 'ray', "
                                         f"got {text!r}")
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected N >= 0 (0: in this process) or 'ray', "
                                         f"got {v}")
    return v


def _names(text: str) -> list[str]:
    return [s.strip() for s in str(text).split(",") if s.strip()]


def _planner_list(text: str) -> str:
    """Comma-separated planner rows, each a known name (built later: a missing extra skips)."""
    rows = _names(text)
    if not rows:
        raise argparse.ArgumentTypeError(f"no planner row in {text!r}; known: "
                                         f"{', '.join(reg.names())}")
    unknown = [r for r in rows if r not in reg._REGISTRY and r not in reg.DIFFUSEARCH_ROWS
               and not r.startswith(reg._ABLATION_PREFIX)]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown planner row(s) {', '.join(map(repr, unknown))};"
                                         f" known: {', '.join(reg.names())}")
    return text


def _agent_list(text: str) -> str:
    """Comma-separated agent modes (log, idm)."""
    modes = _names(text)
    bad = [m for m in modes if m not in AGENT_MODES]
    if not modes or bad:
        raise argparse.ArgumentTypeError(f"expected agent modes from {', '.join(AGENT_MODES)} "
                                         f"(comma-separated), got {text!r}")
    return text


def _check(value, parse, flag: str):
    """``parse(value)`` or SystemExit naming ``flag`` (library callers, not argparse)."""
    try:
        return parse(value)
    except argparse.ArgumentTypeError as e:
        raise SystemExit(f"{flag}: {e}") from None


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--planners", type=_planner_list, default="expert,idm,pdm_closed",
                   help="comma-separated rows (diffusearch.rows.names())")
    p.add_argument("--agents", type=_agent_list, default="log,idm",
                   help="log (CLS-NR) and/or idm (CLS-R)")
    p.add_argument("--split", default="val", help="val | train | val-hard | synthetic")
    p.add_argument("--data", default=None, help="CommonRoad data folder (default: shared data)")
    p.add_argument("--datasets", default=None, help="e.g. highD,SinD,exiD (default: all)")
    p.add_argument("--max-scenarios", type=_int_at_least(1, " (leave it out for no limit)"),
                   default=None, help="at most N >= 1 per dataset (default: no limit)")
    p.add_argument("--workers", type=_workers, default="1",
                   help="N local processes (0: in-process) or 'ray'")
    p.add_argument("--ray-address", default=None, help="existing Ray cluster (default: local)")
    p.add_argument("--out", default="out/benchmark",
                   help="output folder (one run at a time: <out>/.lock)")
    p.add_argument("--resume", action="store_true", help="keep the store and skip done rows")
    p.add_argument("--duration", type=_seconds, default=15.0, help="seconds per scenario")
    p.add_argument("--sim-timeout", type=_seconds, default=None, metavar="S",
                   help="a simulation running longer than S s becomes an error row (its worker "
                        "is killed and replaced); needs --workers N >= 1 or ray (default: no limit)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save-rollouts", action="store_true", help="write every rollout (npz+json)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--referee", action=argparse.BooleanOptionalAction, default=True,
                   help="check every rollout with commonroad-drivability-checker (peers extra)")


def run_on_scenes(scenes: list[Scene], planners: str, agents: str, out: Path, *,
                  workers="1", ray_address=None, resume=False, duration_s=15.0, seed=0,
                  referee=True, save_rollouts=False, progress=True, datasets=None,
                  simulate_missing=True, sim_timeout=None):
    """Run planner rows x agent modes on ``scenes`` into ``out`` and write the tables.

    ``simulate_missing=False`` only tabulates what the store in ``out`` already holds.
    ``out`` is locked for the call (:func:`out_lock`); ``sim_timeout``: see :func:`run_jobs`.

    Raises:
        SystemExit: a bad value (no or unknown planner rows or agent modes, duration <= 0,
            workers < 0, a timeout without a pool), no row can be built here, ``out`` is in use
            by another run, or its store exists without ``resume``; all before any simulation.
    Returns:
        (planner rows run, agent modes, the store rows of these jobs, run statistics).
    """
    _check(planners, _planner_list, "--planners")
    _check(agents, _agent_list, "--agents")
    _check(str(duration_s), _seconds, "--duration")
    workers = _check(workers, _workers, "--workers")
    if sim_timeout is not None:
        _check(str(sim_timeout), _seconds, "--sim-timeout")
        if workers == 0:
            raise SystemExit("--sim-timeout needs a process pool (--workers N >= 1) or Ray, not "
                             "--workers 0")
    out = Path(out)
    with out_lock(out):
        store_path = out / "results.jsonl"
        if store_path.exists() and not resume:
            raise SystemExit(f"{store_path} exists: pass --resume to continue it, or another "
                             "--out")
        rows_names = []
        for name in _names(planners):
            try:
                reg.make_planner(name)
                rows_names.append(name)
            except reg.PlannerUnavailable as e:
                print(f"skipping planner row {name!r}: {e}")
            except KeyError as e:
                raise SystemExit(f"--planners: {e.args[0] if e.args else e}") from None
        if not rows_names:
            raise SystemExit(f"--planners {planners}: no planner row can be built here (see "
                             "the lines above)")
        modes = _names(agents)
        print(f"{len(scenes)} scenes; {len(rows_names)} planners x {len(modes)} agent modes")
        hard = [hard_reason(s, duration_s) for s in scenes]
        jobs = [Job(p, m, i, s.name, seed) for i, s in enumerate(scenes) for m in modes
                for p in rows_names]  # scene-major: the ETA sees every planner early
        if referee and (why := referee_unavailable()):
            print(f"referee off: {why}")
            referee = False
        cfg = RunConfig(duration_s=duration_s, referee=bool(referee),
                        rollout_dir=str(out / "rollouts") if save_rollouts else None,
                        code=code_version())
        store = ResultStore(store_path)
        if simulate_missing:
            stats = run_jobs(jobs, scenes, store, cfg, workers, ray_address, progress=progress,
                             hard=hard, sim_timeout=sim_timeout)
        else:
            stats = {"done": 0, "skipped": len(jobs), "errors": 0, "wall_s": 0.0,
                     "sims_per_min": 0.0}
        keys = {j.key for j in jobs}
        rows = [r for r in store.latest() if r["key"] in keys]
        texts = tables.report(rows, list(datasets or DATASETS))
        if agreement.refereed(rows):
            texts.update(agreement.report(rows))
            texts["tables.md"] += "\n" + texts["referee.md"]
        for name, text in texts.items():
            (out / name).write_text(text)
        stats.update(workers=str(workers), scenes=len(scenes), jobs=len(jobs),
                     hard=sum(h is not None for h in hard),
                     scene_names=[s.name for s in scenes])
        (out / "run.json").write_text(json.dumps(stats, indent=1))
    return rows_names, modes, rows, stats


def run(args: argparse.Namespace) -> int:
    if args.max_scenarios is not None:
        _check(str(args.max_scenarios), _int_at_least(1, " (leave it out for no limit)"),
               "--max-scenarios")
    sim_timeout = getattr(args, "sim_timeout", None)
    workers = _check(args.workers, _workers, "--workers")
    if sim_timeout is not None and workers == 0:
        raise SystemExit("--sim-timeout needs a process pool (--workers N >= 1) or Ray, not "
                         "--workers 0")
    out = Path(args.out)
    with out_lock(out):  # before the scenes load: a second run on this folder stops at once
        datasets = args.datasets.split(",") if args.datasets else None
        scenes, short = benchmark_scenes(args.split, datasets, args.data, args.max_scenarios,
                                         args.seed, args.duration)
        print(f"{len(scenes)} scenes ({short} skipped: < 8 s of logged ego future)")
        # (mypy reads .get on an Any key as Optional; it has a default)
        ds = list(datasets or {"synthetic": ["synthetic"], "val-hard": ["SinD", "exiD"]}.get(  # type: ignore[arg-type]
            args.split, ("highD", "SinD", "exiD")))
        _, _, _, stats = run_on_scenes(
            scenes, args.planners, args.agents, out, workers=args.workers,
            ray_address=args.ray_address, resume=args.resume, duration_s=args.duration,
            seed=args.seed, referee=args.referee, save_rollouts=args.save_rollouts,
            progress=not args.no_progress, datasets=ds, sim_timeout=sim_timeout)
    print((out / "tables.md").read_text())
    print(f"{stats['done']} simulations run now ({stats['skipped']} resumed, {stats['errors']} "
          f"errors) in {stats['wall_s']:.1f} s = {stats['sims_per_min']:.1f} sims/min -> {out}")
    return 0
