"""Append-only JSONL result store of the benchmark: one row per simulation.

Every row is written and flushed (``fsync``) as soon as its simulation finishes, so an
interrupted run loses nothing computed; on reopening, a half-written last line (the process
died mid-write) is cut off and the run resumes with the keys not yet present. Lines that are not
a JSON object with a string ``key`` (garbage, a list, a number, a row without ``key``) are
skipped with a warning naming the file and line, so a damaged file never blocks a resume.

A row: ``key`` (planner|agents|scenario|seed), ``planner``, ``agents``, ``scenario``,
``dataset``, ``hard`` (reason or null), ``seed``, ``metrics`` {name: value}, ``score``,
``runtime_s`` (wall time of the simulation), ``planner_ms_mean``/``planner_ms_max``,
``planner_ms_median`` (per step after the first),
``steps``, ``error`` (null or "Type: message") and ``traceback``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np


def job_key(planner: str, agents: str, scenario: str, seed: int = 0) -> str:
    """Identity of one simulation in the store."""
    return f"{planner}|{agents}|{scenario}|{seed}"


def rollout_path(rollout_dir: str | os.PathLike, key: str) -> Path:
    """Stem (no suffix) of the saved rollout of the simulation ``key`` under ``rollout_dir``."""
    return Path(rollout_dir) / key.replace("|", "__")


class ResultStore:
    """JSONL file of result rows (see module docstring)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._repair()

    def _repair(self) -> None:
        """Cut a trailing partial line left by an interrupted write."""
        if not self.path.exists() or self.path.stat().st_size == 0:
            return
        data = self.path.read_bytes()
        if data.endswith(b"\n"):
            return
        cut = data.rfind(b"\n") + 1
        with open(self.path, "r+b") as f:
            f.truncate(cut)

    def rows(self) -> list[dict]:
        """All complete rows, in the order written (unparseable lines are reported and skipped)."""
        if not self.path.exists():
            return []
        out = []
        for n, line in enumerate(self.path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as e:
                print(f"warning: {self.path}:{n}: skipping unreadable row ({e})")
                continue
            if not isinstance(row, dict):
                print(f"warning: {self.path}:{n}: skipping row that is a JSON "
                      f"{type(row).__name__}, not an object")
            elif not isinstance(row.get("key"), str):
                got = "no 'key'" if "key" not in row else f"'key' {row['key']!r} not a string"
                print(f"warning: {self.path}:{n}: skipping row with {got}")
            else:
                out.append(row)
        return out

    def done_keys(self, include_errors: bool = True) -> set[str]:
        """Keys of the simulations already recorded (optionally not counting failed ones)."""
        return {r["key"] for r in self.rows() if include_errors or not r.get("error")}

    def latest(self) -> list[dict]:
        """One row per key: the last one written (a retried error is replaced by its retry)."""
        by_key: dict[str, dict] = {}
        for r in self.rows():
            by_key[r["key"]] = r
        return list(by_key.values())

    def rewrite(self, rows: list[dict], backup: str | None = None) -> None:
        """Replace the store's rows by ``rows`` atomically (a temporary file moved over it);
        ``backup``: first copy the current file to this name beside it."""
        if backup and self.path.exists():
            (self.path.parent / backup).write_bytes(self.path.read_bytes())
        tmp = self.path.with_suffix(".tmp")
        with open(tmp, "w") as f:
            for row in rows:
                if "key" not in row:
                    raise ValueError("ResultStore.rewrite: row has no 'key'")
                f.write(json.dumps(row, allow_nan=False, default=_default) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.path)

    def append(self, row: dict) -> None:
        """Write one row and make it durable before returning."""
        if "key" not in row:
            raise ValueError("ResultStore.append: row has no 'key'")
        line = json.dumps(row, allow_nan=False, default=_default) + "\n"
        with open(self.path, "a") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())


def _default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"ResultStore: cannot serialise {type(x).__name__}")
