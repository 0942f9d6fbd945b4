"""Time the ESDF tile kernel (``geometry.signed_distance_grid``) on the tiles a closed loop
computes: 30 m tiles at 0.25 m (121 x 121 nodes) along the logged ego paths of decision scenes,
per dataset; checked against shapely's exact signed distance at every node.

    python benchmarks/bench_esdf.py --maps 3 --repeats 5 [--reference OLD_geometry.py] \
        [--md docs/SPEED.md --section esdf_tiles]

``--reference`` names another version of ``diffusearch/geometry.py`` (e.g. ``git show
REV:diffusearch/geometry.py > /tmp/geometry_REV.py``) whose kernel is timed on the same tiles
in turn with the current one, so their ratio comes from one run.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import shapely

from diffusearch import geometry, map_index
from diffusearch.provenance import code_version, machine_line, write_section

TILE_M, RES_M = 30.0, 0.25


def tiles_along(scene, max_tiles: int) -> list[np.ndarray]:
    """Origins of the tiles a 120 m grid around the logged ego path touches, in path order."""
    path = scene.ego.states()[0][scene.current:, :2]
    seen: list[tuple[int, int]] = []
    for xy in path[::5]:
        c = np.round(xy / TILE_M).astype(int)
        for a in range(-2, 2):
            for b in range(-2, 2):
                key = (int(c[0]) + b, int(c[1]) + a)
                if key not in seen:
                    seen.append(key)
    return [np.array(k, np.float64) * TILE_M for k in seen[:max_tiles]]


def _load_reference(path: str):
    spec = importlib.util.spec_from_file_location("geometry_reference", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"--reference {path}: not a Python file")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.signed_distance_grid


def _median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", type=int, default=3, help="recordings (maps) per dataset")
    ap.add_argument("--tiles", type=int, default=12, help="tiles per map")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--reference", default=None, help="another geometry.py to time in turn")
    ap.add_argument("--md", default=None)
    ap.add_argument("--section", default="esdf_tiles")
    args = ap.parse_args()
    from diffusearch.experiments.decision import decision_scenes

    reference = _load_reference(args.reference) if args.reference else None
    n = int(round(TILE_M / RES_M)) + 1
    rows = []
    by_dataset: dict[str, list] = {}
    for s in decision_scenes()[0]:
        maps = by_dataset.setdefault(s.dataset, [])
        if len(maps) < args.maps and all(s.name.split("/")[0] != m.name.split("/")[0] for m in maps):
            maps.append(s)
    for dataset, scenes in by_dataset.items():
        cur, ref, exact, segs, err = [], [], [], [], 0.0
        for s in scenes:
            area = map_index.planning_area(s.map)
            segs.append(len(geometry._boundary_segments(area)))
            for origin in tiles_along(s, args.tiles):
                def run():
                    return geometry.signed_distance_grid(area, origin, (n, n), RES_M)
                cur.append(_median_ms(run, args.repeats))
                if reference is not None:
                    ref.append(_median_ms(lambda: reference(area, origin, (n, n), RES_M),
                                          args.repeats))
                jj, ii = np.meshgrid(np.arange(n), np.arange(n))
                x, y = origin[0] + RES_M * jj.ravel(), origin[1] + RES_M * ii.ravel()
                t0 = time.perf_counter()
                d = shapely.distance(area.boundary, shapely.points(x, y))
                want = np.where(shapely.contains_xy(area, x, y), -d, d)
                exact.append(1e3 * (time.perf_counter() - t0))
                err = max(err, float(np.abs(run().ravel() - want).max()))
        rows.append((dataset, len(scenes), len(cur), int(statistics.median(segs)),
                     statistics.median(cur), statistics.median(ref) if ref else None,
                     statistics.median(exact), err))
        print(rows[-1], flush=True)
    head = ["dataset", "maps", "tiles", "boundary segments", "kernel ms"]
    head += ["reference ms", "reference / kernel"] if reference is not None else []
    head += ["shapely per node ms", "shapely / kernel", "max error m"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for ds, m, t, sg, k, r, e, er in rows:
        cells = [ds, str(m), str(t), str(sg), f"{k:.1f}"]
        cells += [f"{r:.1f}", f"{r / k:.2f}"] if r is not None else []
        cells += [f"{e:.0f}", f"{e / k:.0f}", f"{er:.1e}"]
        lines.append("| " + " | ".join(cells) + " |")
    date = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    cmd = "python " + " ".join(sys.argv)
    md = "\n".join([f"Command: `{cmd}`  ", f"Date: {date}; commit {code_version()}; machine: "
                    f"{machine_line()}  ", f"{n} x {n} nodes per tile ({TILE_M:.0f} m at "
                    f"{RES_M} m); median ms per tile over its {args.repeats} repeats, then "
                    "over the tiles.", "", *lines])
    print(md)
    if args.md:
        write_section(Path(args.md), args.section, md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
