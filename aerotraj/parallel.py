"""Independent tasks at once on Ray, or one after the other.

Ray is used when it is already up (its runtime is joined) or started for the call with `workers`
CPUs and stopped after; each task runs single-threaded (OMP_NUM_THREADS=1) so the results do not
depend on how many run beside it. A runtime started here runs its tasks at the caller's priority:
Ray starts its workers at nice 15 (to keep its own services responsive), where any other busy
process on the machine takes nearly all of the CPU from them (docs/measurements.md, "Ray's
worker priority").
"""

from __future__ import annotations

from typing import Callable, Sequence


def map_tasks(fn: Callable, calls: Sequence[tuple], workers: int = 1) -> list:
    """[fn(*args) for args in calls], on Ray when `workers` > 1 and there is more than one call."""
    if workers <= 1 or len(calls) < 2:
        return [fn(*args) for args in calls]
    import ray

    started = not ray.is_initialized()
    if started:
        init_local_ray(workers, {"OMP_NUM_THREADS": "1"})
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(fn)
        return ray.get([task.remote(*args) for args in calls])
    finally:
        if started:
            ray.shutdown()


def init_local_ray(workers: int, env: dict[str, str]) -> None:
    """A Ray runtime on this machine with `workers` CPUs, its tasks run with `env` and at the caller's priority."""
    import ray

    ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": env},
             _system_config={"worker_niceness": 0})
