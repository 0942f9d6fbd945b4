"""A/B speed of ``DiffusionModel.propose``: this working tree against an earlier commit.

This machine is shared and its speed drifts by tens of percent within minutes, so an absolute
figure from one run says little about a code change. This script checks the other revision out
into a temporary git worktree and times the two trees in alternating subprocesses (1 torch
thread each, same weights: this tree's shipped checkpoint, same scene), then reports each tree's
median and the median of the per-round ratios.

Usage: ``python benchmarks/ab_propose.py --rev REV [--rounds 7] [--repeats 40]
[--md docs/MODEL.md]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

from diffusearch.provenance import code_version, machine_line, write_section

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import json, statistics, sys, time
sys.path.insert(0, sys.argv[1])
import torch
torch.set_num_threads(1)
from diffusearch.model import DiffusionModel
from diffusearch.synthetic import make_scenario
model = DiffusionModel.from_pretrained(sys.argv[2])
scene = make_scenario("cut_in", 0)
guided = sys.argv[4] == "guided"
ctx = None
if guided:
    from diffusearch import objectives as ob
    ctx = ob.planning_context(scene, model.propose(scene, guidance=False))
run = lambda: model.propose(scene, guidance=guided, context=ctx)
for _ in range(5):
    run()
ts = []
for _ in range(int(sys.argv[3])):
    t = time.perf_counter()
    run()
    ts.append(time.perf_counter() - t)
print(json.dumps({"ms": statistics.median(ts) * 1e3}))
"""


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()


def time_tree(tree: Path, weights: Path, repeats: int, mode: str) -> float:
    """Median propose time [ms] of the package in ``tree`` (fresh interpreter)."""
    out = subprocess.run([sys.executable, "-c", CHILD, str(tree), str(weights), str(repeats),
                          mode], capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"timing {tree} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])["ms"]


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rev", required=True, help="the commit to compare against")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--repeats", type=int, default=40, help="timed calls per round and tree")
    ap.add_argument("--md", type=Path, default=None, help="write the table into this markdown")
    a = ap.parse_args()
    base_rev, head_rev = _git("rev-parse", "--short", a.rev), code_version()  # head: "+dirty"
    weights = ROOT / "diffusearch" / "model" / "weights"
    res: dict[str, dict[str, list[float]]] = {}
    with tempfile.TemporaryDirectory(prefix="ab_propose_") as tmp:
        base = Path(tmp) / "base"
        _git("worktree", "add", "--detach", str(base), a.rev)
        try:
            for mode in ("unguided", "guided"):
                res[mode] = {"base": [], "head": []}
                for _ in tqdm(range(a.rounds), desc=mode):
                    for tag, tree in (("base", base), ("head", ROOT)):
                        res[mode][tag].append(time_tree(tree, weights, a.repeats, mode))
        finally:
            _git("worktree", "remove", "--force", str(base))
    lines = [f"## Speed A/B (`python benchmarks/ab_propose.py --rev {a.rev}`)", "",
             (f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {machine_line()}, "
             f"torch 1 thread; `propose` on the synthetic cut_in scene, same "
             f"weights; {a.rounds} alternating rounds of {a.repeats} timed calls per tree "
             "(guided: planning context given, as in bench_model)."), "",
             f"| propose | {base_rev} [ms] | {head_rev} [ms] | ratio (median of rounds) |",
             "|---|---|---|---|"]
    for mode, r in res.items():
        ratio = statistics.median(h / b for h, b in zip(r["head"], r["base"]))
        lines.append(f"| {mode}, 10 steps | {statistics.median(r['base']):.2f} | "
                     f"{statistics.median(r['head']):.2f} | {ratio:.2f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if a.md:
        write_section(a.md, "speed_ab", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
