"""Matplotlib drawing of scenes and trajectories (Agg backend; no display needed)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402

from diffusearch.geometry import box_corners  # noqa: E402
from diffusearch.types import AgentType, Scene  # noqa: E402

_AGENT_COLORS = {AgentType.CAR: "#4c72b0", AgentType.TRUCK: "#55a868", AgentType.BUS: "#55a868",
                 AgentType.MOTORCYCLE: "#8172b2", AgentType.BICYCLE: "#8172b2",
                 AgentType.PEDESTRIAN: "#dd8452", AgentType.STATIC: "#7f7f7f"}
_TRAJ_COLORS = ["#d62728", "#2ca02c", "#9467bd", "#17becf", "#bcbd22", "#e377c2", "#8c564b"]


def _polys(geom):
    return list(geom.geoms) if hasattr(geom, "geoms") else [geom]


def plot_scene(ax, scene: Scene, t: int | None = None,
               trajectories: dict[str, np.ndarray] | None = None, radius_m: float = 60.0,
               show_future: bool = True, title: str | None = None):
    """Draw lanes, the drivable area, agent boxes, the ego and labelled trajectories.

    Args:
        ax: a matplotlib Axes.
        scene: the scene.
        t: time column to draw the boxes at (default: ``scene.current``).
        trajectories: {label: [T, >=2] map-frame positions} drawn as lines (e.g. plans).
        radius_m: half the side of the square view around the ego [m].
        show_future: draw the agents' and the expert's recorded futures as faint lines.
        title: axes title (default: the scene name).
    Returns:
        The Axes.
    """
    t = scene.current if t is None else int(t)
    ex, ey = scene.ego.x[0, t], scene.ego.y[0, t]
    # drivable area and lanes
    for poly in _polys(scene.map.drivable_area):
        xs, ys = poly.exterior.xy
        ax.fill(xs, ys, color="#e9e9e9", zorder=0, lw=0)
        for hole in poly.interiors:
            hx, hy = hole.xy
            ax.fill(hx, hy, color="white", zorder=0, lw=0)
    view = np.array([ex - 1.5 * radius_m, ex + 1.5 * radius_m, ey - 1.5 * radius_m, ey + 1.5 * radius_m])
    route = set(scene.route)
    for lane in scene.map.lanes.values():
        c = lane.centerline
        if (c[:, 0].max() < view[0] or c[:, 0].min() > view[1] or c[:, 1].max() < view[2]
                or c[:, 1].min() > view[3]):
            continue
        for b in (lane.left, lane.right):
            ax.plot(b[:, 0], b[:, 1], color="#9a9a9a", lw=0.6, zorder=1)
        ax.plot(c[:, 0], c[:, 1], color="#c0c0ff" if lane.id in route else "#d0d0d0",
                lw=1.2 if lane.id in route else 0.6, ls="--", zorder=1)
    # agents
    ag = scene.agents
    for i in range(ag.num_agents):
        if not ag.valid[i, t]:
            continue
        kind = AgentType(int(ag.agent_type[i]))
        col = _AGENT_COLORS.get(kind, "#4c72b0")
        if show_future:
            fut = slice(t, None)
            v = ag.valid[i, fut]
            ax.plot(ag.x[i, fut][v], ag.y[i, fut][v], color=col, lw=0.6, alpha=0.35, zorder=2)
        _box(ax, ag.boxes()[i, t], col, zorder=3)
    # ego, expert and extra trajectories
    if show_future:
        fut = slice(t, None)
        v = scene.ego.valid[0, fut]
        ax.plot(scene.ego.x[0, fut][v], scene.ego.y[0, fut][v], color="black", lw=1.0, alpha=0.5,
                ls=":", zorder=4, label="expert")
    for k, (label, traj) in enumerate((trajectories or {}).items()):
        traj = np.asarray(traj)
        ax.plot(traj[:, 0], traj[:, 1], color=_TRAJ_COLORS[k % len(_TRAJ_COLORS)], lw=1.8,
                zorder=5, label=label)
    _box(ax, scene.ego.boxes()[0, t], "#d62728", zorder=6, edge="black")
    ax.set_xlim(ex - radius_m, ex + radius_m)
    ax.set_ylim(ey - radius_m, ey + radius_m)
    ax.set_aspect("equal")
    ax.set_title(title if title is not None else f"{scene.name}  (t = {t * scene.dt_s:.1f} s)",
                 fontsize=9)
    ax.tick_params(labelsize=7)
    if show_future or trajectories:
        ax.legend(loc="upper left", fontsize=7, framealpha=0.8)
    return ax


def _box(ax, box, color, zorder, edge=None):
    c = box_corners(np.asarray(box))
    ax.fill(c[:, 0], c[:, 1], color=color, alpha=0.9, zorder=zorder, ec=edge or color, lw=0.8)
    front = 0.5 * (c[0] + c[3])
    ax.plot([box[0], front[0]], [box[1], front[1]], color="white", lw=0.8, zorder=zorder + 0.1)
