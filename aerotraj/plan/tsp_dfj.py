"""The exact TSP method (aerotraj.plan.tsp, method="dfj"): the symmetric edge formulation (degree 2
per node) with Dantzig-Fulkerson-Johnson subtour cuts added lazily.

LP rounds add subtour cuts (components of the support graph, then exact min cuts by SciPy max
flows) and blossom cuts, then fix edges by reduced cost against the incumbent; MIP rounds are
interrupted as soon as HiGHS finds an integer solution with subtours, which become cuts. Warm
started with the heuristic tour, which stays the answer (with the proven bound) if a work budget
(LP rounds, MIP rounds, branch-and-bound nodes: aerotraj.plan.tsp_budget) ends the search; no
step depends on the clock, so the search is repeatable. HiGHS supplies the LP/MIP solver; the cut
loop is here.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from aerotraj.plan.tsp_budget import TspBudget
from aerotraj.plan.tsp_highs import configured_highs, set_option
from aerotraj.plan.tsp_tours import EPS, edges_to_tour, is_integral, proven, tour_cost

# ----------------------------------------------------------------------------- cuts


def _components(n: int, iu, ju, mask) -> list[np.ndarray]:
    g = coo_matrix((np.ones(int(mask.sum())), (iu[mask], ju[mask])), shape=(n, n))
    k, labels = connected_components(g, directed=False)
    return [np.flatnonzero(labels == i) for i in range(k)] if k > 1 else []


def _cut_rows(h, n, iu, ju, sets) -> None:
    """Add x(delta(S)) >= 2 for each node set S (sparser than x(E(S)) <= |S|-1 for large S)."""
    starts, idx = [], []
    for s in sets:
        inside = np.zeros(n, dtype=bool)
        inside[s] = True
        cols = np.flatnonzero(inside[iu] != inside[ju])
        starts.append(len(idx))
        idx.extend(cols.tolist())
    h.addRows(
        len(sets),
        np.full(len(sets), 2.0),
        np.full(len(sets), np.inf),
        len(idx),
        np.asarray(starts, dtype=np.int32),
        np.asarray(idx, dtype=np.int32),
        np.ones(len(idx)),
    )


def _violated(n, iu, ju, x, s) -> bool:
    """x(delta(S)) < 2 for the node set S."""
    inside = np.zeros(n, dtype=bool)
    inside[s] = True
    return bool(x[inside[iu] != inside[ju]].sum() < 2.0 - EPS)


def _fractional_cuts(n, iu, ju, x) -> list[np.ndarray]:
    """Violated subtour cuts x(delta(S)) < 2: components of the support graph, then components of
    the graph thresholded higher, else exact separation on the support graph with its edges at 1
    shrunk (Padberg & Rinaldi 1990): a max flow from node 0's super-node to every other one (SciPy's
    maximum_flow wants integer capacities, hence the scaling), taking node 0's side of each cut
    below 2.

    Shrinking keeps the separation exact: with every degree at 2, moving v to u's side of a cut
    that splits an edge uv at 1 does not raise the cut, so some minimum cut splits no such edge.
    """
    from scipy.sparse.csgraph import breadth_first_order, maximum_flow

    comps = _components(n, iu, ju, x > EPS)
    if comps:
        return comps
    # Cheap candidates first: components of the support graph thresholded higher.
    found, seen = [], set()
    for level in (0.3, 0.5, 0.7):
        for s in _components(n, iu, ju, x > level):
            if s.tobytes() not in seen and _violated(n, iu, ju, x, s):
                seen.add(s.tobytes())
                found.append(s)
    if found:
        return found
    ones = x >= 1.0 - EPS
    k, label = connected_components(coo_matrix((np.ones(int(ones.sum())), (iu[ones], ju[ones])), shape=(n, n)), directed=False)
    scale = 1e6
    between = (x > EPS) & (label[iu] != label[ju])
    cap = np.round(x[between] * scale).astype(np.int32)
    a, b = label[iu[between]], label[ju[between]]
    graph = coo_matrix((np.concatenate([cap, cap]), (np.concatenate([a, b]), np.concatenate([b, a]))), shape=(k, k)).tocsr()
    source = label[0]
    for t in range(k):
        if t == source:
            continue
        res = maximum_flow(graph, source, t)
        if res.flow_value >= (2.0 - EPS) * scale:
            continue
        residual = (graph - res.flow).tocsr()
        residual.data[residual.data <= 0] = 0
        residual.eliminate_zeros()
        side = np.flatnonzero(np.isin(label, breadth_first_order(residual, source, directed=True, return_predecessors=False)))
        # The scaled capacities are rounded, so a cut at 2 may flow a little less: not violated, and
        # adding it would not move the LP (the cut loop would add it again every round).
        key = side.tobytes()
        if key not in seen and _violated(n, iu, ju, x, side):
            seen.add(key)
            found.append(side)
    return found


def _blossom_cuts(n, iu, ju, x) -> list[tuple[np.ndarray, float]]:
    """Violated blossom (2-matching) inequalities by the odd-component heuristic (Padberg & Hong 1980).

    Handle H: a component of the fractional edges; teeth: the edges at 1 with one end in H. With an
    odd number k >= 3 of disjoint teeth, x(E(H)) + x(teeth) <= |H| + (k - 1) / 2. Returns (columns, rhs).
    """
    frac = (x > EPS) & (x < 1.0 - EPS)
    ones = x >= 1.0 - EPS
    cuts = []
    g = coo_matrix((np.ones(int(frac.sum())), (iu[frac], ju[frac])), shape=(n, n))
    k, labels = connected_components(g, directed=False)
    for comp in range(k):
        inside = labels == comp
        size = int(inside.sum())
        if size < 3:
            continue
        teeth = np.flatnonzero(ones & (inside[iu] != inside[ju]))
        outer = np.where(inside[iu[teeth]], ju[teeth], iu[teeth])
        if len(teeth) < 3 or len(teeth) % 2 == 0 or len(np.unique(outer)) != len(teeth):
            continue
        cols = np.concatenate([np.flatnonzero(inside[iu] & inside[ju]), teeth])
        rhs = size + (len(teeth) - 1) / 2.0
        if x[cols].sum() > rhs + EPS:
            cuts.append((cols, rhs))
    return cuts


def _add_le_rows(h, cuts) -> None:
    starts = np.cumsum([0] + [len(cols) for cols, _ in cuts[:-1]]).astype(np.int32)
    idx = np.concatenate([cols for cols, _ in cuts]).astype(np.int32)
    h.addRows(len(cuts), np.full(len(cuts), -np.inf), np.array([r for _, r in cuts]), len(idx), starts, idx, np.ones(len(idx)))


# ----------------------------------------------------------------------------- the cut loop


def _degree_model(c: np.ndarray, iu: np.ndarray, ju: np.ndarray, mip_nodes: int, seed: int):
    """HiGHS model: columns x_e in [0, 1] over the edges (iu, ju), degree rows sum_{e at v} x_e = 2."""
    n, m = len(c), len(iu)
    h = configured_highs(mip_nodes, seed)
    # Degree rows built column-wise (each edge in two rows).
    h.addCols(m, c[iu, ju], np.zeros(m), np.ones(m), 0, np.zeros(m, dtype=np.int32), np.zeros(0, dtype=np.int32), np.zeros(0))
    inc = coo_matrix((np.ones(2 * m), (np.concatenate([iu, ju]), np.tile(np.arange(m), 2))), shape=(n, m)).tocsr()
    h.addRows(n, np.full(n, 2.0), np.full(n, 2.0), inc.nnz, inc.indptr[:-1].astype(np.int32), inc.indices.astype(np.int32), inc.data)
    return h


def _tour_columns(n: int, m: int, order) -> np.ndarray:
    """The 0/1 edge vector (triu order) of a closed tour, a MIP start."""
    x0 = np.zeros(m)
    o = np.asarray(order)
    lo_end, hi_end = np.minimum(o, np.roll(o, -1)), np.maximum(o, np.roll(o, -1))
    x0[lo_end * n - lo_end * (lo_end + 1) // 2 + (hi_end - lo_end - 1)] = 1.0  # edge (a, b) in triu order
    return x0


class _DfjSearch:
    """One DFJ solve: the HiGHS model over the edges, the incumbent tour, and the work done against
    the budget (`work`: LP rounds, MIP rounds, nodes; `stopped_by`: the budget that ran out)."""

    def __init__(self, c: np.ndarray, start_tour: list[int], budget: TspBudget, seed: int):
        n = len(c)
        self.c, self.n = c, n
        self.integral = is_integral(c)
        rounds, nodes = budget.mip(n)
        self.limits = {"lp_rounds": budget.lp_rounds, "mip_rounds": rounds, "mip_nodes": nodes}
        self.work = dict.fromkeys(self.limits, 0)
        self.stopped_by = ""
        self.iu, self.ju = np.triu_indices(n, 1)
        self.m = len(self.iu)
        self.h = _degree_model(c, self.iu, self.ju, nodes, seed)
        self.best_tour, self.best_obj = start_tour, tour_cost(c, start_tour)
        self.all_cols = np.arange(self.m, dtype=np.int32)
        self.found: list[np.ndarray] = []  # subtours of the MIP round's integer solutions

    def _spend(self, kind: str) -> bool:
        """Take one `kind` (lp_rounds, mip_rounds) from the budget; False (and noted) when it is spent."""
        if self.work[kind] >= self.limits[kind]:
            self.stopped_by = kind
            return False
        self.work[kind] += 1
        return True

    def _set_integrality(self, kind) -> None:
        self.h.changeColsIntegrality(self.m, self.all_cols, np.full(self.m, kind, dtype=np.uint8))

    def _offer(self, x: np.ndarray) -> None:
        """Keep the tour of the 0/1 edge vector `x` when it is one tour shorter than the incumbent."""
        tour = edges_to_tour(self.n, zip(self.iu[x], self.ju[x]))
        if tour is not None and tour_cost(self.c, tour) < self.best_obj - 1e-9:
            self.best_tour, self.best_obj = tour, tour_cost(self.c, tour)

    def tighten(self, lower: float, fix_edges: bool) -> float:
        """LP rounds with subtour and blossom cuts, then (if asked) reduced-cost fixing; returns the bound.

        Fixing is valid for tours better than the incumbent only, so bounds are capped at it. It is
        done once, on the root LP: after MIP rounds HiGHS's column duals were seen to be no longer
        those of the LP just solved (they fixed an edge of the optimal tour on a 40-node instance).
        """
        import highspy

        self._set_integrality(highspy.HighsVarType.kContinuous)
        lower = self._lp_rounds(lower)
        if fix_edges and self.h.getModelStatus() == highspy.HighsModelStatus.kOptimal:
            self._fix_by_reduced_cost()
        self._set_integrality(highspy.HighsVarType.kInteger)
        return lower

    def _lp_rounds(self, lower: float) -> float:
        """Solve the LP and add violated subtour, then blossom cuts until none is found; returns the bound."""
        import highspy

        h, n, iu, ju = self.h, self.n, self.iu, self.ju
        while self._spend("lp_rounds"):
            h.run()
            if h.getModelStatus() == highspy.HighsModelStatus.kInfeasible:
                lower = self.best_obj  # after fixing: no tour better than the incumbent
            if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
                break
            x = np.asarray(h.getSolution().col_value)
            lower = max(lower, min(h.getInfo().objective_function_value, self.best_obj))
            cuts = _fractional_cuts(n, iu, ju, x)
            if cuts:
                _cut_rows(h, n, iu, ju, cuts)
                continue
            blossoms = _blossom_cuts(n, iu, ju, x)
            if not blossoms:
                break
            _add_le_rows(h, blossoms)
        return lower

    def _fix_by_reduced_cost(self) -> None:
        # An edge whose reduced cost lifts the LP bound past the incumbent is in no better tour
        # (integer costs: better means at least 1 shorter).
        h = self.h
        rc = np.asarray(h.getSolution().col_dual)
        slack = self.best_obj - h.getInfo().objective_function_value - (1.0 - EPS if self.integral else 0.0)
        for fix, value in ((np.flatnonzero(rc > slack + EPS), 0.0), (np.flatnonzero(-rc > slack + EPS), 1.0)):
            if len(fix):
                h.changeColsBounds(len(fix), fix.astype(np.int32), np.full(len(fix), value), np.full(len(fix), value))

    def _on_solution(self, event) -> None:
        x = np.asarray(event.data_out.mip_solution) > 0.5
        comps = _components(self.n, self.iu, self.ju, x)
        if comps:
            self.found.extend(comps)
            return
        self._offer(x)  # kept even if a later subtour interrupts the run

    def _on_interrupt(self, event) -> None:
        event.interrupt(bool(self.found))  # set both ways: the flag outlives a run otherwise

    def mip_rounds(self, lower: float) -> float:
        """Cut every subtour of the integer solution until it is one tour; returns the bound.

        HiGHS has no lazy constraints, so an improving integer solution with subtours interrupts the
        solve (no work is spent proving a relaxation optimal), its subtours become cuts, and the MIP
        is solved again, with the nodes left of the budget.
        """
        import highspy

        h = self.h
        h.cbMipImprovingSolution.subscribe(self._on_solution)
        h.cbMipInterrupt.subscribe(self._on_interrupt)
        while not proven(self.best_obj, lower):
            nodes_left = self.limits["mip_nodes"] - self.work["mip_nodes"]
            if nodes_left <= 0:
                self.stopped_by = "mip_nodes"
                break
            if not self._spend("mip_rounds"):
                break
            set_option(h, "mip_max_nodes", nodes_left)
            sol = highspy.HighsSolution()
            sol.col_value = _tour_columns(self.n, self.m, self.best_tour).tolist()
            h.setSolution(sol)
            self.found.clear()
            h.run()
            status = h.getModelStatus()
            info = h.getInfo()
            self.work["mip_nodes"] += max(int(info.mip_node_count), 0)
            lower = max(lower, min(info.mip_dual_bound, self.best_obj))  # a relaxation bound, interrupted or not
            if self.found:
                _cut_rows(h, self.n, self.iu, self.ju, self.found)
                lower = self.tighten(lower, fix_edges=False)
                continue
            if info.primal_solution_status == 2:
                self._offer(np.asarray(h.getSolution().col_value) > 0.5)
            # Optimal, or infeasible: the reduced-cost fixing has excluded every tour better than the incumbent.
            if status in (highspy.HighsModelStatus.kOptimal, highspy.HighsModelStatus.kInfeasible):
                lower = max(lower, self.best_obj)
            elif status == highspy.HighsModelStatus.kSolutionLimit:
                self.stopped_by = "mip_nodes"
            else:
                self.stopped_by = f"highs: {h.modelStatusToString(status)}"
            break  # optimal, or out of nodes with no subtour to cut
        return lower


def solve_dfj(c: np.ndarray, start_tour: list[int], budget: TspBudget, seed: int) -> tuple[list[int], float, str, dict]:
    """Lazy-cut DFJ from a known tour. Returns (best tour found, proven lower bound, the budget that
    ended the search ("" when none did), the work done by budget field)."""
    search = _DfjSearch(c, start_tour, budget, seed)
    lower = search.tighten(-np.inf, fix_edges=True)
    lower = search.mip_rounds(lower)
    return search.best_tour, lower, search.stopped_by, search.work
