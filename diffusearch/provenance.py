"""Where a generated figure comes from: the machine, the code, and the doc section it goes into.

Every benchmark table names its command, date, machine and commit; these are the one probe of
the machine (:func:`machine_line`), of the code (:func:`code_version`) and the one writer of a
generated doc section (:func:`write_section`).
"""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path


def machine_line() -> str:
    """CPUs, CPU model and memory of this machine, for the tables' machine line."""
    try:
        with open("/proc/cpuinfo") as f:
            model = next(line.split(":", 1)[1].strip() for line in f
                         if line.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor() or "unknown CPU"
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return f"{os.cpu_count()} CPU ({model}), {mem:.0f} GB, no GPU"


def code_version() -> str:
    """Short commit of the working tree (``+dirty`` with local edits of tracked files), or
    "unknown" outside a git checkout."""
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                             text=True, timeout=10, check=False).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10, check=False).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (rev + ("+dirty" if dirty else "")) if rev else "unknown"


def write_section(path: Path | str, name: str, text: str, *, opening: str = "begin",
                  heading: str | None = None) -> None:
    """Replace (or append) the block between ``<!-- name:begin -->`` and ``<!-- name:end -->``
    of the markdown file ``path`` (created if missing); the rest of the file is kept.

    ``opening``: the opening marker's word (``"start"`` for ``<!-- name:start -->`` blocks).
    ``heading``: a line written before the block when it is appended (not on replace).
    """
    path = Path(path)
    b, e = f"<!-- {name}:{opening} -->", f"<!-- {name}:end -->"
    path.parent.mkdir(parents=True, exist_ok=True)
    old = path.read_text() if path.is_file() else ""
    block = f"{b}\n{text.rstrip()}\n{e}"
    if b in old and e in old and old.index(b) < old.index(e):
        new = old[:old.index(b)] + block + old[old.index(e) + len(e):]
    else:
        lead = f"{heading}\n\n" if heading else ""
        new = old.rstrip() + ("\n\n" if old else "") + lead + block + "\n"
    path.write_text(new)
