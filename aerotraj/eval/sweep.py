"""The flight-parameter sweep (paper, "Data Collection Parameter Choices"): SLAM error, model quality
and flight time for every combination of speed, distance and LiDAR orientation.

One *cell* (`SweepCell`) flies a short, representative collection pass in the simulator: a straight
pass along the south wall of the textured "small-rect" building (50 m wall, 20 m high, facade detail,
terrain, trees), `pass_length` metres long, at the wall's mid-height and `distance` metres from it,
at `speed`, with the LiDAR turned `orientation_deg` about the wall's normal from the parallel mount
(0 = spin axis vertical, scan lines along the motion; 90 = spin axis along the motion, the paper's
perpendicular). GPS and IMU carry their noise models (aerotraj.sim.sensors). Our LiDAR-inertial
odometry (aerotraj.slam.odometry) estimates the poses from the true start pose; the model is
assembled from the estimated poses (aerotraj.model.assemble) and compared with the scene's ground
truth (aerotraj.model.metrics) on the band of the wall the pass is meant to cover (the frame's
swath at the target density, `swath_width`). `evaluate_cell` returns

* slam_error_m: RMSE of the estimated positions against the truth over the pass (ATE with the start
  pose given, no alignment), with slam_end_error_m and slam_drift_pct (end error in % of distance);
* accuracy_m / completeness_m: the paper's RMSE measures on that band;
* flight_time_s: the planned model-collection flight of the whole reference building at this
  distance and speed, battery swaps at 25 min included (aerotraj.plan.collection, parallel mount;
  the swap itself is not flight time); for other orientations its scanning
  legs are scaled by the ratio of swath widths (the planner lays cells for the parallel mount only),
  transits unchanged.

The accuracy figure has a floor of about 0.08 m: the truth is sampled on a 0.2 m grid and the
measure is point to point (paper), so a perfect model reads 0.08 m; differences above it are SLAM's.

`run_sweep` runs the cells as Ray tasks (a local Ray instance with `workers` CPUs, or an existing
cluster by address). The driver writes each finished cell to DIR/cells/<key>.json the moment it
arrives (atomic rename; on a cluster the files land on the driver's machine), so an interrupted
run keeps every finished cell and a rerun skips them; a task whose worker dies is retried by Ray
(max_retries). `recommend` picks the shortest flight among the cells within a tolerance of the best
SLAM error, accuracy and completeness; `write_outputs` writes the table (markdown + JSON), the heat
maps (matplotlib) and the comparison with the paper's choice. Ray rather than a home-made process
pool: the same code runs on a cluster, with retries and scheduling for free.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np
from pydantic import BaseModel, Field

from aerotraj.atomic_file import write_text_atomically
from aerotraj.errors import InputError, require
from aerotraj.parallel import init_local_ray
from aerotraj.eval.sweep_cell import (THREAD_VARS, DEFAULT_DISTANCES, DEFAULT_ORIENTATIONS, DEFAULT_SPEEDS, PAPER_CHOICE, SCENE,
                                      TABLE_KEYS, SweepCell, evaluate_cell)


def grid(lidar: str, speeds=DEFAULT_SPEEDS, distances=DEFAULT_DISTANCES, orientations=DEFAULT_ORIENTATIONS, seed: int = 0, **cell) -> list[SweepCell]:
    """Every combination, in a fixed order (orientation, distance, speed)."""
    from aerotraj.lidar import preset

    preset(lidar)  # an unknown name fails here, not in a worker
    for name, values in (("speeds", speeds), ("distances", distances), ("orientations", orientations)):
        require(len(values) > 0, name, list(values), "give at least one value")
    try:
        return [SweepCell(lidar=lidar, speed=v, distance=d, orientation_deg=o, seed=seed, **cell)
                for o in orientations for d in distances for v in speeds]
    except ValueError as exc:  # pydantic's ValidationError
        err = exc.errors()[0]
        raise InputError(".".join(map(str, err["loc"])) or "cell", err.get("input"), err["msg"]) from None


def cell_path(out: Path, cell: SweepCell) -> Path:
    return Path(out) / "cells" / f"{cell.key}.json"


def load_done(out: Path, cells: list[SweepCell]) -> dict[str, dict]:
    """Finished cells already in out/cells (a partial or unreadable file counts as not done)."""
    done = {}
    for c in cells:
        p = cell_path(out, c)
        try:
            r = json.loads(p.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            continue
        if r.get("key") == c.key:
            done[c.key] = r
    return done


def _remote_evaluate(cell_json: str) -> dict:
    return evaluate_cell(SweepCell.model_validate_json(cell_json))


def run_sweep(cells: list[SweepCell], out: Path, workers: int = 1, address: str | None = None,
              progress: Callable[[int, int, dict | None], None] | None = None) -> list[dict]:
    """Evaluate the cells not yet in out/cells on Ray; each result is written as soon as it
    arrives. Returns all results in the cells' order. `progress(done, total, result)`."""
    import ray

    out = Path(out)
    require(workers >= 1, "workers", workers, "at least 1")
    results = load_done(out, cells)
    # Longest first (frames flown ~ pass length / speed), so no long cell is left alone at the end.
    todo = sorted((c for c in cells if c.key not in results), key=lambda c: -c.pass_length / c.speed)
    total = len(cells)
    if progress:
        progress(len(results), total, None)
    if todo:
        env = {v: "1" for v in THREAD_VARS}
        started = not ray.is_initialized()
        if started:
            if address:
                ray.init(address=address, runtime_env={"env_vars": env}, log_to_driver=False)
            else:
                init_local_ray(workers, env)
        # Ctrl-C is taken by our handler and acted on between short waits: left to the default
        # handler, it reached the driver only after further cells had finished (under load, the
        # whole sweep), as if ignored.
        interrupted = threading.Event()
        on_main = threading.current_thread() is threading.main_thread()
        previous = signal.signal(signal.SIGINT, lambda *_: interrupted.set()) if on_main else None
        try:
            task = ray.remote(num_cpus=1, max_retries=3)(_remote_evaluate)
            pending = {task.remote(c.model_dump_json()): c for c in todo}
            while pending:
                if interrupted.is_set():
                    raise KeyboardInterrupt
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
                for ref in ready:
                    cell = pending.pop(ref)
                    r = ray.get(ref)
                    write_text_atomically(cell_path(out, cell), json.dumps(r, indent=1))
                    results[cell.key] = r
                    if progress:
                        progress(len(results), total, r)
        finally:
            if previous is not None:
                signal.signal(signal.SIGINT, previous)
            if started:
                ray.shutdown()
    return [results[c.key] for c in cells]


