"""The whole mission end to end on a small scene: the real cloud service on loopback, the real
pipeline, real files written and read back."""

import json

import laspy
import numpy as np
import pytest

from aerotraj.errors import InputError
from aerotraj.mission import MissionConfig
from aerotraj.run import run_demo
from conftest import TruthGuard
from aerotraj.world.presets import scene_preset


# The sides tour's odometry runs ahead at 0.5 m/s from 40 s after take-off (an injected fault): the
# cloud must see it against GPS, call the drone back, and the re-planned flight cover the rest.
CONFIG = MissionConfig(frame_stride=8, cloud={"inject_drift": {"start_t": 40.0, "velocity": [0.5, 0.0, 0.0], "sessions": [0]}})


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """A whole mission (recon, collection, drift, return and re-plan, model, report) on a scene whose
    ground truth only the simulator and the evaluator may read (TruthGuard): planning, the drone
    side and the cloud see the area, the nominal height, the pad and their own sensors."""
    out = tmp_path_factory.mktemp("mission") / "run"
    report = run_demo(TruthGuard(scene_preset("pyramidal")), CONFIG, out)
    return out, report


@pytest.mark.slow
def test_demo_on_one_building_writes_every_product(demo_run):
    out, report = demo_run
    for name in ("report.json", "report.html", "model.laz", "model.ply", "buildings.city.json"):
        assert (out / name).exists(), name
    assert not (out / ".work").exists()
    assert MissionConfig.load(out / "config.json") == CONFIG  # the run says how it was made
    saved = json.loads((out / "report.json").read_text())
    assert saved["total"] == report["total"]
    b = saved["buildings"][0]
    assert b["truth"] == "pyramidal"
    # Recon found it; the re-planned flight covered what the drifted one lost (completeness). Frames
    # between the fault (40 s) and the onset the detector finds stay in the model: the bound on the
    # shape's accuracy allows for a late onset (Algorithm 1 sees metres, not decimetres; 0.03 m when
    # the onset is on time).
    assert saved["recon"]["buildings"] == 1 and b["shape_completeness_m"] < 0.06 and b["shape_accuracy_m"] < 2.0
    assert b["accuracy_m"] < 2.5 and b["completeness_m"] < 2.0 and b["alignment"]["rotation_deg"] < 4.5
    # The injected drift was caught, the drone flew back and then the cells it had not covered.
    drift = [e for e in b["slam_events"] if e["event"] == "excessive_drift"]
    assert b["recalibrations"] == 1 and len(drift) == 1 and drift[0]["session"] == 0 and drift[0]["frames_dropped"] > 0
    # The onset is the start of the first failing segment (20 m of path) or rate window (5 s), so it
    # may come up to a segment before the fault; never at take-off, never long after.
    assert 20.0 <= drift[0]["onset_t"] - saved["recon"]["flight_time_s"] < 90.0
    kinds = sorted(p.stem.split("-", 3)[3] for p in (out / "plans").glob("building-0-*.plan"))
    assert kinds == ["collection", "recalibration", "return"], kinds
    event = b["recalibration_events"][0]
    assert 0 < sum(event["remaining_cells"].values())
    assert b["flight_time_s"] > 0 and b["uplink_mbps"] > 0
    # Where the wait for the model went: the session end's stages, the refinement's wait and the last session's alignment.
    assert b["model_ready_s"] > 0 and {"frame_loop", "poses", "model_files", "laz", "refine_wait", "session_align"} <= set(b["model_ready_parts_s"])
    las = laspy.read(out / "model.laz")
    assert las.header.parse_crs() is not None and las.header.point_count > 1000
    plans = sorted(p.name for p in (out / "plans").iterdir())
    assert any(p.endswith(".plan") for p in plans) and any(p.endswith(".waypoints") for p in plans)
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 5
    # The LOD2 fitted to the model: its roof closer to the true roof (after the model's rigid fit) than the recon's was.
    (lod2,) = saved["cityjson"]["buildings"]
    assert lod2["truth"] == "pyramidal" and lod2["roof_shape_rms_m"] < lod2["recon_roof_shape_rms_m"] and "Building models" in html


def test_bad_scene_file_is_refused_before_anything_is_written(tmp_path):
    from aerotraj.commands.demo import _load_scene

    bad = tmp_path / "bad.geojson"
    bad.write_text(json.dumps({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {"height": -3},
                                "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [0.001, 0], [0.001, 0.001], [0, 0]]]}}]}))
    with pytest.raises(InputError) as err:
        _load_scene(str(bad), 0)
    assert "features[0]" in err.value.field
    with pytest.raises(InputError):
        _load_scene(str(tmp_path / "missing.geojson"), 0)
    with pytest.raises(InputError):
        _load_scene("no-such-preset", 0)
    assert not (tmp_path / "run").exists()


def test_demo_cli_reports_bad_input_in_one_line(tmp_path):
    from typer.testing import CliRunner

    from aerotraj.cli import app

    result = CliRunner().invoke(app, ["demo", "--out", str(tmp_path / "run"), "--scene", "nowhere", "--stride", "8"])
    assert result.exit_code == 2
    assert "scene" in result.output and "Traceback" not in result.output
    assert not (tmp_path / "run" / "report.json").exists()


def render_headless(html_path, png_path):
    """Screenshot a page with headless Chromium; returns Chromium's console output."""
    import shutil
    import subprocess

    exe = shutil.which("chromium")
    assert exe, "chromium is installed by bin/test"
    proc = subprocess.run(
        [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", f"--user-data-dir={png_path.parent / 'chromium-profile'}",
         "--enable-logging=stderr", "--v=0", "--window-size=1200,3000", f"--screenshot={png_path}", html_path.resolve().as_uri()],
        capture_output=True, text=True, timeout=120)
    return proc.stdout + proc.stderr


@pytest.mark.slow
def test_report_renders_in_headless_chromium(demo_run, tmp_path):
    out, _ = demo_run
    shot = tmp_path / "report.png"
    log = render_headless(out / "report.html", shot)
    assert shot.exists() and shot.stat().st_size > 20_000, log[-2000:]
    assert "Uncaught" not in log and "ERR_FILE_NOT_FOUND" not in log, log[-2000:]
    from PIL import Image

    img = np.asarray(Image.open(shot).convert("L"), float)
    assert img.std() > 10  # not a blank page


def test_without_recon_the_mission_plans_only_on_buildings_it_is_given(tmp_path):
    from aerotraj.mission import Mission

    with pytest.raises(InputError, match="recon = False.*known_buildings"):
        Mission(TruthGuard(scene_preset("pyramidal")), MissionConfig(recon=False), tmp_path)
