"""`aerotraj bench tsp`: the default TSP method against the paper's MTZ ILP (aerotraj.plan.tsp)."""

from __future__ import annotations

import numpy as np

from aerotraj.plan.tsp import solve_tsp
from aerotraj.plan.tsp_budget import TspBudget
from aerotraj.plan.tsp_highs import highs_version

KEYS = ("length", "objective", "lower_bound", "gap", "optimal", "seconds", "stopped_by", "work")


def benchmark_tsp(distances, penalties=None, parallel_penalty: float = 0.0, mtz_nodes: int = 2000) -> dict:
    """Default method (default budget) vs the paper's MTZ ILP (at most `mtz_nodes` branch-and-bound
    nodes) on the same matrix: lengths, times, gaps, speed ratio."""
    fast = solve_tsp(distances, penalties=penalties, parallel_penalty=parallel_penalty)
    mtz = solve_tsp(distances, method="mtz", penalties=penalties, parallel_penalty=parallel_penalty, budget=TspBudget(mip_nodes=mtz_nodes))
    return {
        "nodes": len(fast.order),
        "default": {"method": "auto", **{k: getattr(fast, k) for k in KEYS}},
        "mtz": {"mip_nodes": mtz_nodes, **{k: getattr(mtz, k) for k in KEYS}},
        "speedup": mtz.seconds / max(fast.seconds, 1e-9),
        "speedup_is_lower_bound": not mtz.optimal,  # MTZ stopped at its node budget
        "default_no_longer": fast.objective <= mtz.objective + 1e-9 * max(1.0, mtz.objective),
        "highs_version": highs_version(),
    }


def bench_tsp(mtz_nodes: int = 2000) -> dict:
    """`aerotraj bench tsp`: default method on the TSPLIB instances, default vs MTZ on random graphs.

    Random graphs: uniform points in a 100 m square, nint-rounded distances (seeded, so repeatable).
    """
    from pathlib import Path

    from aerotraj.plan.tsplib import read_tsplib

    out: dict = {"highs_version": highs_version(), "tsplib": {}, "random": {}}
    root = Path(__file__).resolve().parents[3] / "shared" / "testdata" / "tsplib"  # next to the checkout
    for name, known in (("st70", 675), ("pr76", 108159)):
        path = root / f"{name}.tsp"
        if path.is_file():
            r = solve_tsp(read_tsplib(path).distances())
            out["tsplib"][name] = {"known_optimum": known, **{k: getattr(r, k) for k in ("length", "lower_bound", "gap", "optimal", "seconds", "work")}}
    rng = np.random.default_rng(0)
    for n in (20, 40, 60):
        pts = rng.uniform(0.0, 100.0, size=(n, 2))
        d = np.floor(np.linalg.norm(pts[:, None] - pts[None], axis=-1) + 0.5)
        out["random"][str(n)] = benchmark_tsp(d, mtz_nodes=mtz_nodes)
    out["goal"] = "default >= 10x faster than MTZ at equal or shorter length; proven gap <= 1 %"
    return out
