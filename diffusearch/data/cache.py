"""On-disk cache of stitched recordings: npz arrays + json metadata + WKB geometry (no pickle).

Layout: ``<root>/<key>/{tracks.npz, lanes.npz, lanes.json, area.wkb, meta.json}`` where the key
hashes the loader version and, for each of the recording's files, its path relative to the data
folder (dataset folder + file name), the dataset its path names and its content hash: a renamed
file, or one moved to another dataset folder, misses the cache (the recording id, the grouping
of windows and the dataset come from the path). Root: ``$DIFFUSEARCH_CACHE`` or
``~/.cache/diffusearch``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from diffusearch.data.commonroad import dataset_of
from diffusearch.data.packed import PackedTracks
from diffusearch.data.stitch import PackedRecording
from diffusearch.types import Lane, Map

_SOURCES = ("commonroad.py", "timebase.py", "stitch.py", "packed.py", "cache.py")


def _version() -> str:
    """Format tag + hash of the loader's own source: any change to it invalidates the cache."""
    h = hashlib.sha1()
    for name in _SOURCES:
        h.update((Path(__file__).parent / name).read_bytes())
    return "diffusearch-data-v2-" + h.hexdigest()[:12]


CACHE_VERSION = _version()


def cache_root() -> Path:
    """``$DIFFUSEARCH_CACHE`` or ``~/.cache/diffusearch`` (created on demand)."""
    env = os.environ.get("DIFFUSEARCH_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "diffusearch"


def file_hash(path: Path) -> str:
    """sha1 of the file content (hex)."""
    return hashlib.sha1(Path(path).read_bytes()).hexdigest()


def file_entry(path: Path, data_dir: Path | None = None) -> str:
    """What the cache key holds of one file: ``<path relative to data_dir>|<dataset named by
    the path>|<sha1 of the content>`` (the full path where it is not under ``data_dir``)."""
    path = Path(path)
    rel = path.as_posix()
    if data_dir is not None:
        try:
            rel = path.relative_to(Path(data_dir)).as_posix()
        except ValueError:
            pass
    return f"{rel}|{dataset_of(path)}|{file_hash(path)}"


def group_key(file_entries: list[str]) -> str:
    """Cache key of a recording: loader version + the sorted :func:`file_entry` strings of its
    files (plain content hashes are accepted too, but then a rename is not noticed)."""
    h = hashlib.sha256(CACHE_VERSION.encode())
    for fe in sorted(file_entries):
        h.update(fe.encode())
        h.update(b"\n")
    return h.hexdigest()[:32]


def _map_arrays(m: Map) -> tuple[dict, list]:
    lanes = list(m.lanes.values())
    n_pts = np.array([len(ln.centerline) for ln in lanes], np.int64)
    arrays: dict[str, Any] = {"n_pts": n_pts}
    for k in ("centerline", "left", "right"):
        arrays[k] = (np.concatenate([getattr(ln, k) for ln in lanes]) if lanes
                     else np.zeros((0, 2)))
    meta = [{"id": ln.id, "successors": list(ln.successors), "predecessors": list(ln.predecessors),
             "adjacent_left": ln.adjacent_left, "adjacent_right": ln.adjacent_right,
             "speed_limit_mps": ln.speed_limit_mps, "in_intersection": ln.in_intersection}
            for ln in lanes]
    return arrays, meta


def _map_from(arrays, meta: list, area_wkb: bytes, name: str) -> Map:
    ends = np.cumsum(arrays["n_pts"])
    lanes = {}
    for m, e, n in zip(meta, ends, arrays["n_pts"]):
        sl = slice(int(e - n), int(e))
        lanes[m["id"]] = Lane(id=m["id"], centerline=arrays["centerline"][sl],
                              left=arrays["left"][sl], right=arrays["right"][sl],
                              successors=tuple(m["successors"]),
                              predecessors=tuple(m["predecessors"]),
                              adjacent_left=m["adjacent_left"], adjacent_right=m["adjacent_right"],
                              speed_limit_mps=m["speed_limit_mps"],
                              in_intersection=m["in_intersection"])
    return Map(lanes=lanes, drivable_area=shapely.from_wkb(area_wkb), name=name)


def save(key: str, rec: PackedRecording | None, failures: list[dict], root: Path | None = None) -> None:
    """Write one cache entry atomically (rec None: every file of the group failed)."""
    root = root or cache_root()
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=".tmp-"))
    meta = {"version": CACHE_VERSION, "failures": failures, "empty": rec is None}
    if rec is not None:
        # numpy's stub checks **kwds against its allow_pickle: bool
        np.savez(tmp / "tracks.npz", **rec.tracks.to_arrays())  # type: ignore[arg-type]
        arrays, lane_meta = _map_arrays(rec.map)
        np.savez(tmp / "lanes.npz", **arrays)
        (tmp / "area.wkb").write_bytes(shapely.to_wkb(rec.map.drivable_area))
        meta.update(id=rec.id, dataset=rec.dataset, map_name=rec.map.name, lanes=lane_meta,
                    source_files=list(rec.source_files), notes=list(rec.notes), info=rec.info)
    (tmp / "meta.json").write_text(json.dumps(meta))
    dest = root / key
    if dest.exists():
        shutil.rmtree(dest, ignore_errors=True)
    try:
        tmp.rename(dest)
    except OSError:  # another process won the race: keep theirs
        shutil.rmtree(tmp, ignore_errors=True)


def load(key: str, root: Path | None = None) -> tuple[PackedRecording | None, list[dict]] | None:
    """Read a cache entry: (recording or None, failures), or None on a miss / bad entry."""
    d = (root or cache_root()) / key
    try:
        meta = json.loads((d / "meta.json").read_text())
        if meta.get("version") != CACHE_VERSION:
            return None
        if meta["empty"]:
            return None, meta["failures"]
        with np.load(d / "tracks.npz") as z:
            tracks = PackedTracks.from_arrays(z)
        with np.load(d / "lanes.npz") as z:
            lanes = {k: z[k] for k in z.files}
        m = _map_from(lanes, meta["lanes"], (d / "area.wkb").read_bytes(), meta["map_name"])
    except (OSError, ValueError, KeyError, json.JSONDecodeError):
        return None
    rec = PackedRecording(id=meta["id"], dataset=meta["dataset"], map=m, tracks=tracks,
                          source_files=tuple(meta["source_files"]), notes=tuple(meta["notes"]),
                          info=meta["info"])
    return rec, meta["failures"]
