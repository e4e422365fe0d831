"""The report's interactive 3D view: the model, drawn at random down to a point budget a browser
turns smoothly, coloured by height or by its error against the truth (each point's distance to the
true surface: the evaluator's figure), the flight paths as lines and the recalibration points as
spheres, turned and zoomed with three.js's OrbitControls.

One offline HTML fragment: three.js (aerotraj/viz/web/three, made by its build.sh) and the view's
script (aerotraj/viz/web/view3d.js) inlined, the data as base64 little-endian Float32 / Uint8
arrays in a JSON script element, coordinates relative to the scene's centre.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import numpy as np

from aerotraj.errors import require

WEB = Path(__file__).parent / "viz" / "web"
POINT_BUDGET = 300_000  # points drawn at most: a few MB in the page, smooth in a laptop's browser
POINT_PX = 2.0
BACKGROUND = "#1d2026"
PATH_COLOURS = {"recon": "#4ea3ff", "collection": "#ff5a5a", "return": "#d0d0d0", "recalibration": "#ffa500"}
MARKER_COLOUR = "#ff2dd2"
COLOURMAPS = {"height": "viridis", "error": "RdYlBu_r"}
ERROR_SCALE_MIN_M = 0.2  # the error scale's top at least this (above the paper's 0.08-0.16 m accuracy): a good model reads blue


def _b64(a: np.ndarray, dtype: str) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode()


def _xyz(name: str, a) -> np.ndarray:
    """`a` as an (N, 3) float array (an empty one when it holds nothing); bad input names `name`."""
    a = np.asarray(a, float).reshape(-1, 3) if np.size(a) == 0 else np.asarray(a, float)
    require(a.ndim == 2 and a.shape[1] == 3, f"{name}.shape", a.shape, "must be an (N, 3) array of ENU metres")
    require(bool(np.isfinite(a).all()), name, "non-finite values", "must be finite (no NaN or inf)")
    return a


def decimate(n: int, budget: int, seed: int = 0) -> np.ndarray:
    """Indices (sorted) of at most `budget` of `n` points, drawn at random with `seed`."""
    require(budget >= 1, "budget", budget, "must be >= 1 point")
    if n <= budget:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, budget, replace=False))


def _range(values: np.ndarray, lo_pct: float, hi_pct: float) -> tuple[float, float]:
    """The colour scale's ends: percentiles of `values` (outliers saturate), 2 significant digits."""
    if not len(values):
        return 0.0, 1.0
    lo, hi = (float(f"{v:.2g}") for v in np.percentile(values, [lo_pct, hi_pct]))
    return lo, max(hi, lo + 0.01)


def _colours(values: np.ndarray, lo: float, hi: float, cmap: str) -> np.ndarray:
    from matplotlib import colormaps

    return (colormaps[cmap](np.clip((values - lo) / (hi - lo), 0, 1))[:, :3] * 255).round().astype(np.uint8)


def _key(name: str, label: str, lo: float, hi: float, hidden: bool) -> str:
    """A colour bar and its ends, shown while `name` colours the points."""
    from matplotlib import colormaps

    stops = ", ".join(f"rgb{tuple(int(c * 255) for c in colormaps[COLOURMAPS[name]](x)[:3])}" for x in np.linspace(0, 1, 9))
    return (f'<div data-colour="{name}"{" hidden" if hidden else ""}>{html.escape(label)}: {lo:g} m '
            f'<span class="view3d-bar" style="background:linear-gradient(to right, {stops})"></span> {hi:g} m</div>')


