"""Closed-loop throughput: simulations per minute for the local pool (1 and 2 workers) and Ray
(local cluster, 2 workers), on the same fixed jobs. Prints medians of repeated runs and can
write a markdown fragment.

    MALLOC_MMAP_THRESHOLD_=1000000000 MALLOC_TRIM_THRESHOLD_=1000000000 \
    MALLOC_TOP_PAD_=100000000 nice python benchmarks/bench_sim.py --scenes 6 --repeats 3 \
        --md out/bench_sim.md
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from diffusearch.provenance import machine_line


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", default="val", help="val (real data) or synthetic")
    ap.add_argument("--scenes", type=int, default=6, help="scenes per dataset")
    ap.add_argument("--planners", default="expert,idm")
    ap.add_argument("--agents", default="log,idm")
    ap.add_argument("--duration", type=float, default=8.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--configs", default="pool1,pool2,ray2")
    ap.add_argument("--md", default=None, help="write a markdown fragment here")
    args = ap.parse_args()

    from diffusearch.experiments.benchmark import Job, RunConfig, run_jobs
    from diffusearch.experiments.scenes import benchmark_scenes, hard_reason
    from diffusearch.experiments.store import ResultStore

    scenes, _ = benchmark_scenes(args.split, max_per_dataset=args.scenes, duration_s=args.duration)
    hard = [hard_reason(s, args.duration) for s in scenes]
    jobs = [Job(p, m, i, s.name) for i, s in enumerate(scenes) for m in args.agents.split(",")
            for p in args.planners.split(",")]
    cfg = RunConfig(duration_s=args.duration)
    results: dict[str, list[float]] = {}
    cpu_per_sim: dict[str, list[float]] = {}  # worker CPU s per simulation (pool only)
    loads: list[float] = []
    for rep in range(args.repeats):
        for name in args.configs.split(","):
            workers = {"pool1": 1, "pool2": 2, "ray2": "ray", "serial": 0}[name]
            with tempfile.TemporaryDirectory() as d:
                store = ResultStore(Path(d) / "r.jsonl")
                if workers == "ray":
                    import ray

                    t0 = time.perf_counter()
                    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1",
                                                       "OPENBLAS_NUM_THREADS": "1"}})
                    try:
                        st = run_jobs(jobs, scenes, store, cfg, "ray", progress=False, hard=hard)
                    finally:
                        ray.shutdown()
                    wall = time.perf_counter() - t0  # includes the cluster start
                else:
                    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
                    st = run_jobs(jobs, scenes, store, cfg, workers, progress=False, hard=hard)
                    wall = st["wall_s"]  # includes the pool start
                    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
                    cpu = (ru1.ru_utime + ru1.ru_stime - ru0.ru_utime - ru0.ru_stime)
                    cpu_per_sim.setdefault(name, []).append(cpu / max(st["done"], 1))
                if st["errors"]:
                    print(f"warning: {st['errors']} failed simulations in {name}")
                loads.append(os.getloadavg()[0])
                rate = 60.0 * st["done"] / wall
                results.setdefault(name, []).append(rate)
                print(f"repeat {rep} {name}: {st['done']} sims in {wall:.1f} s = {rate:.1f} sims/min",
                      flush=True)
    date = subprocess.run(["date", "-u"], capture_output=True, text=True, check=False).stdout.strip()
    cmd = "python benchmarks/bench_sim.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "md" and v is not None)
    lines = [f"Command: `{cmd}`  ", f"Date: {date}  ", f"Machine: {machine_line()}  ",
             (f"Jobs: {len(jobs)} simulations of {args.duration:.0f} s ({len(scenes)} {args.split} "
             f"scenes x planners {args.planners} x agents {args.agents}); wall time includes the "
             "pool / cluster start."), "",
             (f"Load average (1 min) after each config: {min(loads):.1f}-{max(loads):.1f} "
             "(other jobs share the 2 cores; these runs are niced)."), "",
             "| executor | sims/min (median) | runs | worker CPU s / sim |", "|---|---|---|---|"]
    for name, rates in results.items():
        c = cpu_per_sim.get(name)
        lines.append(f"| {name} | {statistics.median(rates):.1f} | "
                     + ", ".join(f"{r:.1f}" for r in rates)
                     + (f" | {statistics.median(c):.2f} |" if c else " | - |"))
    text = "\n".join(lines) + "\n"
    print(text)
    if args.md:
        Path(args.md).parent.mkdir(parents=True, exist_ok=True)
        Path(args.md).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
