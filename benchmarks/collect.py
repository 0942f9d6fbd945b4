"""Assemble docs/BENCHMARKS.md from the generated sections of the topic documents.

Every figure in those sections was written by a benchmark script or CLI command of this repo
(each section names its command, date and machine). This script only copies the sections
verbatim, so BENCHMARKS.md never holds a number typed by hand.

Sections are delimited in the topic documents by marker pairs
``<!-- NAME:start -->`` (or ``:begin``) ... ``<!-- NAME:end -->`` or ``<!-- NAME -->`` ... ``<!-- /NAME -->``.

Usage: python benchmarks/collect.py [--out docs/BENCHMARKS.md]
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"
# (document, what it measures), in the order of the data flow
TOPICS = (
    ("DATA.md", "Real recorded traffic: loading, cache, motion round trip"),
    ("FOUNDATION.md", "Foundation: round trip and tracker"),
    ("OBJECTIVES.md", "Objective registry: MCTS reward and guidance speed"),
    ("MODEL.md", "Joint diffusion model: open-loop quality and speed"),
    ("MCTS.md", "MCTS refiner and planning cycle speed"),
    ("SPEED.md", "Planning-cycle speed: ratio to PDM-Closed, profile split, throughput"),
    ("CONSISTENCY.md", "Refiner trajectory consistency (examples/consistency.py)"),
    ("METRICS.md", "nuPlan metrics and PDM/PLUTO scorer"),
    ("CLOSED_LOOP.md", "Closed-loop benchmark"),
    ("PEERS.md", "Peers and referee"),
)
_OPEN = re.compile(r"<!--\s*([\w\-:]+)\s*-->")


def _demote(body: str) -> str:
    """Headings three levels down (below this file's "### doc / section"), at most level 6."""
    return re.sub(r"(?m)^(#+) ", lambda m: "#" * min(6, len(m.group(1)) + 3) + " ", body)


def sections(text: str) -> list[tuple[str, str]]:
    """(name, body) of every marked section of a document, in order (headings demoted); a
    section inside another one is copied once, with the outer one."""
    out, copied_to = [], -1
    for m in _OPEN.finditer(text):
        if m.start() < copied_to:
            continue
        name = m.group(1)
        base, _, kind = name.rpartition(":")
        if kind in ("start", "begin"):
            name, close = base, rf"<!--\s*{re.escape(base)}:end\s*-->"
        elif kind == "end":
            continue
        else:
            close = rf"<!--\s*/{re.escape(name)}\s*-->"
        c = re.compile(close).search(text, m.end())
        if c:
            out.append((name, _demote(text[m.end():c.start()].strip())))
            copied_to = c.end()
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DOCS / "BENCHMARKS.md")
    args = ap.parse_args()
    parts = ["# Measured figures\n",
             "Assembled by `python benchmarks/collect.py` from the generated sections of the topic",
             "documents (copied verbatim; each names its command, date and machine). Read the topic",
             "document for the method, the deviations and the discussion.\n"]
    for doc, title in TOPICS:
        path = DOCS / doc
        if not path.exists():
            parts.append(f"## {title}\n\n(no `docs/{doc}` yet)\n")
            continue
        found = sections(path.read_text())
        parts.append(f"## {title}\n\nSource: [docs/{doc}]({doc})\n")
        if not found:
            parts.append("(no generated section in this document)\n")
        for name, body in found:
            parts.append(f"### {doc[:-3]} / {name}\n\n{body}\n")
    args.out.write_text("\n".join(parts))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
