"""``diffusearch render-synthetic``: draw synthetic scenarios to PNG.

Examples:
    diffusearch render-synthetic --kind cut_in --seed 0 --out out/cut_in.png
    diffusearch render-synthetic --all --seed 0 --out out/synthetic_all.png
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from diffusearch.synthetic import DENSITIES, KIND_NOTES, SCENARIO_KINDS, make_scenario
from diffusearch.synthetic.checks import constant_velocity_future
from diffusearch.viz import plot_scene


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--kind", choices=SCENARIO_KINDS, default="cut_in")
    parser.add_argument("--all", action="store_true", help="a grid with every kind")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--density", choices=DENSITIES, default="medium")
    parser.add_argument("--time", type=float, default=None,
                        help="seconds after the current step to draw (default 0)")
    parser.add_argument("--radius", type=float, default=60.0, help="half view width [m]")
    parser.add_argument("--no-cv", action="store_true", help="omit the constant-velocity line")
    parser.add_argument("--frame", choices=("ego", "map"), default="ego",
                        help="ego: ego at the origin heading right (default); map: map frame")
    parser.add_argument("--out", type=Path, default=Path("out/synthetic.png"))


def run(args: argparse.Namespace) -> int:
    import matplotlib.pyplot as plt  # here: after diffusearch.viz has chosen the Agg backend

    kinds = SCENARIO_KINDS if args.all else (args.kind,)
    cols = 3 if len(kinds) > 1 else 1
    rows = -(-len(kinds) // cols)
    ratio = 0.5 if args.frame == "ego" else 1.0
    fig, axes = plt.subplots(rows, cols, figsize=(6.4 * cols, 6.4 * ratio * rows + 0.6),
                             squeeze=False)
    for ax in axes.ravel()[len(kinds):]:
        ax.axis("off")
    for ax, kind in zip(axes.ravel(), kinds):
        scene = make_scenario(kind, args.seed, args.density)
        t = scene.current + (0 if args.time is None else int(round(args.time / scene.dt_s)))
        shown = dataclasses.replace(scene, current=t)  # CV from the state that is drawn
        trajs = {} if args.no_cv else {"constant velocity": constant_velocity_future(shown)}
        plot_scene(ax, scene, t=t, trajectories=trajs, radius_m=args.radius, frame=args.frame,
                   height_ratio=ratio)
        ax.set_title(f"{scene.name}: {KIND_NOTES[kind]}", fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0
