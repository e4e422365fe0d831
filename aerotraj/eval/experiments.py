"""`aerotraj experiments`: the paper's evaluation tables reproduced in simulation, our numbers next to
the paper's, with one verdict line per table saying whether the paper's ordering holds here.

A *case* is one run: a simulated mission (aerotraj.mission.Mission, buildings taken from the scene,
no recon flight; a scene preset's several buildings flown by one drone in turn, one row per building), one replay of the AeroTraj flight through unmodified KISS-ICP (the paper's
"SLAM-only" baseline), or one cell of the parameter sweep (aerotraj.eval.sweep, when it is there). A case
is named by what it runs, so tables share runs (AeroTraj on small-rect is one run for the building,
recalibration, baseline and compression tables). Each case's figures go to DIR/cases/<key>.json the
moment it finishes; a rerun skips saved cases, so a full run (hours) can be stopped and resumed.
After every case DIR/experiments.md and DIR/results.json are rebuilt from all saved cases. A mission
without recalibration is not flown again when its recalibrating twin detected no excessive drift
(`same_run`: recalibration acts only on a drift event, so it is the same run, frame for frame).

`--quick` (about 15 minutes on two cores) flies 0.4x-size buildings, every 10th frame, small-rect
only beyond the first table; in both modes the GPS-only and KISS-ICP baselines fly only the flight's
first HEAD_S seconds (unmodified KISS-ICP diverges at the first LiDAR-mount change and then takes seconds per
frame: 19 of the old quick run's 44 minutes; GPS-only's metre-off points make the metrics' nearest
neighbour queries slow: 5 minutes); the density table is left out (at that size both densities plan the
same flight) and the sweep cells fly 10 m passes. Each table's note says what it leaves out.
Frames are not cached across cases: ray casting is about 0.02 s of a mission's 0.1 s per frame
(the cloud's odometry is the rest), and one flight's frames would take about 400 MB in DIR.

Quality is aerotraj.report's per-building crop and metrics (the numbers `aerotraj demo` reports);
a run of part of the flight (the baselines, and the AeroTraj run of the same piece they are compared
with) is judged on the part of the building it saw (`seen_truth`).
Flight time is the collection flight with its return and recalibration legs (no recon: the paper's
tables add about 75-150 s of recon). SLAM error: position RMSE of the cloud's (or KISS-ICP's) sensor
poses against the truth over the first collection flight, and over its first HEAD_S seconds.
Libraries: pydantic (case JSON), rich (progress, in the command), KISS-ICP via aerotraj.slam.baselines.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Literal

from pydantic import BaseModel, ConfigDict, Field

from aerotraj.defaults import DEFAULT_STRIDE
from aerotraj.eval.verdicts import (CEILING, DESKEWED, FAST, HEAD_ROW, HEAD_S, INSTANT, NO_DESKEW, NO_RECAL_ROW, RAW, UNREFINED_ROW, fmt,
                                    verdict_baselines, verdict_buildings, verdict_compression, verdict_density, verdict_distance,
                                    verdict_hard, verdict_orientation, verdict_planner, verdict_recalibration, verdict_receivers, verdict_shapes, verdict_speed,
                                    verdict_sweeps)
from aerotraj.errors import InputError
from aerotraj.eval.runs import SEEN_RADIUS, run_replay, run_mission, run_sweep

BUILDINGS = ("tall-rect", "large-rect", "pentagon", "small-rect", "gabled", "plus")  # the paper's order
OSM_SHAPES = ("l-hipped", "t-gabled", "u-hipped", "courtyard-hipped", "tower-on-podium")  # issue 23: OSM's footprints and parts
NEIGHBOURHOOD = "neighbourhood"  # issue 23's scene of such houses with trees between them, flown as one mission
# Where SLAM struggles (issue 19): (row name, building preset, flight conditions of aerotraj.sim.conditions)
HARD = (("glass-tower", "glass-tower", ()), ("warehouse", "warehouse", ()), ("small-rect, windy", "small-rect", ("windy",)),
        ("tall-rect, gps-multipath", "tall-rect", ("gps-multipath",)))
OPT_IN = ("shapes", "hard", "receivers")  # tables a run has only when --only names them
FULL_STRIDE = DEFAULT_STRIDE  # stream every 4th frame (10 Hz -> 2.5 Hz), as the demo does
QUICK_STRIDE = 10  # 1 m between streamed frames at 1 m/s (2 m at 2 m/s): still registers; every 12th does not
NOT_DESKEWED = {"odometry": {"deskew": False}}  # the cloud setting of the rows without deskewing
QUICK_SCALE = 0.4  # --quick flies the same shapes at 40 % size (small-rect: 20 x 20 x 8 m)
QUICK_PASS_M = 10.0  # m of wall each --quick sweep cell flies (aerotraj.eval.sweep's default: 20)


class Case(BaseModel):
    """One run. `building`: a building preset, or (a mission) a scene preset of several, flown whole
    at full size (aerotraj.eval.runs.case_scene). `config`: MissionConfig fields (mission, kiss-icp) or SweepCell fields (sweep).
    `replay_s`: only the first `replay_s` seconds of the (first) flight are flown (None: all)."""

    model_config = ConfigDict(frozen=True)
    method: Literal["mission", "kiss-icp", "true-pose", "sweep"] = "mission"
    building: str = "small-rect"
    scale: float = Field(1.0, gt=0)
    config: dict = Field(default_factory=dict)
    replay_s: float | None = Field(None, gt=0)

    @property
    def key(self) -> str:
        items = [f"{k}={v}" for k, v in sorted(self.config.items())]
        head = [] if self.replay_s is None else [f"first{self.replay_s:g}s"]  # absent when None: full-run keys stay as they were
        text = "_".join([self.method, self.building, f"x{self.scale:g}", *head, *items])
        slug = re.sub(r"[^A-Za-z0-9.=_-]+", "-", text)
        return f"{slug[:90]}-{hashlib.sha1(text.encode()).hexdigest()[:8]}"


@dataclass
class Row:
    label: str
    case: Case | None  # None: the paper has the row, we cannot run it (the reason in `note`)
    paper: dict = field(default_factory=dict)
    note: str = ""
    part: str | None = None  # a scene's case: the building of its result this row shows


@dataclass
class Table:
    name: str  # what --only selects
    title: str
    source: str  # the paper's table or figure
    columns: tuple[tuple[str, str], ...]  # (result key, header)
    rows: list[Row]
    verdict: Callable[[dict[str, dict]], str]  # {row label: our result} -> one line
    note: str = ""  # how this mode's table departs from the paper's (printed under the source)


SHAPE_ACC, SHAPE_COMP = ("shape_accuracy_m", "shape accuracy (m)"), ("shape_completeness_m", "shape completeness (m)")
ACC, COMP, FLIGHT, RECAL, BW, SLAM = (("accuracy_m", "accuracy (m)"), ("completeness_m", "completeness (m)"),
                                      ("flight_time_s", "flight (s)"), ("recalibrations", "recalibrations"),
                                      ("uplink_mbps", "uplink at 10 Hz (Mbps)"), ("slam_error_m", "SLAM error (m)"))
SLAM_HEAD = ("slam_error_head_m", f"SLAM error, first {HEAD_S:g} s (m)")
LOD2_ROOF = ("lod2_roof_shape_rms_m", "LOD2 roof to true roof, shape RMS (m)")


# ------------------------------------------------------------------------------------ the plan

def _paper_buildings() -> dict[str, dict]:
    # tab:e2e_reconstruction_vs_building_types and tab:reconstruction_with_recalibration
    rows = {"tall-rect": (1147, 1430, 0.31, 0.08, 0.15, 0.06), "large-rect": (855, 1145, 0.87, 0.09, 0.35, 0.05),
            "pentagon": (891, 1204, 0.61, 0.11, 0.22, 0.08), "small-rect": (678, 864, 0.53, 0.12, 0.13, 0.09),
            "gabled": (667, 862, 0.32, 0.13, 0.11, 0.07), "plus": (620, 1063, 0.48, 0.16, 0.51, 0.07)}
    large = ("tall-rect", "large-rect", "pentagon")  # text: these needed two recalibration flights, the others one
    return {b: {"without": {"flight_time_s": v[0], "accuracy_m": v[2], "completeness_m": v[4], "recalibrations": 0},
                "with": {"flight_time_s": v[1], "accuracy_m": v[3], "completeness_m": v[5], "recalibrations": 2 if b in large else 1}}
            for b, v in rows.items()}


TABLE_NAMES = ("buildings", "recalibration", "baselines", "planner", "compression", "speed", "sweeps", "density", "distance", "orientation", "shapes",
               "hard", "receivers")


# long: one block per table of the paper, in its order, so each reads beside the paper's
def plan_tables(quick: bool) -> list[Table]:
    """Every table with its rows and cases; `quick` flies smaller copies of fewer buildings."""
    scale, stride = (QUICK_SCALE, QUICK_STRIDE) if quick else (1.0, FULL_STRIDE)
    buildings = ("small-rect", "gabled") if quick else BUILDINGS  # the buildings table
    compared = ("small-rect",) if quick else BUILDINGS  # the recalibration and baseline tables
    from aerotraj.mission import MissionConfig

    base = {"frame_stride": stride, "profile": "low", "recon": False}  # the paper's building tables are at low compression

    def canonical(**cfg) -> dict:  # only what differs from MissionConfig's defaults, so equal runs share a key
        return MissionConfig(**{**base, **cfg}).model_dump(mode="json", exclude_defaults=True)

    def mission(building: str, **cfg) -> Case:
        return Case(building=building, scale=scale, config=canonical(**cfg))

    def scene(name: str, **cfg) -> Case:  # every building of a scene preset in one mission, full size in both modes
        return Case(building=name, config=canonical(**cfg))

    # The baselines fly the first HEAD_S seconds only, also in a full run: there unmodified KISS-ICP
    # took over 13 minutes for the first 300 s of one full-size building on this machine.
    def kiss(building: str) -> Case:
        return Case(method="kiss-icp", building=building, scale=scale, config=canonical(recalibrate=False), replay_s=HEAD_S)

    def gps(building: str) -> Case:
        return Case(building=building, scale=scale, config=canonical(positioning="gps", recalibrate=False), replay_s=HEAD_S)

    def head(building: str) -> Case:  # AeroTraj on the piece the baselines fly, judged like them
        return Case(building=building, scale=scale, config=canonical(), replay_s=HEAD_S)

    head_note = f"first {HEAD_S:g} s of the flight only"

    paper = _paper_buildings()
    real = {"AeroTraj": {"accuracy_m": 0.13, "completeness_m": 0.09}, "GPS-only": {"accuracy_m": 1.60, "completeness_m": 0.53},
            "SLAM-only": {"accuracy_m": 2.30, "completeness_m": 1.30}}  # tab:e2e_reconstruction_quality_real (Cartographer)
    tables = [
        Table("buildings", "Six buildings: AeroTraj flight duration and quality", "tab:e2e_reconstruction_vs_building_types",
              (FLIGHT, ACC, COMP, RECAL), [Row(b, mission(b), paper[b]["with"]) for b in buildings], verdict_buildings),
        Table("recalibration", "With (w) and without (w/o) recalibration", "tab:reconstruction_with_recalibration",
              (FLIGHT, ACC, COMP, RECAL), [Row(f"{b} {w}", mission(b, recalibrate=(w == "w")), paper[b]["with" if w == "w" else "without"])
                                           for b in compared for w in ("w/o", "w")], verdict_recalibration),
        Table("baselines", "AeroTraj vs GPS-only vs SLAM-only", "tab:e2e_reconstruction_quality_real (paper: one real 70x40x20 m building)",
              (ACC, COMP, SLAM_HEAD, FLIGHT), [r for b in compared for r in (
                  Row(f"{b} AeroTraj", mission(b), real["AeroTraj"]),
                  Row(f"{b} {HEAD_ROW}", head(b), {}, head_note),
                  Row(f"{b} GPS-only", gps(b), real["GPS-only"], head_note),
                  Row(f"{b} SLAM-only (unmodified KISS-ICP)", kiss(b), real["SLAM-only"], head_note),
                  Row(f"{b} {NO_RECAL_ROW}", mission(b, recalibrate=False)),
                  Row(f"{b} {UNREFINED_ROW}", mission(b, recalibrate=False, refine=False)))],
              verdict_baselines,
              (f"the two baselines fly only the first {HEAD_S:g} s of the flight (unmodified KISS-ICP slows to seconds per "
               f"frame once it diverges), and so does the '{HEAD_ROW}' row they are compared with. A run of part of the flight "
               f"is judged on the part of the building it saw: its completeness is over the ground-truth points within "
               f"{SEEN_RADIUS:g} m of the returns its frames took from their true poses (aerotraj.eval.runs.seen_truth).")),
        Table("planner", "AeroTraj-st (rectilinear trajectory) vs AeroTraj", "tab:trajectory_planning",
              (ACC, COMP, FLIGHT, RECAL), [r for b, st, at in (("large-rect", (0.21, 0.24, 1520), (0.09, 0.05, 1430)),
                                                               ("small-rect", (0.25, 0.14, 900), (0.12, 0.09, 864)))
                                           if not quick or b == "small-rect"
                                           for r in (Row(f"{b} AeroTraj-st", mission(b, planner="rectilinear"), dict(zip(("accuracy_m", "completeness_m", "flight_time_s"), st))),
                                                     Row(f"{b} AeroTraj", mission(b), dict(zip(("accuracy_m", "completeness_m", "flight_time_s"), at))))],
              verdict_planner),
        Table("compression", "Compression profiles (small-rect)", "tab:reconstruction_vs_compression (AirSim small building)",
              (BW, ACC, COMP), [Row("viewpoint", None, {"uplink_mbps": 42.7, "accuracy_m": 0.10, "completeness_m": 0.08},
                                    "no viewpoint codec in aerotraj.compress; its points equal lossless'")]
              + [Row(p, mission("small-rect", profile=p), dict(zip(("uplink_mbps", "accuracy_m", "completeness_m"), v)))
                 for p, v in (("lossless", (7.86, 0.10, 0.10)), ("low", (3.80, 0.12, 0.09)), ("medium", (2.50, 0.35, 0.09)), ("high", (1.27, 0.44, 0.10)))
                 if not quick or p in ("low", "high")], verdict_compression),
        Table("speed", "Flight speed, on rolling sweeps deskewed and not", "tab:flight_speeds (large rectangle)", (ACC, COMP, SHAPE_ACC, SHAPE_COMP, FLIGHT, RECAL),
              [r for s, v in ((0.5, (0.43, 0.34, 2045)), (1.0, (0.09, 0.05, 1145)), (2.0, (0.91, 0.45, 768)), (3.0, ()))
               for r in (Row(f"{s:g} m/s", mission("small-rect" if quick else "large-rect", speed=s), dict(zip(("accuracy_m", "completeness_m", "flight_time_s"), v))),
                         Row(f"{s:g} m/s, {NO_DESKEW}", mission("small-rect" if quick else "large-rect", speed=s, cloud=NOT_DESKEWED)))],
              verdict_speed),
        Table("sweeps", "Rolling sweeps: deskewed, not deskewed, instantaneous, and the true-pose ceiling", "issue 18 (no paper table)",
              (SHAPE_ACC, SHAPE_COMP, ACC, COMP, SLAM, LOD2_ROOF), [r for b in buildings for r in (
                  Row(f"{b} {DESKEWED}", mission(b)), Row(f"{b} {FAST}", mission(b, speed=2.0)), Row(f"{b} {RAW}", mission(b, cloud=NOT_DESKEWED)),
                  Row(f"{b} {INSTANT}", mission(b, sweep="instant")),
                  Row(f"{b} {CEILING}", Case(method="true-pose", building=b, scale=scale, config=canonical(recalibrate=False))))],
              verdict_sweeps, "judged on the shape figures (after the rigid fit onto the truth), which leave out the take-off "
                              "heading's error that the georeferenced ones carry; the ceiling: the same planned flight with every frame at "
                              "its true pose and every point moved by the true motion of its sweep, uncompressed (aerotraj.eval.runs.run_replay)"),
        Table("density", "Target density", "text, Sensitivity: Target Density (tall rectangle)", (ACC, COMP, FLIGHT, RECAL),
              [Row(f"{d:g} points/m²", None if quick else mission("tall-rect", density=d), v, "not run in --quick" if quick else "")
               for d, v in ((1.0, {"accuracy_m": 0.18, "completeness_m": 0.24, "flight_time_s": "31 % of 7.5's"}),
                            (7.5, {"accuracy_m": 0.08, "completeness_m": 0.06}))], verdict_density,
              f"--quick does not run this table: at {QUICK_SCALE:g}x size one swath covers each wall, so the 1 and 7.5 points/m² "
              "plans are the same flight; a full run flies the paper's tall rectangle at both densities." if quick else ""),
    ]
    tables += _sweep_tables(quick)
    tables.append(_shapes_table(mission, scene))
    tables.append(_hard_table(mission, paper["small-rect"]))
    tables.append(Table("receivers", "Georeferencing with each GNSS receiver: code (metres) and RTK (centimetres)",
                        "issue 19 (no paper table; opt-in: --only receivers)", (ACC, COMP, SHAPE_ACC, SHAPE_COMP, RECAL),
                        [Row(f"{b} {g}", mission(b, **({"gnss": g} if g != "code" else {}))) for b in buildings for g in ("code", "rtk")],
                        verdict_receivers, "the take-off state from the drone's own sensors; at the end the cloud refines the "
                                           "session's placement from the GPS track (aerotraj.slam.placement)"))
    return tables


def _shapes_table(mission: Callable[..., Case], scene: Callable[..., Case]) -> Table:
    """Issue 23's presets, and its neighbourhood scene's houses, with the code receiver and with RTK
    ('<row> rtk'): the goal is georeferenced with RTK and on the shape with both."""
    from aerotraj.world.presets import scene_preset

    receiver = lambda g: {} if g == "code" else {"gnss": g}  # noqa: E731
    suffix = lambda g: "" if g == "code" else f" {g}"  # noqa: E731
    houses = [b.name for b in scene_preset(NEIGHBOURHOOD).buildings]
    rows = ([Row(f"{b}{suffix(g)}", mission(b, **receiver(g))) for b in OSM_SHAPES for g in ("code", "rtk")]
            + [Row(f"{NEIGHBOURHOOD}: {h}{suffix(g)}", scene(NEIGHBOURHOOD, **receiver(g)), part=h) for h in houses for g in ("code", "rtk")])
    return Table("shapes", "Pitched roofs on L, T, U and courtyard footprints, a tower on a podium, and a neighbourhood of such houses",
                 "issue 23 (no paper table; opt-in: --only shapes)", (FLIGHT, ACC, COMP, SHAPE_ACC, SHAPE_COMP, RECAL), rows, verdict_shapes,
                 f"the {NEIGHBOURHOOD} ({', '.join(houses)} side by side, trees between them) is one mission, one drone flying "
                 "each house in turn, each judged on its own truth; at full size also in --quick (the 20 m stand-off and the "
                 "trees' clearance from the walls do not scale, so the gaps between the houses cannot)")


def _hard_table(mission: Callable[..., Case], paper: dict[str, dict]) -> Table:
    """Issue 19's hard scenes, each flown with and without recalibration, beside the paper's small
    rectangle (its recalibration table's 0.53 -> 0.12 m)."""
    return Table("hard", "Hard scenes: with and without recalibration",
                 "tab:reconstruction_with_recalibration, small rectangle; text: on average 70 % better accuracy at 35 % longer "
                 "flights (no paper table of these scenes; opt-in: --only hard)",
                 (ACC, COMP, SHAPE_ACC, SHAPE_COMP, FLIGHT, RECAL),
                 [Row(f"{name} {w}", mission(b, recalibrate=(w == "w"), **({"conditions": list(cond)} if cond else {})),
                      paper["with" if w == "w" else "without"]) for name, b, cond in HARD for w in ("w/o", "w")],
                 verdict_hard,
                 "glass: most returns lost on the curtain wall's panes (aerotraj.sim.glass); warehouse: a long facade without "
                 "features; windy: an 11 m/s gusty wind pushes the drone off its track (aerotraj.sim.wind); gps-multipath: the "
                 "fix degrades beside the walls (aerotraj.sim.multipath)")


def _sweep_tables(quick: bool) -> list[Table]:
    """The parameter study (fig:param_study): SLAM error against distance and LiDAR orientation."""
    distances = (10.0, 20.0, 40.0) if quick else (10.0, 20.0, 30.0, 40.0)
    angles = (0.0, 90.0) if quick else (0.0, 45.0, 90.0)
    paper_d = {10.0: "lowest", 20.0: "about 1 m", 30.0: "> 1 m", 40.0: "> 1 m"}
    paper_o = {0.0: "lowest (parallel)", 90.0: "highest (perpendicular)"}
    extra = {"pass_length": QUICK_PASS_M} if quick else {}
    cell = lambda d, o: Case(method="sweep", building="small-rect-wall", config={"lidar": "ouster-os1-64", "speed": 1.0,  # noqa: E731
                                                                                  "distance": d, "orientation_deg": o, "seed": 0, **extra})
    note = (f"--quick: {', '.join(f'{d:g}' for d in distances)} m / {', '.join(f'{o:g}°' for o in angles)} only, each a "
            f"{QUICK_PASS_M:g} m pass along the wall (a full run: 20 m)." if quick else "")
    return [
        Table("distance", "Distance from the building (parallel orientation, 1 m/s)", "fig:parallel_slam_vs_height_speed", (SLAM, ACC, COMP, FLIGHT),
              [Row(f"{d:g} m", cell(d, 0.0), {"slam_error_m": paper_d[d]}) for d in distances], verdict_distance, note),
        Table("orientation", "LiDAR orientation (20 m, 1 m/s; 0° = parallel)", "fig:parallel_vs_other_orientations", (SLAM, ACC, COMP, FLIGHT),
              [Row(f"{o:g}°", cell(20.0, o), {"slam_error_m": paper_o.get(o, "between")}) for o in angles], verdict_orientation, note),
    ]


# ------------------------------------------------------------------------------------ verdicts

RUNNERS = {"mission": run_mission, "kiss-icp": run_replay, "true-pose": run_replay, "sweep": run_sweep}


def same_run(case: Case, done: dict[str, dict]) -> dict | None:
    """The result of `case` without running it, where a saved run is provably the same flight: a
    mission without recalibration is the recalibrating mission's run when that one detected no
    excessive drift (recalibration only acts on a drift event: same frames, same pipeline). None
    otherwise (also when the twin is not run, or was saved without its drift count)."""
    if case.method != "mission" or case.config.get("recalibrate") is not False:
        return None
    twin = case.model_copy(update={"config": {k: v for k, v in case.config.items() if k != "recalibrate"}})  # recalibrate=True: the default
    r = done.get(twin.key)
    if r is None or r.get("drift_events") != 0 or r.get("recalibrations") != 0:
        return None
    return {**r, "same_run_as": twin.key, "wall_s": 0.0}


def run_case(case: Case, work: Path, progress=None) -> dict:
    """Run one case in `work` (removed afterwards); its figures plus the wall time."""
    progress = progress or (lambda phase, done, total: None)
    t0 = time.time()
    try:
        out = RUNNERS[case.method](case, Path(work), progress)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {**out, "wall_s": round(time.time() - t0, 1)}


# ------------------------------------------------------------------------------------ the whole run

def select(tables: list[Table], only: list[str] | None, known=TABLE_NAMES) -> list[Table]:
    """The tables named in `only` (names, or comma-separated lists of them); all but OPT_IN when empty."""
    if not only:
        return [t for t in tables if t.name not in OPT_IN]
    names = [n.strip() for part in only for n in part.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if unknown or not names:
        raise InputError("only", ",".join(unknown) or ",".join(only), f"table names, one or more of {', '.join(known)}")
    return [t for t in tables if t.name in names]


def load_cases(out: Path) -> dict[str, dict]:
    """Saved case results by key (a file that does not parse is ignored, so the case reruns)."""
    done = {}
    for p in sorted((Path(out) / "cases").glob("*.json")):
        try:
            d = json.loads(p.read_text())
            done[d["key"]] = d["result"]
        except (ValueError, KeyError):
            continue
    return done


def _save_case(out: Path, case: Case, result: dict) -> None:
    d = Path(out) / "cases"
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / f"{case.key}.json.tmp"
    tmp.write_text(json.dumps({"key": case.key, "case": case.model_dump(), "result": result}, indent=1, default=float))
    tmp.replace(d / f"{case.key}.json")


def table_results(table: Table, done: dict[str, dict]) -> dict[str, dict]:
    """{row label: its result}: the case's figures, or for a row of a scene's case its building's."""
    out = {}
    for r in table.rows:
        res = done.get(r.case.key, {}) if r.case else {}
        out[r.label] = res.get("buildings", {}).get(r.part, {}) if r.part and res else res
    return out


def render(tables: list[Table], done: dict[str, dict], quick: bool) -> tuple[str, dict]:
    """experiments.md text and the results.json document, from the saved cases."""
    mode = (f"--quick: small-rect (and gabled in the first table) at {QUICK_SCALE:g}x size in every table, every {QUICK_STRIDE}th frame "
            f"streamed; fewer rows than a full run (each table's note says what --quick leaves out)" if quick
            else f"full: paper-size buildings, every {FULL_STRIDE}th frame streamed")
    lines = ["# AeroTraj experiments: the paper's tables in simulation", "",
             f"Mode {mode}. OS1-64, 20 m, 1 m/s, 7.5 points/m², low compression unless a table varies it; buildings from the "
             "scene (no recon), flight = collection + return/recalibration legs. Each cell: ours (paper).", ""]
    doc = {"mode": "quick" if quick else "full", "tables": []}
    for t in tables:
        res = table_results(t, done)
        verdict = t.verdict(res) if any(r.case for r in t.rows) else "not run in this mode (see the note)"
        lines += [f"## {t.title}", "", f"Paper: {t.source}.", "", *([f"Note: {t.note}", ""] if t.note else []),
                  "| case | " + " | ".join(h for _, h in t.columns) + " | note |",
                  "|---" * (len(t.columns) + 2) + "|"]
        rows = []
        for r in t.rows:
            ours = res[r.label]
            same = "same run as the recalibrating one: it detected no excessive drift, so nothing differs" if ours.get("same_run_as") else ""
            note = "; ".join(n for n in (r.note, ours.get("skipped", ""), same) if n) or ("" if ours else "not run yet")
            cells = [f"{fmt(ours.get(k))} ({fmt(r.paper.get(k))})" for k, _ in t.columns]
            lines.append(f"| {r.label} | " + " | ".join(cells) + f" | {note} |")
            rows.append({"label": r.label, "case": r.case.key if r.case else None, "ours": ours, "paper": r.paper, "note": note})
        lines += ["", f"**Verdict:** {verdict}", ""]
        doc["tables"].append({"name": t.name, "title": t.title, "source": t.source, "note": t.note, "rows": rows, "verdict": verdict})
    return "\n".join(lines), doc


def write_outputs(out: Path, tables: list[Table], done: dict[str, dict], quick: bool) -> dict:
    text, doc = render(tables, done, quick)
    for name, body in (("experiments.md", text), ("results.json", json.dumps(doc, indent=1, default=float))):
        tmp = Path(out) / f"{name}.tmp"
        tmp.write_text(body)
        tmp.replace(Path(out) / name)
    return doc


def run_experiments(out: Path, quick: bool = False, only: list[str] | None = None,
                    on_case: Callable[[int, int, Case, dict | None], None] | None = None,
                    progress: Callable[[str, float, float], None] | None = None, tables: list[Table] | None = None) -> dict:
    """Run the selected tables' missing cases (each saved when it finishes), then write the
    selected tables and every other one with saved results; returns the results.json document.
    `tables` defaults to `plan_tables(quick)`. `on_case(i, n, case, result)` is called before
    (result None) and after each case."""
    out = Path(out)
    everything = plan_tables(quick) if tables is None else tables
    chosen = select(everything, only, [t.name for t in everything])
    out.mkdir(parents=True, exist_ok=True)
    done = load_cases(out)
    todo, seen = [], set()
    for t in chosen:
        for r in t.rows:
            if r.case is not None and r.case.key not in done and r.case.key not in seen:
                seen.add(r.case.key)
                todo.append(r.case)
    todo.sort(key=lambda c: c.method == "mission" and c.config.get("recalibrate") is False)  # the recalibrating twins first (same_run)
    on_case = on_case or (lambda i, n, case, result: None)
    for i, case in enumerate(todo):
        on_case(i, len(todo), case, None)
        result = same_run(case, done) or run_case(case, out / "work" / case.key, progress)
        _save_case(out, case, result)
        done[case.key] = result
        on_case(i, len(todo), case, result)
        write_outputs(out, [t for t in everything if t in chosen or any(r.case and r.case.key in done for r in t.rows)], done, quick)
    shutil.rmtree(out / "work", ignore_errors=True)
    shown = [t for t in everything if t in chosen or any(r.case and r.case.key in done for r in t.rows)]
    return write_outputs(out, shown, done, quick)
