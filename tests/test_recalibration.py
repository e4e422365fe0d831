"""Recalibration end to end through the real ReconstructionPipeline on simulated flights.

Flight A flies the stand-in loop around "pyramidal" from 6 m before its first corner (OS1-64, every
4th frame, encoded as the mission streams it). With an odometry fault injected from t = 20 s
(`PipelineConfig.inject_drift`: the odometry's output runs ahead by 0.5 m/s along the 60 m leg,
a 50 % scale error that no rigid alignment absorbs) the drift detector must
call the drone back (return_to_origin), the frames from the drift onset on must leave the model,
and flight B, the recalibration flight starting 1 m from where A started (the origin; the drone
hovers back imprecisely), must start a new SLAM session relocalised against the origin map, at
its true pose. The same flight without the fault must not fire.
"""

from __future__ import annotations

import numpy as np
import pytest

from aerotraj.cloud.pipeline import ReconstructionPipeline
from aerotraj.sim.drone import flight_messages

pytestmark = pytest.mark.slow  # two simulated flights and three pipeline runs: ~2 min on a shared core

STRIDE = 4
DRIFT_FROM = 20.0


def _fly(lead_in: float, duration: float, seed: int):
    from aerotraj.lidar import preset
    from aerotraj.sim.flight import SimConfig, fly
    from aerotraj.eval.bench_odometry import loop_plan
    from aerotraj.world.presets import scene_preset

    scene = scene_preset("pyramidal")
    return scene, fly(scene, loop_plan(scene, lead_in=lead_in), preset("ouster-os1-64"), seed=seed, config=SimConfig(duration=duration, nthreads=1))


@pytest.fixture(scope="module")
def flight_a():
    scene, fl = _fly(6.0, 70.0, seed=4)
    return scene, fl, flight_messages(fl, STRIDE)


def _config(scene, **extra) -> dict:
    f = scene.frame
    return {"origin": [f.lat0, f.lon0, f.alt0], "write_model": False, **extra}


def _until_command(pipe, messages):
    for msg in messages:
        out = pipe.process(msg)
        if "command" in out:
            return msg, out["command"]
    return None, None


def test_injected_drift_calls_the_drone_back_and_a_new_session_starts_at_the_origin(flight_a, tmp_path):
    scene, fl, messages = flight_a
    pipe = ReconstructionPipeline(tmp_path, _config(scene, inject_drift={"start_t": DRIFT_FROM, "velocity": [0.0, 0.5, 0.0]},
                                                   refine={"online": True}))
    msg, command = _until_command(pipe, messages)
    assert command is not None and command["cmd"] == "return_to_origin"
    t_fire, onset = msg["t"], command["last_good_t"]
    assert DRIFT_FROM < t_fire < DRIFT_FROM + 30  # 0.5 m/s: past rho = 6 m within half a minute
    assert onset < t_fire
    drift = [e for e in pipe.events if e["event"] == "excessive_drift"]
    assert len(drift) == 1 and drift[0]["frames_dropped"] > 0
    # Frames from before the fault are centimetres from the truth. (Algorithm 1's onset, the start of
    # the first segment over rho, comes later than the fault: the alignment spreads the error.)
    truth = fl.trajectory()
    kept = [(t, p) for t, s, p in pipe.poses if t < DRIFT_FROM]
    err = [np.linalg.norm(p[:3, 3] - truth.positions[np.searchsorted(truth.t, t - 1e-6)]) for t, p in kept]
    assert max(err) < 0.2

    # The recalibration flight: back at the origin (1 m off), times after the return leg.
    _, fl_b = _fly(7.0, 12.0, seed=5)
    t_b = t_fire + 40.0
    later = flight_messages(fl_b, STRIDE, session=1, t_offset=t_b, seq0=msg["seq"] + 1)
    for m in later:
        assert "command" not in pipe.process(m)
    start = [e for e in pipe.events if e["event"] == "session_start"]
    assert len(start) == 1 and start[0]["session"] == 1 and start[0]["relocalized"]
    assert 0.6 < start[0]["relocalized_shift_m"] < 1.4  # it found the 1 m hover offset
    truth_b = fl_b.trajectory()
    session_1 = [(t, p) for t, s, p in pipe.poses if s == 1]
    assert len(session_1) == len(later)
    err_b = [np.linalg.norm(p[:3, 3] - truth_b.positions[np.searchsorted(truth_b.t, t - t_b - 1e-6)]) for t, p in session_1]
    assert err_b[0] < 0.15 and max(err_b) < 0.25
    summary = pipe.finish()  # the model is assembled from the refined poses at the end
    assert summary["sessions"] == 2 and summary["odometry"]["sessions"] == 2
    assert [r["session"] for r in summary["refine"]] == [0, 1] and all(r["online"] for r in summary["refine"])
    assert [a["session"] for a in summary["session_align"]] == [1]  # aligned onto session 0's keyframes before the onset, or said why not
    assert summary["model_ready_s"] > 0 and set(summary["finish_s"]) == {"frame_loop", "assembly_wait", "poses", "model", "points", "model_files"}  # no files asked for
    model = pipe.assembler.model()
    assert set(np.unique(model.session)) == {0, 1}
    first = model.session == 0
    assert first.sum() > 10_000 and model.gps_time[first].max() <= onset  # session 0's frames after the onset are out


def test_a_clean_flight_does_not_fire(flight_a, tmp_path):
    scene, fl, messages = flight_a
    pipe = ReconstructionPipeline(tmp_path, _config(scene))
    _, command = _until_command(pipe, messages)
    assert command is None
    assert not [e for e in pipe.events if e["event"] == "excessive_drift"]
    worst = max(d["max_segment_rmse"] for d in pipe.drift_history)
    assert 0 < worst < pipe.config.drift.rho_m  # checks ran, with segments to judge



def test_refinement_can_be_turned_off(flight_a, tmp_path):
    """Without refinement the model grows as frames arrive, from the online poses, and no frames are kept."""
    scene, fl, messages = flight_a
    pipe = ReconstructionPipeline(tmp_path, _config(scene, refine={"enabled": False}))
    for m in messages[:40]:
        pipe.process(m)
    assert len(pipe.assembler.model()) > 10_000
    online = [p.copy() for _, _, p in pipe.poses]
    summary = pipe.finish()
    assert "refine" not in summary and not (tmp_path / "frames.spill").exists()
    np.testing.assert_array_equal(np.array([p for _, _, p in pipe.poses]), np.array(online))
