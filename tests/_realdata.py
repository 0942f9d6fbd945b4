"""A few real files per dataset, loaded once per test session into a private cache."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

SUBSET = {  # consecutive windows of one recording per dataset
    "highD": ["DEU_LocationAUpper43-1_430_T-75", "DEU_LocationAUpper43-1_4375_T-150",
              "DEU_LocationAUpper43-1_43150_T-225"],
    "SinD": ["CHN_SIND-834_1_T-75", "CHN_SIND-834_75_T-150", "CHN_SIND-834_150_T-225",
             "CHN_SIND-834_225_T-300"],
    "exiD": ["DEU_AachenBrand-1_431579_T-1654", "DEU_AachenBrand-1_431654_T-1729",
             "DEU_AachenBrand-1_431729_T-1804"],
}
_STATE: dict = {}


def subset_dir(data_dir: Path) -> Path:
    """A temp folder ``<dataset>/<file>`` of symlinks to the SUBSET files."""
    if "dir" not in _STATE:
        root = Path(tempfile.mkdtemp(prefix="diffusearch-real-"))
        for ds, names in SUBSET.items():
            (root / ds).mkdir()
            for n in names:
                src = Path(data_dir) / ds / f"{n}.cr.xml.gz"
                (root / ds / src.name).symlink_to(src)
        _STATE["dir"] = root
        _STATE["cache"] = root.parent / (root.name + "-cache")
    return _STATE["dir"]


def load_subset(data_dir: Path):
    """LoadResult of the subset (cached in a private folder, loaded once)."""
    from diffusearch.data import load_recordings

    if "res" not in _STATE:
        d = subset_dir(data_dir)
        old = os.environ.get("DIFFUSEARCH_CACHE")
        os.environ["DIFFUSEARCH_CACHE"] = str(_STATE["cache"])
        try:
            _STATE["res"] = load_recordings(d, progress=False)
        finally:
            if old is None:
                os.environ.pop("DIFFUSEARCH_CACHE")
            else:
                os.environ["DIFFUSEARCH_CACHE"] = old
    return _STATE["res"]


def recording(data_dir: Path, dataset: str):
    return next(r for r in load_subset(data_dir).packed if r.dataset == dataset)
