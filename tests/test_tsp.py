"""TSP solvers: TSPLIB optima, MTZ vs DFJ, brute force, the parallel penalty, bad input, work budgets
(the same tour whatever the clock and the load)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from aerotraj.errors import InputError
from aerotraj.eval.bench_tsp import benchmark_tsp
from aerotraj.plan.tsp import solve_tsp
from aerotraj.plan.tsp_budget import TspBudget
from aerotraj.plan.tsplib import read_tsplib

TSPLIB = Path(__file__).resolve().parents[2] / "shared" / "testdata" / "tsplib"


def _points(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0, 100, size=(n, 2))


def _euclid(p: np.ndarray) -> np.ndarray:
    return np.linalg.norm(p[:, None] - p[None], axis=-1)


def _check_tour(r, n: int) -> None:
    assert r.order[0] == 0
    assert sorted(r.order) == list(range(n))
    assert r.lower_bound <= r.objective + 1e-9  # the bound is on the objective (length + penalties)
    assert r.objective >= r.length - 1e-9


@pytest.mark.parametrize(
    "name, optimum",
    # pr76 needs branching beyond the subtour + blossom bound (2 % gap at the root): 10-35 s here.
    [("st70", 675), pytest.param("pr76", 108159, marks=pytest.mark.slow)],
)
def test_tsplib_optimum_default_method(name, optimum):
    inst = read_tsplib(TSPLIB / f"{name}.tsp")
    d = inst.distances()
    assert d.shape == (int(name[2:]),) * 2
    r = solve_tsp(d)  # the default budget proves both
    _check_tour(r, len(d))
    assert r.length == optimum
    assert r.optimal and r.gap == 0.0 and r.lower_bound == optimum
    # the reported length is the closed tour's length
    o = np.asarray(r.order)
    assert d[o, np.roll(o, -1)].sum() == optimum


def test_brute_force_agreement_8_nodes():
    d = _euclid(_points(8, 3))
    best = min(
        d[0, p[0]] + sum(d[p[k], p[k + 1]] for k in range(6)) + d[p[-1], 0] for p in itertools.permutations(range(1, 8))
    )
    for method in ("auto", "dfj", "mtz", "heuristic"):
        r = solve_tsp(d, method=method)
        _check_tour(r, 8)
        assert r.length == pytest.approx(best, rel=1e-9), method
    assert solve_tsp(d, method="dfj").optimal


def test_mtz_equals_dfj_on_13_points():
    d = np.round(_euclid(_points(13, 7)))
    mtz = solve_tsp(d, method="mtz")
    dfj = solve_tsp(d, method="dfj")
    assert mtz.optimal and dfj.optimal
    assert mtz.length == dfj.length
    _check_tour(mtz, 13)


def test_heuristic_reports_a_proven_gap():
    d = read_tsplib(TSPLIB / "st70.tsp").distances()
    r = solve_tsp(d, method="heuristic")
    _check_tour(r, 70)
    assert r.lower_bound <= 675 <= r.length
    assert r.gap == pytest.approx((r.objective - r.lower_bound) / r.objective)
    assert r.gap < 0.05


def _ladder():
    """Two rows of 4 points: rows 1 m apart, columns 1.2 m apart (legs run along x)."""
    pts = np.array([(x * 1.2, y) for y in (0.0, 1.0) for x in range(4)])
    d = _euclid(pts)
    along_y = np.abs(pts[:, None, 1] - pts[None, :, 1]) > 1e-9  # edge not parallel to x
    return pts, d, along_y.astype(float)


def test_parallel_penalty_shifts_the_tour():
    pts, d, p = _ladder()
    free = solve_tsp(d, method="dfj")

    def cross(order):  # number of tour edges between the rows (the penalised, non-parallel ones)
        o = np.asarray(order)
        return int(p[o, np.roll(o, -1)].sum())

    # A tour must change row at least twice; with a strong penalty it does exactly that.
    pen = solve_tsp(d, method="dfj", penalties=p, parallel_penalty=10.0)
    assert cross(pen.order) == 2
    assert pen.objective == pytest.approx(pen.length + 10.0 * 2)
    # Make diagonal hops cheap so the unpenalised optimum changes rows more than twice.
    d2 = d.copy()
    d2[p == 1] *= 0.3
    short = solve_tsp(d2, method="dfj")
    longer = solve_tsp(d2, method="dfj", penalties=p, parallel_penalty=5.0)
    assert cross(short.order) > 2 and cross(longer.order) == 2
    assert longer.length > short.length  # longer but more parallel
    for method in ("mtz", "heuristic", "auto"):
        assert solve_tsp(d2, method=method, penalties=p, parallel_penalty=5.0).objective == pytest.approx(longer.objective)
    assert free.optimal and pen.optimal and longer.optimal


def test_result_to_dict_round_trips():
    d = _euclid(_points(10, 1))
    r = solve_tsp(d)
    dct = r.to_dict()
    assert dct["order"] == r.order and dct["length"] == r.length and dct["method"] == "auto"


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.ones((3, 4)), "square"),
        (np.ones((0, 0)), "at least 1"),
        (np.array([[0, 1, np.nan], [1, 0, 1], [np.nan, 1, 0]]), "finite"),
        (np.array([[0, -1, 1], [-1, 0, 1], [1, 1, 0]]), ">= 0"),
        (np.array([[0, 1, 2], [5, 0, 1], [2, 1, 0]]), "symmetric"),
    ],
)
def test_bad_input_names_distances(bad, match):
    with pytest.raises(InputError, match=match) as err:
        solve_tsp(bad)
    assert err.value.field == "distances"


@pytest.mark.parametrize("method", ["auto", "dfj", "mtz", "heuristic"])
def test_one_or_two_nodes_is_the_only_tour(method):
    one = solve_tsp(np.zeros((1, 1)), method=method)
    assert one.order == [0] and one.length == 0.0 and one.optimal
    two = solve_tsp(np.array([[0.0, 7.0], [7.0, 0.0]]), method=method, penalties=np.array([[0, 1], [1, 0]]), parallel_penalty=2.0)
    assert two.order == [0, 1] and two.length == 14.0 and two.objective == 18.0 and two.optimal and two.gap == 0.0


def test_asymmetric_input_is_solved_by_mtz():
    d = np.round(_euclid(_points(7, 5)))
    d[0, 1] += 50.0  # going 0 -> 1 is expensive, 1 -> 0 is not
    r = solve_tsp(d, method="mtz")
    _check_tour(r, 7)
    best = min(
        d[0, p[0]] + sum(d[p[k], p[k + 1]] for k in range(5)) + d[p[-1], 0] for p in itertools.permutations(range(1, 7))
    )
    assert r.length == best and r.optimal


def test_other_bad_arguments():
    d = _euclid(_points(5, 0))
    with pytest.raises(InputError) as err:
        solve_tsp(d, method="lkh")
    assert err.value.field == "method"
    with pytest.raises(InputError) as err:
        solve_tsp(d, penalties=np.full((5, 5), 0.5))
    assert err.value.field == "penalties"
    with pytest.raises(InputError) as err:
        solve_tsp(d, parallel_penalty=-1.0)
    assert err.value.field == "parallel_penalty"


def test_benchmark_compares_default_and_mtz():
    d = np.round(_euclid(_points(12, 11)))
    b = benchmark_tsp(d, mtz_nodes=1000)
    assert b["nodes"] == 12
    assert b["mtz"]["optimal"] and b["default"]["optimal"]
    assert b["default"]["length"] == b["mtz"]["length"] and b["default_no_longer"]
    assert b["speedup"] > 0 and b["highs_version"].count(".") == 2


def _held_karp_dp(d: np.ndarray) -> float:
    """Exact optimum by the Held-Karp dynamic programme (independent of the solvers under test)."""
    n = len(d)
    full = 1 << (n - 1)
    best = np.full((full, n - 1), np.inf)
    for j in range(n - 1):
        best[1 << j, j] = d[0, j + 1]
    for mask in range(1, full):
        for j in range(n - 1):
            if not (mask >> j) & 1 or not np.isfinite(best[mask, j]):
                continue
            rest = ~mask & (full - 1)
            for k in range(n - 1):
                if (rest >> k) & 1:
                    nm = mask | (1 << k)
                    best[nm, k] = min(best[nm, k], best[mask, j] + d[j + 1, k + 1])
    return float(min(best[full - 1, j] + d[j + 1, 0] for j in range(n - 1)))


@pytest.mark.parametrize("seed", range(4))
def test_default_method_matches_exact_dp(seed):
    d = np.round(_euclid(_points(10, 100 + seed)))
    r = solve_tsp(d)
    assert r.optimal and r.length == _held_karp_dp(d)


def test_claimed_optimum_is_never_beaten_by_the_heuristic():
    # Regression: reduced-cost fixing from stale duals once returned 505 as "optimal" here (optimum 504).
    rng = np.random.default_rng(0)
    for n in (20, 40):
        d = np.floor(_euclid(rng.uniform(0.0, 100.0, size=(n, 2))) + 0.5)
        best = solve_tsp(d)
        assert best.optimal
        assert best.length <= solve_tsp(d, method="heuristic").length


def _grid_with_penalties(cols: int, rows: int):
    """A cols x rows grid and an origin beside it; changing row is penalised (lambda = 2)."""
    xs, ys = np.meshgrid(np.arange(float(cols)), np.arange(float(rows)))
    pts = np.vstack([[-1.5, -1.0], np.column_stack([xs.ravel(), ys.ravel()])])
    pen = (np.abs(pts[:, None, 1] - pts[None, :, 1]) > 1e-9).astype(float)
    np.fill_diagonal(pen, 0.0)
    return {"distances": _euclid(pts), "penalties": pen, "parallel_penalty": 2.0}


def _solves():
    """Every method where its budgets matter: DFJ to optimality over several LP and MIP rounds and a
    few nodes (4 x 5 grid), stopped by its MIP rounds, MTZ stopped by its node budget mid-branching
    (3 x 3 grid: 14 nodes to optimality), the heuristic with its Held-Karp bound."""
    grid = _grid_with_penalties(4, 5)
    runs = [
        solve_tsp(**grid),
        solve_tsp(**grid, budget=TspBudget(mip_rounds=2)),
        solve_tsp(**_grid_with_penalties(3, 3), method="mtz", budget=TspBudget(mip_nodes=8)),
        solve_tsp(np.round(_euclid(_points(30, 4))), method="heuristic"),
    ]
    return [{k: v for k, v in r.to_dict().items() if k != "seconds"} for r in runs]


def test_the_solve_does_not_depend_on_the_clock_or_the_load(monkeypatch):
    """Same inputs and seed, same tours: run again with busy processes beside it (HiGHS on one
    thread, stopped by its node count) and every clock jumping an hour at each reading (a deadline
    anywhere would fire)."""
    import os
    import subprocess
    import sys
    import time

    first = _solves()
    assert [r["stopped_by"] for r in first] == ["optimal", "mip_rounds", "mip_nodes", "stall"]
    assert first[0]["work"]["mip_rounds"] > 2 and first[2]["work"] == {"mip_nodes": 8}
    for name in ("perf_counter", "monotonic", "time", "process_time"):
        jumps = iter(range(1, 10**9))
        monkeypatch.setattr(time, name, lambda real=getattr(time, name), jumps=jumps: real() + 3600.0 * next(jumps))
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(min(os.cpu_count() or 1, 2))]
    try:
        again = _solves()
    finally:
        for p in hogs:
            p.kill()
            p.wait()
    assert again == first


@pytest.mark.parametrize(
    "field, value",
    [("kicks", -1), ("stall", 1.5), ("bound_iterations", 0), ("lp_rounds", 0), ("mip_nodes", True), ("mip_rounds", 2**31)],
)
def test_bad_budget_names_the_field(field, value):
    with pytest.raises(InputError) as err:
        TspBudget(**{field: value})
    assert err.value.field == f"budget.{field}" and err.value.value == value and "whole number" in err.value.limit
    with pytest.raises(InputError) as err:
        solve_tsp(_euclid(_points(5, 0)), budget={"kicks": 5})
    assert err.value.field == "budget"


def test_budgets_follow_the_tour_size():
    b = TspBudget()
    assert b.ils(20, strong=True) == (100, 40) and b.ils(20, strong=False) == (60, 10)
    assert b.ils(1000, strong=True)[0] == 60  # a kick costs about n²: capped at KICK_WORK / n²
    assert b.bound_steps(70) == 750 and b.bound_steps(1000) == 600
    assert b.mip(25) == (334, 10000) and b.mip(400) == (2, 38)
    assert TspBudget(kicks=7, mip_nodes=3).ils(20, True) == (7, 40) and TspBudget(mip_nodes=3).mip(25)[1] == 3
