"""The mission's products: the merged model (LAZ with CRS, PLY; COPC when the config asks), each
building's mesh (aerotraj.report_mesh), the plans in every export format,
report.json with the figures per building and in total, and report.html, one self-contained page
(pictures embedded as PNG data URIs, the 3D view of aerotraj.report_view3d) a person opens in a
browser, offline.

Quality is measured as the paper defines it (aerotraj.model.metrics): accuracy = RMSE model ->
truth, completeness = RMSE truth -> model, both inside each building's region (the truth holds
building surfaces only, not terrain or trees).
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import numpy as np

from aerotraj.atomic_file import write_text_atomically
from aerotraj.report_lag import lag_png, lag_rows
from aerotraj.report_eval import TRUTH_SPACING, truth_match
from aerotraj.report_mesh import MESH_DIR

PAPER = {"accuracy_m": "0.08-0.16", "completeness_m": "0.05-0.09", "uplink_mbps_high": 1.27,
         "latency_ms": {"end_to_end": {"mean": 234.0, "p99": 552.1}}}  # the paper's figures, beside ours


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _boundaries(result, scene) -> dict:
    from aerotraj.recon.metrics import boundary_scores

    if not result.config.recon:
        return {}
    out = {}
    for b in result.buildings:
        truth = next((t for t in scene.buildings if t.name == truth_match(scene, b)), None)
        if truth is None:
            continue
        s = boundary_scores([b.polygon], [truth.polygon])
        out[b.name] = {"truth": truth.name, **{k: (round(v, 3) if isinstance(v, float) else v) for k, v in s.items()},
                       "eave_error_m": round(abs(b.height - truth.height), 3), "roof_shape": b.roof_shape, "true_roof_shape": truth.roof_shape}
    return out


def merged_model(result):
    """All buildings' models as one. Each building's flights keep the points in their own building's
    region (the surfaces they were planned and posed for); a flight's view of another building is
    left to that building's flights. What lies outside every building's region (ground, trees) was
    seen by several flights and is thinned across them to one point per model voxel, the earliest
    flight's. Concatenating the sessions held the ground and the neighbours up to three times: the
    demo's model had 37.8 M points, a 1.5 GB PLY. Each session's points come from its model.ply:
    the coordinates as the session made them (its model.laz holds them on the LAS millimetre grid,
    which reading back would turn into ENU again, point by point, through pyproj)."""
    from aerotraj.cloud.pipeline import PipelineConfig
    from aerotraj.model.assemble import PointModel, first_come
    from aerotraj.model.io import read_ply
    from aerotraj.model.metrics import building_region

    done = [(k, r) for k, r in enumerate(result.results) if r.summary.get("model_ply")]
    if not done:
        return None
    parts, outside = [], []
    for k, r in done:
        p = read_ply(r.summary["model_ply"])[0]
        parts.append((k, r, p, building_region(p.xyz, [result.buildings[k]], ground_clearance=0.0)))
        outside.append(~building_region(p.xyz, result.buildings, ground_clearance=0.0))
    # One point per voxel of what no building owns, over all flights in mission order.
    first = first_come(np.concatenate([p.xyz[out] for (_, _, p, _), out in zip(parts, outside)]), PipelineConfig().voxel_size)
    chunks, at = [], 0
    for (k, r, p, own), out in zip(parts, outside):
        keep = own.copy()
        keep[np.flatnonzero(out)] = first[at:at + int(out.sum())]
        at += int(out.sum())
        intensity = p.intensity if p.intensity is not None else np.zeros(len(p.xyz), np.float32)
        chunks.append((p.xyz[keep], p.gps_time[keep] + r.time_shift_s, (p.session[keep] + 100 * k).astype(np.uint16), intensity[keep]))
    return PointModel(*(np.concatenate([c[i] for c in chunks]) for i in range(4)))


def _samples(results, stage: str) -> np.ndarray:
    """Every frame's latency (ms) in `stage` over the sessions of `results`."""
    return np.concatenate([np.asarray(r.summary.get("latency_samples_ms", {}).get(stage, []), float) for r in results] or [np.zeros(0)])


def _latency(results) -> dict:
    from aerotraj.cloud.latency import STAGES

    out = {}
    for stage in STAGES:
        v = _samples(results, stage)
        out[stage] = {"mean": round(float(v.mean()), 2) if len(v) else None, "p99": round(float(np.percentile(v, 99)), 2) if len(v) else None}
    return out


