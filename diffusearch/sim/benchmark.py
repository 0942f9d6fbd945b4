"""``diffusearch benchmark``: many closed-loop simulations (planner x scenario x agent mode).

Runs on a local process pool (default; torch 1 thread per worker), in-process
(``--workers 0``) or on Ray (``--workers ray``: ``ray.init(address=--ray-address)`` joins an
existing cluster, otherwise a local one is started), so the same command scales past one
machine. Every finished simulation is appended to ``<out>/results.jsonl``
(:class:`~diffusearch.sim.store.ResultStore`); ``--resume`` skips what is there, and a
simulation that raises is recorded with its error while the run goes on. At the end the
tables (CLS-NR / CLS-R per dataset, hard split, metric breakdown) are written to
``<out>/tables.md``, ``cls.csv`` and ``breakdown.csv``.

With ``--referee`` (default) every rollout is also checked by commonroad-drivability-checker
(:func:`diffusearch.peers.referee.referee_rollout`): the row gets ``referee`` (first collision /
off-road step, build and check times) beside ``ours`` (the same facts from our metrics), and
``referee.md`` / ``referee.csv`` hold the agreement table (:mod:`diffusearch.sim.agreement`).
Without the ``peers`` extra the referee is skipped with a one-line note.

Example::

    diffusearch benchmark --planners expert,idm,pdm_closed --agents log,idm --split val \
        --max-scenarios 10 --workers 2 --out out/bench
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Iterator

from diffusearch.sim.store import ResultStore, job_key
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
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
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
    from diffusearch.sim.simulator import _blas_one_thread

    with _blas_one_thread():
        return _run_job(job, scene, hard, cfg)


def _run_job(job: Job, scene: Scene, hard: str | None, cfg: RunConfig) -> dict:
    from diffusearch.sim.planners import make_planner
    from diffusearch.sim.simulator import simulate

    row = {"key": job.key, "planner": job.planner, "agents": job.agents,
           "scenario": job.scenario, "dataset": scene.dataset, "hard": hard, "seed": job.seed,
           "metrics": {}, "score": None, "error": None, "traceback": None}
    t0 = time.perf_counter()
    try:
        if job.planner not in _PLANNERS:
            _PLANNERS[job.planner] = make_planner(job.planner)
        from diffusearch.metrics import evaluate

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
            from diffusearch.metrics import scenario_score

            row["score"] = _finite(float(scenario_score(m)))
        rt = ro.info["planner_runtime_s"]
        row.update(steps=ro.info["steps"], duration_s=ro.info["duration_s"],
                   planner_ms_mean=1e3 * sum(rt) / len(rt), planner_ms_max=1e3 * max(rt))
        if cfg.rollout_dir:
            from diffusearch.sim.rollout_io import save_rollout

            save_rollout(ro, Path(cfg.rollout_dir) / job.key.replace("|", "__"))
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


def _referee(ro) -> dict:
    """commonroad-drivability-checker verdict of one rollout (JSON-able)."""
    from diffusearch.peers.referee import referee_rollout

    r = referee_rollout(ro)
    return {"first_collision_step": r.first_collision_step,
            "first_offroad_step": r.first_offroad_step, "build_s": r.build_s, "check_s": r.check_s}


def referee_unavailable() -> str | None:
    """One line naming the missing extra, or None when the referee can run."""
    from diffusearch.peers import missing_extra

    return missing_extra("commonroad_dc")


def _pool_job(job: Job, cfg: RunConfig) -> dict:
    return run_job(job, _SCENES[job.scene_index], _HARD[job.scene_index], cfg)


# ----------------------------------------------------------------------------- executors
def _strip_caches(scenes: list[Scene]) -> list[Scene]:
    """Scenes without the maps' lazy caches (STRtrees, ESDFs) for shipping to workers."""
    maps = {}
    out = []
    for s in scenes:
        if id(s.map) not in maps:
            maps[id(s.map)] = dataclasses.replace(s.map, _cache={})
        out.append(dataclasses.replace(s, map=maps[id(s.map)]))
    return out


def _run_serial(jobs, scenes, hard, cfg) -> Iterator[dict]:
    _init_worker(scenes, hard)
    for j in jobs:
        yield _pool_job(j, cfg)


