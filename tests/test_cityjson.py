"""Buildings as CityJSON 2.0: written, read back with cjio, checked as the official validator's
geometry checks do (closed shells, semantics per surface, indices, no duplicate or orphan
vertices); and the LOD2 fit to a point model built from a building's own surfaces."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import shapely
import trimesh
from cjio import cityjson
from pyproj import Transformer

from aerotraj.errors import InputError
from aerotraj.geo import DEFAULT_ORIGIN
from aerotraj.model.cityjson import ROOF_TYPE, city_json, write_cityjson
from aerotraj.model.lod2 import from_building, lod2_models, rms, sample_faces, surface_distances
from aerotraj.model.lod2_fit import FitConfig, refine, trimmed_fit
from aerotraj.world.building import Building
from aerotraj.world.parts import PartedBuilding
from aerotraj.world.presets import building_preset, rect

FLAT = Building("flat", [[0, 0], [30, 0], [30, 20], [0, 20]], 12.0, base=2.0)
GABLED = Building("gabled", [[40, 0], [60, 0], [60, 12], [40, 12]], 6.0, "gabled", 4.0)
HIPPED = Building("hipped", [[0, 40], [24, 40], [24, 56], [0, 56]], 7.0, "hipped", 3.5, base=1.0)
COURTYARD = Building("courtyard", [[70, 0], [100, 0], [100, 30], [70, 30]], 9.0, holes=([[78, 8], [92, 8], [92, 22], [78, 22]],))
BUILDINGS = (FLAT, GABLED, HIPPED, COURTYARD)


def _read(path):
    with open(path) as f:
        cm = cityjson.reader(f)
    cm.check_version()
    return cm


def _shell_is_closed(shell) -> bool:
    """Every directed edge of the shell's rings used once and its reverse once (a closed, consistently oriented 2-manifold)."""
    edges = {}
    for face in shell:
        for ring in face:
            for a, b in zip(ring, ring[1:] + ring[:1]):
                edges[(a, b)] = edges.get((a, b), 0) + 1
    return all(n == 1 and edges.get((b, a)) == 1 for (a, b), n in edges.items())


def _off_plane(face, v) -> float:
    """Largest distance (m) of a surface's vertices from their least-squares plane."""
    p = v[np.concatenate(face)]
    return float(np.abs((p - p.mean(axis=0)) @ np.linalg.svd(p - p.mean(axis=0))[2][2]).max())


def _volume(shell, v) -> float:
    """Divergence theorem over planar polygons: 1/3 sum of (point . area vector), holes included."""
    total = 0.0
    for face in shell:
        for ring in face:
            p = v[ring]
            area = 0.5 * np.cross(p, np.roll(p, -1, axis=0)).sum(axis=0)
            total += float(p[0] @ area)
    return total / 3.0


def test_buildings_read_back_with_cjio_as_closed_semantic_solids(tmp_path):
    models = [from_building(b, {"source": "test"}) for b in BUILDINGS]
    path = write_cityjson(tmp_path / "buildings.city.json", models, DEFAULT_ORIGIN)
    cm = _read(path)
    j = cm.j
    assert j["version"] == "2.0" and cm.get_epsg() == DEFAULT_ORIGIN.utm_epsg
    assert j["metadata"]["referenceSystem"] == f"https://www.opengis.net/def/crs/EPSG/0/{DEFAULT_ORIGIN.utm_epsg}"
    assert j["transform"]["scale"] == [0.001] * 3 and all(isinstance(c, int) for v in j["vertices"] for c in v)
    ints = np.array(j["vertices"])
    assert len(np.unique(ints, axis=0)) == len(ints)  # no duplicate vertices
    used = {i for o in j["CityObjects"].values() for g in o["geometry"] for s in g["boundaries"] for f in s for r in f for i in r}
    assert used == set(range(len(ints)))  # no orphans, no index out of range
    assert set(j["CityObjects"]) == {b.name for b in BUILDINGS}
    cm.decompress()
    crs, enu = _enu(cm)
    for b in BUILDINGS:
        o = cm.j["CityObjects"][b.name]
        assert o["type"] == "Building"
        a = o["attributes"]
        assert a["roofType"] == ROOF_TYPE[b.roof_shape] and a["roofShape"] == b.roof_shape and a["source"] == "test"
        assert a["measuredHeight"] == pytest.approx(b.top - b.base, abs=1e-3) and a["eaveHeight"] == pytest.approx(b.height, abs=1e-3)
        _check_solids(o, b, crs, enu)


