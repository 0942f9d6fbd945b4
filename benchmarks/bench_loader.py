"""Benchmark the CommonRoad loader: a cold load (empty cache) and repeated cached loads.

Usage:
    nice python benchmarks/bench_loader.py [--data DIR] [--repeats 3] [--markdown out.md]
        [--cache DIR] [--skip-cold]
The cold load uses a fresh temporary cache folder (unless --cache names one); the warm loads
read that same cache. Prints medians; --markdown writes a fragment for docs/DATA.md.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

from diffusearch.experiments.data_stats import BENCH_SECTION
from diffusearch.provenance import machine_line, write_section


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cache", default=None, help="cache folder (default: a fresh temp folder)")
    ap.add_argument("--skip-cold", action="store_true", help="only time cached loads")
    ap.add_argument("--markdown", default=None)
    args = ap.parse_args()
    cache = Path(args.cache) if args.cache else Path(tempfile.mkdtemp(prefix="diffusearch-cache-"))
    os.environ["DIFFUSEARCH_CACHE"] = str(cache)
    from diffusearch.data import load_recordings, load_scenes

    rows = []
    if not args.skip_cold:
        t0 = time.perf_counter()
        res = load_recordings(args.data, progress=False)
        cold = time.perf_counter() - t0
        rows.append(("first load (empty cache): parse, repair, stitch, write cache", cold, 1))
        print(f"cold: {cold:.1f} s, {res.files} files, {len(res.packed)} recordings, "
              f"{len(res.failures)} failures")
    warm = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        res = load_recordings(args.data, progress=False)
        warm.append(time.perf_counter() - t0)
    assert res.from_cache == len(res.packed), "warm load did not come from the cache"
    rows.append(("second load (cache): hash files, read npz/json/WKB", statistics.median(warm),
                 args.repeats))
    print(f"warm: median {statistics.median(warm):.2f} s over {args.repeats} ({res.files} files)")
    sc = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        scenes = load_scenes(split="val", data_dir=args.data, max_scenes=200)
        sc.append(time.perf_counter() - t0)
    rows.append((f"load_scenes(split='val', max_scenes=200) -> {len(scenes)} scenes (cache warm)",
                 statistics.median(sc), args.repeats))
    print(f"load_scenes val 200: median {statistics.median(sc):.2f} s")
    if args.markdown:
        date = subprocess.run(["date", "-u"], capture_output=True, text=True, check=False).stdout.strip()
        lines = ["| step | median [s] | runs |", "|---|---|---|"]
        lines += [f"| {name} | {t:.2f} | {n} |" for name, t, n in rows]
        lines += ["", (f"{res.files} files, {len(res.packed)} recordings. Command: `nice python "
                  f"benchmarks/bench_loader.py --markdown {args.markdown}`; {date}; {machine_line()}.")]
        write_section(args.markdown, BENCH_SECTION, "\n".join(lines), opening="start",
                      heading="## Loader timing")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
