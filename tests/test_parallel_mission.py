"""Buildings planned and reconstructed in parallel (MissionConfig.workers, Ray tasks): the same
results as the sequential mission, point for point, whatever the machine's load."""

import subprocess
import sys
import time

import numpy as np
import pytest

HOG = """
import time
while True:
    busy_until = time.monotonic() + 0.3
    while time.monotonic() < busy_until:
        pass
    time.sleep(0.7)
"""


@pytest.mark.slow
def test_buildings_reconstructed_in_parallel_on_ray_under_load_match_the_sequential_mission(tmp_path):
    import ray

    from aerotraj.mission import Mission, MissionConfig
    from aerotraj.world.building import Building
    from aerotraj.world.presets import rect
    from aerotraj.world.scene import make_scene

    scene = make_scene([Building("west", rect(16, 16, -30, 0), 8.0), Building("east", rect(18, 14, 30, 0), 7.0, "hipped", 4.0)], "two-houses")
    # Each building's odometry drifts from 20 s (injected): its one recalibration (a command the
    # cloud sends while the drone flies) must come at the same frame however loaded the machine is.
    drift = {"inject_drift": {"start_t": 20.0, "velocity": [1.5, 0.0, 0.0], "sessions": [0]}}
    runs = {}
    for w in (1, 2):
        config = MissionConfig(frame_stride=24, recon=False, workers=w, max_recalibrations=1, cloud=drift)
        m = Mission(scene, config, tmp_path / f"w{w}", known_buildings=scene.buildings)
        # The parallel run also shares the machine with a CPU hog (issue 24: results must not
        # depend on the machine's load): the models must still be the same, point for point. The
        # hog takes a whole core in bursts (0.3 s of every 1 s), so the load changes under the run as
        # on a shared machine, at a third of a steady hog's cost to the rest of the suite.
        hog = subprocess.Popen([sys.executable, "-c", HOG]) if w == 2 else None
        try:
            t0 = time.perf_counter()
            result = m.run()
            runs[w] = (result, time.perf_counter() - t0)
        finally:
            if hog is not None:
                hog.kill()
                hog.wait()
    assert not ray.is_initialized()
    (seq, t_seq), (par, t_par) = runs[1], runs[2]
    assert [r.name for r in par.results] == ["west", "east"]
    for a, b in zip(seq.results, par.results):
        assert a.flight_time_s == b.flight_time_s and a.frames == b.frames and a.bytes == b.bytes
        assert a.summary["points"] == b.summary["points"] > 1000
        assert np.array_equal(np.load(a.summary["model_xyz"]), np.load(b.summary["model_xyz"]))  # the same model, point for point
        assert [p.length for p in a.plans] == [p.length for p in b.plans]
    # One drone: the second building is flown after the first on the mission clock.
    assert [(s.building, s.kind, s.t0, s.t1) for s in seq.segments] == [(s.building, s.kind, s.t0, s.t1) for s in par.segments]
    assert sorted((s.building, s.kind) for s in par.segments if s.kind == "recalibration") == [("east", "recalibration"), ("west", "recalibration")]
    west = [s for s in par.segments if s.building == "west"]
    east = [s for s in par.segments if s.building == "east"]
    assert min(s.t0 for s in east) >= max(s.t1 for s in west)
    assert par.end_clock_s == pytest.approx(sum(r.flight_time_s for r in par.results))
    from aerotraj.report import merged_model

    model = merged_model(par)  # its GPS times are the one drone's: east's points come after west's
    assert model.gps_time[model.session >= 100].min() >= model.gps_time[model.session < 100].max()
    print(f"mission wall time: 1 worker {t_seq:.0f} s, 2 workers {t_par:.0f} s")
