"""Pictures of plans (matplotlib, Agg): the unfolded meshes with the tour, and the folded 3D path
with the points where the LiDAR mount changes (each tour's first waypoint, its gimbal angles)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aerotraj.plan.mount import mount_angles

_COLOURS = {"sides": "tab:blue", "roof": "tab:orange", "recon": "tab:green"}


def _unfolded(ax, graph, tour_order, title):
    from matplotlib.patches import Polygon

    for c in graph.charts:
        ax.add_patch(Polygon(c.to_picture(c.polygon), closed=True, fc="0.9", ec="0.3", lw=0.8))
    for bad, cell in [(False, c) for c in graph.cells] + [(True, c) for c in graph.unreachable]:
        ch = graph.charts[cell.chart]
        corner = cell.uv - np.array(cell.size) / 2
        quad = ch.to_picture([corner, corner + [cell.size[0], 0], corner + cell.size, corner + [0, cell.size[1]]])
        ax.add_patch(Polygon(quad, closed=True, fill=bad, fc="tab:red" if bad else "none", alpha=0.4 if bad else 1, ec="0.6", lw=0.4))
    centres = np.array([graph.charts[c.chart].to_picture(c.uv)[0] for c in graph.cells])
    order = [k - 1 for k in tour_order if k > 0]
    ax.plot(centres[order, 0], centres[order, 1], "-o", ms=3, lw=1.2, color=_COLOURS.get(graph.surface, "k"))
    ax.plot(*centres[order[0]], "g^", ms=8, label="first cell")
    ax.set_aspect("equal")
    ax.autoscale()
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("unfolded u (m)")


def _folded(ax, plan, building):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    if building is not None:
        faces = building.faces()
        ax.add_collection3d(Poly3DCollection([f.polygon for f in faces], facecolors=["0.75" if f.kind == "wall" else "0.55" for f in faces],
                                             edgecolors="0.3", linewidths=0.4, alpha=0.6))
    for t in plan.tours:
        w = plan.waypoints[t.first : t.last + 1]
        ax.plot(w[:, 0], w[:, 1], w[:, 2], lw=1.2, color=_COLOURS.get(t.surface, "k"), label=t.name)
    o = np.asarray(plan.origin)
    ax.scatter([o[0]], [o[1]], [o[2]], marker="x", color="k", s=40, label="origin")
    _mount_changes(ax, plan)
    lo, hi = plan.waypoints.min(axis=0), plan.waypoints.max(axis=0)
    span = (hi - lo).max() / 2
    mid = (hi + lo) / 2
    ax.set_xlim(mid[0] - span, mid[0] + span)
    ax.set_ylim(mid[1] - span, mid[1] + span)
    ax.set_zlim(max(0.0, mid[2] - span), mid[2] + span)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.legend(fontsize=7, loc="upper left")


def _mount_changes(ax, plan):
    """A diamond where each tour sets its mount, labelled with the angles in the legend (growing, so
    the changes at one point, the origin, stay apart)."""
    for k, t in enumerate(plan.tours):
        a, p = mount_angles(t, plan.yaw), plan.waypoints[t.first]
        ax.scatter([p[0]], [p[1]], [p[2]], marker="D", s=60 + 60 * k, facecolors="none", edgecolors=_COLOURS.get(t.surface, "k"), linewidths=1.5,
                   label=f"mount for {t.name}: pitch {a.pitch:g}°, yaw {a.yaw:g}°" + (f", roll {a.roll:g}°" if a.roll else ""))


def plot_collection(run, building, path) -> Path:
    """`run` is a collection.CollectionRun: one unfolded panel per sub-graph, then the 3D path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(run.graphs)
    fig = plt.figure(figsize=(6 * (n + 1), 5.5))
    for k, (g, tour) in enumerate(zip(run.graphs, run.tours)):
        ax = fig.add_subplot(1, n + 1, k + 1)
        m = run.plan.meta["tours"][g.surface]
        _unfolded(ax, g, tour.order, f"{g.surface}: {m['cells']} cells, tour {m['length_m']:.0f} m, gap {tour.gap:.2%}")
    ax = fig.add_subplot(1, n + 1, n + 1, projection="3d")
    _folded(ax, run.plan, building)
    ax.set_title(f"{building.name}: {run.plan.length:.0f} m, {run.plan.duration:.0f} s", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_plan(plan, path, buildings=(), area=None) -> Path:
    """Top view and 3D view of any plan (recon, baseline) over its buildings / area."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 5.5))
    ax = fig.add_subplot(1, 2, 1)
    if area is not None:
        ax.fill(*np.asarray(area.exterior.coords).T, fc="0.95", ec="0.5")
    for b in buildings:
        ax.fill(*np.vstack([b.footprint, b.footprint[:1]]).T, fc="0.6", ec="0.3")
    for t in plan.tours:
        w = plan.waypoints[t.first : t.last + 1]
        ax.plot(w[:, 0], w[:, 1], "-", lw=1, color=_COLOURS.get(t.surface, "k"), label=t.name)
    ax.set_aspect("equal")
    ax.legend(fontsize=7)
    ax.set_title(f"{plan.meta.get('kind', 'plan')}: {plan.length:.0f} m, {plan.duration:.0f} s", fontsize=9)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    _folded(ax3, plan, buildings[0] if len(buildings) == 1 else None)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
