"""The whole mission end to end on a small scene: the real cloud service on loopback, the real
pipeline, real files written and read back."""

import json

import laspy
import numpy as np
import pytest

from aerotraj.errors import InputError
from aerotraj.mission import MissionConfig, run_demo
from aerotraj.world.presets import scene_preset


@pytest.mark.slow
def test_demo_on_one_building_writes_every_product(tmp_path):
    scene = scene_preset("pyramidal")
    out = tmp_path / "run"
    report = run_demo(scene, MissionConfig(frame_stride=8, recon=False), out)
    for name in ("report.json", "report.html", "model.laz", "model.ply"):
        assert (out / name).exists(), name
    assert not (out / ".work").exists()
    saved = json.loads((out / "report.json").read_text())
    assert saved["total"] == report["total"]
    b = saved["buildings"][0]
    assert b["truth"] == "pyramidal"
    # Centimetre-level model on a small building with true take-off pose and SLAM positioning.
    assert b["accuracy_m"] < 0.3 and b["completeness_m"] < 0.3
    assert b["flight_time_s"] > 0 and b["uplink_mbps"] > 0
    las = laspy.read(out / "model.laz")
    assert las.header.parse_crs() is not None and las.header.point_count > 1000
    plans = sorted(p.name for p in (out / "plans").iterdir())
    assert any(p.endswith(".plan") for p in plans) and any(p.endswith(".waypoints") for p in plans)
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 5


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