def _building_rows(result, recon_share: float, rate: float, evaluations: list[dict]) -> list[dict]:
    """Per building: its report row (quality against the truth it matches, flight, uplink,
    latency) from its `evaluations` entry (aerotraj.report_eval)."""
    rows = []
    for r, ev in zip(result.results, evaluations):
        mbps = r.bytes * 8 / max(r.frames, 1) * rate / 1e6
        rows.append({"name": r.name, "truth": ev["truth"], **ev["quality"], **ev["shape"],
                     "flight_time_s": round(r.flight_time_s + recon_share, 1),
                     "collection_time_s": round(r.flight_time_s, 1), "model_ready_s": r.summary.get("model_ready_s"),
                     "model_ready_parts_s": _ready_parts(r.summary),
                     "recalibrations": len(r.recalibrations),
                     "recalibration_events": r.recalibrations, "uplink_mbps": round(mbps, 3),
                     "bits_per_frame": round(r.bytes * 8 / max(r.frames, 1)),
                     "latency_ms": _latency([r]), "planned_length_m": round(r.plans[0].length, 1),
                     "slam_events": r.summary.get("events", [])})
    return rows


def _ready_parts(summary: dict) -> dict:
    """Where a building's `model_ready_s` went (wall clock, s): the cloud's session end by stage
    (aerotraj.cloud.pipeline `finish_s`), with the refinement's wait and the last session's
    alignment inside `poses`."""
    return {**summary.get("finish_s", {}), **{k[:-2]: summary[k] for k in ("refine_wait_s", "session_align_s") if k in summary}}


def _model_files(result, out: Path) -> tuple[dict, object]:
    """The merged model as out/model.laz, model.ply and (when the config asks) model.copc.laz:
    ({product: file name}, the model; None when the mission made none)."""
    from aerotraj.model.copc import write_copc
    from aerotraj.model.io import las_data, write_laz, write_ply

    model = merged_model(result)
    if model is None:
        return {}, None
    files = {"model_laz": write_laz(out / "model.laz", model, result.frame).name,
             "model_ply": write_ply(out / "model.ply", model, color_by_height=True).name}
    if result.config.copc:
        files["model_copc"] = write_copc(out / "model.copc.laz", las_data(model, result.frame)).name
    return files, model


def _export_plans(result, plans_dir: Path) -> None:
    """Every flight's plan in every export format, in the mission's frame."""
    from aerotraj.plan.export import export_all

    if result.recon_plan is not None:
        export_all(result.recon_plan, plans_dir, result.frame, stem="recon")
    for k, r in enumerate(result.results):
        for j, p in enumerate(r.plans):
            export_all(p, plans_dir, result.frame, stem=f"building-{k}-{j}-{p.meta.get('kind', 'flight')}")


def _totals(result, buildings: list[dict], recon_time: float, rate: float, wall_s: float) -> dict:
    """The report's `total` row: the buildings' figures together, the flight, the link, the wall time."""
    def mean(key):
        v = [b[key] for b in buildings if b.get(key) is not None]
        return round(float(np.mean(v)), 4) if v else None

    accs, comps = ([b[k] for b in buildings if b[k] is not None] for k in ("accuracy_m", "completeness_m"))
    tot_frames, tot_bytes = sum(r.frames for r in result.results), sum(r.bytes for r in result.results)
    return {
        "accuracy_m": mean("accuracy_m"),
        "completeness_m": mean("completeness_m"),
        "shape_accuracy_m": mean("shape_accuracy_m"),
        "shape_completeness_m": mean("shape_completeness_m"),
        "worst_accuracy_m": max(accs) if accs else None,
        "worst_completeness_m": max(comps) if comps else None,
        "flight_time_s": round(sum(s.t1 - s.t0 for s in result.segments), 1),
        "recalibrations": sum(b["recalibrations"] for b in buildings),
        "uplink_mbps": round(tot_bytes * 8 / max(tot_frames, 1) * rate / 1e6, 3),
        "uplink_mbps_at_lidar_rate": round(tot_bytes * 8 / max(tot_frames, 1) * result.spec.rate_hz / 1e6, 3),
        "streamed_rate_hz": rate,
        "latency_ms": _latency(result.results),
        "wall_time_s": round(wall_s, 1),
    }