# ------------------------------------------------------------------------------ recommendation

class Tolerance(BaseModel):
    """How much worse than the best cell a cell may be and still count as good (metres)."""

    slam_m: float = Field(0.25, ge=0, description="on the SLAM error extrapolated over the building's flight")
    accuracy_m: float = Field(0.05, ge=0)
    completeness_m: float = Field(0.05, ge=0)


def _mean_over_seeds(results: list[dict]) -> list[dict]:
    """One row per (lidar, speed, distance, orientation): the table's figures averaged over seeds."""
    rows: dict[tuple, dict] = {}
    for r in results:
        c = r["cell"]
        k = (c["lidar"], c["speed"], c["distance"], c["orientation_deg"])
        row = rows.setdefault(k, {"lidar": k[0], "speed": k[1], "distance": k[2], "orientation_deg": k[3], "seeds": 0,
                                  **{m: 0.0 for m in TABLE_KEYS}, "slam_flight_error_m": 0.0})
        row["seeds"] += 1
        for m in TABLE_KEYS:
            row[m] += r[m]
        # The pass's error per metre flown, over the whole building's flight (linear growth: what a
        # 20 m pass cannot show by itself, a cell with twice the drift per metre but half the
        # flight ends up alike).
        row["slam_flight_error_m"] += r["slam_error_m"] / max(r["distance_flown_m"], 1e-9) * r["flight_time_s"] * c["speed"]
    for row in rows.values():
        for m in (*TABLE_KEYS, "slam_flight_error_m"):
            row[m] = round(row[m] / row["seeds"], 4)
    return sorted(rows.values(), key=lambda r: (r["orientation_deg"], r["distance"], r["speed"]))


