"""Foundation measurements: expert round-trip errors, tracker errors, generation and tracker speed.

Usage:
    python benchmarks/foundation.py [--seeds 5] [--markdown docs/FOUNDATION_measured.md]

Round trip: synthetic expert (8 s from the current step and from +5 s, +10 s) ->
``dynamics.actions_from_trajectory`` -> ``dynamics.rollout``; max position error [m].
Tracker: ``tracker.track`` on the same 8 s expert plans; max position error [m].
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import time

import numpy as np

from diffusearch.dynamics import actions_from_trajectory, rollout
from diffusearch.synthetic import DENSITIES, SCENARIO_KINDS, make_scenario
from diffusearch.tracker import track


def _cases():
    for k in SCENARIO_KINDS:
        for d in (DENSITIES if k == "dense_lane_change" else ("medium",)):
            yield k, d


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--markdown", default=None)
    args = ap.parse_args()
    rows = []
    for kind, dens in _cases():
        gen_s, rt, tr = [], [], []
        for seed in range(args.seeds):
            t0 = time.perf_counter()
            s = make_scenario(kind, seed, dens)
            gen_s.append(time.perf_counter() - t0)
            st = s.ego.states()[0]
            starts = [s.current, s.current + 50, s.current + 100]
            x0 = st[starts]
            fut = np.stack([st[c + 1:c + 81] for c in starts])
            rec = rollout(x0, actions_from_trajectory(x0, fut, s.vehicle), s.vehicle)
            rt.append(np.hypot(*(rec[..., :2] - fut[..., :2]).transpose(2, 0, 1)).max())
            res = track(x0, fut, s.vehicle)
            tr.append(np.hypot(*(res.states[..., :2] - fut[..., :2]).transpose(2, 0, 1)).max())
        name = f"{kind} ({dens})" if kind == "dense_lane_change" else kind
        rows.append((name, np.median(rt), np.max(rt), np.median(tr), np.max(tr), np.median(gen_s)))
    # tracker speed
    s = make_scenario("curve", 0)
    plan, _ = s.expert(80)
    speed = []
    for b, steps in ((1, 1), (1, 80), (64, 80), (256, 80)):
        x0 = np.repeat(s.ego_state[None], b, 0)
        pl = np.repeat(plan[None], b, 0)
        ts = []
        for _ in range(9):
            t0 = time.perf_counter()
            track(x0, pl, s.vehicle, steps=steps)
            ts.append(time.perf_counter() - t0)
        speed.append((b, steps, np.median(ts)))
    date = subprocess.run(["date", "-u"], capture_output=True, text=True).stdout.strip()
    load = os.getloadavg()[0]  # the machine is shared: times are pessimistic when this is > 2
    lines = [f"Measured {date} on {platform.node() or 'host'} (2-core KVM Xeon, 24 GB, no GPU) "
             f"with `python benchmarks/foundation.py --seeds {args.seeds}` "
             f"(1-min load average {load:.1f} on 2 cores).", "",
             "| kind | round trip median [m] | round trip max [m] | tracker median [m] "
             "| tracker max [m] | make_scenario median [s] |",
             "|---|---|---|---|---|---|"]
    lines += [f"| {r[0]} | {r[1]:.4f} | {r[2]:.4f} | {r[3]:.3f} | {r[4]:.3f} | {r[5]:.2f} |"
              for r in rows]
    lines += ["", "| track(): batch B | steps | median time [ms] |", "|---|---|---|"]
    lines += [f"| {b} | {n} | {1e3 * t:.2f} |" for b, n, t in speed]
    text = "\n".join(lines)
    print(text)
    if args.markdown:
        with open(args.markdown, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
