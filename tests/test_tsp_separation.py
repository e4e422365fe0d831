"""The DFJ method's exact subtour separation (aerotraj.plan.tsp_dfj._fractional_cuts), which shrinks
the support graph's edges at 1 before its max flows: on fractional points of the degree-2 polytope
it finds a violated subtour cut exactly when one exists (every node set tried by brute force), and
every cut it returns is violated."""

from __future__ import annotations

import itertools

import numpy as np

from aerotraj.plan.tsp_dfj import _fractional_cuts
from aerotraj.plan.tsp_tours import EPS


def _edge_vector(n, cycles, weight, x=None):
    """x plus `weight` on the edges (triu order) of each closed cycle in `cycles`."""
    iu, ju = np.triu_indices(n, 1)
    col = {(int(a), int(b)): k for k, (a, b) in enumerate(zip(iu, ju))}
    x = np.zeros(len(iu)) if x is None else x
    for cyc in cycles:
        for a, b in zip(cyc, cyc[1:] + cyc[:1]):
            x[col[(min(a, b), max(a, b))]] += weight
    return iu, ju, x


def _violated_by_brute_force(n, iu, ju, x) -> bool:
    for size in range(1, n):
        for s in itertools.combinations(range(n), size):
            inside = np.zeros(n, bool)
            inside[list(s)] = True
            if x[inside[iu] != inside[ju]].sum() < 2.0 - EPS:
                return True
    return False


def test_the_shrunk_separation_finds_a_violated_cut_exactly_when_there_is_one():
    rng = np.random.default_rng(0)
    found_some = found_none = 0
    for _ in range(40):
        n = int(rng.integers(6, 10))
        tour = [int(v) for v in rng.permutation(n)]
        k = int(rng.integers(3, n - 2))  # two subtours, or a second tour: the mix is connected, fractional or not
        other = [tour[:k], tour[k:]] if rng.random() < 0.6 else [[int(v) for v in rng.permutation(n)]]
        w = float(rng.choice([0.5, 0.25, 0.75]))
        iu, ju, x = _edge_vector(n, [tour], 1.0 - w)
        _, _, x = _edge_vector(n, other, w, x)
        cuts = _fractional_cuts(n, iu, ju, x)
        for s in cuts:
            inside = np.zeros(n, bool)
            inside[s] = True
            assert 0 < inside.sum() < n and x[inside[iu] != inside[ju]].sum() < 2.0 - EPS
        assert bool(cuts) == _violated_by_brute_force(n, iu, ju, x)
        found_some += bool(cuts)
        found_none += not cuts
    assert found_some and found_none  # both cases met