def _enu(cm) -> tuple[np.ndarray, np.ndarray]:
    """A decompressed file's vertices in its CRS and in DEFAULT_ORIGIN's ENU."""
    crs = np.array(cm.j["vertices"], float)
    lon, lat = Transformer.from_crs(f"EPSG:{cm.get_epsg()}", "EPSG:4326", always_xy=True).transform(crs[:, 0], crs[:, 1])
    return crs, DEFAULT_ORIGIN.to_enu(lat, lon, crs[:, 2])


def _check_solids(o: dict, b: Building, crs: np.ndarray, enu: np.ndarray) -> None:
    """The object's LOD "1" and "2" solids: one closed shell each, a semantic surface per face,
    planar, holding `b`'s volume; the LOD2 one with `b`'s walls and roof faces, on its roof."""
    assert [g["lod"] for g in o["geometry"]] == ["1", "2"]
    truth = trimesh.Trimesh(b.mesh().vertices, b.mesh().triangles, process=False)
    assert truth.is_watertight
    for g in o["geometry"]:
        assert g["type"] == "Solid" and len(g["boundaries"]) == 1
        (shell,) = g["boundaries"]
        kinds = [g["semantics"]["surfaces"][i]["type"] for i in g["semantics"]["values"][0]]
        assert len(kinds) == len(shell) and set(kinds) == {"WallSurface", "RoofSurface", "GroundSurface"}
        assert _shell_is_closed(shell), (b.name, g["lod"])
        assert max(_off_plane(face, crs) for face in shell) < 0.01  # val3dity's planarity tolerance, in the file's CRS
        # Both solids hold the building's volume (LOD1 by construction), read back in ENU.
        assert _volume(shell, enu) == pytest.approx(truth.volume, rel=2e-4), (b.name, g["lod"])
    lod2 = o["geometry"][1]
    kinds = [lod2["semantics"]["surfaces"][i]["type"] for i in lod2["semantics"]["values"][0]]
    assert kinds.count("RoofSurface") == len(b.roof_faces()) and kinds.count("WallSurface") == len(b.wall_faces())
    # The roof surfaces lie on the building's roof.
    roof_v = np.unique([i for f, k in zip(lod2["boundaries"][0], kinds) if k == "RoofSurface" for r in f for i in r])
    assert np.abs(enu[roof_v, 2] - b.roof_z(enu[roof_v, 0], enu[roof_v, 1])).max() < 2e-3


