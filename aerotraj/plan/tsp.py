"""TSP solvers for the planner's sub-graphs (paper: "Optimization Formulation").

One entry point, :func:`solve_tsp`, over a square distance matrix with the paper's objective
``sum_ij (w_ij + lambda * p_ij) x_ij`` (the paper prints ``lambda * p_ij`` outside the product with
``x_ij``; a penalty that does not depend on the chosen edges would be a constant, so it is read as
applying to the selected edges). Methods:

- ``"mtz"`` (:mod:`aerotraj.plan.tsp_mtz`): the paper's ILP exactly: binary ``x_ij`` on directed
  arcs, constraints (1)-(5) with Miller-Tucker-Zemlin potentials ``u_i``, solved by HiGHS
  (``highspy``), or Gurobi when ``gurobipy`` is importable. Constraint (2) lets the origin be
  entered more than once (several loops from the origin); such a solution is spliced into one
  tour, which is no longer under the triangle inequality.
- ``"dfj"`` (:mod:`aerotraj.plan.tsp_dfj`): the symmetric edge formulation (degree 2 per node) with
  Dantzig-Fulkerson-Johnson subtour cuts added lazily, warm started with the heuristic tour, which
  stays the answer (with the proven bound) if the work budget ends the search.
- ``"heuristic"`` (:mod:`aerotraj.plan.tsp_heuristic`): iterated local search (2-opt + Or-opt,
  double-bridge kicks), plus a Held-Karp 1-tree lower bound so the gap is proven.
- ``"auto"`` (default): ``"dfj"`` up to ``DFJ_MAX_NODES`` nodes, ``"heuristic"`` above.

Every method stops on a work budget (:class:`aerotraj.plan.tsp_budget.TspBudget`: kicks,
subgradient steps, LP and MIP rounds, branch-and-bound nodes), never on the clock, so a solve is a
deterministic function of (distances, penalties, seed, budget) on a busy machine as on an idle one.
``TourResult.seconds`` is measured, never decided on.

Asymmetric input: only ``"mtz"`` (a directed formulation) accepts it; the other methods raise
``InputError`` naming ``distances`` and pointing at ``method="mtz"``. The diagonal is ignored.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np

from aerotraj.errors import InputError
from aerotraj.plan.tsp_budget import TspBudget
from aerotraj.plan.tsp_dfj import solve_dfj
from aerotraj.plan.tsp_heuristic import held_karp_bound, heuristic_tour
from aerotraj.plan.tsp_mtz import mtz_order, solve_mtz
from aerotraj.plan.tsp_tours import EPS, is_integral, proven, tour_cost

METHODS = ("auto", "dfj", "mtz", "heuristic")
DFJ_MAX_NODES = 400  # the edge formulation has n(n-1)/2 columns; above this auto uses the heuristic alone


@dataclass
class TourResult:
    order: list[int]  # node indices of the closed tour, starting at node 0, each once
    length: float  # sum of distances along the closed tour (no penalties)
    objective: float  # length + lambda * (number of penalised edges on the tour)
    lower_bound: float  # proven lower bound on the objective
    gap: float  # (objective - lower_bound) / objective; 0 when optimal
    optimal: bool
    method: str
    seconds: float  # measured only: nothing in the solve depends on it
    stopped_by: str  # "optimal", the TspBudget field whose count ended the search, or "highs: <status>"
    work: dict  # the counts spent, by TspBudget field (kicks, bound_iterations, lp_rounds, mip_rounds, mip_nodes)

    def to_dict(self) -> dict:
        return asdict(self)


def _validate(distances, penalties, parallel_penalty, method, budget) -> tuple[np.ndarray, np.ndarray]:
    if method not in METHODS:
        raise InputError("method", method, f"must be one of {', '.join(METHODS)}")
    d = np.asarray(distances, dtype=float)
    shape = d.shape
    if d.ndim != 2 or shape[0] != shape[1]:
        raise InputError("distances", f"array{shape}", "must be a square (n, n) matrix")
    if shape[0] < 1:
        raise InputError("distances", f"array{shape}", "needs at least 1 node for a tour")
    if not np.all(np.isfinite(d)):
        raise InputError("distances", f"array{shape}", "must be finite (no NaN or inf)")
    if np.any(d < 0):
        raise InputError("distances", f"array{shape}", f"must be >= 0 (min {d.min():g})")
    if not (np.isfinite(parallel_penalty) and parallel_penalty >= 0):
        raise InputError("parallel_penalty", parallel_penalty, "must be a finite number >= 0")
    if not isinstance(budget, TspBudget):
        raise InputError("budget", budget, "must be a TspBudget (aerotraj.plan.tsp_budget)")
    if penalties is None:
        p = np.zeros_like(d)
    else:
        p = np.asarray(penalties, dtype=float)
        if p.shape != shape:
            raise InputError("penalties", f"array{p.shape}", f"must have the shape of distances {shape}")
        if not np.all((p == 0) | (p == 1)):
            raise InputError("penalties", f"array{p.shape}", "must be a 0/1 matrix (1 = edge not parallel)")
    cost = d + parallel_penalty * p
    np.fill_diagonal(cost, 0.0)
    if method != "mtz":
        asym = np.abs(cost - cost.T).max()
        if asym > 1e-9 * max(1.0, np.abs(cost).max()):
            raise InputError(
                "distances",
                f"array{shape}",
                f"must be symmetric (with penalties) for method {method!r} (max |c_ij - c_ji| = {asym:g}); "
                "use method='mtz' for directed costs",
            )
    return d, cost


def _result(d, c, order, lower_bound, method, t0, integral, stopped_by: str, work: dict) -> TourResult:
    order = [int(i) for i in order]
    k = order.index(0)
    order = order[k:] + order[:k]
    objective = tour_cost(c, order)
    if integral:  # an integer objective can round its bound up
        lower_bound = float(np.ceil(lower_bound - EPS))
    lower_bound = min(max(0.0, float(lower_bound)), objective)  # costs are >= 0
    gap = (objective - lower_bound) / objective if objective > 0 else 0.0
    optimal = proven(objective, lower_bound)
    return TourResult(order, tour_cost(d, order), objective, lower_bound, 0.0 if optimal else gap, optimal, method,
                      time.perf_counter() - t0, "optimal" if optimal else stopped_by, work)


def solve_tsp(
    distances,
    method: str = "auto",
    penalties=None,
    parallel_penalty: float = 0.0,
    budget: TspBudget = TspBudget(),
    seed: int = 0,
) -> TourResult:
    """Shortest closed tour from node 0 over all nodes, minimising sum (d_ij + lambda p_ij) x_ij.

    `distances` (n, n) non-negative, symmetric except for method="mtz"; `penalties` an optional 0/1
    matrix (1 = edge not in the parallel direction) weighted by `parallel_penalty` (lambda >= 0).
    `budget` bounds the work (counts, not seconds, so the result does not depend on the machine's
    load); when it ends the search, the best tour and the proven bound are returned with
    optimal=False and `stopped_by` naming the budget. `seed` drives the local search kicks and
    HiGHS's random seed.
    """
    t0 = time.perf_counter()
    d, c = _validate(distances, penalties, parallel_penalty, method, budget)
    n = len(c)
    integral = is_integral(c)
    if n <= 2:  # one node, or there and back: the only tour
        return _result(d, c, list(range(n)), tour_cost(c, range(n)), method, t0, integral, "optimal", {})

    if method == "mtz":
        x, bound, _, nodes = solve_mtz(c, budget.mip(n)[1], seed)
        order = mtz_order(n, x)
        if order is None:  # out of nodes without an incumbent: no tour to report but the trivial one
            order = list(range(n))
        return _result(d, c, order, bound, "mtz", t0, integral, "mip_nodes", {"mip_nodes": nodes})

    heuristic_only = method == "heuristic" or (method == "auto" and n > DFJ_MAX_NODES)
    # The heuristic tour is the upper bound and warm start of DFJ, and its fallback when DFJ's budget runs out.
    tour, stopped_by, kicks = heuristic_tour(c, budget, heuristic_only, seed)
    if heuristic_only:  # the Held-Karp bound certifies the gap (DFJ's LP bound is at least as strong)
        bound, hk_tour, steps = held_karp_bound(c, tour_cost(c, tour), budget.bound_steps(n))
        if hk_tour is not None and tour_cost(c, hk_tour) < tour_cost(c, tour):
            tour = hk_tour
        work = {"kicks": kicks, "bound_iterations": steps}
    else:
        tour, bound, stopped_by, work = solve_dfj(c, tour, budget, seed)
        work = {"kicks": kicks, **work}
    return _result(d, c, tour, bound, method, t0, integral, stopped_by, work)
