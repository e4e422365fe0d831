"""Work budgets of a TSP solve (aerotraj.plan.tsp): counts of steps, never seconds.

A solve stops on these counts only, so its tour is a deterministic function of (inputs, seed,
budget) whatever the machine's load: a wall-clock deadline returns a different tour on a busy
machine than on an idle one. HiGHS runs on one thread with a fixed random seed and no time limit,
and stops on its node limit (``mip_max_nodes``), which it counts deterministically.

A budget left at None follows the size n of the tour, so that a large tour's work stays about what
the former wall-clock limit allowed on an idle machine (docs/measurements.md, "Planner"):

- kicks: 5 n for the heuristic method, 3 n as DFJ's warm start; a kick's local search scores
  every 2-opt and Or-opt move, about n² a step, so at most ``KICK_WORK / n²`` (``WARM_KICK_WORK``).
- stall: 2 n kicks in a row without a shorter tour (n / 2 as DFJ's warm start).
- bound_iterations: 50 + 10 n Held-Karp subgradient steps, at most ``BOUND_WORK / n`` (a 1-tree
  is n Prim steps).
- mip_rounds, mip_nodes: HiGHS's work per MIP solve grows with the edge columns m = n (n - 1) / 2,
  so at most ``ROUND_WORK / m`` MIP solves and ``NODE_WORK / m`` branch-and-bound nodes (and
  ``MAX_ROUNDS``, ``MAX_NODES`` on small tours).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from aerotraj.errors import InputError

KICK_WORK = 6e7  # kicks x n² of the heuristic method's search
WARM_KICK_WORK = 2e7  # kicks x n² of DFJ's warm start (HiGHS improves the tour too)
BOUND_WORK = 6e5  # Held-Karp subgradient steps x n
ROUND_WORK = 1e5  # DFJ MIP solves x edge columns
NODE_WORK = 3e6  # branch-and-bound nodes x edge columns
MAX_ROUNDS = 500
MAX_NODES = 100_000
MAX_COUNT = 2**31 - 1  # HiGHS's integer options are 32-bit
_BY_SIZE = ("kicks", "stall", "bound_iterations", "mip_rounds", "mip_nodes")
_AT_LEAST_ONE = ("bound_iterations", "lp_rounds")


@dataclass(frozen=True)
class TspBudget:
    """How much work one solve may do; None: by the tour's size (module docstring)."""

    kicks: int | None = None  # iterated local search: double-bridge kicks
    stall: int | None = None  # ... stop after this many kicks in a row without a shorter tour
    bound_iterations: int | None = None  # Held-Karp subgradient steps (method "heuristic")
    lp_rounds: int = 500  # DFJ: LP solves, each followed by a search for violated cuts, all together
    mip_rounds: int | None = None  # DFJ: MIP solves, each ended by an integer solution with subtours (cut, solved again)
    mip_nodes: int | None = None  # branch-and-bound nodes, all MIP solves together (DFJ and MTZ)

    def __post_init__(self):
        for name, value in asdict(self).items():
            if value is None and name in _BY_SIZE:
                continue
            low = 1 if name in _AT_LEAST_ONE else 0
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= MAX_COUNT:
                none = " or None (by the tour's size)" if name in _BY_SIZE else ""
                raise InputError(f"budget.{name}", value, f"must be a whole number in [{low}, {MAX_COUNT}]{none}")

    def ils(self, n: int, strong: bool) -> tuple[int, int]:
        """(kicks, stall) of the search over n nodes: `strong` the heuristic method, else DFJ's warm start."""
        per, work, stall = (5, KICK_WORK, 2 * n) if strong else (3, WARM_KICK_WORK, n // 2)
        return _given(self.kicks, min(per * n, math.ceil(work / n**2))), _given(self.stall, stall)

    def bound_steps(self, n: int) -> int:
        return _given(self.bound_iterations, min(50 + 10 * n, math.ceil(BOUND_WORK / n)))

    def mip(self, n: int) -> tuple[int, int]:
        """(MIP solves, branch-and-bound nodes) over n nodes."""
        m = max(n * (n - 1) // 2, 1)
        return (_given(self.mip_rounds, min(MAX_ROUNDS, math.ceil(ROUND_WORK / m))),
                _given(self.mip_nodes, min(MAX_NODES, math.ceil(NODE_WORK / m))))


def _given(value: int | None, by_size: int) -> int:
    return by_size if value is None else value