def test_a_building_of_parts_is_a_building_with_building_parts(tmp_path):
    """The tower on its podium and a gabled part beside a tall one: a Building without geometry whose
    children are BuildingParts (parents: it), each with its own closed semantic solids; cjio reads the
    hierarchy (its info tree, a subset by the building's id taking its parts along)."""
    beside = PartedBuilding("gable-beside-tall", (Building("low", rect(10, 10), 6.0, "gabled", 3.0, 0.0),
                                                  Building("tall", rect(10, 10, 10, 0), 12.0))).moved(60.0, 0.0)
    parted = (building_preset("tower-on-podium"), beside)
    models = [m for b in (*parted, FLAT.moved(0.0, -60.0)) for m in lod2_models(b, {"source": "test"})]
    cm = _read(write_cityjson(tmp_path / "buildings.city.json", models, DEFAULT_ORIGIN))
    assert "|-- Building (3)" in cm.get_info() and "    |-- BuildingPart (4)" in cm.get_info()
    objects = cm.j["CityObjects"]
    assert objects["flat"]["type"] == "Building" and not {"children", "parents"} & set(objects["flat"])
    for b in parted:
        ids = [f"{b.name}/{p.name}" for p in b.parts]
        assert set(cm.get_subset_ids([b.name]).j["CityObjects"]) == {b.name, *ids}
    cm.decompress()
    crs, enu = _enu(cm)
    for b in parted:
        o, ids = objects[b.name], [f"{b.name}/{p.name}" for p in b.parts]
        assert o["type"] == "Building" and o["children"] == ids and not {"geometry", "parents"} & set(o)
        a = o["attributes"]
        assert a["measuredHeight"] == pytest.approx(b.top - b.base, abs=1e-3) and a["roofShape"] == b.roof_shape and a["source"] == "test"
        assert a["footprintArea"] == pytest.approx(b.polygon.area, abs=0.01)
        for p, i in zip(b.parts, ids):
            c = objects[i]
            assert c["type"] == "BuildingPart" and c["parents"] == [b.name] and "children" not in c
            assert c["attributes"]["roofType"] == ROOF_TYPE[p.roof_shape] and c["attributes"]["measuredHeight"] == pytest.approx(p.top - p.base, abs=1e-3)
            _check_solids(c, p, crs, enu)


def test_bad_input_is_named():
    m = from_building(FLAT)
    with pytest.raises(InputError, match="models"):
        city_json([m, m], DEFAULT_ORIGIN)
    with pytest.raises(InputError, match="models"):  # a building named as another's part
        city_json([replace(m, parent="flat")], DEFAULT_ORIGIN)
    with pytest.raises(InputError, match="lod2_models"):
        from_building(building_preset("tower-on-podium"))
    with pytest.raises(InputError, match="epsg"):
        city_json([m], DEFAULT_ORIGIN, epsg=4326)  # geographic: not metres
    with pytest.raises(InputError, match="min_cover"):
        FitConfig(min_cover=0.0)
    assert json.loads(json.dumps(city_json([], DEFAULT_ORIGIN)))["CityObjects"] == {}


def _scan(b: Building, rng, noise=0.03, clutter=True) -> np.ndarray:
    """What a collection flight sees of `b`: its walls and roof sampled with noise, the ground
    around it, a box on the roof and a tree beside it."""
    pts = [sample_faces(b.faces(), 0.3)]
    ring = b.polygon.buffer(6.0).difference(b.polygon)
    xy = rng.uniform(*np.reshape(ring.bounds, (2, 2)), size=(20000, 2))
    xy = xy[shapely.contains_xy(ring, xy[:, 0], xy[:, 1])]
    pts.append(np.column_stack([xy, np.full(len(xy), b.base)]))
    if clutter:
        c = np.asarray(b.polygon.centroid.coords[0])
        box = Building("box", c + [[-1.5, -1.5], [1.5, -1.5], [1.5, 1.5], [-1.5, 1.5]], 1.2, base=float(b.roof_z(*c)))
        box = sample_faces(box.faces(), 0.1)
        box = box[box[:, 2] > b.roof_z(box[:, 0], box[:, 1])]  # what shows above the roof
        tree = rng.normal([*b.footprint[0] + [-3.0, -3.0], b.base + 5], [1.2, 1.2, 2.0], size=(3000, 3))
        pts += [box, tree]
    p = np.vstack(pts)
    return p + rng.normal(0, noise, p.shape)


