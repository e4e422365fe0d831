"""The cell graph of one sub-graph (roof or sides) and the planner's objective.

Nodes: node 0 is the fixed origin (loop-closure point), nodes 1..N the cells' waypoints (cell
centre refolded to 3D at the stand-off). Edges: the 8-neighbourhood (or 4) of each cell in its
chart's grid, cells of different charts whose surface centres are within one cell diagonal (edges
across face boundaries: wall corners, ridges, hips), and the origin to its nearest cells. Each edge
carries the 3D length of its *safe* path (the straight segment, or the detour that keeps the
clearance; see clearance.SafeConnector; a pair with neither gets no edge, `link_graph`) and p_ij = 1 when the motion leaves the scan plane
(not the parallel orientation). The TSP runs on the metric closure (all-pairs shortest paths,
scipy.sparse.csgraph) of `Objective.cost`; a tour step between non-neighbours flies the
shortest path through the graph, so every flown leg is one of the checked safe edges.

We use 3D safe-path lengths, not the paper's 2D distances in the unfolded plane, because the 3D
flight length is what the drone flies (the unfolded distance ignores the corner detours and the
climbs between faces).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from aerotraj.plan.clearance import SafeConnector
from aerotraj.plan.unfold import Cell, Chart

LINK_TRIES = 8  # reached nodes a part of the graph the origin does not reach is tried against

PARALLEL_SIN = np.sin(np.radians(10.0))  # motion within 10 deg of the scan plane counts as parallel


@dataclass(frozen=True)
class Objective:
    """Paper eq. (1): tour length + lambda * number of non-parallel edges (lambda in metres)."""

    parallel_penalty: float = 5.0

    def cost(self, length, non_parallel):
        return np.asarray(length, float) + self.parallel_penalty * np.asarray(non_parallel, float)

    def evaluate(self, lengths, non_parallel) -> dict:
        length = float(np.sum(lengths))
        count = int(np.sum(non_parallel))
        return {"length": length, "non_parallel_edges": count, "value": length + self.parallel_penalty * count}


def non_parallel(direction, spin_axis) -> bool:
    d = np.asarray(direction, float)
    n = np.linalg.norm(d)
    return bool(n > 1e-9 and abs(d @ spin_axis) / n > PARALLEL_SIN)


@dataclass
class CellGraph:
    surface: str
    spin_axis: np.ndarray
    charts: list[Chart]
    cells: list[Cell]
    points: np.ndarray  # (N+1, 3): node 0 the origin, then each cell's waypoint
    surface_points: np.ndarray  # (N, 3) cell centres on the faces
    edges: dict = field(default_factory=dict)  # (i, j) i<j -> (via points (K,3), length, p_ij)
    cost: np.ndarray | None = None  # (N+1, N+1) metric closure of Objective.cost
    predecessors: np.ndarray | None = None
    unreachable: list[Cell] = field(default_factory=list)  # cells whose waypoint cannot keep the clearance
    viewpoints: int = 0  # of the cells, those added for surface the building hides (occlusion.gap_viewpoints), last
    hidden: int = 0  # samples of the faces still hidden from every waypoint at the target density

    @property
    def n_nodes(self) -> int:
        return len(self.points)

    def leg(self, i: int, j: int) -> np.ndarray:
        """Via points from node i to node j along an edge (exclusive of both ends)."""
        via = self.edges[(min(i, j), max(i, j))][0]
        return via if i < j else via[::-1]

    def path(self, i: int, j: int) -> list[int]:
        """Nodes of the shortest path i -> j (both included)."""
        out = [j]
        while out[-1] != i:
            out.append(int(self.predecessors[i, out[-1]]))
        return out[::-1]

    def summary(self) -> dict:
        return {"nodes": self.n_nodes, "cells": len(self.cells), "edges": len(self.edges), "charts": len(self.charts)}


def neighbour_pairs(cells: list[Cell], surface_points: np.ndarray, neighbourhood: int = 8) -> list[tuple[int, int]]:
    """Cell index pairs: grid neighbours within a chart (cells of one level: quarters with quarters), and
    near cells across chart boundaries."""
    from scipy.spatial import cKDTree

    step = ((1, 0), (0, 1), (1, 1), (1, -1)) if neighbourhood == 8 else ((1, 0), (0, 1))
    index = {(c.chart, c.level, c.i, c.j): k for k, c in enumerate(cells)}
    pairs = set()
    for k, c in enumerate(cells):
        for di, dj in step:
            m = index.get((c.chart, c.level, c.i + di, c.j + dj))
            if m is not None:
                pairs.add((min(k, m), max(k, m)))
    diag = max(float(np.hypot(*c.size)) for c in cells)
    for k, m in cKDTree(surface_points).query_pairs(1.05 * diag):
        if cells[k].chart != cells[m].chart:
            pairs.add((k, m))
    return sorted(pairs)


def close_graph(graph: CellGraph, objective: Objective) -> None:
    """All-pairs shortest paths of the edge costs (the TSP's distance matrix)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import shortest_path

    n = graph.n_nodes
    ij = np.array(list(graph.edges.keys()), dtype=int)
    w = np.array([objective.cost(length, p) for _, length, p in graph.edges.values()])
    m = coo_matrix((np.concatenate([w, w]), (np.concatenate([ij[:, 0], ij[:, 1]]), np.concatenate([ij[:, 1], ij[:, 0]]))), shape=(n, n))
    graph.cost, graph.predecessors = shortest_path(m.tocsr(), method="D", directed=False, return_predecessors=True)


def link_graph(g: CellGraph, pairs: list, connector: SafeConnector, objective: Objective) -> list[int]:
    """Join the node `pairs` by safe paths (a pair with none gets no edge: the graph goes round it)
    and close the graph; a part of it the origin does not reach gets a link to the origin, else to
    one of the LINK_TRIES reached nodes nearest to it. Returns the nodes no safe path joins."""
    tried, dead = set(), set()
    while True:
        pairs = [p for p in dict.fromkeys(pairs) if p not in tried]
        tried.update(pairs)
        if pairs:
            P = np.array(pairs)
            ok = connector.segments_ok(g.points[P[:, 0]], g.points[P[:, 1]])
            bent = np.flatnonzero(~ok)
            detours = dict(zip(bent.tolist(), connector.find_many(g.points[P[bent, 0]], g.points[P[bent, 1]])))
            for n, (i, j) in enumerate(pairs):
                via = np.zeros((0, 3)) if ok[n] else detours[n]
                if via is None:
                    continue
                legs = np.diff(np.vstack([g.points[i], via, g.points[j]]), axis=0)
                p = 0 if i == 0 else int(any(non_parallel(d, g.spin_axis) for d in legs))
                g.edges[(i, j)] = (via, float(np.linalg.norm(legs, axis=1).sum()), p)
            close_graph(g, objective)
        reached = np.isfinite(g.cost[0])
        lost = [int(k) for k in np.flatnonzero(~reached) if k not in dead]
        if not lost:
            return sorted(dead)
        k = lost[0]
        near = np.flatnonzero(reached)
        near = near[np.argsort(np.linalg.norm(g.points[near] - g.points[k], axis=1), kind="stable")]
        pairs = [(int(min(k, m)), int(max(k, m))) for m in [0, *[m for m in near if m][:LINK_TRIES]]]
        if all(p in tried for p in pairs):  # its part cannot be joined: out of reach
            dead.update(int(m) for m in np.flatnonzero(np.isfinite(g.cost[k])))


def without(g: CellGraph, lost: list[int], objective: Objective) -> CellGraph:
    """The graph without the nodes `lost` (their cells moved to `unreachable`), closed again."""
    keep = np.array([k for k in range(g.n_nodes) if k not in set(lost)])
    new = {int(old): n for n, old in enumerate(keep)}
    cells = [g.cells[k - 1] for k in keep[1:]]
    n_view = sum(1 for k in keep[1:] if k - 1 >= len(g.cells) - g.viewpoints)
    out = CellGraph(g.surface, g.spin_axis, g.charts, cells, g.points[keep], g.surface_points[keep[1:] - 1],
                    unreachable=g.unreachable + [g.cells[k - 1] for k in lost], viewpoints=n_view, hidden=g.hidden)
    out.edges = {(new[i], new[j]): e for (i, j), e in g.edges.items() if i in new and j in new}
    close_graph(out, objective)
    return out
