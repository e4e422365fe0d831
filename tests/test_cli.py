"""The command line: commands are importable functions, `demo --config` (JSON / YAML) with
command-line overrides, bad configuration files refused in one line, `--help` instant and complete.

No mission flies here: `aerotraj.run.run_demo` is replaced by a stand-in that records the
configuration the demo would run."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys

import pytest
import typer
from typer.testing import CliRunner

from aerotraj.cli import _COMMAND_MODULES, app
from aerotraj.config import MissionConfig

runner = CliRunner()

COMMANDS = {"demo", "simulate", "plan", "plan-recon", "recon", "info", "process", "serve", "fly", "bench", "experiments", "sweep"}


@pytest.fixture
def flown(monkeypatch):
    """The MissionConfig (and out folder) each demo run would fly, with nothing flown."""
    import aerotraj.run

    runs = []

    def fake_run_demo(scene, config, out, progress=None, known_buildings=None):
        runs.append((scene, config, out))
        return {"total": {k: 0 for k in ("accuracy_m", "completeness_m", "flight_time_s", "recalibrations", "uplink_mbps")}}

    monkeypatch.setattr(aerotraj.run, "run_demo", fake_run_demo)
    return runs


def test_every_command_is_a_module_level_function():
    registered = typer.Typer()
    for name in _COMMAND_MODULES:
        module = importlib.import_module(f"aerotraj.commands.{name}")
        before = len(registered.registered_commands)
        module.register(registered)
        added = registered.registered_commands[before:]
        assert added, f"aerotraj.commands.{name} registers no command"
        for info in added:
            fn = info.callback
            assert getattr(module, fn.__name__) is fn, f"{name}.{fn.__name__} is not a module-level function"
            assert "<locals>" not in fn.__qualname__
            assert hasattr(fn, "__wrapped__"), f"{fn.__name__} is not wrapped by friendly_errors"


def test_commands_called_from_python(flown, tmp_path):
    from aerotraj.commands.bench import bench
    from aerotraj.commands.demo import demo

    demo(out=tmp_path / "run", stride=2, density=5.0)  # real defaults for everything not given
    _, cfg, out = flown[-1]
    assert out == tmp_path / "run"
    assert (cfg.frame_stride, cfg.density) == (2, 5.0)
    assert cfg.model_dump(exclude={"frame_stride", "density"}) == MissionConfig().model_dump(exclude={"frame_stride", "density"})
    with pytest.raises(SystemExit) as exc:
        bench("no-such-bench")
    assert exc.value.code == 2


@pytest.mark.parametrize("suffix", [".json", ".yaml"])
def test_demo_config_file_with_command_line_overrides(flown, tmp_path, suffix):
    saved = MissionConfig(density=5.0, distance=15.0, frame_stride=3, seed=2, profile="low", recalibrate=False,
                          cloud={"drift": {"segment_length_m": 25.0}})
    path = tmp_path / f"run{suffix}"
    if suffix == ".json":
        saved.save(path)
    else:
        import yaml

        path.write_text(yaml.safe_dump(saved.model_dump(mode="json")))
    assert MissionConfig.load(path) == saved
    # --stride and --profile given (--stride at its default value: given still wins); the rest from the file
    r = runner.invoke(app, ["demo", "--config", str(path), "--stride", "4", "--profile", "medium", "--out", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    _, cfg, _ = flown[-1]
    assert cfg == saved.model_copy(update={"frame_stride": 4, "profile": "medium"})

    from aerotraj.commands.demo import demo_config

    assert demo_config(path, stride=4, profile="medium") == cfg
    assert demo_config(path) == saved
    assert demo_config() == MissionConfig()


def test_demo_without_config_runs_the_defaults(flown, tmp_path):
    r = runner.invoke(app, ["demo", "--out", str(tmp_path), "--no-recon", "--density", "6"])
    assert r.exit_code == 0, r.output
    assert flown[-1][1] == MissionConfig(recon=False, density=6.0)
    r = runner.invoke(app, ["demo", "--out", str(tmp_path), "--gnss", "rtk"])
    assert r.exit_code == 0, r.output
    assert flown[-1][1] == MissionConfig(gnss="rtk")
    r = runner.invoke(app, ["demo", "--out", str(tmp_path), "--gnss", "dgps"])
    assert r.exit_code != 0 and "gnss" in r.output and "rtk" in r.output


@pytest.mark.parametrize("content, field", [
    ({"densty": 3.0}, "densty"),  # unknown field
    ({"density": -1}, "density"),  # out of range
    ({"frame_stride": "every"}, "frame_stride"),  # wrong type
    ({"lidar": "no-such-lidar"}, "lidar"),  # checked against the presets
    ({"cloud": {"drift": {"no_such_setting": 1}}}, "cloud.drift.no_such_setting"),  # a cloud section, refused before flying
    ({"positioning": "no-such-backend"}, "positioning"),
])
def test_bad_config_file_is_one_line_naming_the_field(flown, tmp_path, content, field):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(content))
    r = runner.invoke(app, ["demo", "--config", str(path), "--out", str(tmp_path / "out")])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {field}"), r.output
    assert "Traceback" not in r.output
    assert not flown


@pytest.mark.parametrize("name, text", [("missing.json", None), ("list.yaml", "- 1\n- 2\n"), ("broken.json", "{"),
                                        ("broken.yaml", "density: [1\n")])
def test_unreadable_config_file_is_refused(flown, tmp_path, name, text):
    path = tmp_path / name
    if text is not None:
        path.write_text(text)
    r = runner.invoke(app, ["demo", "--config", str(path)])
    assert r.exit_code == 2, r.output
    assert r.output.strip().startswith("error: config = ") and len(r.output.strip().splitlines()) == 1


def test_validation_error_line():
    from pydantic import ValidationError

    from aerotraj.commands import error_line

    with pytest.raises(ValidationError) as exc:
        MissionConfig(density=0, seed="x")
    assert error_line(exc.value) == "error: density = 0: Input should be greater than 0 (and 1 more)"
    assert error_line(RuntimeError("a bug")) is None  # anything else keeps its traceback


def test_help_lists_every_command_and_imports_nothing_heavy():
    r = runner.invoke(app, ["--help"])
    assert r.exit_code == 0
    listed = {line.split()[1] for line in r.output.splitlines() if line.startswith("│ ") and len(line.split()) > 2}
    assert COMMANDS <= listed, COMMANDS - listed
    out = subprocess.run([sys.executable, "-c", "import sys, aerotraj.cli; "
                          "print(sorted(m for m in ('numpy', 'pydantic', 'open3d', 'rich.progress', 'aerotraj.config') if m in sys.modules))"],
                         capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
