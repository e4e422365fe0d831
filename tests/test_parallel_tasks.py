"""aerotraj.parallel: tasks on a Ray runtime started for the call."""

import math
import os

from aerotraj.parallel import map_tasks


def niceness(_: int) -> int:
    return os.nice(0)


def test_tasks_run_at_the_callers_priority_in_order():
    """Ray starts its workers at nice 15 unless told otherwise; there any busy process beside them
    (a second test worker, the drone's simulator) takes nearly all of the CPU from them."""
    import sys

    from ray import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    mine = os.nice(0)
    assert map_tasks(niceness, [(0,), (1,), (2,)], workers=2) == [mine] * 3
    assert map_tasks(math.pow, [(2, 3), (3, 2)], workers=1) == [8, 9]
