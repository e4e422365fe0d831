"""The heuristic TSP method (aerotraj.plan.tsp, method="heuristic", and DFJ's warm start).

Iterated local search (2-opt + Or-opt, double-bridge kicks), plus a Held-Karp 1-tree lower bound
(subgradient optimisation over Prim's algorithm) so the gap is proven. Both are written here in
NumPy: OR-Tools routing with guided local search was tried and stayed above the TSPLIB optima where
this search reaches them (docs/measurements.md, "Planner"). Both stop on counts (kicks, subgradient
steps; aerotraj.plan.tsp_budget), never on the clock, so a seed gives the same tour on any machine.
"""

from __future__ import annotations

import numpy as np

from aerotraj.plan.tsp_budget import TspBudget
from aerotraj.plan.tsp_tours import edges_to_tour, tour_cost


def _local_search(c: np.ndarray, tour) -> list[int]:
    """Best-improvement 2-opt + Or-opt (segments of 1-3 nodes, both orientations) to a local optimum.

    Each step scores every move at once on the tour-ordered cost matrix (NumPy), then applies the best.
    """
    t = np.asarray(tour)
    n = len(t)
    idx = np.arange(n)
    nx = np.roll(idx, -1)
    # What depends on n only, not on the tour: the 2-opt pairs that are no move (scored 0), and per
    # Or-opt segment length the insertion points that are none (j = p, or inside the segment: +inf).
    keep_two = np.triu(np.ones((n, n)), 2)
    keep_two[0, n - 1] = 0.0  # those two edges are adjacent through the wrap
    ors = []
    for L in (1, 2, 3):
        e, p, q = (idx + L - 1) % n, (idx - 1) % n, (idx + L) % n
        no_move = np.where((idx[None, :] - p[:, None]) % n <= L, np.inf, 0.0)
        ors.append((L, e, p, q, no_move, ((idx, e),) if L == 1 else ((idx, e), (e, idx))))  # 1 node reversed is itself
    while True:
        D = c[np.ix_(t, t)]
        DT, Dn = np.ascontiguousarray(D.T), D[:, nx]
        edge = D[idx, nx]  # cost of the edge from position k to k+1
        # 2-opt: edges (i, i+1), (j, j+1) become (i, j), (i+1, j+1), reversing positions i+1..j.
        two = (D + Dn[nx] - edge[:, None] - edge[None, :]) * keep_two
        i, j = np.unravel_index(np.argmin(two), two.shape)
        best, move = two[i, j], ("2opt", i, j, 0, False)
        # Or-opt: cut the segment at positions s..s+L-1 out and insert it between positions j and j+1.
        for L, e, p, q, no_move, orients in ors:
            removed = D[p, idx] + D[e, q] - D[p, q]
            for first, last in orients:
                delta = DT[first] + Dn[last] - edge[None, :] - removed[:, None] + no_move
                a, b = np.unravel_index(np.argmin(delta), delta.shape)
                if delta[a, b] < best:
                    best, move = delta[a, b], ("or", a, b, L, first is e)
        if best > -1e-9 * max(1.0, float(edge.max())):
            return t.tolist()
        kind, a, b, L, reverse = move
        if kind == "2opt":
            t[a + 1 : b + 1] = t[a + 1 : b + 1][::-1].copy()
        else:
            pos = (a + np.arange(L)) % n
            seg = t[pos][::-1] if reverse else t[pos]
            after = t[b]
            rest = np.delete(t, pos)
            k = int(np.flatnonzero(rest == after)[0]) + 1
            t = np.concatenate([rest[:k], seg, rest[k:]])


def _nearest_neighbour(c: np.ndarray) -> list[int]:
    n = len(c)
    seen = np.zeros(n, dtype=bool)
    order = [0]
    seen[0] = True
    for _ in range(n - 1):
        row = np.where(seen, np.inf, c[order[-1]])
        nxt = int(np.argmin(row))
        order.append(nxt)
        seen[nxt] = True
    return order


