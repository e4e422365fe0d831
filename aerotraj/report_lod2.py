"""The mission's building models (`buildings.city.json`) and the report's `cityjson` row.

Each building the mission flew (as recon found it, or as given) starts as its LOD2 solids, one per
part (`aerotraj.model.lod2.lod2_models`), each fitted to the model its collection flights made in
that part's region (`aerotraj.model.lod2_fit.refine_parts`); nothing of the truth goes into the
file. The row holds, per building and per part, the model's RMS distance to the LOD2 surfaces the
parts leave exposed (its points within 0.5 m of a part's footprint, from 0.5 m above its base, each
counted for the part whose surface is nearest: roof clutter and facade details, which LOD2 leaves
out, count), each part's also before the fit, and, as the evaluator, the RMS distance of the LOD2
roofs (0.25 m samples) to the true roof surfaces, as placed (georeferenced) and after the rigid fit
that lays the model onto the truth (the shape: report_eval.shape_quality's alignment), beside the same
for the recon's roofs before the fit.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

GOAL_ROOF_RMS_M = 0.15  # issue 22: LOD2 roofs within this of the true roof surfaces
ROOF_SPACING = 0.25  # m between the roof samples that are measured


def lod2_building(found, row: dict, pts, scene, recon: bool) -> tuple[list, dict]:
    """One building's fitted LOD2 parts (none when its roof cannot be held yet) and its row entry;
    `pts`: its collection flights' model points (N,3) or None; `recon`: found by recon (else given)."""
    from aerotraj.errors import InputError
    from aerotraj.model.lod2 import lod2_models
    from aerotraj.model.lod2_fit import refine_parts

    try:
        first = lod2_models(found, {"source": "recon" if recon else "given"})
    except InputError as exc:  # a roof the LOD2 solid cannot hold yet (a pitched roof around a courtyard)
        return [], {"name": found.name, "truth": row.get("truth"), "skipped": str(exc)}
    fitted = refine_parts(first, pts)
    return fitted, {"name": found.name, "truth": row.get("truth"), **parts_distances(fitted, first, pts, scene, row)}


def lod2_file(parts: list[tuple[list, dict]], out: Path, frame) -> dict:
    """Write out/buildings.city.json from the buildings' `lod2_building` results; the `cityjson` row."""
    from aerotraj.model.cityjson import write_cityjson

    path = write_cityjson(Path(out) / "buildings.city.json", [m for models, _ in parts for m in models], frame)
    return {"file": path.name, "goal_roof_rms_m": GOAL_ROOF_RMS_M, "buildings": [entry for _, entry in parts]}


def parts_distances(models: list, firsts: list, pts, scene, row: dict) -> dict:
    """The row's figures for a building's fitted LOD2 parts `models` (started from `firsts`)
    against the model points, per part and in all, and, when `row` names its true building (and
    the shape alignment), the true roofs."""
    from aerotraj.model.lod2 import exposed_faces, moved_faces, rms, sample_faces, surface_distances
    from aerotraj.model.metrics import building_region

    near = pts[building_region(pts, models, margin=0.5)] if pts is not None and len(pts) else np.zeros((0, 3))
    (owner, dist), (owner0, dist0) = (_nearest_part(x, near) for x in (models, firsts))
    figures = ("lod2FittedWalls", "lod2FittedRoofFaces")
    parts = [{"name": m.name, "model_to_lod2_rms_m": rms(dist[owner == k]), "model_points": int((owner == k).sum()),
              "recon_model_to_lod2_rms_m": rms(dist0[owner0 == k]), **{f: m.figures.get(f) for f in figures}}
             for k, m in enumerate(models)]
    out = {"model_to_lod2_rms_m": rms(dist), "model_points": int(len(near)),
           **{f: _sum_counts(p[f] for p in parts) for f in figures}, "parts": parts}
    truth = next((b for b in scene.buildings if b.name == row.get("truth")), None)
    if truth is None:
        return out
    roofs = truth.roof_faces()
    # The rigid fit lays the model onto the truth; the truth moved back is the same distance.
    shape = moved_faces(roofs, np.linalg.inv(row["alignment"]["matrix"])) if row.get("alignment") else None
    for key, x in (("roof", models), ("recon_roof", firsts)):
        s = sample_faces([f for faces in exposed_faces(x) for f in faces if f.kind == "roof"], ROOF_SPACING)
        out[f"{key}_rms_m"] = rms(surface_distances(s, roofs))
        out[f"{key}_shape_rms_m"] = rms(surface_distances(s, shape)) if shape else None
    return out


def _nearest_part(models: list, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each point's part (the one whose exposed surface is nearest) and its distance (m) to it."""
    from aerotraj.model.lod2 import exposed_faces, surface_distances

    d = np.array([surface_distances(points, faces) for faces in exposed_faces(models)]).reshape(len(models), len(points))
    return d.argmin(axis=0), d.min(axis=0)


def _sum_counts(counts) -> str:
    """"a/b" counts summed: "3/4" and "4/4" make "7/8"; None when any is None (not fitted)."""
    counts = list(counts)
    if None in counts:
        return None
    done, of = np.sum([[int(x) for x in c.split("/")] for c in counts], axis=0)
    return f"{done}/{of}"


def lod2_table(row: dict) -> str:
    """The report.html section of the `cityjson` row."""
    cells = "".join(
        f"<tr><td>{html.escape(b['name'])}</td><td>{html.escape(str(b['truth']))}</td><td colspan=5>not modelled: {html.escape(b['skipped'])}</td></tr>"
        if "skipped" in b else
        f"<tr><td>{html.escape(b['name'])}</td><td>{html.escape(str(b['truth']))}</td><td>{b['model_to_lod2_rms_m']}</td>"
        f"<td>{b.get('roof_rms_m')} / {b.get('roof_shape_rms_m')}</td><td>{b.get('recon_roof_rms_m')} / {b.get('recon_roof_shape_rms_m')}</td>"
        f"<td>{b['lod2FittedWalls']}, {b['lod2FittedRoofFaces']}</td><td>{_parts_cell(b['parts'])}</td></tr>" for b in row["buildings"])
    return f"""<h2>Building models (CityJSON 2.0, LOD1 and LOD2: {html.escape(row['file'])})</h2>
<table><tr><th>building</th><th>truth</th><th>model to LOD2, RMS (m)</th><th>LOD2 roof to true roof, RMS placed / shape (m)</th>
<th>recon's roof before the fit, placed / shape (m)</th><th>fitted walls, roof faces</th>
<th>per part: model to LOD2 before -> after the fit, RMS (m) (fitted walls, roof faces)</th></tr>
{cells}</table>
<p>Each building part's walls, roof faces and ground fitted to its collected model (robust plane fits; the
faces parts share are not fitted); the
roofs' distance to the true roof surfaces as placed and after the rigid fit of the model onto the truth
(goal: {row['goal_roof_rms_m']} m RMS). The model's distance counts roof clutter and facade details, which LOD2 leaves out.</p>"""


def _parts_cell(parts: list[dict]) -> str:
    return "<br>".join(f"{html.escape(p['name'])}: {p['recon_model_to_lod2_rms_m']} -> {p['model_to_lod2_rms_m']} ({p['lod2FittedWalls']}, {p['lod2FittedRoofFaces']})" for p in parts)