def _run_pool(jobs, scenes, hard, cfg, workers: int) -> Iterator[dict]:
    import multiprocessing as mp

    for k, v in _ONE_THREAD.items():  # read by the workers' numpy / torch at import
        os.environ.setdefault(k, v)
    ctx = mp.get_context("spawn")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(_strip_caches(scenes), hard)) as ex:
        pending = {ex.submit(_pool_job, j, cfg) for j in jobs}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                yield f.result()


def _ray_remote():
    import ray

    @ray.remote(num_cpus=1)
    def _ray_job(job: Job, scenes_ref, hard, cfg: RunConfig) -> dict:
        _init_worker([], [])
        return run_job(job, scenes_ref[job.scene_index], hard[job.scene_index], cfg)

    return _ray_job


def _run_ray(jobs, scenes, hard, cfg, address: str | None, num_cpus: int | None) -> Iterator[dict]:
    import ray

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
        remote = _ray_remote()
        scenes_ref = ray.put(_strip_caches(scenes))
        pending = [remote.remote(j, scenes_ref, hard, cfg) for j in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for d in done:
                yield ray.get(d)
    finally:
        if started:
            ray.shutdown()


def run_jobs(jobs: list[Job], scenes: list[Scene], store: ResultStore, cfg: RunConfig,
             workers: int | str = 1, ray_address: str | None = None, progress: bool = True,
             hard: list[str | None] | None = None) -> dict:
    """Run ``jobs`` (skipping keys already in ``store``) and stream rows into it.

    Args:
        workers: 0 = in this process, N = local process pool, "ray" = Ray.
    Returns:
        {"done": n simulations run now, "errors": n, "wall_s": s, "sims_per_min": rate}.
    """
    from tqdm import tqdm

    if hard is None:
        from diffusearch.sim.scenes import hard_reason

        hard = [hard_reason(s, cfg.duration_s) for s in scenes]
    have = store.done_keys()
    todo = [j for j in jobs if j.key not in have]
    t0 = time.perf_counter()
    if workers == "ray":
        it = _run_ray(todo, scenes, hard, cfg, ray_address, None)
    elif int(workers) <= 0:
        it = _run_serial(todo, scenes, hard, cfg)
    else:
        it = _run_pool(todo, scenes, hard, cfg, int(workers))
    n = errors = 0
    bar = tqdm(total=len(todo), desc="simulations", unit="sim", disable=not progress,
               dynamic_ncols=True, mininterval=1.0)
    for row in it:
        store.append(row)
        n += 1
        errors += bool(row["error"])
        bar.update(1)
        bar.set_postfix(errors=errors)
    bar.close()
    wall = time.perf_counter() - t0
    return {"done": n, "skipped": len(jobs) - len(todo), "errors": errors, "wall_s": wall,
            "sims_per_min": 60.0 * n / wall if wall > 0 and n else 0.0}


# ----------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--planners", default="expert,idm,pdm_closed",
                   help="comma-separated rows (diffusearch.sim.planners.names())")
    p.add_argument("--agents", default="log,idm", help="log (CLS-NR) and/or idm (CLS-R)")
    p.add_argument("--split", default="val", help="val | train | val-hard | synthetic")
    p.add_argument("--data", default=None, help="CommonRoad data folder (default: shared data)")
    p.add_argument("--datasets", default=None, help="e.g. highD,SinD,exiD (default: all)")
    p.add_argument("--max-scenarios", type=int, default=None, help="at most N per dataset")
    p.add_argument("--workers", default="1", help="N local processes (0: in-process) or 'ray'")
    p.add_argument("--ray-address", default=None, help="existing Ray cluster (default: local)")
    p.add_argument("--out", default="out/benchmark", help="output folder")
    p.add_argument("--resume", action="store_true", help="keep the store and skip done rows")
    p.add_argument("--duration", type=float, default=15.0, help="seconds per scenario")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save-rollouts", action="store_true", help="write every rollout (npz+json)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--referee", action=argparse.BooleanOptionalAction, default=True,
                   help="check every rollout with commonroad-drivability-checker (peers extra)")