def _ils_tour(c: np.ndarray, kicks: int, stall: int, seed: int) -> tuple[list[int], str, int]:
    """Iterated local search: 2-opt + Or-opt, double-bridge kicks, keep the kick when not worse.

    Stops after `kicks` kicks or `stall` kicks in a row without a shorter tour. Returns (tour, the
    budget that stopped it: "kicks" or "stall", kicks made).
    """
    rng = np.random.default_rng(seed)
    n = len(c)
    tour = _local_search(c, _nearest_neighbour(c))
    best = tour_cost(c, tour)
    if n < 8:
        return tour, "kicks", 0
    since = 0
    for made in range(kicks):
        if since >= stall:
            return tour, "stall", made
        a, b, e = np.sort(rng.choice(np.arange(1, n), 3, replace=False))
        cand = _local_search(c, tour[:a] + tour[b:e] + tour[a:b] + tour[e:])
        value = tour_cost(c, cand)
        since = 0 if value < best - 1e-9 else since + 1
        if value <= best:
            tour, best = cand, value
    return tour, "kicks", kicks


def _one_tree(w: np.ndarray) -> tuple[float, np.ndarray, np.ndarray | None]:
    """Minimum 1-tree: Prim's MST on nodes 1..n-1 plus the two cheapest edges at node 0.

    Returns (cost, degrees, tour) where tour is the node order when the 1-tree is a Hamiltonian cycle.
    """
    n = len(w)
    deg = np.zeros(n, dtype=int)
    in_tree = np.zeros(n, dtype=bool)
    in_tree[0] = in_tree[1] = True
    key = w[1].copy()
    parent = np.ones(n, dtype=int)
    key[in_tree] = np.inf
    cost = 0.0
    edges = []
    for _ in range(n - 2):
        v = int(np.argmin(key))
        cost += key[v]
        u = parent[v]
        edges.append((u, v))
        deg[u] += 1
        deg[v] += 1
        in_tree[v] = True
        key[v] = np.inf
        closer = (~in_tree) & (w[v] < key)
        key[closer] = w[v][closer]
        parent[closer] = v
    a, b = np.argsort(w[0, 1:])[:2] + 1
    cost += w[0, a] + w[0, b]
    edges += [(0, a), (0, b)]
    deg[0] = 2
    deg[a] += 1
    deg[b] += 1
    tour = edges_to_tour(n, edges) if np.all(deg == 2) else None
    return float(cost), deg, tour


def held_karp_bound(c: np.ndarray, upper: float, steps: int) -> tuple[float, list[int] | None, int]:
    """Held-Karp 1-tree bound with subgradient optimisation (Held & Karp 1971, Polyak steps), at most
    `steps` 1-trees.

    Returns (bound, tour, steps taken) where tour is set when a 1-tree is a tour (then the bound is tight).
    """
    n = len(c)
    pi = np.zeros(n)
    best = -np.inf
    alpha, stall = 2.0, 0
    for step in range(1, steps + 1):
        w = c + pi[:, None] + pi[None, :]
        cost, deg, tour = _one_tree(w)
        value = cost - 2.0 * pi.sum()
        if tour is not None:
            return value, tour, step
        if value > best + 1e-9:
            best, stall = value, 0
        else:
            stall += 1
            if stall >= 10:
                alpha, stall = alpha / 2.0, 0
        g = deg - 2
        if alpha < 1e-4 or upper - value <= 1e-9:
            break
        pi += alpha * (upper - value) / float(g @ g) * g
    return float(best), None, step


def heuristic_tour(c: np.ndarray, budget: TspBudget, strong: bool, seed: int) -> tuple[list[int], str, int]:
    """The search's tour, the budget that stopped it and the kicks made: `strong` (the heuristic
    method) gets more kicks than a DFJ warm start (HiGHS improves the tour too, but a tight tour
    matters: it drives the reduced-cost fixing)."""
    kicks, stall = budget.ils(len(c), strong)
    return _ils_tour(c, kicks, stall, seed)
