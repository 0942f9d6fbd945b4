"""Where the shared CommonRoad data lives."""

from __future__ import annotations

import os
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[2]


def default_data_dir(path: str | os.PathLike | None = None) -> Path | None:
    """The data folder: ``path`` if given, else ``$DIFFUSEARCH_DATA``, else
    ``../shared/data/commonroad`` relative to the project root when it exists, else None."""
    if path is not None:
        return Path(path)
    env = os.environ.get("DIFFUSEARCH_DATA")
    if env:
        return Path(env)
    cand = PROJECT_ROOT.parent / "shared" / "data" / "commonroad"
    return cand if cand.is_dir() else None
