"""Load CommonRoad files and directories into stitched, time-repaired recordings.

``load_recordings`` scans a data folder (``<dir>/<dataset>/*.xml[.gz]`` or any tree of such
files), groups the files by recording id (from the file name), and for each group either reads
the cached result (keyed by the files' paths relative to the data folder and their content
hashes) or parses, repairs and stitches it.
Files that fail (:class:`ScenarioFormatError`) are skipped and reported in
``LoadResult.failures``; the scan goes on.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import cast

from diffusearch.data import cache as _cache
from diffusearch.data.commonroad import parse_name, read_window
from diffusearch.data.errors import ScenarioFormatError
from diffusearch.data.paths import PROJECT_ROOT, default_data_dir
from diffusearch.data.stitch import PackedRecording, single_window, stitch
from diffusearch.types import Recording

DATASETS = ("highD", "SinD", "exiD")


@dataclass(frozen=True)
class Failure:
    """A file the scan skipped: its path and the reason."""

    path: str
    reason: str


class _Recordings(Sequence):
    """Sequence of :class:`Recording`, materialised (dense tracks) on access, not kept."""

    def __init__(self, packed: list[PackedRecording]):
        self._packed = packed

    def __len__(self) -> int:
        return len(self._packed)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [p.to_recording() for p in self._packed[i]]
        return self._packed[i].to_recording()


@dataclass(frozen=True)
class LoadResult:
    """What a directory scan produced.

    Attributes:
        packed: the stitched recordings in compact form (cheap; what scene drawing uses).
        failures: files skipped, with the reason.
        files: number of files scanned; from_cache: recordings served by the cache.
        seconds: wall time of the scan.
    """

    packed: list[PackedRecording]
    failures: list[Failure] = field(default_factory=list)
    files: int = 0
    from_cache: int = 0
    seconds: float = 0.0

    @property
    def recordings(self) -> Sequence[Recording]:
        """Recordings with dense [N, T] tracks (built on each access; can be large)."""
        return _Recordings(self.packed)

    def summary(self) -> str:
        """One paragraph: counts, cache hits, time, and every failure with its reason."""
        lines = [f"{len(self.packed)} recordings from {self.files} files "
                 f"({self.from_cache} from cache) in {self.seconds:.1f} s; "
                 f"{len(self.failures)} files skipped"]
        lines += [f"  skipped {f.path}: {f.reason}" for f in self.failures]
        return "\n".join(lines)


def load_file(path) -> Recording:
    """One scenario file as a :class:`Recording` (time base repaired, 10 Hz).

    Raises:
        ScenarioFormatError: truncated / non-2020a file or NaN states (names file and reason).
    """
    return single_window(read_window(path)).to_recording()


def scan_files(data_dir: Path, datasets=None) -> list[Path]:
    """CommonRoad files under ``data_dir`` (restricted to ``datasets`` sub-folders if given)."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise FileNotFoundError(f"data folder {data_dir} does not exist")
    roots = [data_dir / d for d in datasets] if datasets else [data_dir]
    if datasets:
        for r in roots:
            if not r.is_dir():
                raise FileNotFoundError(f"dataset folder {r} does not exist")
    files = []
    for r in roots:
        files += [p for p in r.rglob("*") if p.is_file() and (p.name.endswith(".xml")
                                                             or p.name.endswith(".xml.gz"))]
    if not files:
        where = ", ".join(str(r) for r in roots)
        raise FileNotFoundError(f"data folder {where}: no CommonRoad files (*.xml or *.xml.gz) "
                                "in it or its sub-folders")
    return sorted(files)


def _recording_of(path: Path) -> str:
    stem = path.name.split(".")[0]
    try:
        return parse_name(stem)[0]
    except ValueError:
        return stem


def _build(files: list[Path]) -> tuple[PackedRecording | None, list[Failure]]:
    windows, failures = [], []
    for p in files:
        try:
            windows.append(read_window(p))
        except ScenarioFormatError as e:
            failures.append(Failure(e.path, e.reason))
    return (stitch(windows) if windows else None), failures


def load_recordings(data_dir=None, datasets=None, cache: bool = True,
                    progress: bool = True) -> LoadResult:
    """Load, repair and stitch every recording under ``data_dir``.

    Args:
        data_dir: folder (default :func:`default_data_dir`).
        datasets: names of sub-folders to load (e.g. ``["highD"]``); default all.
        cache: read/write the content-hash cache (``$DIFFUSEARCH_CACHE``).
        progress: print one line per recording to stderr.
    """
    t_start = time.perf_counter()
    data_dir = default_data_dir(data_dir)
    if data_dir is None:
        raise FileNotFoundError("no data folder: pass data_dir or set DIFFUSEARCH_DATA (the "
                                f"default {PROJECT_ROOT.parent / 'shared' / 'data' / 'commonroad'} "
                                "does not exist)")
    files = scan_files(data_dir, datasets)
    groups: dict[str, list[Path]] = defaultdict(list)
    for p in files:
        groups[_recording_of(p)].append(p)
    packed, failures, hits = [], [], 0
    for i, (rec_id, paths) in enumerate(sorted(groups.items())):
        t0 = time.perf_counter()
        key = _cache.group_key([_cache.file_entry(p, data_dir) for p in paths]) if cache else None
        hit = _cache.load(cast(str, key)) if cache else None
        if hit is not None:
            rec, fails = hit[0], [Failure(**f) for f in hit[1]]
            hits += 1
        else:
            rec, fails = _build(paths)
            if cache:
                _cache.save(cast(str, key), rec, [f.__dict__ for f in fails])
        by_name = {p.name: str(p) for p in paths}
        if rec is not None:
            rec = _with_paths(rec, by_name)
            packed.append(rec)
        failures += [Failure(by_name.get(Path(f.path).name, f.path), f.reason) for f in fails]
        if progress:
            print(f"[{i + 1}/{len(groups)}] {rec_id}: {len(paths)} files, "
                  f"{'cache' if hit is not None else 'parsed'} in {time.perf_counter() - t0:.1f} s"
                  + (f", {len(fails)} failed" if fails else ""), file=sys.stderr)
    res = LoadResult(packed=packed, failures=failures, files=len(files), from_cache=hits,
                     seconds=time.perf_counter() - t_start)
    if progress and failures:
        print(res.summary(), file=sys.stderr)
    return res


def _with_paths(rec: PackedRecording, by_name: dict[str, str]) -> PackedRecording:
    """Point source_files at this scan's paths (a cache entry may come from another folder)."""
    src = tuple(by_name.get(Path(s).name, s) for s in rec.source_files)
    return dataclasses.replace(rec, source_files=src)