def machine_line() -> str:
    """CPUs, CPU model and memory of this machine, for the tables' machine line."""
    import platform

    try:
        model = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                     if line.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor() or "unknown CPU"
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{os.cpu_count()} CPU ({model}), {mem:.0f} GB, no GPU"


def run_on_scenes(scenes: list[Scene], planners: str, agents: str, out: Path, *,
                  workers="1", ray_address=None, resume=False, duration_s=15.0, seed=0,
                  referee=True, save_rollouts=False, progress=True, datasets=None,
                  simulate_missing=True):
    """Run planner rows x agent modes on ``scenes`` into ``out`` and write the tables.

    ``simulate_missing=False`` only tabulates what the store in ``out`` already holds.

    Returns:
        (planner rows run, agent modes, the store rows of these jobs, run statistics).
    """
    from diffusearch.sim import planners as reg
    from diffusearch.sim import agreement, tables
    from diffusearch.sim.scenes import DATASETS, hard_reason

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store_path = out / "results.jsonl"
    if store_path.exists() and not resume:
        raise SystemExit(f"{store_path} exists: pass --resume to continue it, or another --out")
    rows_names = []
    for name in [s.strip() for s in planners.split(",") if s.strip()]:
        try:
            reg.make_planner(name)
            rows_names.append(name)
        except reg.PlannerUnavailable as e:
            print(f"skipping planner row {name!r}: {e}")
    modes = [m.strip() for m in agents.split(",") if m.strip()]
    print(f"{len(scenes)} scenes; {len(rows_names)} planners x {len(modes)} agent modes")
    hard = [hard_reason(s, duration_s) for s in scenes]
    jobs = [Job(p, m, i, s.name, seed) for i, s in enumerate(scenes) for m in modes
            for p in rows_names]  # scene-major: the ETA sees every planner early
    workers = "ray" if workers == "ray" else int(workers)
    if referee and (why := referee_unavailable()):
        print(f"referee off: {why}")
        referee = False
    cfg = RunConfig(duration_s=duration_s, referee=bool(referee),
                    rollout_dir=str(out / "rollouts") if save_rollouts else None)
    store = ResultStore(store_path)
    if simulate_missing:
        stats = run_jobs(jobs, scenes, store, cfg, workers, ray_address, progress=progress,
                         hard=hard)
    else:
        stats = {"done": 0, "skipped": len(jobs), "errors": 0, "wall_s": 0.0, "sims_per_min": 0.0}
    keys = {j.key for j in jobs}
    rows = [r for r in store.latest() if r["key"] in keys]
    texts = tables.report(rows, list(datasets or DATASETS))
    if agreement.refereed(rows):
        texts.update(agreement.report(rows))
        texts["tables.md"] += "\n" + texts["referee.md"]
    for name, text in texts.items():
        (out / name).write_text(text)
    stats.update(workers=str(workers), scenes=len(scenes), jobs=len(jobs),
                 hard=sum(h is not None for h in hard), scene_names=[s.name for s in scenes])
    (out / "run.json").write_text(json.dumps(stats, indent=1))
    return rows_names, modes, rows, stats


def run(args: argparse.Namespace) -> int:
    from diffusearch.sim.scenes import benchmark_scenes

    datasets = args.datasets.split(",") if args.datasets else None
    scenes, short = benchmark_scenes(args.split, datasets, args.data, args.max_scenarios,
                                     args.seed, args.duration)
    print(f"{len(scenes)} scenes ({short} skipped: < 8 s of logged ego future)")
    ds = list(datasets or {"synthetic": ["synthetic"], "val-hard": ["SinD", "exiD"]}.get(
        args.split, ("highD", "SinD", "exiD")))
    out = Path(args.out)
    _, _, _, stats = run_on_scenes(
        scenes, args.planners, args.agents, out, workers=args.workers,
        ray_address=args.ray_address, resume=args.resume, duration_s=args.duration,
        seed=args.seed, referee=args.referee, save_rollouts=args.save_rollouts,
        progress=not args.no_progress, datasets=ds)
    print((out / "tables.md").read_text())
    print(f"{stats['done']} simulations run now ({stats['skipped']} resumed, {stats['errors']} "
          f"errors) in {stats['wall_s']:.1f} s = {stats['sims_per_min']:.1f} sims/min -> {out}")
    return 0
