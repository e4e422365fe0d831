"""The mission's building models (`buildings.city.json`) and the report's `cityjson` row.

Each building the mission flew (as recon found it, or as given) starts as its LOD2 solid
(`aerotraj.model.lod2.from_building`) and is fitted to the model its collection flights made
(`aerotraj.model.lod2_fit.refine`); nothing of the truth goes into the file. The row holds, per
building, the model's RMS distance to the LOD2 surfaces (its points within 0.5 m of the footprint,
from 0.5 m above the base: roof clutter and facade details, which LOD2 leaves out, count), and, as
the evaluator, the RMS distance of the LOD2 roofs (0.25 m samples) to the true roof surfaces, as
placed (georeferenced) and after the rigid fit that lays the model onto the truth (the shape:
report.shape_quality's alignment), beside the same for the recon's roofs before the fit.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

GOAL_ROOF_RMS_M = 0.15  # issue 22: LOD2 roofs within this of the true roof surfaces
ROOF_SPACING = 0.25  # m between the roof samples that are measured


def lod2_row(result, scene, rows: list[dict], out: Path, points_of) -> dict:
    """Write out/buildings.city.json; the `cityjson` row. `rows`: the report's building rows
    (their truth and alignment); `points_of(summary)`: a session's model points (N,3) or None."""
    from aerotraj.errors import InputError
    from aerotraj.model.cityjson import write_cityjson
    from aerotraj.model.lod2 import from_building
    from aerotraj.model.lod2_fit import refine

    models, out_rows = [], []
    for r, found, row in zip(result.results, result.buildings, rows):
        pts = points_of(r.summary)
        try:
            first = from_building(found, {"source": "recon" if result.config.recon else "given"})
        except InputError as exc:  # a roof the LOD2 solid cannot hold yet (a pitched roof around a courtyard)
            out_rows.append({"name": found.name, "truth": row.get("truth"), "skipped": str(exc)})
            continue
        m = refine(first, pts)
        models.append(m)
        out_rows.append({"name": m.name, "truth": row.get("truth"), **lod2_distances(m, first, pts, scene, row),
                         **{k: m.figures[k] for k in ("lod2FittedWalls", "lod2FittedRoofFaces")}})
    path = write_cityjson(Path(out) / "buildings.city.json", models, result.frame)
    return {"file": path.name, "goal_roof_rms_m": GOAL_ROOF_RMS_M, "buildings": out_rows}


def lod2_distances(m, first, pts, scene, row: dict) -> dict:
    """The row's figures for the fitted LOD2 `m` (started from `first`) against the model points and, when `row`
    names its true building (and the shape alignment), the true roofs."""
    from aerotraj.model.lod2 import moved_faces, rms, sample_faces, surface_distances
    from aerotraj.model.metrics import building_region

    near = pts[building_region(pts, [m], margin=0.5)] if pts is not None and len(pts) else np.zeros((0, 3))
    out = {"model_to_lod2_rms_m": rms(surface_distances(near, m.faces())), "model_points": int(len(near))}
    truth = next((b for b in scene.buildings if b.name == row.get("truth")), None)
    if truth is None:
        return out
    roofs = truth.roof_faces()
    # The rigid fit lays the model onto the truth; the truth moved back is the same distance.
    shape = moved_faces(roofs, np.linalg.inv(row["alignment"]["matrix"])) if row.get("alignment") else None
    for key, x in (("roof", m), ("recon_roof", first)):
        s = sample_faces(x.roof_faces(), ROOF_SPACING)
        out[f"{key}_rms_m"] = rms(surface_distances(s, roofs))
        out[f"{key}_shape_rms_m"] = rms(surface_distances(s, shape)) if shape else None
    return out


def lod2_table(row: dict) -> str:
    """The report.html section of the `cityjson` row."""
    cells = "".join(
        f"<tr><td>{html.escape(b['name'])}</td><td>{html.escape(str(b['truth']))}</td><td colspan=4>not modelled: {html.escape(b['skipped'])}</td></tr>"
        if "skipped" in b else
        f"<tr><td>{html.escape(b['name'])}</td><td>{html.escape(str(b['truth']))}</td><td>{b['model_to_lod2_rms_m']}</td>"
        f"<td>{b.get('roof_rms_m')} / {b.get('roof_shape_rms_m')}</td><td>{b.get('recon_roof_rms_m')} / {b.get('recon_roof_shape_rms_m')}</td>"
        f"<td>{b['lod2FittedWalls']}, {b['lod2FittedRoofFaces']}</td></tr>" for b in row["buildings"])
    return f"""<h2>Building models (CityJSON 2.0, LOD1 and LOD2: {html.escape(row['file'])})</h2>
<table><tr><th>building</th><th>truth</th><th>model to LOD2, RMS (m)</th><th>LOD2 roof to true roof, RMS placed / shape (m)</th>
<th>recon's roof before the fit, placed / shape (m)</th><th>fitted walls, roof faces</th></tr>
{cells}</table>
<p>Each building's walls, roof faces and ground fitted to its collected model (robust plane fits); the
roofs' distance to the true roof surfaces as placed and after the rigid fit of the model onto the truth
(goal: {row['goal_roof_rms_m']} m RMS). The model's distance counts roof clutter and facade details, which LOD2 leaves out.</p>"""
