"""Tour arithmetic shared by the TSP solvers (aerotraj.plan.tsp): a closed tour's cost, when a
bound proves it optimal, and an edge list read back as a node order."""

from __future__ import annotations

import numpy as np

EPS = 1e-6


def tour_cost(c: np.ndarray, order) -> float:
    """Sum of `c` along the closed tour `order` (back to its first node)."""
    o = np.asarray(order)
    return float(c[o, np.roll(o, -1)].sum())


def proven(objective: float, bound: float) -> bool:
    """The bound proves the objective optimal (within HiGHS's mip_abs_gap, or a relative 1e-9)."""
    return objective - bound <= max(1e-6, 1e-9 * objective)


def is_integral(c: np.ndarray) -> bool:
    """Every cost a whole number (then a bound can be rounded up)."""
    return bool(np.all(c == np.round(c)))


def edges_to_tour(n: int, edges) -> list[int] | None:
    """Node order of a single Hamiltonian cycle given as an edge list, else None."""
    adj = [[] for _ in range(n)]
    for u, v in edges:
        adj[int(u)].append(int(v))
        adj[int(v)].append(int(u))
    if any(len(a) != 2 for a in adj):
        return None
    order, prev, cur = [0], -1, 0
    while True:
        nxt = adj[cur][0] if adj[cur][0] != prev else adj[cur][1]
        if nxt == 0:
            break
        order.append(nxt)
        prev, cur = cur, nxt
        if len(order) > n:
            return None
    return order if len(order) == n else None
