"""The SLAM-side drift trigger on a short simulated flight (part of `aerotraj bench drift`).

The flight: the simulator's stand-in loop around "pyramidal" from 6 m before its first corner
(OS1-64, GPS with the simulator's bias), every 4th frame through the frame loop with the `slam`
positioning (no refinement: only the online poses matter here) and both triggers on. The fault
is `PipelineConfig.inject_drift`, a velocity error from `FAULT_T` on in a horizontal direction,
as in the mission test. Reported per run: when each trigger first fired (seconds after the fault
starts; None: never), the onset it gave, the largest residual and GPS segment RMSE seen, and
the CPU the revisit checks cost. The clean run is the same flight without the fault.
"""

from __future__ import annotations

import copy
import time

import numpy as np

STRIDE = 4
FAULT_T = 30.0  # seconds after the session's first frame


def _simulate(duration: float, seed: int):
    from aerotraj.eval.bench_odometry import loop_plan
    from aerotraj.lidar import preset
    from aerotraj.sim.flight import SimConfig, fly
    from aerotraj.world.presets import scene_preset

    scene = scene_preset("pyramidal")
    flight = fly(scene, loop_plan(scene, lead_in=6.0), preset("ouster-os1-64"), seed=seed, config=SimConfig(duration=duration, nthreads=1))
    return scene, [frame for _, frame in flight.strided(STRIDE)]


def run_loop(scene, frames: list, velocity: tuple[float, float, float] | None, revisit: dict | None = None) -> dict:
    """The frames through a FrameLoop with both triggers; what each saw and when it fired."""
    from aerotraj.cloud.frameloop import FrameLoop, PipelineConfig

    f = scene.frame
    config = PipelineConfig(origin=(f.lat0, f.lon0, f.alt0), recalibrate=True, write_model=False, refine={"enabled": False},
                            revisit={"enabled": True, **(revisit or {})},
                            inject_drift=None if velocity is None else {"start_t": FAULT_T, "velocity": velocity})
    loop = FrameLoop(config)
    first: dict[str, float] = {}
    cpu = 0.0
    t0 = frames[0].t
    for frame in frames:
        c0 = time.thread_time()
        out, _ = loop.step(copy.copy(frame), 0)  # the loop replaces the frame's arrays, never writes into them
        cpu += time.thread_time() - c0
        if "command" in out:
            trigger = loop.events[-1]["trigger"]
            first.setdefault(trigger, float(frame.t - t0 - FAULT_T))
    fired = [e for e in loop.events if e["event"] == "excessive_drift"]
    residuals = [c.residual_m for c in loop.revisit.checks] if loop.revisit else []
    return {
        "fired_by": fired[0]["trigger"] if fired else None,
        "seconds_after_fault": round(first[fired[0]["trigger"]], 1) if fired else None,
        "onset_after_fault_s": round(fired[0]["onset_t"] - t0 - FAULT_T, 1) if fired else None,
        "revisit_checks": len(residuals),
        "max_revisit_residual_m": round(max(residuals), 3) if residuals else None,
        "max_gps_segment_rmse_m": round(max((d["max_segment_rmse"] for d in loop.drift_history), default=0.0), 2),
        "cpu_ms_per_frame": round(1e3 * cpu / len(frames), 1),
        "revisit_cpu_ms_per_frame": round(1e3 * loop.revisit.cpu_s / len(frames), 2) if loop.revisit else None,
    }


def slam_trigger(duration: float = 80.0, speeds: tuple[float, ...] = (0.05, 0.1), seed: int = 4) -> dict:
    """Clean and faulty runs of one simulated flight; the GPS detector runs beside in each."""
    c0 = time.process_time()
    scene, frames = _simulate(duration, seed)
    simulate_s = time.process_time() - c0
    direction = np.array([np.cos(0.6), np.sin(0.6), 0.0])
    runs = {"clean": run_loop(scene, frames, None)}
    for v in speeds:
        runs[f"velocity {v:g} m/s"] = run_loop(scene, frames, tuple(float(x) for x in v * direction))
    return {"flight": {"scene": "pyramidal", "plan": "stand-in loop from 6 m before the first corner", "duration_s": duration,
                       "stride": STRIDE, "frames": len(frames), "fault_from_s": FAULT_T, "simulate_cpu_s": round(simulate_s, 1)},
            "runs": runs}
