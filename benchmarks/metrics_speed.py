"""Runtime of the CLS metrics and the PDM / PLUTO scorer (medians of repeated runs).

    python benchmarks/metrics_speed.py [--repeats 5] [--markdown docs/METRICS.md]

Rollouts: the recorded ego future (15 s, 150 steps) of the synthetic suite, log-replayed
agents. Scorer: constant-velocity forecasts of the scene's agents, K candidates = braking and
lateral-offset variants of constant velocity.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import subprocess
import time

import numpy as np

from diffusearch.metrics import evaluate
from diffusearch.provenance import write_section
from diffusearch.scoring import score_candidates
from diffusearch.metrics.map_predicates import lane_index
from diffusearch.synthetic import suite
from diffusearch.types import Rollout


def expert_rollout(sc, steps: int = 150) -> Rollout:
    """The scene's recorded ego future as a rollout (the metrics' reference input)."""
    w = sc.ego.window(sc.current, sc.current + steps)
    n = int(w.valid[0].sum())
    ego = w.states()[0][:n]
    return Rollout(scene_name=sc.name, dataset=sc.dataset, map=sc.map, vehicle=sc.vehicle,
                   ego=ego, ego_accel=np.gradient(ego[:, 3], sc.dt_s), ego_steer=np.zeros(n),
                   agents=sc.agents.window(sc.current, sc.current + n), expert=ego,
                   expert_valid=np.ones(n, bool), route=sc.route, dt_s=sc.dt_s)


def candidates(sc, k: int, t: int) -> np.ndarray:
    """[k, t, 4] braking x lateral-offset variants of constant velocity."""
    x, y, h, v = sc.ego_state
    decel = np.linspace(0.0, 3.0, max(k // 3, 1))
    off = np.array([-1.0, 0.0, 1.0])
    d, o = np.meshgrid(decel, off, indexing="ij")
    d, o = d.ravel()[:k], o.ravel()[:k]
    tt = sc.dt_s * np.arange(1, t + 1)
    vel = np.maximum(v - d[:, None] * tt, 0.0)
    s = np.cumsum(vel * sc.dt_s, 1)
    lat = o[:, None] * np.minimum(tt / 2.0, 1.0)
    return np.stack([x + s * np.cos(h) - lat * np.sin(h), y + s * np.sin(h) + lat * np.cos(h),
                     np.full_like(s, h), vel], -1)


def cv_forecast(sc, t: int):
    a = sc.agents
    c = sc.current
    ok = a.valid[:, c]
    tt = sc.dt_s * np.arange(1, t + 1)
    x = a.x[ok, c, None] + a.vx[ok, c, None] * tt
    y = a.y[ok, c, None] + a.vy[ok, c, None] * tt
    m = int(ok.sum())
    boxes = np.stack([x, y, np.repeat(a.heading[ok, c, None], t, 1),
                      np.repeat(a.length[ok, None], t, 1), np.repeat(a.width[ok, None], t, 1)], -1)
    speed = np.repeat(np.hypot(a.vx[ok, c], a.vy[ok, c])[:, None], t, 1)
    return boxes, np.ones((m, t), bool), speed, a.agent_type[ok]


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up (caches, imports)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scenes", type=int, default=9)
    ap.add_argument("--markdown", default=None)
    args = ap.parse_args()
    scenes = suite(args.scenes, seed=0)
    rows = []
    for sc in scenes:
        lane_index(sc.map)
        ro = expert_rollout(sc)
        m_cls = _median_ms(lambda: evaluate(ro), args.repeats)
        res = {}
        for variant, k, t in (("pdm", 15, 40), ("pluto", 64, 80)):
            cands, fc = candidates(sc, k, t), cv_forecast(sc, t)
            res[variant] = _median_ms(lambda: score_candidates(cands, sc, *fc, variant=variant), args.repeats)
        rows.append((sc.name, ro.ego.shape[0], ro.agents.num_agents, len(sc.map.lanes), m_cls,
                     res["pdm"], res["pluto"]))
        print(f"{sc.name:28s} T={rows[-1][1]} N={rows[-1][2]:3d} L={rows[-1][3]:3d} "
              f"CLS {m_cls:7.1f} ms  pdm(K=15,T=40) {res['pdm']:6.1f} ms  pluto(K=64,T=80) {res['pluto']:6.1f} ms")
    med = [statistics.median(r[i] for r in rows) for i in (4, 5, 6)]
    print(f"median over scenes: CLS {med[0]:.1f} ms, pdm {med[1]:.1f} ms, pluto {med[2]:.1f} ms")
    if args.markdown:
        date = subprocess.run(["date", "-u"], capture_output=True, text=True).stdout.strip()
        lines = [f"Command: `python benchmarks/metrics_speed.py --repeats {args.repeats} --scenes {args.scenes} --markdown docs/METRICS.md`",
                 f"Date: {date}; machine: 2-core KVM Xeon, 24 GB, no GPU ({platform.python_version()}, "
                 f"numpy {np.__version__}). Medians of {args.repeats} runs (ms).", "",
                 "| scene | T | agents | lanes | run_metrics | PDM K=15 T=40 | PLUTO K=64 T=80 |",
                 "|---|---|---|---|---|---|---|"]
        lines += [f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]:.1f} | {r[5]:.1f} | {r[6]:.1f} |" for r in rows]
        lines.append(f"| **median** | | | | {med[0]:.1f} | {med[1]:.1f} | {med[2]:.1f} |")
        write_section(args.markdown, "bench", "\n".join(lines), opening="start")


if __name__ == "__main__":
    main()
