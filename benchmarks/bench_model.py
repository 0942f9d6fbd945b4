"""Speed of the joint diffusion model on one scene, 1 thread: unguided / guided 10-step sampling,
where the time goes, and training throughput (samples/s).

Usage: ``MALLOC_MMAP_THRESHOLD_=1000000000 MALLOC_TRIM_THRESHOLD_=1000000000
MALLOC_TOP_PAD_=100000000 python benchmarks/bench_model.py [--repeats 30] [--md docs/MODEL.md]``
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from diffusearch.model import DiffusionModel
from diffusearch.model import data as md
from diffusearch.model.loss import diffusion_loss
from diffusearch.provenance import code_version, write_section
from diffusearch.scene import features as ft

TESTS = Path(__file__).resolve().parents[1] / "tests"


def _scene():
    try:
        from diffusearch.synthetic import make_scenario

        return make_scenario("cut_in", 0), "synthetic cut_in seed 0"
    except Exception:  # noqa: BLE001 - fall back to the analytic test scene
        spec = importlib.util.spec_from_file_location("worlds", TESTS / "worlds.py")
        scenes = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(scenes)
        return scenes.toy_scene(n_agents=12, stopped_ahead_m=40.0), "toy two-lane road, 12 agents"


def _median(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--weights", default=None)
    ap.add_argument("--md", type=Path, default=None, help="write the table into this markdown")
    ap.add_argument("--train-steps", type=int, default=15)
    ap.add_argument("--train-threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(1)
    model = DiffusionModel.from_pretrained(a.weights)
    scene, what = _scene()
    net = model.net
    rows = {}
    st = ft.featurize(scene, with_target=False)
    batch = ft.as_torch(ft.collate([st]))
    rows["features (featurize + to torch)"] = _median(
        lambda: ft.as_torch(ft.collate([ft.featurize(scene, with_target=False)])), a.repeats)
    with torch.inference_mode():
        rows["scene encoder (once per call)"] = _median(lambda: net.encode(batch), a.repeats)
        tok, tm = net.encode(batch)
        x = torch.randn(1, 11, 81, 4)
        tt = torch.full((1,), 0.5)
        am = batch["target_mask"][:, :, 0]
        rows["denoiser context: scene keys/values, stacked weights (once per call)"] = _median(
            lambda: net.denoiser.context(tok, tm, am), a.repeats)
        dctx = net.denoiser.context(tok, tm, am)
        rows["denoiser step (x10 per sample)"] = _median(
            lambda: net.denoiser.step(x, tt, dctx), a.repeats)
    rows["**unguided propose, 10 steps**"] = _median(
        lambda: model.propose(scene, guidance=False), a.repeats)
    guided_ok = True
    try:
        from diffusearch import objectives as ob

        ctx = ob.planning_context(scene, model.propose(scene, guidance=False))
        loss = ob.guidance_loss(ob.ObjectiveSet.default(), ctx)
        ego = torch.zeros(1, 80, 4, dtype=torch.float64)
        ego[..., 0] = torch.arange(1, 81) * 1.0
        boxes = torch.as_tensor(ctx.agent_boxes[None])

        def one_grad():
            e = ego.clone().requires_grad_(True)
            (loss(e, agent_boxes=boxes).sum()).backward()

        rows["objective cost + gradient (one call)"] = _median(one_grad, a.repeats)
        pred0 = model.propose(scene, guidance=False)
        rows["planning_context (ESDF cached; not in the guided figure)"] = _median(
            lambda: ob.planning_context(scene, pred0), 5)
        gc = model.guidance
        n_g = sum(1 for t in model.schedule.timesteps(model.sampler.steps).tolist()[:-1]
                  if gc.active(t))
        rows[f"**guided propose, 10 steps** (context given; {gc.iterations} gradient + line "
             f"search per step on {n_g} of the steps)"] = _median(
            lambda: model.propose(scene, guidance=True, context=ctx), a.repeats)
    except Exception as e:  # noqa: BLE001 - report, keep the rest
        guided_ok = False
        print(f"guided timing skipped: {type(e).__name__}: {e}")
    # training throughput (batch 64, 1 thread as in the shipped run)
    torch.set_num_threads(a.train_threads)
    scenes = [scene] * 64
    arr = md.featurize_all(scenes)
    gen = torch.Generator().manual_seed(0)
    opt = torch.optim.AdamW(net.parameters(), lr=1e-5)
    net.train()

    def train_step():
        b = md.augment(md.batch_from(arr, np.arange(64)), gen)
        loss_, _ = diffusion_loss(net, model.schedule, b, gen)
        opt.zero_grad()
        loss_.backward()
        opt.step()

    ms = _median(train_step, a.train_steps)
    net.eval()
    rows[f"training step, batch 64, {a.train_threads} thread(s)"] = ms
    thr = 64 / (ms / 1e3)
    date = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    rev = code_version()
    load = Path("/proc/loadavg").read_text().split()[0] if Path("/proc/loadavg").is_file() else "?"
    lines = [f"## Speed (`python benchmarks/bench_model.py`), {date}, commit {rev}", "",
             (f"2-core KVM Xeon, 24 GB, no GPU; torch {torch.__version__}, 1 thread (eager); "
             f"scene: {what}; {net.num_parameters() / 1e6:.2f} M parameters; medians of "
             f"{a.repeats} runs; load average at the end {load} (the machine is shared: "
             "contention inflates every figure)."), "", "| stage | median [ms] |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in rows.items()]
    lines += ["", (f"Training throughput: **{thr:.0f} samples/s** (batch 64, {a.train_threads} thread(s), "
              f"augmentation + forward + backward + AdamW).")]
    if not guided_ok:
        lines.append("Guided timing not measured (objectives unavailable).")
    text = "\n".join(lines)
    print(text)
    if a.md:
        write_section(a.md, "speed", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