@pytest.mark.parametrize("truth", (FLAT, GABLED, HIPPED), ids=lambda b: b.name)
def test_the_fit_moves_a_wrong_roof_and_walls_onto_the_points(truth):
    rng = np.random.default_rng(3)
    pts = _scan(truth, rng)
    # Recon's guess: the eave 0.9 m too high, the roof 30 % too tall, the footprint 0.4 m off.
    wrong = replace(truth, height=truth.height + 0.9, roof_height=truth.roof_height * 1.3, footprint=truth.footprint + [0.4, -0.3])
    first = from_building(wrong)
    fitted = refine(first, pts)
    samples = lambda m: sample_faces(m.roof_faces(), 0.25)  # noqa: E731
    assert rms(surface_distances(samples(first), truth.roof_faces())) > 0.5
    assert rms(surface_distances(samples(fitted), truth.roof_faces())) < 0.03
    assert fitted.figures["lod2FittedRoofFaces"] == f"{len(truth.roof_faces())}/{len(truth.roof_faces())}"
    assert fitted.figures["lod2FittedWalls"] == "4/4" and fitted.figures["lod2BaseFitted"]
    assert fitted.polygon.symmetric_difference(truth.polygon).area < 0.01 * truth.polygon.area
    assert abs(fitted.eave - truth.eave) < 0.05 and abs(fitted.top - truth.top) < 0.05 and abs(fitted.base - truth.base) < 0.02
    # Still one closed solid, the truth's volume.
    mesh = fitted.mesh()
    tm = trimesh.Trimesh(mesh.vertices, mesh.triangles, process=False)
    assert tm.is_watertight and tm.volume == pytest.approx(fitted.volume) == pytest.approx(from_building(truth).volume, rel=0.01)


def test_without_points_the_model_stays_and_says_so():
    first = from_building(GABLED)
    for pts in (None, np.zeros((0, 3)), np.array([[500.0, 500.0, 0.0]])):
        m = refine(first, pts)
        assert np.array_equal(m.planes, first.planes) and np.array_equal(m.footprint, first.footprint)
        assert m.figures["lod2FittedRoofFaces"] == "0/2" and m.figures["lod2RoofFitRms"] is None


def test_trimmed_fit_ignores_outliers_and_finds_a_far_offset():
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 10, 500)
    y = 0.3 * x + 5.0 + rng.normal(0, 0.02, 500)
    y[:100] += rng.uniform(0.5, 3.0, 100)  # a fifth of them clutter above the plane
    X = np.column_stack([x, np.ones_like(x)])
    beta, inl = trimmed_fit(X, y, np.array([0.3, 6.5]), search=2.5)  # started 1.5 m off
    assert beta == pytest.approx([0.3, 5.0], abs=0.01) and not inl[:100].any()
    assert trimmed_fit(X, y, np.array([0.3, 50.0]), search=2.5) is None
    assert math.isclose(FitConfig().max_tilt, math.radians(15))


def test_the_report_row_fits_the_collected_model_and_scores_it_against_the_truth(tmp_path):
    """report_lod2's row for one building whose model sits 0.5 m north of the truth (a
    georeferencing error) and whose rigid fit onto the truth says so."""
    from types import SimpleNamespace

    from aerotraj.report_lod2 import lod2_building, lod2_file, lod2_table

    pts = _scan(GABLED, np.random.default_rng(5)) + [0.0, 0.5, 0.0]
    found = replace(GABLED, name="recon-1", height=GABLED.height + 0.6, footprint=GABLED.footprint + [0.2, 0.2])
    T = np.eye(4)
    T[1, 3] = -0.5  # lays the model onto the truth
    row = {"truth": "gabled", "alignment": {"matrix": T.tolist()}}
    row = lod2_file([lod2_building(found, row, pts, SimpleNamespace(buildings=[GABLED]), True)], tmp_path, DEFAULT_ORIGIN)
    (b,) = row["buildings"]
    assert row["file"] == "buildings.city.json" and set(_read(tmp_path / row["file"]).j["CityObjects"]) == {"recon-1"}
    # Across the ridge, 0.5 m moves the roof by 0.5 m * sin(slope) off the truth: that stays as placed.
    slope = math.atan(GABLED.roof_height / 6.0)
    assert b["roof_shape_rms_m"] < 0.03 and b["roof_rms_m"] == pytest.approx(0.5 * math.sin(slope), abs=0.04)
    assert b["recon_roof_shape_rms_m"] > 0.3 and b["model_to_lod2_rms_m"] < 0.5 and b["model_points"] > 1000
    assert b["lod2FittedRoofFaces"] == "2/2" and "recon-1" in lod2_table(row)