def view3d_html(points, paths=(), markers=(), truth_mesh=None, budget: int = POINT_BUDGET, seed: int = 0) -> str:
    """The 3D view's HTML section. `points`: the model (N, 3), ENU metres; `paths`: (kind, (M, 3)
    positions) per flight, coloured by kind (PATH_COLOURS); `markers`: recalibration points (K, 3);
    `truth_mesh`: the true surfaces (aerotraj.world.mesh.SceneMesh) the error colouring measures
    against, None for height only."""
    from aerotraj.model.metrics import surface_distance

    points = _xyz("points", points)
    shown = points[decimate(len(points), budget, seed)]
    paths = [(kind, _xyz(f"paths[{i}]", p)) for i, (kind, p) in enumerate(paths)]
    markers = _xyz("markers", markers)
    every = np.vstack([shown, markers, *(p for _, p in paths)])
    lo, hi = (every.min(0), every.max(0)) if len(every) else (np.zeros(3), np.zeros(3))
    centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1.0)

    scales = {"height": _range(shown[:, 2], 1, 99)}
    values = {"height": shown[:, 2]}
    if truth_mesh is not None and len(shown):
        values["error"] = surface_distance(shown, truth_mesh)
        scales["error"] = (0.0, max(_range(values["error"], 0, 95)[1], ERROR_SCALE_MIN_M))
    data = {
        "background": BACKGROUND, "point_px": POINT_PX, "radius": radius,
        "points": _b64(shown - centre, "<f4"),
        "colours": {k: _b64(_colours(v, *scales[k], COLOURMAPS[k]), "u1") for k, v in values.items()},
        "paths": [{"colour": PATH_COLOURS.get(kind, "#999999"), "xyz": _b64(p - centre, "<f4")} for kind, p in paths if len(p) > 1],
        "markers": np.round(markers - centre, 3).ravel().tolist(), "marker_m": round(radius / 60, 3), "marker_colour": MARKER_COLOUR,
    }
    labels = {"height": "height", "error": "error against truth"}
    radios = "".join(f'<label><input type="radio" name="view3d-colour" value="{k}"{" checked" if k == "height" else ""}> {labels[k]}</label> '
                     for k in values)
    keys = "".join(_key(k, labels[k], *scales[k], hidden=k != "height") for k in values)
    kinds = dict.fromkeys(kind for kind, p in paths if len(p) > 1)
    swatches = "".join(f'<div><span class="view3d-line" style="background:{PATH_COLOURS.get(k, "#999999")}"></span> {html.escape(k)}</div>' for k in kinds)
    if len(markers):
        swatches += f'<div><span class="view3d-dot" style="background:{MARKER_COLOUR}"></span> recalibration point</div>'
    three, script = (WEB / "three" / "three.min.js").read_text(), (WEB / "view3d.js").read_text()
    return f"""<h2>3D view</h2>
<p>The model ({len(shown):,} of its {len(points):,} points, drawn at random), the flight paths and the recalibration points.
Left drag turns, right drag pans, the wheel zooms.{'' if 'error' in values else ' (No truth given: colour by height only.)'}</p>
<style>.view3d{{position:relative;height:640px;background:{BACKGROUND}}} .view3d canvas{{display:block}}
.view3d-legend{{position:absolute;top:8px;left:8px;padding:6px 10px;background:rgba(255,255,255,.85);font-size:13px;line-height:1.6}}
.view3d-bar{{display:inline-block;width:140px;height:10px;vertical-align:middle}} .view3d-line{{display:inline-block;width:24px;height:3px;vertical-align:middle}}
.view3d-dot{{display:inline-block;width:10px;height:10px;border-radius:50%;vertical-align:middle}} .view3d-msg{{color:#eee;padding:3em}}</style>
<div id="view3d" class="view3d"><div class="view3d-msg"></div><div class="view3d-legend">{radios}{keys}{swatches}</div></div>
<script type="application/json" id="view3d-data">{json.dumps(data).replace("<", chr(92) + "u003c")}</script>
<script>{three}</script>
<script>{script}</script>"""


def mission_view3d(result, scene, model_xyz) -> str:
    """The view of a MissionResult: the merged model's points (None when the mission made none),
    the flown segments (the simulator's true positions) and the recalibration points, the error
    measured against `scene`'s mesh (the evaluator's truth)."""
    paths = [(s.kind, s.positions) for s in result.segments]
    markers = [e["position"] for r in result.results for e in r.recalibrations]
    return view3d_html(np.zeros((0, 3)) if model_xyz is None else model_xyz, paths, markers, scene.mesh())
