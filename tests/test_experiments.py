"""`aerotraj experiments`: the table writer on a real tiny mission (small scene, short flight), the
resumability of saved cases, --only selection, the verdicts and bad input."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from aerotraj.errors import InputError
from aerotraj.eval.experiments import Case, Row, Table, plan_tables, render, run_experiments, same_run, select
from aerotraj.eval.runs import SEEN_RADIUS, seen_truth
from aerotraj.eval.verdicts import HEAD_ROW, HEAD_S, verdict_baselines, verdict_buildings, verdict_recalibration, verdict_speed

# A half-size pyramidal-roof house (10 x 10 x 5 m) flown at 10 m, every 8th frame streamed: a real
# mission of about 240 s flight and 350 frames (every 16th frame is too sparse for the odometry).
TINY = Case(building="pyramidal", scale=0.5, config={"frame_stride": 8, "distance": 10.0, "recon": False})
OTHER = Case(building="pyramidal", scale=0.5, config={"frame_stride": 8, "distance": 10.0, "recon": False, "positioning": "gps"})
NO_RECAL = Case(building="pyramidal", scale=0.5, config={**TINY.config, "recalibrate": False})
KISS = Case(method="kiss-icp", building="pyramidal", scale=0.5, config=NO_RECAL.config, replay_s=20.0)
GPS_HEAD = Case(building="pyramidal", scale=0.5, config={**NO_RECAL.config, "positioning": "gps"}, replay_s=20.0)


def _tables():
    cols = (("flight_time_s", "flight (s)"), ("accuracy_m", "accuracy (m)"), ("completeness_m", "completeness (m)"))
    return [Table("a", "Tiny house", "tab:e2e_reconstruction_vs_building_types", cols,
                  [Row("pyramidal", TINY, {"accuracy_m": 0.08, "completeness_m": 0.06, "flight_time_s": 1430})], verdict_buildings),
            Table("b", "Tiny house, GPS", "tab:e2e_reconstruction_quality_real", cols, [Row("pyramidal gps", OTHER, {"accuracy_m": 1.6})],
                  verdict_buildings)]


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


def test_shapes_table_flies_the_osm_shape_presets_only_when_named():
    from aerotraj.eval.experiments import OSM_SHAPES
    from aerotraj.world.presets import building_preset

    assert "shapes" not in [t.name for t in select(plan_tables(False), None)]
    (shapes,) = select(plan_tables(False), ["shapes"])
    presets = [r for r in shapes.rows if r.label in OSM_SHAPES]  # the code receiver's rows of the building presets
    assert [r.label for r in presets] == list(OSM_SHAPES) and all(r.case.method == "mission" for r in shapes.rows)
    assert [building_preset(r.case.building).roof_shape for r in presets] == ["hipped", "gabled", "hipped", "hipped", "flat"]
    assert len(building_preset(presets[-1].case.building).parts) == 2  # the tower on its podium
    assert "not run yet" in shapes.verdict({})


def test_shapes_table_flies_the_neighbourhood_as_one_mission_a_row_per_house():
    from aerotraj.eval.experiments import NEIGHBOURHOOD, table_results

    (shapes,) = select(plan_tables(True), ["shapes"])
    rows = {r.label: r for r in shapes.rows}
    houses = [r for r in shapes.rows if r.part]
    assert [r.label for r in houses] == [f"neighbourhood: {h}{g}" for h in ("l-hipped", "t-gabled", "u-hipped") for g in ("", " rtk")]
    assert {r.case.key for r in houses if r.label.endswith(" rtk")} == {rows["neighbourhood: u-hipped rtk"].case.key}  # one mission per receiver
    assert all(r.case.building == NEIGHBOURHOOD and r.case.scale == 1.0 for r in houses)  # the scene at full size in --quick
    assert rows["l-hipped"].case.scale == 0.4 and rows["l-hipped rtk"].case.config["gnss"] == "rtk"
    got = {"accuracy_m": 0.03, "completeness_m": 0.02, "shape_accuracy_m": 0.03, "shape_completeness_m": 0.05}
    res = table_results(shapes, {houses[0].case.key: {"buildings": {"l-hipped": got}}})
    assert res["neighbourhood: l-hipped"] == got and res["neighbourhood: t-gabled"] == {} and res["l-hipped"] == {}
    verdict = shapes.verdict({"a rtk": got, "a": {**got, "accuracy_m": 0.2, "shape_completeness_m": 0.03}})
    assert "with RTK 1 of 1 rows meet" in verdict and "1 of 2 rows with either receiver" in verdict and "a rtk 0.030/0.050" in verdict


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
    from aerotraj.eval.experiments import load_cases

    (out / "cases" / "broken.json").write_text('{"key": "x", "res')
    assert set(load_cases(out)) == {TINY.key}
    (out / "cases" / "broken.json").unlink()


def test_equal_runs_share_one_case_across_tables():
    tables = {t.name: t for t in plan_tables(True)}
    aerotraj = {t: [r.case.key for r in tables[t].rows if r.label.endswith("AeroTraj") or r.label in ("small-rect", "small-rect w", "low", "1 m/s")]
                for t in ("buildings", "recalibration", "baselines", "planner", "compression", "speed")}
    keys = {k for v in aerotraj.values() for k in v}
    assert len(keys) == 1, aerotraj
    full = {r.case.key for t in select(plan_tables(False), None) for r in t.rows if r.case}  # a run's default tables
    # 6 buildings each add AeroTraj's first HEAD_S seconds, which the baselines are compared with, and an unrefined run (50);
    # the speed table 3 m/s and four runs without deskew, one of them the sweeps table's (+5); the sweeps table's
    # not deskewed, instantaneous and true-pose runs of each building (+18, one shared with the speed table), and
    # its 2 m/s runs (+5: large-rect's is the speed table's).
    assert len(full) == 77
    quick = {r.case.key for t in select(list(tables.values()), None) for r in t.rows if r.case}
    assert len(quick) == 26  # gabled at 2 m/s: small-rect's is the speed table's
    not_deskewed = lambda t, label: next(r.case.key for r in tables[t].rows if r.label == label)  # noqa: E731
    assert not_deskewed("speed", "1 m/s, no deskew") == not_deskewed("sweeps", "small-rect not deskewed")
    # The baselines replay the first HEAD_S seconds in both modes; density is left out of --quick, and says so.
    both = (tables, {t.name: t for t in plan_tables(False)})
    kiss = [r.case for t in both for r in t["baselines"].rows if r.case.method == "kiss-icp"]
    assert all(c.replay_s == HEAD_S for c in kiss) and len(kiss) == 7
    gps = [r.case for t in both for r in t["baselines"].rows if "GPS" in r.label]
    assert all(c.replay_s == HEAD_S for c in gps) and len(gps) == 7
    heads = [r.case for t in both for r in t["baselines"].rows if r.label.endswith(HEAD_ROW)]
    assert all(c.replay_s == HEAD_S and c.method == "mission" and "positioning" not in c.config for c in heads) and len(heads) == 7
    assert all(r.case is None and r.note for r in tables["density"].rows) and "does not run" in tables["density"].note
    assert "first" in tables["baselines"].note and tables["baselines"].columns[2][0] == "slam_error_head_m"


def test_quick_tables_say_what_they_leave_out():
    md, doc = render(plan_tables(True), {}, quick=True)
    density = md.split("## Target density")[1].split("## ")[0]
    assert "Note: --quick does not run this table" in density and "**Verdict:** not run in this mode (see the note)" in density
    assert "| 1 points/m² | — (0.180) | — (0.240) | — (31 % of 7.5's) | — (—) | not run in --quick |" in density
    assert md.count(f"first {HEAD_S:g} s of the flight only") == 3 and "10 m pass along the wall" in md  # the baselines and ours on their piece
    assert [t["note"] != "" for t in doc["tables"]] == [False, False, True, False, False, False, True, True, True, True, True, True, True]


def test_a_run_without_recalibration_is_the_recalibrating_run_only_when_nothing_drifted():
    twin = {"accuracy_m": 0.04, "completeness_m": 0.03, "recalibrations": 0, "drift_events": 0, "wall_s": 50.0}
    tables = {t.name: t for t in plan_tables(True)}
    wo, w = (r.case for r in tables["recalibration"].rows)
    got = same_run(wo, {w.key: twin})
    assert got == {**twin, "same_run_as": w.key, "wall_s": 0.0}
    assert same_run(wo, {w.key: {**twin, "drift_events": 1}}) is None  # drift detected: recalibration changes the run
    assert same_run(wo, {w.key: {k: v for k, v in twin.items() if k != "drift_events"}}) is None  # saved before the count existed
    assert same_run(wo, {}) is None and same_run(w, {w.key: twin}) is None
    gps = next(r.case for r in tables["baselines"].rows if "GPS" in r.label)
    assert same_run(gps, {w.key: twin}) is None  # GPS-only positions differently: never the same run
    md, _ = render([tables["recalibration"]], {w.key: twin, wo.key: got}, quick=True)
    assert "same run as the recalibrating one" in md and "no drift exceeded the threshold" in md


def test_baselineverdict_compares_the_baselines_with_aerotraj_on_the_same_piece():
    head = {"accuracy_m": 0.04, "completeness_m": 0.03, "slam_error_head_m": 0.05}
    res = {"b AeroTraj": {"accuracy_m": 0.06, "completeness_m": 0.05}, f"b {HEAD_ROW}": head,
           "b SLAM-only (unmodified KISS-ICP)": {"accuracy_m": 0.05, "completeness_m": 0.2, "slam_error_head_m": 0.09}}
    for quick in (True, False):
        v = {t.name: t for t in plan_tables(quick)}["baselines"].verdict(res)
        assert "vs KISS-ICP: holds: AeroTraj better on 1 of 1 buildings" in v and "vs GPS-only: not run yet" in v
    # Better on the whole flight than KISS-ICP on its piece does not count: the piece is what is compared.
    worse = verdict_baselines({**res, f"b {HEAD_ROW}": {**head, "completeness_m": 0.3}})
    assert "vs KISS-ICP: does NOT hold" in worse and "0.040/0.300/0.050 m" in worse


def test_a_piece_of_a_flight_is_judged_on_what_it_saw():
    from aerotraj.frame import Frame

    # Truth on a 10 x 10 m wall (x = 0), 0.1 m apart; one frame 5 m in front of it sees y, z in [0, 2].
    y, z = np.meshgrid(np.arange(0, 10, 0.1), np.arange(0, 10, 0.1))
    truth = np.column_stack([np.zeros(y.size), y.ravel(), z.ravel()])
    ys, zs = np.meshgrid(np.arange(0, 2, 0.05), np.arange(0, 2, 0.05))
    pose = np.eye(4)
    pose[:3, 3] = (-5.0, 0.0, 0.0)
    frame = Frame(seq=0, t=0.0, points=np.column_stack([np.full(ys.size, 5.0), ys.ravel(), zs.ravel()]), pose_true=pose)
    seen = seen_truth(truth, [frame], max_range=100.0)
    assert len(seen) and seen[:, 1].max() < 2.0 + SEEN_RADIUS and seen[:, 2].max() < 2.0 + SEEN_RADIUS
    assert {(round(a, 1), round(b, 1)) for a, b in seen[:, 1:]} >= {(a, b) for a in np.arange(0, 2, 0.1).round(1) for b in np.arange(0, 2, 0.1).round(1)}
    assert len(seen_truth(truth, [frame], max_range=4.0)) == 0  # the model keeps returns up to its range only: so does the judge


def test_verdicts_say_plainly_when_the_papers_order_does_not_hold():
    good = {"0.5 m/s": {"accuracy_m": 0.3, "completeness_m": 0.2}, "1 m/s": {"accuracy_m": 0.1, "completeness_m": 0.05},
            "2 m/s": {"accuracy_m": 0.9, "completeness_m": 0.4}}
    assert verdict_speed(good).startswith("holds")
    bad = {**good, "0.5 m/s": {"accuracy_m": 0.05, "completeness_m": 0.2}}
    v = verdict_speed(bad)
    assert v.startswith("does NOT hold") and "0.5 m/s 0.050/0.200 m" in v
    rec = {"x w/o": {"accuracy_m": 0.2, "completeness_m": 0.1}, "x w": {"accuracy_m": 0.3, "completeness_m": 0.05}}
    v = verdict_recalibration(rec)
    assert v.startswith("does NOT hold: recalibration helps on 0 of 1") and "x: w 0.300/0.050 m vs w/o 0.200/0.100 m" in v
    same = verdict_recalibration({"x w/o": rec["x w/o"], "x w": rec["x w/o"]})
    assert same.startswith("does NOT hold") and "no recalibration flew" in same
    assert verdict_recalibration({"x w": rec["x w"]}) == "not run yet"  # the w/o side missing: no verdict
    assert verdict_speed({}) == "not run yet"


def test_cli_refuses_unknown_table_before_writing(tmp_path):
    from aerotraj.cli import app

    out = tmp_path / "exp"
    r = CliRunner().invoke(app, ["experiments", "--only", "buildings,nope", "--out", str(out)])
    assert r.exit_code == 2 and "error: only = 'nope'" in r.output and "Traceback" not in r.output
    assert not out.exists()


@pytest.mark.slow
def test_mission_reports_its_slam_error_and_kiss_replays_a_piece(tiny_run):
    out, _, _ = tiny_run
    ours = json.loads((out / "cases" / f"{TINY.key}.json").read_text())["result"]
    assert 0 < ours["slam_error_head_m"] < 0.3 and 0 < ours["slam_error_m"] < 0.3 and ours["drift_events"] == 0
    cols = (("accuracy_m", "accuracy (m)"), ("slam_error_head_m", "head"))
    table = Table("c", "Tiny house without recalibration, and KISS-ICP", "tab:reconstruction_with_recalibration", cols,
                  [Row("pyramidal w/o", NO_RECAL), Row("pyramidal kiss", KISS), Row("pyramidal gps", GPS_HEAD)], verdict_buildings)
    calls = []
    doc = run_experiments(out, only=["c"], tables=[table], on_case=lambda i, n, case, result: calls.append((case.key, result)))
    done = {k: r for k, r in calls if r is not None}
    # No drift on the recalibrating run: the run without recalibration is that run, not flown again.
    assert done[NO_RECAL.key]["same_run_as"] == TINY.key and done[NO_RECAL.key]["accuracy_m"] == ours["accuracy_m"]
    kiss = done[KISS.key]
    assert kiss["replayed_s"] == kiss["flight_time_s"] == 20.0 and kiss["frames_streamed"] == 26 and kiss["slam_error_m"] is None
    assert 0 <= kiss["slam_error_head_m"] < 1.0 and kiss["accuracy_m"] is not None
    gps = done[GPS_HEAD.key]  # the mission's first 20 s only: the same flight, stopped
    assert gps["frames_streamed"] == 26 and gps["flight_time_s"] <= 20.2 and gps["slam_error_m"] is None
    assert gps["slam_error_head_m"] > 3 * kiss["slam_error_head_m"] and gps["accuracy_m"] > ours["accuracy_m"]
    assert [k for k, _ in calls][::2] == [KISS.key, NO_RECAL.key, GPS_HEAD.key]  # missions without recalibration last
    assert doc["tables"][0]["rows"][0]["note"].startswith("same run as the recalibrating one")
