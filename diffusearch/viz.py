"""Matplotlib drawing of scenes and trajectories (Agg backend; no display needed)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import shapely  # noqa: E402

from diffusearch import map_index  # noqa: E402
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
               show_future: bool = True, title: str | None = None, frame: str = "map",
               lookahead: float = 0.4, height_ratio: float = 1.0):
    """Draw the drivable area, lanes, the ego's route, agent boxes, the ego and trajectories.

    Args:
        ax: a matplotlib Axes.
        scene: the scene.
        t: time column to draw the boxes at (default: ``scene.current``).
        trajectories: {label: [T, >=2] map-frame positions} drawn as lines (e.g. plans).
        radius_m: half the width of the view [m].
        show_future: draw the agents' recorded futures (faint) and the expert (dashed).
        title: axes title (default: scene name and time).
        frame: "map" (map coordinates) or "ego" (ego at step t at the origin, rotated so that
            its heading at ``scene.current`` points along +x).
        lookahead: shift of the view centre ahead of the ego, as a fraction of ``radius_m``.
        height_ratio: view height / width (1 = square).
    Returns:
        The Axes.
    """
    if frame not in ("map", "ego"):
        raise ValueError(f"plot_scene: frame must be 'map' or 'ego', got {frame!r}")
    t = scene.current if t is None else int(t)
    p0 = np.array([scene.ego.x[0, t], scene.ego.y[0, t]])
    h0 = float(scene.ego.heading[0, scene.current])  # the view keeps the heading of "now"
    if frame == "ego":
        rot = np.array([[np.cos(h0), np.sin(h0)], [-np.sin(h0), np.cos(h0)]])
        tf = lambda xy: (np.asarray(xy, np.float64)[..., :2] - p0) @ rot.T  # noqa: E731
        dh = -h0
        cx, cy = lookahead * radius_m, 0.0
    else:
        tf = lambda xy: np.asarray(xy, np.float64)[..., :2]  # noqa: E731
        dh = 0.0
        cx, cy = p0 + lookahead * radius_m * np.array([np.cos(h0), np.sin(h0)])
    half_w, half_h = radius_m, radius_m * height_ratio
    view = shapely.box(cx - 1.2 * half_w, cy - 1.2 * half_h, cx + 1.2 * half_w, cy + 1.2 * half_h)

    def fill_geom(geom, **kw):
        for poly in _polys(shapely.transform(geom, tf).intersection(view)):
            if poly.is_empty or not hasattr(poly, "exterior"):
                continue
            ax.fill(*poly.exterior.xy, lw=0, **kw)
            for hole in poly.interiors:
                ax.fill(*hole.xy, color="white", lw=0, zorder=kw.get("zorder", 0))

    def box(b, color, zorder, edge=None):
        b = np.asarray(b, np.float64)
        c = box_corners(np.r_[tf(b[:2]), b[2] + dh, b[3:5]])
        ax.fill(c[:, 0], c[:, 1], color=color, alpha=0.9, zorder=zorder, ec=edge or color, lw=0.8)
        front = 0.5 * (c[0] + c[3])
        ctr = c.mean(0)
        ax.plot([ctr[0], front[0]], [ctr[1], front[1]], color="white", lw=0.8, zorder=zorder + 0.1)

    fill_geom(scene.map.drivable_area, color="#e6e6e6", zorder=0)
    polys = map_index.lane_polygons(scene.map)
    for lid in scene.route:  # the ego's route, lightly shaded
        fill_geom(polys[lid], color="#d9e4f7", zorder=0.5)
    for lane in scene.map.lanes.values():
        if not polys[lane.id].intersects(shapely.transform(view, lambda xy: xy)) and frame == "map":
            continue
        for b in (lane.left, lane.right):
            xy = tf(b)
            ax.plot(xy[:, 0], xy[:, 1], color="#a0a0a0", lw=0.6, zorder=1)
        xy = tf(lane.centerline)
        ax.plot(xy[:, 0], xy[:, 1], color="#bdbdbd", lw=0.5, ls=(0, (4, 6)), zorder=1)
    ag = scene.agents
    boxes = ag.boxes()
    ped_label: str | None = "pedestrian"
    for i in range(ag.num_agents):
        if not ag.valid[i, t]:
            continue
        kind = AgentType(int(ag.agent_type[i]))
        col = _AGENT_COLORS.get(kind, "#4c72b0")
        if show_future:
            v = ag.valid[i, t:]
            fut = tf(np.stack([ag.x[i, t:][v], ag.y[i, t:][v]], -1))
            ax.plot(fut[:, 0], fut[:, 1], color=col, lw=0.6, alpha=0.35, zorder=2)
        if kind == AgentType.PEDESTRIAN:  # a 0.6 m box is invisible at this scale
            xy = tf(boxes[i, t, :2])
            ax.scatter([xy[0]], [xy[1]], s=40, color=col, edgecolor="black", lw=0.6, zorder=3.5,
                       label=ped_label)
            ped_label = None
        else:
            box(boxes[i, t], col, zorder=3)
    if show_future:
        v = scene.ego.valid[0, t:]
        fut = tf(np.stack([scene.ego.x[0, t:][v], scene.ego.y[0, t:][v]], -1))
        ax.plot(fut[:, 0], fut[:, 1], color="black", lw=1.3, ls="--", zorder=4, label="expert")
    for k, (label, traj) in enumerate((trajectories or {}).items()):
        xy = tf(np.asarray(traj))
        ax.plot(xy[:, 0], xy[:, 1], color=_TRAJ_COLORS[k % len(_TRAJ_COLORS)], lw=1.8, zorder=5,
                label=label, alpha=0.85)
    box(scene.ego.boxes()[0, t], "#d62728", zorder=6, edge="black")
    ax.fill([], [], color="#d62728", label="ego")
    ax.fill([], [], color=_AGENT_COLORS[AgentType.CAR], label="car")
    ax.fill([], [], color=_AGENT_COLORS[AgentType.TRUCK], label="truck")
    ax.set_xlim(cx - half_w, cx + half_w)
    ax.set_ylim(cy - half_h, cy + half_h)
    ax.set_aspect("equal")
    ax.set_title(title if title is not None else f"{scene.name}  (t = {t * scene.dt_s:.1f} s)",
                 fontsize=9)
    ax.tick_params(labelsize=7)
    if frame == "ego":
        ax.set_xlabel("ahead [m]", fontsize=7)
        ax.set_ylabel("left [m]", fontsize=7)
    ax.legend(loc="upper left", fontsize=6.5, framealpha=0.85, ncol=3)
    return ax
