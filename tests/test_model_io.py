"""Model assembly (thinning, bad input) and the LAZ / PLY files, read back with laspy and Open3D."""

from pathlib import Path

import laspy
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aerotraj.errors import InputError
from aerotraj.frame import Frame
from aerotraj.geo import DEFAULT_ORIGIN
from aerotraj.model.assemble import ModelAssembler, PointModel
from aerotraj.model.io import read_las_points, read_laz, read_ply, write_laz, write_ply

AUTZEN = Path(__file__).resolve().parents[2] / "shared" / "testdata" / "autzen_trim.las"


def pose(yaw_deg=0.0, t=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T


def wall_scan(rng, n=20000):
    """Points on the sensor-frame plane x = 20 (a wall 20 m ahead), 10 x 10 m."""
    return np.column_stack([np.full(n, 20.0), rng.uniform(-5, 5, n), rng.uniform(-5, 5, n)])


def test_frames_are_posed_merged_per_session_and_keep_attributes():
    rng = np.random.default_rng(0)
    asm = ModelAssembler()
    pts = rng.uniform(-1, 1, (100, 3))
    asm.add(pts, pose(90, (10, 0, 5)), session=0, t=1.5, intensity=np.full(100, 0.25))
    asm.add(pts, pose(0, (0, 0, 0)), session=2, t=7.0)
    m = asm.model()
    assert len(m) == 200 and list(np.unique(m.session)) == [0, 2]
    first = m.xyz[m.session == 0]
    np.testing.assert_allclose(first, pts @ pose(90)[:3, :3].T + [10, 0, 5])
    assert set(m.gps_time[m.session == 2]) == {7.0}
    assert m.intensity is not None and set(m.intensity[m.session == 0]) == {0.25} and set(m.intensity[m.session == 2]) == {0.0}


def test_thinning_caps_per_voxel_but_keeps_target_density():
    rng = np.random.default_rng(1)
    density, v = 400.0, 0.1
    asm = ModelAssembler(target_density=density, voxel_size=v)
    for k in range(10):  # the same 10 x 10 m wall seen 10 times: 2000 points/m² arrive
        asm.add(wall_scan(rng), pose(), session=0, t=k)
    m = asm.model()
    assert asm.cap == int(np.ceil(np.sqrt(2) * density * v**2))
    keys, counts = np.unique(np.floor(m.xyz / v).astype(int), axis=0, return_counts=True)
    assert counts.max() <= asm.cap
    # Density kept per 0.5 m cell of the wall: never below the target.
    cells = np.floor(m.xyz[:, 1:] / 0.5).astype(int)
    _, per_cell = np.unique(cells, axis=0, return_counts=True)
    assert per_cell.min() / 0.25 >= density
    assert len(m) < 0.5 * asm.stats.points_in and asm.stats.points_thinned + len(m) == asm.stats.points_in


def test_sparse_regions_are_not_thinned():
    rng = np.random.default_rng(2)
    asm = ModelAssembler(target_density=400.0, voxel_size=0.1)
    sparse = wall_scan(rng, 500)  # 5 points/m², far below the target
    assert asm.add(sparse, pose(), 0, 0.0) == 500


def test_nan_inf_empty_frames_and_bad_poses_never_reach_the_model():
    rng = np.random.default_rng(3)
    asm = ModelAssembler()
    pts = wall_scan(rng, 1000)
    pts[::10, 1] = np.nan
    pts[5, 2] = np.inf
    assert asm.add(pts, pose(), 0, 0.0) == 899
    assert asm.add(np.zeros((0, 3)), pose(), 0, 0.1) == 0
    bad = pose()
    bad[0, 3] = np.nan
    assert asm.add(wall_scan(rng, 10), bad, 0, 0.2) == 0
    assert asm.add(wall_scan(rng, 10), 2 * pose(), 0, 0.3) == 0  # not rigid
    s = asm.stats
    assert (s.points_nonfinite, s.frames_empty, s.frames_bad_pose, s.frames) == (101, 1, 2, 4)
    assert np.isfinite(asm.model().xyz).all()
    with pytest.raises(InputError):
        ModelAssembler(voxel_size=0)


def test_add_frame_and_drop_session_after():
    rng = np.random.default_rng(4)
    asm = ModelAssembler(target_density=50.0, voxel_size=0.2)
    for k in range(5):
        f = Frame(seq=k, t=float(k), points=wall_scan(rng, 200), pose_true=pose(0, (k, 0, 0)))
        asm.add_frame(f, f.pose_true, session=1)
    n = len(asm.model())
    dropped = asm.drop_session_after(1, 2.0)
    m = asm.model()
    assert dropped > 0 and len(m) == n - dropped and m.gps_time.max() == 2.0
    assert asm.stats.points_kept == len(m)


def model_near_origin(n=5000, seed=5):
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([-60, -60, 0], [60, 60, 40], (n, 3))
    return PointModel(xyz, np.sort(rng.uniform(0, 600, n)), rng.integers(0, 3, n).astype(np.uint16), rng.uniform(0, 1, n).astype(np.float32))


def test_laz_round_trip_crs_and_millimetre_coordinates(tmp_path):
    model = model_near_origin()
    out = write_laz(tmp_path / "model.laz", model, DEFAULT_ORIGIN)
    assert out.exists() and not list(tmp_path.glob(".model.laz.*"))  # temp file renamed away
    las = laspy.read(out)
    assert las.header.version.major == 1 and las.header.version.minor == 4 and las.header.point_format.id == 6
    assert las.header.parse_crs().to_epsg() == DEFAULT_ORIGIN.utm_epsg == 32611
    assert las.header.global_encoding.wkt
    assert any(isinstance(v, laspy.vlrs.known.WktCoordinateSystemVlr) for v in las.header.vlrs)
    np.testing.assert_allclose(las.header.scales, 0.001)
    np.testing.assert_array_equal(las.session_id, model.session)
    back, frame, crs = read_laz(out)
    assert frame == DEFAULT_ORIGIN
    assert np.abs(back.xyz - model.xyz).max() < 1e-3
    np.testing.assert_allclose(back.gps_time, model.gps_time)
    assert np.abs(back.intensity - model.intensity).max() < 1e-4


def test_laz_records_are_those_laspy_s_own_setters_make():
    """las_data fills the records' fields straight: the same integers and attributes as laspy's
    scale-aware setters give, so the file is the one laspy would write."""
    from aerotraj.model.io import crs_coords, las_data

    model = model_near_origin(20_000)
    las = las_data(model, DEFAULT_ORIGIN)
    ref = laspy.LasData(las.header.copy(), points=laspy.ScaleAwarePointRecord.zeros(len(model), header=las.header))
    coords = crs_coords(DEFAULT_ORIGIN, model.xyz, DEFAULT_ORIGIN.utm_epsg)
    ref.x, ref.y, ref.z = coords.T
    ref.gps_time, ref.session_id = model.gps_time, model.session
    ref.intensity = np.clip(np.round(model.intensity * 65535), 0, 65535).astype(np.uint16)
    assert las.points.array.tobytes() == ref.points.array.tobytes()


@pytest.mark.parametrize("colour", [False, True])
def test_laz_written_piece_by_piece_is_the_file_of_the_whole_records(tmp_path, monkeypatch, colour):
    """write_laz compresses the records piece by piece (here 3 pieces and a rest): the same header
    and compressed points as las_data's records written at once, lazrs reads every point back, and
    the session's range in the extra-bytes record is the true one (laspy's whole-data write keeps
    the maximum as the minimum too)."""
    import aerotraj.model.io as mio

    monkeypatch.setattr(mio, "_PIECE", 50_000)
    model = model_near_origin(170_000)
    whole = tmp_path / "whole.laz"
    mio.las_data(model, DEFAULT_ORIGIN, color_by_height=colour).write(whole, laz_backend=laspy.LazBackend.LazrsParallel)
    pieces = mio.write_laz(tmp_path / "pieces.laz", model, DEFAULT_ORIGIN, color_by_height=colour)
    las = laspy.read(pieces, laz_backend=laspy.LazBackend.Lazrs)
    start, a, b = las.header.offset_to_point_data, pieces.read_bytes(), whole.read_bytes()
    assert a[:375] == b[:375] and a[start:] == b[start:]  # the LAS 1.4 header; the points and their chunk table
    assert len(las.points) == len(model) and las.header.parse_crs().to_epsg() == DEFAULT_ORIGIN.utm_epsg
    eb = las.header.vlrs.get("ExtraBytesVlr")[0].extra_bytes_structs[0]
    assert (eb.min[0], eb.max[0]) == (model.session.min(), model.session.max())
    np.testing.assert_array_equal(las.gps_time, model.gps_time)


def test_laz_refuses_a_model_wider_than_its_integers():
    from aerotraj.errors import InputError
    from aerotraj.model.io import las_data

    far = PointModel(np.array([[0.0, 0, 0], [3.0e6, 0, 0]]), np.zeros(2), np.zeros(2, np.uint16))
    with pytest.raises(InputError, match="2147 km"):
        las_data(far, DEFAULT_ORIGIN)


@pytest.mark.parametrize("span", [300.0, 5000.0, 600_000.0])
def test_crs_coordinates_match_the_exact_transform(span):
    """The fitted polynomial within FIT_TOLERANCE_M of pyproj point by point; a box too large for
    it (600 km) gets the exact transform."""
    from aerotraj.model.io import FIT_TOLERANCE_M, crs_coords

    xyz = np.random.default_rng(2).uniform([-span / 2, -span / 2, -10], [span / 2, span / 2, 90], (20_000, 3))
    exact = DEFAULT_ORIGIN.enu_to_crs(xyz, DEFAULT_ORIGIN.utm_epsg)
    got = crs_coords(DEFAULT_ORIGIN, xyz, DEFAULT_ORIGIN.utm_epsg)
    assert np.abs(got - exact).max() < FIT_TOLERANCE_M
    if span > 100_000:
        np.testing.assert_array_equal(got, exact)


def test_products_get_the_mode_a_plain_open_gives_not_owner_only(tmp_path):
    import os
    import stat

    model = model_near_origin()
    umask = os.umask(0o022)
    os.umask(umask)
    plain = tmp_path / "plain"
    plain.write_text("x")
    for out in (write_laz(tmp_path / "model.laz", model, DEFAULT_ORIGIN), write_ply(tmp_path / "model.ply", model)):
        assert stat.S_IMODE(out.stat().st_mode) == stat.S_IMODE(plain.stat().st_mode) == 0o666 & ~umask


def test_laz_user_epsg_and_colour(tmp_path):
    model = model_near_origin(500)
    out = write_laz(tmp_path / "m.laz", model, DEFAULT_ORIGIN, epsg=3857, color_by_height=True)
    las = laspy.read(out)
    assert las.header.parse_crs().to_epsg() == 3857 and las.header.point_format.id == 7
    assert np.asarray(las.red).max() > 0
    with pytest.raises(InputError, match="epsg"):
        write_laz(tmp_path / "bad.laz", model, DEFAULT_ORIGIN, epsg=4326)  # geographic, not projected
    with pytest.raises(InputError, match="model"):
        write_laz(tmp_path / "empty.laz", PointModel(np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.uint16)), DEFAULT_ORIGIN)


