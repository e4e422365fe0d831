"""The paper's ILP (aerotraj.plan.tsp, method="mtz"): binary x_ij on directed arcs, constraints
(1)-(5) with Miller-Tucker-Zemlin potentials u_i, solved by HiGHS, or Gurobi when gurobipy is
importable. Constraint (2) lets the origin be entered more than once; `mtz_order` splices such a
solution into one tour. Either solver stops on a branch-and-bound node budget on one thread, never
on the clock (aerotraj.plan.tsp_budget), so a solve is repeatable.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix

from aerotraj.plan.tsp_highs import configured_highs


def _mtz_arcs(n: int) -> tuple[np.ndarray, np.ndarray]:
    ii, jj = np.nonzero(~np.eye(n, dtype=bool))
    return ii, jj


def _mtz_highs(c: np.ndarray, mip_nodes: int, seed: int) -> tuple[np.ndarray, float, bool, int]:
    """Constraints (1)-(5) of the paper with HiGHS. Returns (x over arcs, dual bound, proven optimal, nodes)."""
    import highspy

    n = len(c)
    ii, jj = _mtz_arcs(n)
    m = len(ii)
    h = configured_highs(mip_nodes, seed)
    # Columns: x_ij (binary) for every arc, then u_0..u_{n-1} (u_0 = 1, 2 <= u_i <= N) -- paper's 1-based u_1 is u_0 here.
    lo = np.concatenate([np.zeros(m), [1.0], np.full(n - 1, 2.0)])
    hi = np.concatenate([np.ones(m), [1.0], np.full(n - 1, float(n))])
    cost = np.concatenate([c[ii, jj], np.zeros(n)])
    h.addCols(m + n, cost, lo, hi, 0, np.zeros(m + n, dtype=np.int32), np.zeros(0, dtype=np.int32), np.zeros(0))
    h.changeColsIntegrality(m, np.arange(m, dtype=np.int32), np.full(m, highspy.HighsVarType.kInteger, dtype=np.uint8))
    rows, cols, vals, rlo, rhi = [], [], [], [], []
    r = 0
    arc = np.arange(m)
    for j in range(n):  # (1) in-degree 1 for j != origin, (2) >= 1 at the origin
        into = arc[jj == j]
        rows += [r] * len(into)
        cols += into.tolist()
        vals += [1.0] * len(into)
        rlo.append(1.0)
        rhi.append(1.0 if j else np.inf)
        r += 1
    for j in range(n):  # (3) flow conservation: in = out
        into, out = arc[jj == j], arc[ii == j]
        rows += [r] * (len(into) + len(out))
        cols += into.tolist() + out.tolist()
        vals += [1.0] * len(into) + [-1.0] * len(out)
        rlo.append(0.0)
        rhi.append(0.0)
        r += 1
    sel = arc[(ii > 0) & (jj > 0)]  # (5) u_i - u_j + (N-1) x_ij <= N-2 for non-origin i != j
    k = len(sel)
    rr = r + np.arange(k)
    rows += np.repeat(rr, 3).tolist()
    cols += np.stack([m + ii[sel], m + jj[sel], sel], axis=1).ravel().tolist()
    vals += np.tile([1.0, -1.0, float(n - 1)], k).tolist()
    rlo += [-np.inf] * k
    rhi += [float(n - 2)] * k
    a = coo_matrix((vals, (rows, cols)), shape=(r + k, m + n)).tocsr()
    h.addRows(r + k, np.asarray(rlo), np.asarray(rhi), a.nnz, a.indptr[:-1].astype(np.int32), a.indices.astype(np.int32), a.data)
    h.run()
    info = h.getInfo()
    nodes = max(int(info.mip_node_count), 0)
    if info.primal_solution_status != 2:
        return np.zeros(m), info.mip_dual_bound, False, nodes
    x = np.asarray(h.getSolution().col_value)[:m]
    return x, info.mip_dual_bound, h.getModelStatus() == highspy.HighsModelStatus.kOptimal, nodes


def _mtz_gurobi(c: np.ndarray, mip_nodes: int, seed: int) -> tuple[np.ndarray, float, bool, int]:
    """The same model with Gurobi's matrix API (deterministic by default; one thread as with HiGHS)."""
    import gurobipy as gp

    n = len(c)
    ii, jj = _mtz_arcs(n)
    with gp.Env(params={"OutputFlag": 0}) as env, gp.Model(env=env) as model:
        model.Params.NodeLimit = mip_nodes
        model.Params.Threads = 1
        model.Params.Seed = seed
        model.Params.MIPGap = 0.0
        x = model.addMVar(len(ii), vtype=gp.GRB.BINARY, obj=c[ii, jj])
        u = model.addMVar(n, lb=np.r_[1.0, np.full(n - 1, 2.0)], ub=np.r_[1.0, np.full(n - 1, float(n))])
        for j in range(n):
            into, out = np.flatnonzero(jj == j), np.flatnonzero(ii == j)
            model.addConstr(x[into].sum() == 1 if j else x[into].sum() >= 1)
            model.addConstr(x[into].sum() == x[out].sum())
        sel = np.flatnonzero((ii > 0) & (jj > 0))
        model.addConstr(u[ii[sel]] - u[jj[sel]] + (n - 1) * x[sel] <= n - 2)
        model.optimize()
        nodes = int(model.NodeCount)
        if model.SolCount == 0:
            return np.zeros(len(ii)), model.ObjBound, False, nodes
        return x.X, model.ObjBound, model.Status == gp.GRB.OPTIMAL, nodes


def mtz_order(n: int, x: np.ndarray) -> list[int] | None:
    """Splice the origin's loops of an MTZ solution into one node order (None if incomplete)."""
    ii, jj = _mtz_arcs(n)
    chosen = x > 0.5
    succ: dict[int, list[int]] = {}
    for a, b in zip(ii[chosen], jj[chosen]):
        succ.setdefault(int(a), []).append(int(b))
    order = [0]
    for first in succ.get(0, []):
        cur = first
        while cur != 0 and len(order) <= n:
            order.append(cur)
            cur = succ[cur][0]
    return order if sorted(order) == list(range(n)) else None



def solve_mtz(c: np.ndarray, mip_nodes: int, seed: int) -> tuple[np.ndarray, float, bool, int]:
    """The paper's ILP on Gurobi when gurobipy is importable, else HiGHS, with at most `mip_nodes`
    branch-and-bound nodes: (x over arcs, dual bound, optimal, nodes)."""
    import importlib.util

    solver = _mtz_gurobi if importlib.util.find_spec("gurobipy") else _mtz_highs
    return solver(c, mip_nodes, seed)
