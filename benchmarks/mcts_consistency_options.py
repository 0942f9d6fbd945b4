"""How far MCTS moves the diffusion proposal, per action grid / completion option.

The same scenes, proposals and measures as ``examples/consistency.py`` (it is imported), MCTS only,
one row per configuration. Writes a markdown fragment between ``<!-- mcts-options:start -->`` and
``<!-- mcts-options:end -->`` of ``--markdown`` (docs/MCTS.md)::

    python benchmarks/mcts_consistency_options.py --markdown docs/MCTS.md
"""

from __future__ import annotations

import argparse
import datetime
import importlib.util
import time
from pathlib import Path

import numpy as np

from diffusearch.provenance import write_section

CONFIGS = {
    "absolute / replay, no smoothing (old grid and actions)": dict(action_grid="absolute", completion="replay",
                                                     proposal_smoothing_steps=1),
    "absolute / replay": dict(action_grid="absolute", completion="replay"),
    "residual / replay (default)": dict(action_grid="residual", completion="replay"),
    "residual / path": dict(action_grid="residual", completion="path"),
    "residual / track": dict(action_grid="residual", completion="track"),
}


def _example():
    path = Path(__file__).resolve().parents[1] / "examples" / "consistency.py"
    spec = importlib.util.spec_from_file_location("consistency_example", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run_split(ex, data: str | None, n: int) -> dict[str, dict]:
    """{config name: {dl2, dl2_std, objective, kept}} on one split."""
    import torch

    from diffusearch.objectives import ObjectiveSet, planning_context
    from diffusearch.refiners import get_refiner
    from diffusearch.types import Budget, RefineStatus

    torch.set_num_threads(1)
    args = ex.parse_args((["--data", data] if data else []) + ["--n", str(n)])
    objs = ObjectiveSet.default()
    scenes, _ = ex.load_scenes(args)
    propose, kind = ex.make_proposer("model")
    preds = [propose(s, objs, args.seed) for s in scenes]
    ctxs = [planning_context(s, p, esdf_resolution_m=ex.ESDF_RESOLUTION_M)
            for s, p in zip(scenes, preds)]
    out = {}
    for name, cfg in CONFIGS.items():
        ref = get_refiner("mcts", **cfg)
        rows = []
        for sc, p, ctx in zip(scenes, preds, ctxs):
            r = ref.refine(p, ctx, objs, Budget(simulations=256))
            rows.append(ex.evaluate(sc, p, ctx, objs, name, r, 0.0)
                        | {"kept": r.status in (RefineStatus.KEPT_PROPOSAL,
                                              RefineStatus.SKIPPED)})
        dl2 = np.array([r["dl2_m"] for r in rows])
        out[name] = {"dl2": dl2.mean(), "dl2_std": dl2.std(), "kept": np.mean([r["kept"] for r in rows]),
                     "objective": np.mean([r["objective"] for r in rows]), "proposal": kind}
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=30)
    p.add_argument("--markdown", default=None)
    args = p.parse_args()
    ex = _example()
    t0 = time.perf_counter()
    syn, real = run_split(ex, None, args.n), run_split(ex, "shared", args.n)
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M")
    lines = [f"Command: `python benchmarks/mcts_consistency_options.py --markdown docs/MCTS.md`  ",
             f"Date: {date} UTC; machine: 2-core KVM Xeon, 24 GB, no GPU; {args.n} scenes per split "
             f"(synthetic suite, real val split), proposal: {syn[next(iter(syn))]['proposal']}, "
             f"256 simulations; wall time {time.perf_counter() - t0:.0f} s", "",
             "| grid / completion | synthetic ΔL2 [m] | synthetic objective | kept | "
             "real ΔL2 [m] | real objective | kept |", "|---|---|---|---|---|---|---|"]
    for name in CONFIGS:
        a, b = syn[name], real[name]
        lines.append(f"| {name} | {a['dl2']:.3f} ± {a['dl2_std']:.3f} | {a['objective']:.4g} | "
                     f"{a['kept']:.0%} | {b['dl2']:.3f} ± {b['dl2_std']:.3f} | {b['objective']:.4g} | "
                     f"{b['kept']:.0%} |")
    text = "\n".join(lines)
    print(text)
    if args.markdown:
        write_section(args.markdown, "mcts-options", text, opening="start")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
