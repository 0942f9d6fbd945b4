"""GIF and PNG of a solved planning problem: the drive, the plan, the route and the goal region."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import shapely

from diffusearch.commonroad_io.problem import Problem
from diffusearch.geometry import box_corners
from diffusearch.sim.simulator import rollout_scene
from diffusearch.types import Rollout

GOAL_FACE, GOAL_EDGE = "#ffbf00", "#b8860b"


def draw_frame(rollout: Rollout, prob: Problem, t: int, radius_m: float = 40.0, dpi: int = 80,
               view: tuple[float, float, float, float] | None = None,
               ghosts_every_s: float | None = None):
    """One frame (PIL RGB image) at step ``t``: :func:`diffusearch.viz.plot_scene` around the
    ego plus the goal region (hatched) and the route to the goal.

    Args:
        view: (centre x, centre y, half width, half height) [m] instead of the view around
            the ego of radius ``radius_m``.
        ghosts_every_s: also draw the ego's box every so many seconds of the drive so far.
    """
    import matplotlib  # lazy: matplotlib and PIL load only when a frame is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from diffusearch.viz import plot_scene

    scene = rollout_scene(rollout, t)
    trajs = {"driven": rollout.ego[: t + 1]}
    if rollout.plans is not None:
        trajs["plan"] = np.asarray(rollout.plans[t])
    if len(prob.reference):
        trajs["route to goal"] = prob.reference
    title = (f"{rollout.scene_name} | {rollout.info.get('planner', '?')} | "
             f"t={t * rollout.dt_s:4.1f} s | v={rollout.ego[t, 3]:4.1f} m/s")
    if view is None:
        fig, ax = plt.subplots(figsize=(6.0, 6.0), dpi=dpi)
        plot_scene(ax, scene, t=t, trajectories=trajs, radius_m=radius_m, show_future=False,
                   title=title)
    else:
        cx, cy, hw, hh = view
        fig, ax = plt.subplots(figsize=(9.0, max(9.0 * hh / hw + 1.3, 2.6)), dpi=dpi)
        r = 1.3 * max(hw, hh)  # plot_scene draws a 1.2 r box: cover the view
        p, h = rollout.ego[t, :2], rollout.ego[t, 2]
        ahead = float(np.dot([cx, cy] - p, [np.cos(h), np.sin(h)])) / r
        plot_scene(ax, scene, t=t, trajectories=trajs, radius_m=r, show_future=False,
                   title=title, lookahead=ahead)
        ax.set_xlim(cx - hw, cx + hw)
        ax.set_ylim(cy - hh, cy + hh)
    if ghosts_every_s:
        k = max(int(round(ghosts_every_s / rollout.dt_s)), 1)
        veh = rollout.vehicle
        for j in range(0, t, k):
            c = box_corners(np.r_[rollout.ego[j, :3], veh.length_m, veh.width_m])
            ax.fill(c[:, 0], c[:, 1], facecolor="none", edgecolor="#d62728", lw=0.8,
                    alpha=0.6, zorder=5.5)
    label: str | None = "goal"
    for g in prob.goal_geoms:
        if g is None:
            continue
        for poly in getattr(g, "geoms", [g]):
            if isinstance(poly, shapely.Polygon):
                ax.fill(*poly.exterior.xy, facecolor=GOAL_FACE, alpha=0.35, hatch="//",
                        edgecolor=GOAL_EDGE, lw=1.0, zorder=2.5, label=label)
                label = None
    if view is None:
        ax.legend(loc="upper left", fontsize=6.5, framealpha=0.85, ncol=4)
    else:  # below the axes: a wide view has no free corner
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), fontsize=7, ncol=9,
                  frameon=False)
    ax.title.set_fontsize(8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    buf.seek(0)
    return Image.open(buf).convert("RGB")


def overview(rollout: Rollout, prob: Problem, dpi: int = 100, margin_m: float = 15.0):
    """The whole drive in one picture: the last step, the view fitted to the driven path and
    the goal, the ego's box every second."""
    pts = [rollout.ego[:, :2]]
    pts += [np.asarray(g.exterior.coords) for g in prob.goal_geoms
            if g is not None and hasattr(g, "exterior")]
    xy = np.concatenate(pts, 0)
    lo, hi = xy.min(0) - margin_m, xy.max(0) + margin_m
    hw, hh = 0.5 * (hi - lo)
    hw, hh = max(hw, 25.0, 0.3 * hh), max(hh, 12.0, 0.12 * hw)
    c = 0.5 * (lo + hi)
    return draw_frame(rollout, prob, rollout.ego.shape[0] - 1, dpi=dpi,
                      view=(float(c[0]), float(c[1]), float(hw), float(hh)), ghosts_every_s=1.0)


def render_drive(rollout: Rollout, prob: Problem, out: Path, every: int = 2) -> list[Path]:
    """Write ``out`` (a GIF following the ego, every ``every``-th step, real time) and a PNG
    beside it (:func:`overview`)."""
    out = Path(out)
    n = rollout.ego.shape[0]
    steps = list(range(0, n, max(int(every), 1)))
    if steps[-1] != n - 1:
        steps.append(n - 1)
    frames = [draw_frame(rollout, prob, t) for t in steps]
    ms = int(round(1000 * rollout.dt_s * max(int(every), 1)))
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=ms, loop=0)
    png = out.with_suffix(".png")
    overview(rollout, prob).save(png)
    return [out, png]
