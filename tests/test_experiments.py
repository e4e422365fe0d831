"""`aerotraj experiments`: the table writer on a real tiny mission (small scene, short flight), the
resumability of saved cases, --only selection, the verdicts and bad input."""

import json

import pytest
from typer.testing import CliRunner

from aerotraj.errors import InputError
from aerotraj.experiments import (
    Case, Row, Table, _verdict_buildings, _verdict_recalibration, _verdict_speed, plan_tables, run_experiments, select)

# A half-size pyramidal-roof house (10 x 10 x 5 m) flown at 10 m, every 8th frame streamed: a real
# mission of about 240 s flight and 350 frames (every 16th frame is too sparse for the odometry).
TINY = Case(building="pyramidal", scale=0.5, config={"frame_stride": 8, "distance": 10.0, "recon": False})
OTHER = Case(building="pyramidal", scale=0.5, config={"frame_stride": 8, "distance": 10.0, "recon": False, "positioning": "gps"})


def _tables():
    cols = (("flight_time_s", "flight (s)"), ("accuracy_m", "accuracy (m)"), ("completeness_m", "completeness (m)"))
    return [Table("a", "Tiny house", "tab:e2e_reconstruction_vs_building_types", cols,
                  [Row("pyramidal", TINY, {"accuracy_m": 0.08, "completeness_m": 0.06, "flight_time_s": 1430})], _verdict_buildings),
            Table("b", "Tiny house, GPS", "tab:e2e_reconstruction_quality_real", cols, [Row("pyramidal gps", OTHER, {"accuracy_m": 1.6})],
                  _verdict_buildings)]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("experiments")
    calls = []
    doc = run_experiments(out, only=["a"], tables=_tables(), on_case=lambda i, n, case, result: calls.append((i, n, case.key, result)))
    return out, doc, calls


@pytest.mark.slow
def test_table_writer_puts_real_results_next_to_the_papers(tiny_run):
    out, doc, calls = tiny_run
    assert [(c[0], c[1], c[2]) for c in calls] == [(0, 1, TINY.key)] * 2 and calls[0][3] is None
    saved = json.loads((out / "cases" / f"{TINY.key}.json").read_text())
    ours = saved["result"]
    assert 0 < ours["accuracy_m"] < 0.3 and 0 < ours["completeness_m"] < 0.3 and ours["flight_time_s"] > 100
    assert ours["frames_streamed"] > 10 and ours["uplink_mbps"] > 0
    md = (out / "experiments.md").read_text()
    row = next(line for line in md.splitlines() if line.startswith("| pyramidal |"))
    assert f"{ours['accuracy_m']:.3f} (0.080)" in row and f"{ours['completeness_m']:.3f} (0.060)" in row and "(1430)" in row
    assert "**Verdict:**" in md and "meet the issue's goal" in md
    results = json.loads((out / "results.json").read_text())
    assert results == json.loads(json.dumps(doc))
    assert results["tables"][0]["rows"][0]["ours"]["accuracy_m"] == ours["accuracy_m"]
    assert not (out / "work").exists()  # the mission's cloud folders are removed after each case


@pytest.mark.slow
def test_only_runs_the_selected_tables(tiny_run):
    out, doc, _ = tiny_run
    assert [t["name"] for t in doc["tables"]] == ["a"]
    assert not (out / "cases" / f"{OTHER.key}.json").exists()


def test_only_names_tables_and_refuses_unknown_ones():
    assert [t.name for t in select(plan_tables(True), ["speed,density", "orientation"])] == ["speed", "density", "orientation"]
    with pytest.raises(InputError) as err:
        select(plan_tables(True), ["speed", "sped"])
    assert err.value.field == "only" and "sped" in str(err.value)
    with pytest.raises(InputError):
        select(plan_tables(True), [" , "])


@pytest.mark.slow
def test_rerun_skips_saved_cases_and_rebuilds_the_tables(tiny_run):
    out, _, _ = tiny_run
    case_file = out / "cases" / f"{TINY.key}.json"
    before = case_file.stat().st_mtime_ns
    (out / "experiments.md").unlink()
    calls = []
    doc = run_experiments(out, only=["a"], tables=_tables(), on_case=lambda *a: calls.append(a))
    assert calls == [] and case_file.stat().st_mtime_ns == before
    assert "| pyramidal |" in (out / "experiments.md").read_text()
    assert doc["tables"][0]["rows"][0]["ours"] == json.loads(case_file.read_text())["result"]
    # A truncated case file does not count as done (it would rerun); it is not read as a result.
    from aerotraj.experiments import load_cases

    (out / "cases" / "broken.json").write_text('{"key": "x", "res')
    assert set(load_cases(out)) == {TINY.key}
    (out / "cases" / "broken.json").unlink()


def test_equal_runs_share_one_case_across_tables():
    tables = {t.name: t for t in plan_tables(True)}
    aerotraj = {t: [r.case.key for r in tables[t].rows if r.label.endswith("AeroTraj") or r.label in ("small-rect", "small-rect w", "low", "1 m/s", "7.5 points/m²")]
                for t in ("buildings", "recalibration", "baselines", "planner", "compression", "speed", "density")}
    keys = {k for v in aerotraj.values() for k in v}
    assert len(keys) == 1, aerotraj
    full = {r.case.key for t in plan_tables(False) for r in t.rows if r.case}
    assert len(full) == 38


def test_verdicts_say_plainly_when_the_papers_order_does_not_hold():
    good = {"0.5 m/s": {"accuracy_m": 0.3, "completeness_m": 0.2}, "1 m/s": {"accuracy_m": 0.1, "completeness_m": 0.05},
            "2 m/s": {"accuracy_m": 0.9, "completeness_m": 0.4}}
    assert _verdict_speed(good).startswith("holds")
    bad = {**good, "0.5 m/s": {"accuracy_m": 0.05, "completeness_m": 0.2}}
    v = _verdict_speed(bad)
    assert v.startswith("does NOT hold") and "0.5 m/s 0.050/0.200 m" in v
    rec = {"x w/o": {"accuracy_m": 0.2, "completeness_m": 0.1}, "x w": {"accuracy_m": 0.3, "completeness_m": 0.05}}
    v = _verdict_recalibration(rec)
    assert v.startswith("does NOT hold: recalibration helps on 0 of 1") and "x: w 0.300/0.050 m vs w/o 0.200/0.100 m" in v
    same = _verdict_recalibration({"x w/o": rec["x w/o"], "x w": rec["x w/o"]})
    assert same.startswith("does NOT hold") and "no recalibration flew" in same
    assert _verdict_recalibration({"x w": rec["x w"]}) == "not run yet"  # the w/o side missing: no verdict
    assert _verdict_speed({}) == "not run yet"


def test_cli_refuses_unknown_table_before_writing(tmp_path):
    from aerotraj.cli import app

    out = tmp_path / "exp"
    r = CliRunner().invoke(app, ["experiments", "--only", "buildings,nope", "--out", str(out)])
    assert r.exit_code == 2 and "error: only = 'nope'" in r.output and "Traceback" not in r.output
    assert not out.exists()
