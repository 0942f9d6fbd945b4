"""``diffusearch render``: PNG and animated GIF of a closed-loop run (matplotlib + pillow).

Either an existing rollout (``--rollout out/x.npz``) or a scenario simulated on the spot
(``--scenario NAME --planner idm --agents log [--split val --data PATH]``). Frames are drawn
with :func:`diffusearch.viz.plot_scene` around the ego: the agents and ego at step t, the
driven path so far, the plan of step t and the expert (logged) path.

    diffusearch render --rollout out/bench/rollouts/idm__log__X__0.npz --out out/x.gif
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import numpy as np

from diffusearch.data import load_scenes
from diffusearch.sim import load_rollout, save_rollout, simulate
from diffusearch.rows import make_planner
from diffusearch.sim.simulator import rollout_scene
from diffusearch.synthetic import SCENARIO_KINDS, make_scenario, suite
from diffusearch.types import Rollout


def draw_frame(rollout: Rollout, t: int, radius_m: float = 50.0, dpi: int = 80,
               figsize=(6.0, 6.0)):
    """One frame (PIL RGB image) of ``rollout`` at step ``t``."""
    import matplotlib  # lazy: matplotlib and PIL load only when a frame is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from diffusearch.viz import plot_scene

    scene = rollout_scene(rollout, t)
    trajs = {"driven": rollout.ego[: t + 1], "expert": rollout.expert[rollout.expert_valid]}
    if rollout.plans is not None:
        trajs["plan"] = np.asarray(rollout.plans[t])
    fig, ax = plt.subplots(figsize=figsize, dpi=dpi)
    info = rollout.info
    title = (f"{rollout.scene_name} | {info.get('planner', '?')} | agents={info.get('agents', '?')}"
             f" | t={t * rollout.dt_s:4.1f} s | v={rollout.ego[t, 3]:4.1f} m/s")
    plot_scene(ax, scene, t=t, trajectories=trajs, radius_m=radius_m, show_future=False,
               title=title)
    ax.title.set_fontsize(8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    buf.seek(0)
    return Image.open(buf).convert("RGB")


def render(rollout: Rollout, out: str | Path, every: int = 2, radius_m: float = 50.0,
           frame: int | None = None) -> list[Path]:
    """Write ``out``: a GIF (every ``every``-th step, real time) plus a PNG of the last frame
    beside it, or only a PNG (``out`` ending in .png; step ``frame``, default the last).

    Returns:
        The written paths.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    n = rollout.ego.shape[0]
    last = n - 1 if frame is None else int(np.clip(frame, 0, n - 1))
    if out.suffix.lower() == ".png":
        draw_frame(rollout, last, radius_m).save(out)
        return [out]
    if out.suffix.lower() != ".gif":
        raise ValueError(f"--out {out}: expected a .gif or .png file")
    steps = list(range(0, n, max(int(every), 1)))
    if steps[-1] != n - 1:
        steps.append(n - 1)
    frames = [draw_frame(rollout, t, radius_m) for t in steps]
    ms = int(round(1000 * rollout.dt_s * max(int(every), 1)))
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=ms, loop=0,
                   optimize=False)
    png = out.with_suffix(".png")
    frames[-1].save(png) if frame is None else draw_frame(rollout, last, radius_m).save(png)
    return [out, png]


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--rollout", help="a saved rollout (.npz/.json or stem)")
    src.add_argument("--scenario", help="scene name to simulate (see --split)")
    p.add_argument("--planner", default="idm", help="planner row for --scenario")
    p.add_argument("--agents", default="log", help="log | idm, for --scenario")
    p.add_argument("--split", default="synthetic", help="val | train | synthetic, for --scenario")
    p.add_argument("--data", default=None)
    p.add_argument("--duration", type=float, default=15.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--every", type=int, default=2, help="GIF: draw every N-th step")
    p.add_argument("--frame", type=int, default=None, help="PNG: step to draw (default last)")
    p.add_argument("--radius", type=float, default=50.0, help="view radius [m]")
    p.add_argument("--save-rollout", default=None, help="also save the simulated rollout here")
    p.add_argument("--out", required=True, help="out/x.gif (GIF + PNG) or out/x.png")


def _find_scene(name: str, split: str, data):
    if split == "synthetic":
        for s in suite(64):
            if s.name == name:
                return s
        kind, _, seed = name.partition(":")
        if kind in SCENARIO_KINDS:
            return make_scenario(kind, int(seed or 0))
        raise SystemExit(f"--scenario {name!r}: not a synthetic scene (kinds: {SCENARIO_KINDS})")

    for s in load_scenes(split=split, data_dir=data, future_steps=80, max_future_steps=230):
        if s.name == name:
            return s
    raise SystemExit(f"--scenario {name!r}: no such scene in split {split!r}")


def run(args: argparse.Namespace) -> int:
    if args.rollout:
        ro = load_rollout(args.rollout)
    else:
        scene = _find_scene(args.scenario, args.split, args.data)
        ro = simulate(scene, make_planner(args.planner), agents=args.agents,
                      duration_s=args.duration, seed=args.seed, planner_name=args.planner)
        if args.save_rollout:
            save_rollout(ro, args.save_rollout)
    paths = render(ro, args.out, every=args.every, radius_m=args.radius, frame=args.frame)
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0