def test_ply_round_trip_and_open3d_reads_it(tmp_path):
    import open3d as o3d

    model = model_near_origin(2000)
    out = write_ply(tmp_path / "model.ply", model, color_by_height=True)
    back, rgb = read_ply(out)
    np.testing.assert_array_equal(back.xyz, model.xyz)
    np.testing.assert_array_equal(back.session, model.session)
    np.testing.assert_array_equal(back.intensity, model.intensity)
    assert rgb.shape == (2000, 3) and rgb[np.argmax(model.xyz[:, 2])].tolist() != rgb[np.argmin(model.xyz[:, 2])].tolist()
    pc = o3d.io.read_point_cloud(str(out))
    np.testing.assert_allclose(np.asarray(pc.points), model.xyz)
    assert pc.has_colors()


def test_autzen_tile_in_metres():
    pts, crs, classes = read_las_points(AUTZEN)
    assert len(pts) == 110000 and set(np.unique(classes)) == {1, 2}
    assert "Lambert" in crs.name and crs.axis_info[0].unit_name == "foot"
    header = laspy.read(AUTZEN).header
    np.testing.assert_allclose(pts.max(axis=0), (header.maxs - header.mins) * 0.3048, atol=1e-6)
    assert pts.min() == pytest.approx(0.0, abs=1e-9)
    assert 30 < pts[:, 2].max() < 40  # 114 ft of relief: river bank to tree tops
    with pytest.raises(InputError, match="path"):
        read_las_points(AUTZEN.with_name("missing.las"))