def recommend(rows: list[dict], tol: Tolerance | None = None) -> dict:
    """The combination with the shortest flight among those whose SLAM error (extrapolated over the
    building's flight), accuracy and completeness are each within `tol` of the best cell's (the
    paper's trade: fly no slower or closer than SLAM needs). Ties go to the lower SLAM error."""
    tol = tol or Tolerance()
    best = {m: min(r[m] for r in rows) for m in ("slam_flight_error_m", "accuracy_m", "completeness_m")}
    good = [r for r in rows if r["slam_flight_error_m"] <= best["slam_flight_error_m"] + tol.slam_m
            and r["accuracy_m"] <= best["accuracy_m"] + tol.accuracy_m
            and r["completeness_m"] <= best["completeness_m"] + tol.completeness_m]
    pick = min(good, key=lambda r: (r["flight_time_s"], r["slam_flight_error_m"], r["speed"], r["distance"], r["orientation_deg"]))
    return {"speed": pick["speed"], "distance": pick["distance"], "orientation_deg": pick["orientation_deg"],
            "row": pick, "best": best, "tolerance": tol.model_dump(), "acceptable_cells": len(good), "cells": len(rows)}


def _find(rows, **want):
    for r in rows:
        if all(r[k] == v for k, v in want.items()):
            return r
    return None


def _fmt(r: dict) -> str:
    return (f"SLAM error {r['slam_error_m']:.3f} m over the pass ({r['slam_flight_error_m']:.2f} m over the flight), accuracy {r['accuracy_m']:.3f} m, completeness "
            f"{r['completeness_m']:.3f} m, flight {r['flight_time_s']:.0f} s")


_ODOMETRY = ("Our odometry predicts each frame from the 200 Hz IMU and registers it to a local map of recent "
             "keyframes, not to the previous frame alone, so it keeps track where the paper's Cartographer lost it "
             "for want of overlap between successive frames.")
_REASONS = {
    "speed": lambda a, b: (f"At {a['speed']:g} m/s frames are {a['speed'] / 10:.2f} m apart (10 Hz) against {b['speed'] / 10:.2f} m. "
                           + _ODOMETRY + " The simulated sweeps are instantaneous, though: a real LiDAR smears each sweep over "
                           f"{a['speed'] / 10:.2f} m of travel, which this sweep cannot see (deskew it, or keep the paper's speed)."),
    "distance": lambda a, b: (f"The planner sizes its cells by the swath at the target density ({a['swath_width_m']:.1f} m at "
                              f"{a['distance']:g} m, {b['swath_width_m']:.1f} m at {b['distance']:g} m) and flies the building in "
                              f"{a['flight_time_s']:.0f} s against {b['flight_time_s']:.0f} s."),
    "orientation_deg": lambda a, b: (f"Turned {a['orientation_deg']:g} deg the swath across the motion is {a['swath_width_m']:.1f} m "
                                     f"against {b['swath_width_m']:.1f} m parallel (fewer passes); successive frames overlap less, "
                                     "but " + _ODOMETRY[0].lower() + _ODOMETRY[1:]),
}


def compare_with_paper(rows: list[dict], rec: dict) -> list[str]:
    """Plain sentences: our recommendation next to the paper's choice, with the numbers behind each
    parameter where they differ (the cell that changes only that parameter back to the paper's)."""
    p = PAPER_CHOICE
    lines = [f"Recommended: {rec['speed']:g} m/s, {rec['distance']:g} m, orientation {rec['orientation_deg']:g} deg "
             f"({_fmt(rec['row'])}). Paper: {p['speed']:g} m/s, {p['distance']:g} m, parallel (0 deg)."]
    at_paper = _find(rows, speed=p["speed"], distance=p["distance"], orientation_deg=p["orientation_deg"])
    if at_paper is not None:
        lines.append(f"At the paper's choice: {_fmt(at_paper)}.")
    names = {"speed": ("speed", "m/s"), "distance": ("distance", "m"), "orientation_deg": ("orientation", "deg")}
    tol = rec["tolerance"]
    for key, (name, unit) in names.items():
        if rec[key] == p[key]:
            lines.append(f"{name}: same as the paper ({p[key]:g} {unit}).")
            continue
        other = _find(rows, **{**{k: rec[k] for k in names}, key: p[key]})
        if other is None:
            lines.append(f"{name}: {rec[key]:g} {unit} vs the paper's {p[key]:g} {unit}; the paper's value was not in the grid.")
            continue
        a, b = rec["row"], other
        worse = [m for m, t in (("slam_flight_error_m", tol["slam_m"]), ("accuracy_m", tol["accuracy_m"]), ("completeness_m", tol["completeness_m"]))
                 if a[m] > b[m] + t]
        why = (f"with {p[key]:g} {unit} (the rest unchanged): {_fmt(b)}; with {rec[key]:g} {unit}: {_fmt(a)}. ")
        if not worse and a["flight_time_s"] < b["flight_time_s"]:
            why += (f"Both are within the tolerance of the best cell ({tol['slam_m']:g} m SLAM over the flight, {tol['accuracy_m']:g} m accuracy, "
                    f"{tol['completeness_m']:g} m completeness), so the {100 * (1 - a['flight_time_s'] / b['flight_time_s']):.0f}% "
                    f"shorter flight wins. {_REASONS[key](a, b)}")
        elif a["slam_flight_error_m"] < b["slam_flight_error_m"]:
            why += "The paper's value gives a larger SLAM error over the flight here."
        lines.append(f"{name}: {rec[key]:g} {unit} vs the paper's {p[key]:g} {unit}: {why}")
    return lines


