"""The flight-parameter sweep: cells measure real simulated flights, Ray runs them in parallel,
finished cells survive an interrupted or killed run, the rerun completes only what is missing, and
the recommendation lands in the LiDAR preset table that `aerotraj plan` reads."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from aerotraj.errors import InputError
from aerotraj.lidar import FlightParameters, preset, recommended, scan_footprint, write_recommended
from aerotraj.eval.sweep import Tolerance, cell_path, grid, load_done, recommend, run_sweep, write_outputs
from aerotraj.eval.sweep_cell import SweepCell, evaluate_cell, swath_width

SPEC = preset("ouster-os1-64")
CLI = [str(Path(sys.executable).with_name("aerotraj"))]


def _same_figures(a: dict, b: dict) -> bool:
    return {k: v for k, v in a.items() if k != "compute_s"} == {k: v for k, v in b.items() if k != "compute_s"}


def test_swath_width_is_the_scan_width_at_parallel_and_the_scan_length_at_perpendicular():
    for d in (10.0, 20.0, 40.0):
        f = scan_footprint(SPEC, d, 7.5)
        assert swath_width(SPEC, d, 7.5, 0.0) == pytest.approx(f.scan_width, abs=0.05)
        assert swath_width(SPEC, d, 7.5, 90.0) == pytest.approx(f.scan_length, abs=0.05)
    # Turning the LiDAR from parallel widens the swath at 20 m (the azimuth fan is longer than the beams).
    w = [swath_width(SPEC, 20.0, 7.5, o) for o in (0, 30, 60, 90)]
    assert w == sorted(w)


def test_grid_order_keys_and_bad_input():
    cells = grid("ouster-os1-64", [1, 2], [10, 20], [0, 90])
    assert len(cells) == 8 and len({c.key for c in cells}) == 8
    assert [(c.orientation_deg, c.distance, c.speed) for c in cells[:3]] == [(0, 10, 1), (0, 10, 2), (0, 20, 1)]
    with pytest.raises(InputError) as e:
        grid("no-such-lidar")
    assert e.value.field == "lidar"
    with pytest.raises(InputError) as e:
        grid("ouster-os1-64", speeds=[-1.0])
    assert e.value.field == "speed"
    with pytest.raises(InputError):
        grid("ouster-os1-64", orientations=[])


def test_a_cell_measures_the_flight_and_is_reproducible():
    cell = SweepCell(speed=3.0, distance=20.0, pass_length=3.0)
    a = evaluate_cell(cell)
    for k in ("slam_error_m", "accuracy_m", "completeness_m", "flight_time_s"):
        assert a[k] > 0
    # Real figures: cm-level odometry on a textured wall, the model on the wall, a whole-building flight.
    assert a["slam_error_m"] < 0.5 and a["accuracy_m"] < 0.5 and a["completeness_m"] < 0.5
    assert a["distance_flown_m"] == pytest.approx(3.0, abs=0.05)
    assert a["truth_points"] > 1000 and a["model_points"] > 1000
    from aerotraj.plan.collection import PlannerConfig, run_collection
    from aerotraj.world.presets import building_preset

    whole = run_collection(building_preset("small-rect"), SPEC, PlannerConfig(speed=3.0, solver="heuristic")).plan
    assert a["flight_time_s"] == pytest.approx(whole.duration, abs=0.1)  # the whole building's plan at parallel
    b = evaluate_cell(cell)
    assert _same_figures(a, b)
    # Perpendicular at the same speed and distance: wider swath, so the building takes less time.
    c = evaluate_cell(SweepCell(speed=3.0, distance=20.0, orientation_deg=90.0, pass_length=3.0))
    assert c["swath_width_m"] > a["swath_width_m"] and c["flight_time_s"] < a["flight_time_s"]


def _row(speed, distance, orient, slam, acc, comp, t):
    return {"lidar": "ouster-os1-64", "speed": speed, "distance": distance, "orientation_deg": orient, "seeds": 1,
            "slam_error_m": slam, "slam_end_error_m": slam, "slam_drift_pct": 0.1, "accuracy_m": acc, "completeness_m": comp, "flight_time_s": t,
            "swath_width_m": 16.6, "slam_flight_error_m": slam}


def test_recommendation_trades_flight_time_within_the_error_tolerance():
    rows = [_row(1, 20, 0, 0.10, 0.10, 0.05, 800), _row(2, 20, 0, 0.12, 0.11, 0.06, 400), _row(3, 20, 0, 0.90, 0.60, 0.30, 270),
            _row(1, 40, 0, 0.11, 0.12, 0.07, 1300)]
    rec = recommend(rows, Tolerance(slam_m=0.05, accuracy_m=0.05, completeness_m=0.05))
    assert (rec["speed"], rec["distance"]) == (2, 20) and rec["acceptable_cells"] == 3
    rec = recommend(rows, Tolerance(slam_m=0.0, accuracy_m=0.0, completeness_m=0.0))
    assert (rec["speed"], rec["distance"]) == (1, 20)


def test_recommended_parameters_table_round_trips(tmp_path):
    table = tmp_path / "rec.json"
    assert recommended("ouster-os1-64", table) == FlightParameters(1.0, 20.0, 0.0)  # the paper's, without an entry
    write_recommended("ouster-os1-64", FlightParameters(2.0, 25.0, 0.0, "test"), table)
    write_recommended("velodyne-vlp16", FlightParameters(0.5, 10.0, 0.0, "test"), table)
    assert recommended("ouster-os1-64@1024x20", table).speed == 2.0  # a mode falls back to its preset
    assert recommended("velodyne-vlp16", table).distance == 10.0
    with pytest.raises(InputError):
        write_recommended("no-such-lidar", FlightParameters(1, 1), table)


def test_shipped_table_holds_the_os1_64_recommendation():
    from aerotraj.lidar import RECOMMENDED_FILE

    entry = json.loads(RECOMMENDED_FILE.read_text())["ouster-os1-64"]
    assert entry["source"].startswith(("aerotraj sweep", "paper's choice"))
    r = recommended("ouster-os1-64")
    assert (r.speed, r.distance) == (entry["speed"], entry["distance"]) and 10 <= r.distance <= 40


@pytest.mark.slow
def test_tiny_grid_on_ray_with_two_workers_gives_the_table(tmp_path):
    import ray

    # Tiny cells: a 2 m pass at 20 m (the planner is quick there), fast speeds (few frames).
    cells = grid("ouster-os1-64", [2.0, 3.0], [20.0], [0.0], pass_length=2.0)
    seen = []
    results = run_sweep(cells, tmp_path, workers=2, progress=lambda d, t, r: seen.append((d, t, r is not None)))
    assert not ray.is_initialized()  # shut down after the sweep
    assert [r["key"] for r in results] == [c.key for c in cells]
    assert seen[-1] == (2, 2, True)
    for c in cells:
        assert json.loads(cell_path(tmp_path, c).read_text())["key"] == c.key
    summary = write_outputs(results, tmp_path)
    md = (tmp_path / "table.md").read_text()
    assert md.count("\n| 0 | 20 |") == 2 and "Paper: 1 m/s, 20 m, parallel" in md
    assert (tmp_path / "heatmap.png").stat().st_size > 10_000
    assert summary["recommended"]["speed"] in (2.0, 3.0)
    # A rerun finds every cell done and computes nothing; the table is the same file.
    again = run_sweep(cells, tmp_path, workers=2, progress=lambda d, t, r: seen.append(r))
    write_outputs(again, tmp_path)
    assert (tmp_path / "table.md").read_text() == md and seen[-1] is None


def _ray_task_pids(root: int) -> list[int]:
    """Ray workers running a cell that descend from process `root` (never another user's Ray)."""
    out = subprocess.run(["ps", "-eo", "pid,ppid,args"], capture_output=True, text=True).stdout
    parent, busy = {}, []
    for line in out.splitlines()[1:]:
        pid, ppid, *args = line.split(None, 2)
        parent[int(pid)] = int(ppid)
        if args and "ray::_remote_evaluate" in args[0]:
            busy.append(int(pid))

    def descends(p):
        while p > 1:
            if p == root:
                return True
            p = parent.get(p, 0)
        return False

    return [p for p in busy if descends(p)]


def _wait(predicate, timeout: float, what: str):
    t0 = time.time()
    while not predicate():
        if time.time() - t0 > timeout:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


@pytest.mark.slow
def test_interrupted_sweep_keeps_finished_cells_and_the_rerun_completes_only_the_rest(tmp_path):
    # 6 m passes (60-70 frames a cell with the lead-in): the sweep acts on Ctrl-C within its 0.5 s
    # waits, a small part of a cell's flight.
    args = ["sweep", "--speeds", "3,2.5,2", "--distances", "20", "--orientations", "0", "--pass-length", "6", "--workers", "1", "--out", str(tmp_path)]
    proc = subprocess.Popen(CLI + args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        _wait(lambda: len(list((tmp_path / "cells").glob("*.json"))) >= 1 if (tmp_path / "cells").exists() else False, 600, "the first cell")
        proc.send_signal(signal.SIGINT)  # Ctrl-C mid-sweep
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    cells = grid("ouster-os1-64", [3.0, 2.5, 2.0], [20.0], [0.0], pass_length=6.0)
    done = load_done(tmp_path, cells)
    assert 1 <= len(done) < 3, "interrupt came after the first cell and before the last"
    assert not list((tmp_path / "cells").glob(".*")), "no partial files left"
    mtimes = {k: cell_path(tmp_path, c).stat().st_mtime_ns for c in cells for k in [c.key] if k in done}
    computed = []
    results = run_sweep(cells, tmp_path, workers=1, progress=lambda d, t, r: computed.append(r["key"]) if r else None)
    assert sorted(computed) == sorted(c.key for c in cells if c.key not in done)
    assert {k: cell_path(tmp_path, c).stat().st_mtime_ns for c in cells for k in [c.key] if k in done} == mtimes
    assert len(results) == 3 and all(r["slam_error_m"] > 0 for r in results)


@pytest.mark.slow
def test_a_killed_worker_loses_no_finished_cell(tmp_path):
    args = ["sweep", "--speeds", "3,2.5,2,1.5", "--distances", "20", "--orientations", "0", "--pass-length", "2", "--workers", "2", "--out", str(tmp_path)]
    proc = subprocess.Popen(CLI + args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        _wait(lambda: (tmp_path / "cells").exists() and len(list((tmp_path / "cells").glob("*.json"))) >= 1, 600, "the first cell")
        before = {p.name: p.read_text() for p in (tmp_path / "cells").glob("*.json")}
        _wait(lambda: len(_ray_task_pids(proc.pid)) >= 1, 300, "a running cell")
        os.kill(_ray_task_pids(proc.pid)[0], signal.SIGKILL)  # a worker dies mid-cell; Ray retries its task
        output, _ = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, output
    files = {p.name: p.read_text() for p in (tmp_path / "cells").glob("*.json")}
    assert len(files) == 4 and all(files[k] == v for k, v in before.items())
    assert (tmp_path / "table.md").exists()


def test_cli_bad_lists_exit_2(tmp_path):
    from typer.testing import CliRunner

    from aerotraj.cli import app

    r = CliRunner().invoke(app, ["sweep", "--speeds", "1,fast", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "error: speeds" in r.output
    r = CliRunner().invoke(app, ["sweep", "--lidar", "nope", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "error: lidar" in r.output