def test_cap_applies_across_sessions_earlier_session_first():
    rng = np.random.default_rng(6)
    asm = ModelAssembler(target_density=400.0, voxel_size=0.1)
    for sid in (0, 1):
        for k in range(5):
            asm.add(wall_scan(rng), pose(), session=sid, t=10 * sid + k)
    merged, separate = asm.model(), asm.model(thin_across_sessions=False)
    _, counts = np.unique(np.floor(merged.xyz / 0.1).astype(int), axis=0, return_counts=True)
    assert counts.max() <= asm.cap < np.unique(np.floor(separate.xyz / 0.1).astype(int), axis=0, return_counts=True)[1].max()
    assert (merged.session == 0).sum() == (separate.session == 0).sum()  # session 0 is kept whole
    assert len(asm.model(sessions=[1])) == (separate.session == 1).sum()
    rows = lambda m: {(*p, t, s) for p, t, s in zip(m.xyz.tolist(), m.gps_time.tolist(), m.session.tolist())}  # noqa: E731
    assert rows(merged) < rows(separate)  # each kept point with its own time and session


@pytest.mark.parametrize("span", [0.5, 300.0, 5000.0])
def test_the_polynomials_box_holds_the_points_and_the_header_has_their_own_bounds(span, tmp_path):
    """The LAZ's offsets come from a box the fitted polynomial cannot leave (no pass over the
    points): it holds every point's exact CRS coordinates, a few metres at most beyond them, and
    the file's header still gives the points' own bounds (laspy's writer grows them)."""
    from aerotraj.model.io import _column_bounds, _crs_map

    rng = np.random.default_rng(4)
    xyz = rng.uniform([-span / 2, -span / 3, -10], [span / 2, span / 3, 90], (20_000, 3))
    exact = DEFAULT_ORIGIN.enu_to_crs(xyz, DEFAULT_ORIGIN.utm_epsg)
    box = _crs_map(DEFAULT_ORIGIN, *_column_bounds(xyz), DEFAULT_ORIGIN.utm_epsg)[1]
    if span < 1000:
        lo, hi = box
        assert (lo <= exact.min(axis=0)).all() and (hi >= exact.max(axis=0)).all()
        assert (exact.min(axis=0) - lo).max() < 1.0 + 0.02 * span and (hi - exact.max(axis=0)).max() < 1.0 + 0.02 * span
    else:  # too wide for the polynomial: the exact transform, and the box from a pass over the points
        assert box is None
    model = PointModel(xyz, np.zeros(len(xyz)), np.zeros(len(xyz), np.uint16))
    las = laspy.read(write_laz(tmp_path / "model.laz", model, DEFAULT_ORIGIN))
    assert (las.header.offsets <= exact.min(axis=0)).all()
    np.testing.assert_allclose(las.header.mins, exact.min(axis=0), atol=1e-3)
    np.testing.assert_allclose(las.header.maxs, exact.max(axis=0), atol=1e-3)
