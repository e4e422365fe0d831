"""Fills the caches that a fresh checkout lacks, once, before its first real run.

Two caches matter: numba's compiled kernels (the odometry's registration, the deskew, the
codecs, the model assembly), which each process that finds them missing compiles for itself,
and the drift detector's default thresholds, a Monte Carlo of tens of CPU seconds
(aerotraj.slam.drift_threshold). A mission starts several processes that need both, and the
test suite many more, at the same time: each would pay them again until one has written its
cache (docs/measurements.md, "Test suite time").
This runs the real code path once instead (a short stand-in flight, encoded as the drone
streams it, through a collection session's pipeline to its model files), so that every kernel is
compiled for the argument types the product gives it. `bin/bootstrap` runs it when the sources
changed.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

FLIGHT_S = 8.0  # past the take-off rest (5 s), so that the odometry registers moving frames too


def warm() -> dict:
    """Run the frame path once in this process: the seconds each part took, the model's points."""
    from aerotraj.cloud.pipeline import ReconstructionPipeline
    from aerotraj.lidar import preset
    from aerotraj.model.interior import with_solids
    from aerotraj.sim.drone import flight_messages
    from aerotraj.sim.flight import SimConfig, fly, standin_plan
    from aerotraj.slam.drift import DriftConfig
    from aerotraj.world.presets import scene_preset

    seconds = {}
    t0 = time.perf_counter()
    DriftConfig()  # the default thresholds, drawn once and kept on disk
    seconds["drift_thresholds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    world = scene_preset("small-rect")
    flight = fly(world, standin_plan(world), preset("ouster-os1-64"), config=SimConfig(duration=FLIGHT_S, nthreads=1))
    f = world.frame
    with tempfile.TemporaryDirectory(prefix="aerotraj-warmup-") as tmp:
        # With the building's solids, as a mission's session has them: the model's box and the interior cut's kernel.
        pipe = ReconstructionPipeline(Path(tmp), with_solids({"origin": [f.lat0, f.lon0, f.alt0]}, world.buildings[0]))
        for msg in flight_messages(flight, 2):
            pipe.process(msg)
        summary = pipe.finish()
    if "error" in summary:
        raise RuntimeError(f"warm-up pipeline failed: {summary['error']}")
    seconds["frame_path"] = time.perf_counter() - t0
    return {**seconds, "points": summary["points"]}


def main() -> int:
    done = warm()
    print(f"warm-up: drift thresholds {done['drift_thresholds']:.1f} s, frame path {done['frame_path']:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