@pytest.mark.parametrize("name", ["l-hipped", "t-gabled", "u-hipped", "courtyard-hipped"])
def test_a_skeleton_roof_is_written_as_its_own_faces_and_left_by_the_fit(tmp_path, name):
    """Pitched roofs on L, T, U footprints and around a courtyard (issue 23) are their straight
    skeleton's faces, not a lower envelope of planes (which put these walls' tops below the
    ground): the LOD2 solid takes the building's own faces, closed and holding its volume, and
    the fit, which moves planes and walls, leaves them and fits only the base."""
    b = building_preset(name)
    m = from_building(b, {"source": "test"})
    cm = _read(write_cityjson(tmp_path / "b.city.json", [m], DEFAULT_ORIGIN))
    cm.decompress()
    crs, enu = _enu(cm)
    _check_solids(cm.j["CityObjects"][m.name], b, crs, enu)
    fitted = refine(m, sample_faces(b.faces(), 0.5) + [0.0, 0.0, 0.2])
    assert fitted.free is m.free and fitted.figures["lod2FittedWalls"].startswith("0/")
    assert min(w.polygon[:, 2].min() for w in fitted.wall_faces()) >= fitted.base - 1e-9


def test_a_building_of_parts_is_fitted_part_by_part(tmp_path):
    """A tower on a podium whose recon'd tower is 0.5 m too tall on a podium 0.3 m too low: each
    part fitted to the points of its region (the podium's roof under the tower and the tower's
    bottom, faces the parts share, take none), the tower's base found on the podium's roof; the
    cityjson row's distance per part drops, and the file holds the building with its fitted parts."""
    from types import SimpleNamespace

    from aerotraj.report_lod2 import lod2_building, lod2_file, lod2_table

    truth = PartedBuilding("stack", (Building("podium", rect(20, 14), 6.0), Building("tower", rect(8, 8, 4, 1), 10.0, base=6.0)))
    pts = _scan(truth, np.random.default_rng(7), clutter=False)
    found = PartedBuilding("recon-1", (Building("podium", rect(20, 14), 5.7), Building("tower", rect(8, 8, 4, 1), 10.8, base=5.7)))
    row = lod2_file([lod2_building(found, {"truth": "stack"}, pts, SimpleNamespace(buildings=[truth]), True)], tmp_path, DEFAULT_ORIGIN)
    (b,) = row["buildings"]
    podium, tower = b["parts"]
    assert [podium["name"], tower["name"]] == ["recon-1/podium", "recon-1/tower"]
    assert tower["recon_model_to_lod2_rms_m"] > 0.15 and tower["model_to_lod2_rms_m"] < 0.05
    assert podium["recon_model_to_lod2_rms_m"] > 0.1 and podium["model_to_lod2_rms_m"] < 0.05
    assert podium["lod2FittedRoofFaces"] == tower["lod2FittedRoofFaces"] == "1/1" and b["lod2FittedWalls"] == "8/8"
    assert b["recon_roof_rms_m"] > 0.3 and b["roof_rms_m"] < 0.03 and b["model_to_lod2_rms_m"] < 0.05
    assert "recon-1/tower" in lod2_table(row)
    cm = _read(tmp_path / row["file"])
    objects = cm.j["CityObjects"]
    assert objects["recon-1"]["children"] == ["recon-1/podium", "recon-1/tower"] and objects["recon-1"]["attributes"]["measuredHeight"] == pytest.approx(16.0, abs=0.05)
    for name, eave in (("recon-1/podium", 6.0), ("recon-1/tower", 10.0)):
        a = objects[name]["attributes"]
        assert objects[name]["type"] == "BuildingPart" and a["eaveHeight"] == pytest.approx(eave, abs=0.05) and a["lod2BaseFitted"]
    cm.decompress()
    _, enu = _enu(cm)
    (shell,) = objects["recon-1/tower"]["geometry"][1]["boundaries"]
    assert _shell_is_closed(shell) and enu[np.concatenate([r for f in shell for r in f]), 2].min() == pytest.approx(6.0, abs=0.05)
