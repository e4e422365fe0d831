"""COPC files (aerotraj.model.copc): read back with laspy's CopcReader (spatial and level queries,
the CRS, every point and attribute) and checked by copc-lib's own reader (every point inside its
node, as copclib places nodes); the same file from the same model; model.laz converted keeps it all."""

import copclib
import laspy
import numpy as np
import pytest

from aerotraj.errors import InputError
from aerotraj.geo import DEFAULT_ORIGIN
from aerotraj.model.assemble import PointModel
from aerotraj.model.copc import LEAF_POINTS, laz_to_copc, write_copc
from aerotraj.model.io import las_data, read_laz, write_laz


@pytest.fixture(scope="module")
def model():
    """An area with buildings' worth of points: walls, roofs and ground over 300 m x 200 m."""
    rng = np.random.default_rng(3)
    n = 3 * LEAF_POINTS
    xyz = rng.uniform([-150, -100, 0], [150, 100, 1], (n, 3))
    xyz[: n // 3, 2] = rng.uniform(0, 25, n // 3)  # tall things
    return PointModel(xyz, np.sort(rng.uniform(0, 600, n)), rng.integers(0, 4, n).astype(np.uint16),
                      rng.uniform(0, 1, n).astype(np.float32))


@pytest.fixture(scope="module")
def copc(model, tmp_path_factory):
    return write_copc(tmp_path_factory.mktemp("copc") / "model.copc.laz", las_data(model, DEFAULT_ORIGIN))


def _rows(records) -> np.ndarray:
    """The records as one sortable row per point (coordinates and attributes as stored)."""
    a = np.asarray(records.array) if hasattr(records, "array") else np.asarray(records)
    return np.sort(a.view(np.dtype((np.void, a.dtype.itemsize))).ravel())


def test_reads_back_with_laspys_copc_reader(model, copc):
    want = las_data(model, DEFAULT_ORIGIN)
    with laspy.CopcReader.open(copc) as r:
        assert r.header.point_count == len(model)
        assert r.header.parse_crs().to_epsg() == DEFAULT_ORIGIN.utm_epsg  # the same CRS as model.laz
        assert r.copc_info.spacing > 0 and r.copc_info.hierarchy_root_size % 32 == 0
        every = r.query()
        assert np.array_equal(_rows(every), _rows(want.points))  # each point once, attributes intact
        assert set(np.unique(every["session_id"])) == {0, 1, 2, 3}
        # A box query returns exactly the points in the box, read from the nodes that cut it.
        lo = r.header.mins + [100.0, 60.0, 2.0]
        hi = lo + [35.0, 20.0, 10.0]
        got = r.spatial_query(laspy.copc.Bounds(lo, hi))
        x = np.column_stack([want.x, want.y, want.z])
        inside = ((x >= lo) & (x <= hi)).all(axis=1)
        assert inside.sum() > 100 and np.array_equal(_rows(got), _rows(want.points[inside]))
        # The root is a thin, even subsample of the whole area; deeper levels hold the rest.
        root = r.level_query(0)
        assert 0 < len(root) < len(model) / 2
        assert np.ptp(np.asarray(root.x)) > 290 and np.ptp(np.asarray(root.y)) > 190
        assert len(r.query(level=range(1, 20))) == len(model) - len(root)


def test_copclibs_reader_finds_every_point_in_its_node(model, copc):
    reader = copclib.FileReader(str(copc))
    assert reader.ValidateSpatialBounds(False)
    assert reader.GetMaxDepth() >= 1 and sum(n.point_count for n in reader.GetAllNodes()) == len(model)
    assert "UTM zone 11N" in reader.copc_config.wkt


def test_same_model_same_file_and_an_ordinary_laz_too(model, copc, tmp_path):
    again = write_copc(tmp_path / "again.copc.laz", las_data(model, DEFAULT_ORIGIN))
    assert again.read_bytes() == copc.read_bytes()
    back, frame, crs = read_laz(copc)  # any LAZ reader reads it whole, the ENU origin included
    assert crs.to_epsg() == DEFAULT_ORIGIN.utm_epsg and frame.lat0 == DEFAULT_ORIGIN.lat0
    mine, theirs = np.argsort(back.gps_time), np.argsort(model.gps_time)  # the times are distinct
    np.testing.assert_allclose(back.xyz[mine], model.xyz[theirs], atol=1e-3)  # 1 mm LAS scale
    assert np.array_equal(back.session[mine], model.session[theirs])


def test_model_laz_converted(model, tmp_path):
    laz = write_laz(tmp_path / "model.laz", model, DEFAULT_ORIGIN, color_by_height=True)
    out = laz_to_copc(laz, tmp_path / "model.copc.laz")
    src = laspy.read(laz)
    with laspy.CopcReader.open(out) as r:
        assert r.header.point_format.id == 7 and np.array_equal(_rows(r.query()), _rows(src.points))
        assert [v.user_id for v in r.header.vlrs if v.user_id == "aerotraj"] == ["aerotraj"]
    # Converting the COPC file again replaces its octree rather than adding a second one.
    twice = laz_to_copc(out, tmp_path / "twice.copc.laz")
    with laspy.CopcReader.open(twice) as r:
        assert sum(v.user_id == "copc" for v in r.header.vlrs) == 1 and r.header.point_count == len(model)


def test_refuses_what_copc_cannot_hold():
    las = laspy.LasData(laspy.LasHeader(point_format=3, version="1.2"))
    las.x, las.y, las.z = np.zeros(3), np.zeros(3), np.zeros(3)
    with pytest.raises(InputError, match="point format 6, 7 or 8"):
        write_copc("never.copc.laz", las)


def test_demo_asks_for_copc_through_its_config(monkeypatch, tmp_path):
    """`aerotraj demo --copc` sets MissionConfig.copc, which report.write_products reads."""
    from typer.testing import CliRunner

    import aerotraj.run
    from aerotraj.cli import app

    runs = []
    monkeypatch.setattr(aerotraj.run, "run_demo", lambda scene, config, out, progress=None, known_buildings=None: runs.append(config) or
                        {"total": {k: 0 for k in ("accuracy_m", "completeness_m", "flight_time_s", "recalibrations", "uplink_mbps")}})
    for args, want in ((["--copc"], True), ([], False)):
        res = CliRunner().invoke(app, ["demo", "--out", str(tmp_path / "run"), *args])
        assert res.exit_code == 0, res.output
        assert runs[-1].copc is want