def write_products(result, scene, out: Path, wall_s: float, during=None) -> dict:
    """The products of a MissionResult, measured against `scene`'s truth (the evaluator's).
    `during`: the aerotraj.report_eval.BuildingEvaluator that buildings went to during the mission;
    those it has not started are evaluated here, beside the merged model's files."""
    import matplotlib

    matplotlib.use("Agg")
    from aerotraj.report_eval import BuildingEvaluator
    from aerotraj.report_lod2 import lod2_file
    from aerotraj.report_view3d import mission_view3d

    out = Path(out)
    pairs = list(zip(result.results, result.buildings))
    if during is not None:
        during.renice(0)  # no flight to make way for now
    with BuildingEvaluator(scene, result.config, out, TRUTH_SPACING) as now:
        mine = [k for k in range(len(pairs)) if during is None or during.claim(k)]
        for k in mine:
            now.submit(k, *pairs[k])
        _export_plans(result, out / "plans")
        products, model = _model_files(result, out)
        view3d = mission_view3d(result, scene, None if model is None else model.xyz)
        del model  # the view keeps a sample; the whole model is not held through the evaluations
        evaluations = [(now if k in mine else during).result(k, *pairs[k]) for k in range(len(pairs))]
    recon_time = sum(s.t1 - s.t0 for s in result.segments if s.kind == "recon")
    rate = result.spec.rate_hz / result.config.frame_stride
    buildings = _building_rows(result, recon_time / max(1, len(result.results)), rate, evaluations)
    crops = {r.name: ev["crop"] for r, ev in zip(result.results, evaluations)}
    mesh = {"folder": MESH_DIR, "buildings": [ev["mesh"] for ev in evaluations]}
    products["meshes"] = mesh["folder"]
    cityjson = lod2_file([ev["lod2"] for ev in evaluations], out, result.frame)
    products["cityjson"] = cityjson["file"]
    report = {
        "scene": scene.name,
        "config": json.loads(result.config.model_dump_json()),
        "lidar": result.spec.to_dict(),
        "buildings": buildings,
        "recon": {"flight_time_s": round(recon_time, 1), **{k: v for k, v in (result.recon_summary or {}).items() if k not in ("latency_samples_ms", "lag_samples")},
                  "boundaries": _boundaries(result, scene), "true_buildings": len(scene.buildings)},
        "total": _totals(result, buildings, recon_time, rate, wall_s),
        "cityjson": cityjson,
        "mesh": mesh,
        "cloud_lag": lag_rows(result),
        "paper": PAPER,
        "products": products,
    }
    report["html"] = "report.html"
    (out / "report.html").write_text(_html(result, scene, report, crops, view3d))
    write_text_atomically(out / "report.json", json.dumps(report, indent=1, default=float))
    return report


def _area_png(result, scene) -> str:
    """The area from above: buildings, recon and collection paths, recalibration points."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 8))
    for b in scene.buildings:
        xy = np.vstack([b.footprint, b.footprint[:1]])
        ax.fill(xy[:, 0], xy[:, 1], color="0.8", zorder=1)
    for b in result.buildings:
        xy = np.vstack([b.footprint, b.footprint[:1]])
        ax.plot(xy[:, 0], xy[:, 1], color="green", lw=1.5, zorder=3)
    colours = {"recon": "tab:blue", "collection": "tab:red", "return": "k", "recalibration": "tab:orange"}
    for s in result.segments:
        if len(s.positions):
            ax.plot(s.positions[:, 0], s.positions[:, 1], color=colours.get(s.kind, "gray"), lw=0.8,
                    ls="--" if s.kind == "return" else "-", zorder=2)
    for kind, c in colours.items():
        ax.plot([], [], color=c, label=kind)
    for r in result.results:
        for e in r.recalibrations:
            ax.plot(*e["position"][:2], "o", mfc="none", mec="red", ms=12, mew=2, zorder=4)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("Area from above: recon (blue), collection (red), returns (dashed), recalibrations (circles)")
    return _png(fig)


def _drift_png(result) -> str:
    """Drift RMSE per segment over time, with the threshold."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    rho = result.config.drift_rho_m
    for r in result.results:
        path = r.summary.get("drift")
        if path and Path(path).exists():
            hist = json.loads(Path(path).read_text())
            if hist:
                ax.plot([h["t"] for h in hist], [h["max_segment_rmse"] for h in hist], lw=1, label=r.name)
    if rho is None:
        from aerotraj.slam.drift import DriftConfig

        rho = DriftConfig().rho_m
    ax.axhline(rho, color="red", ls="--", label=f"threshold rho = {rho:g} m")
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("worst segment RMSE (m)")
    ax.legend(fontsize=8)
    return _png(fig)


def _latency_png(result) -> str:
    """Latency distribution per stage."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.5))
    for stage in ("compression", "network", "decompression", "reconstruction", "end_to_end"):
        v = _samples(result.results, stage)
        if len(v):
            ax.hist(v, bins=60, histtype="step", label=stage, range=(0, max(1.0, np.percentile(v, 99.5))))
    ax.set_xlabel("ms per frame")
    ax.set_ylabel("frames")
    ax.legend(fontsize=8)
    return _png(fig)


def _uplink_png(result) -> str:
    """Uplink over time (1 s bins)."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3))
    if result.bandwidth:
        t, b = np.array(result.bandwidth).T
        bins = np.arange(0, t.max() + 2)
        mbps = np.histogram(t, bins=bins, weights=b * 8)[0] / 1e6
        ax.plot(bins[:-1], mbps, lw=0.8)
    ax.axhline(1.27, color="red", ls="--", label="paper's high profile, 1.27 Mbps")
    ax.set_xlabel("mission time (s)")
    ax.set_ylabel("uplink (Mbps)")
    ax.legend(fontsize=8)
    return _png(fig)