# ------------------------------------------------------------------------------------ products

def table_markdown(rows: list[dict]) -> str:
    head = ("| orientation (deg) | distance (m) | speed (m/s) | SLAM RMSE (m) | SLAM end (m) | drift (%) | accuracy (m) | completeness (m) "
            "| flight time (s) | swath (m) | SLAM over flight (m) |")
    out = [head, "|" + "---|" * 11]
    for r in rows:
        out.append(f"| {r['orientation_deg']:g} | {r['distance']:g} | {r['speed']:g} | {r['slam_error_m']:.4f} | {r['slam_end_error_m']:.4f} | "
                   f"{r['slam_drift_pct']:.3f} | {r['accuracy_m']:.4f} | {r['completeness_m']:.4f} | {r['flight_time_s']:.0f} | {r['swath_width_m']:.1f} | {r['slam_flight_error_m']:.3f} |")
    return "\n".join(out) + "\n"


def heatmaps(rows: list[dict], path: Path, title: str = "") -> Path:
    """One row of panels per orientation: SLAM error, accuracy, flight time over speed x distance."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    speeds = sorted({r["speed"] for r in rows})
    dists = sorted({r["distance"] for r in rows})
    orients = sorted({r["orientation_deg"] for r in rows})
    metrics = [("slam_error_m", "SLAM RMSE (m)"), ("accuracy_m", "accuracy (m)"), ("flight_time_s", "flight time (s)")]
    fig, axes = plt.subplots(len(orients), 3, figsize=(12, 3.2 * len(orients) + 0.6), squeeze=False)
    for i, o in enumerate(orients):
        for j, (m, label) in enumerate(metrics):
            Z = np.full((len(dists), len(speeds)), np.nan)
            for r in rows:
                if r["orientation_deg"] == o:
                    Z[dists.index(r["distance"]), speeds.index(r["speed"])] = r[m]
            vmin, vmax = (np.nanmin([r[m] for r in rows]), np.nanmax([r[m] for r in rows]))  # one scale per metric
            ax = axes[i, j]
            im = ax.imshow(Z, origin="lower", cmap="viridis", vmin=vmin, vmax=vmax, aspect="auto")
            for (a, b), z in np.ndenumerate(Z):
                if np.isfinite(z):
                    ax.text(b, a, f"{z:.0f}" if m == "flight_time_s" else f"{z:.3f}", ha="center", va="center", fontsize=7, color="w")
            ax.set_xticks(range(len(speeds)), [f"{v:g}" for v in speeds])
            ax.set_yticks(range(len(dists)), [f"{d:g}" for d in dists])
            ax.set_xlabel("speed (m/s)")
            ax.set_ylabel("distance (m)")
            ax.set_title(f"{label}, orientation {o:g} deg", fontsize=9)
            fig.colorbar(im, ax=ax, fraction=0.046)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def write_outputs(results: list[dict], out: Path, tol: Tolerance | None = None) -> dict:
    """table.md, table.json, heatmap.png and recommendation.json in `out`; returns the summary.
    Nothing here depends on run time, so the same cells give the same files."""
    out = Path(out)
    rows = _mean_over_seeds(results)
    # The planner flies the parallel mount only (and other orientations' flight times are swath-scaled
    # estimates), so the stored recommendation is the best parallel cell; the best over every
    # orientation is reported beside it.
    parallel = [r for r in rows if r["orientation_deg"] == 0.0] or rows
    rec, any_rec = recommend(parallel, tol), recommend(rows, tol)
    lidar = rows[0]["lidar"]
    comparison = compare_with_paper(rows, rec)
    if any_rec["row"] is not rec["row"]:
        comparison.append(f"Over every orientation the pick would be {any_rec['speed']:g} m/s, {any_rec['distance']:g} m, "
                          f"{any_rec['orientation_deg']:g} deg ({_fmt(any_rec['row'])}); its flight time is an estimate (scanning legs "
                          "scaled by the swath) and the planner flies the parallel mount only, so the parallel cell is the one stored.")
    summary = {"lidar": lidar, "recommended": {k: rec[k] for k in ("speed", "distance", "orientation_deg")},
               "recommendation": rec, "best_any_orientation": any_rec, "paper_choice": PAPER_CHOICE, "comparison": comparison, "rows": rows}
    md = [f"# Flight-parameter sweep: {lidar}", "", f"Reference: a {results[0]['cell']['pass_length']:g} m pass along the {SCENE} "
          "building's south wall per cell; flight time is the whole building's collection plan.", "", table_markdown(rows), "",
          "## Recommendation", ""] + [f"- {line}" for line in summary["comparison"]]
    write_text_atomically(out / "table.md", "\n".join(md) + "\n")
    write_text_atomically(out / "table.json", json.dumps(summary, indent=1))
    heatmaps(rows, out / "heatmap.png", f"{lidar}: SLAM error, accuracy and flight time")
    return summary


# ----------------------------------------------------------------------------------- benchmark

def bench(speeds=(1.0, 2.0, 3.0), distances=(10.0, 20.0, 30.0), orientations=(0.0, 90.0),
          pass_length: float = SweepCell.model_fields["pass_length"].default) -> dict:
    """`aerotraj bench sweep`: a 3 x 3 x 2 grid of the sweep's own cells with 1 and with 2 Ray
    workers, one after the other in this run (goal: >= 1.7x), each from scratch; the tables must be
    the same file, and a rerun over the finished cells computes nothing and writes the same table
    again. The cells are the ones `aerotraj sweep` flies: with 2 m passes (2 s cells) Ray's start
    and each worker's set-up, which do not parallelise, were a sixth of the 1-worker wall time."""
    import tempfile

    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
    cells = grid("ouster-os1-64", speeds, distances, orientations, pass_length=pass_length)
    runs, tables = {}, {}
    with tempfile.TemporaryDirectory(prefix="aerotraj-bench-sweep-") as tmp:
        for w in (1, 2):
            out = Path(tmp) / f"workers-{w}"
            load0 = os.getloadavg()[0]
            t0 = time.perf_counter()
            results = run_sweep(cells, out, workers=w)
            wall = time.perf_counter() - t0
            write_outputs(results, out)
            tables[w] = (out / "table.md").read_text()
            runs[w] = {"wall_s": round(wall, 1), "cell_compute_s_mean": round(float(np.mean([r["compute_s"] for r in results])), 2),
                       "load_average_1min_before": round(load0, 2)}
        out = Path(tmp) / "workers-2"
        computed = []
        t0 = time.perf_counter()
        write_outputs(run_sweep(cells, out, workers=2, progress=lambda d, t, r: computed.append(r) if r else None), out)
        rerun = {"wall_s": round(time.perf_counter() - t0, 2), "cells_computed": len(computed),
                 "same_table": (out / "table.md").read_text() == tables[2]}
        summary = json.loads((out / "table.json").read_text())
    speedup = runs[1]["wall_s"] / runs[2]["wall_s"]
    return {
        "grid": {"cells": len(cells), "speeds": list(speeds), "distances": list(distances), "orientations": list(orientations),
                 "pass_length_m": pass_length},
        "runs": {"1_worker": runs[1], "2_workers": runs[2]},
        "speedup": round(speedup, 2),
        "goal_speedup": 1.7,
        "meets_goal": speedup >= 1.7,
        "same_table_1_vs_2_workers": tables[1] == tables[2],
        "rerun": rerun,
        "recommended": summary["recommended"],
        "cpu_count": os.cpu_count(),
        "note": "wall time includes starting Ray and each worker's scene/truth/planner set-up; the machine is shared (load above)",
    }