def _model_pngs(result, crops: dict) -> list[str]:
    """The model coloured by height next to the ground truth, per building."""
    import matplotlib.pyplot as plt

    rows = []
    rng = np.random.default_rng(0)
    for r in result.results:
        if crops.get(r.name) is None:
            continue
        tb, m, g = crops[r.name]
        fig = plt.figure(figsize=(10, 4.5))
        for i, (pts, title) in enumerate(((m, f"model ({r.name})"), (g, f"ground truth ({tb.name})"))):
            ax = fig.add_subplot(1, 2, i + 1, projection="3d")
            if len(pts):
                pts = pts[rng.choice(len(pts), min(len(pts), 40000), replace=False)]
                ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=pts[:, 2], s=0.2, cmap="viridis")
            ax.set_title(title)
            ax.set_box_aspect((1, 1, 0.5))
        rows.append(_png(fig))
    return rows


def _html(result, scene, report, crops: dict, view3d: str) -> str:
    from aerotraj.report_lod2 import lod2_table
    from aerotraj.report_mesh import mesh_table

    figs = {"area": _area_png(result, scene), "drift": _drift_png(result), "latency": _latency_png(result),
            "bandwidth": _uplink_png(result), "lag": lag_png(result, _png)}
    rows = _model_pngs(result, crops)
    t = report["total"]
    table = "".join(
        f"<tr><td>{html.escape(b['name'])}</td><td>{html.escape(str(b['truth']))}</td><td>{b['accuracy_m']}</td><td>{b['completeness_m']}</td>"
        f"<td>{b.get('shape_accuracy_m')} / {b.get('shape_completeness_m')}</td>"
        f"<td>{b['flight_time_s']}</td><td>{b['recalibrations']}</td><td>{b['uplink_mbps']}</td>"
        f"<td>{b['latency_ms']['end_to_end']['mean']} / {b['latency_ms']['end_to_end']['p99']}</td></tr>"
        for b in report["buildings"])
    views = "".join(f'<img alt="model vs truth" src="{src}">' for src in rows)
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>aerotraj mission report: {html.escape(report['scene'])}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}} table{{border-collapse:collapse}}
td,th{{border:1px solid #bbb;padding:4px 8px;text-align:right}} img{{max-width:100%;display:block;margin:1em 0}}</style></head>
<body><h1>aerotraj mission report</h1>
<p>Scene <b>{html.escape(report['scene'])}</b>, LiDAR {html.escape(report['lidar']['name'])}, target density {report['config']['density']} points/m² per frame,
{report['config']['distance']} m from the surfaces at {report['config']['speed']} m/s, compression profile {html.escape(report['config']['profile'])}.
Found {report['recon'].get('buildings', len(report['buildings']))} of {report['recon']['true_buildings']} buildings.</p>
<h2>Results</h2>
<table><tr><th>building</th><th>truth</th><th>accuracy (m)</th><th>completeness (m)</th><th>shape accuracy / completeness (m)</th><th>flight (s)</th><th>recalibrations</th><th>uplink (Mbps)</th><th>end-to-end latency mean / p99 (ms)</th></tr>
{table}
<tr><th>total</th><th></th><th>{t['accuracy_m']}</th><th>{t['completeness_m']}</th><th>{t['shape_accuracy_m']} / {t['shape_completeness_m']}</th><th>{t['flight_time_s']}</th><th>{t['recalibrations']}</th><th>{t['uplink_mbps']}</th><th>{t['latency_ms']['end_to_end']['mean']} / {t['latency_ms']['end_to_end']['p99']}</th></tr></table>
<p>Accuracy and completeness are georeferenced (the model where the drone's own sensors put it, against
the truth); the shape figures come after a rigid fit of the model onto the truth (what is left once the
take-off heading and pad errors that turn and move the whole model are taken out).
Paper (AirSim, six buildings): accuracy 0.08-0.16 m, completeness 0.05-0.09 m; end-to-end latency 234 ms mean, 552 ms p99 over LTE.</p>
{lod2_table(report['cityjson'])}
{mesh_table(report['mesh'])}
<h2>Area and flights</h2><img alt="area" src="{figs['area']}">
{view3d}
<h2>Drift detection</h2><img alt="drift" src="{figs['drift']}">
<h2>Latency per stage</h2><img alt="latency" src="{figs['latency']}">
<h2>Cloud lag</h2><p>How long the oldest frame each cloud session had logged waited for its pipeline, as each frame arrived.</p><img alt="cloud lag" src="{figs['lag']}">
<h2>Uplink</h2><img alt="bandwidth" src="{figs['bandwidth']}">
<h2>Models (coloured by height) and ground truth</h2>{views}
</body></html>"""
