"""A collection session placed from the recon's map (aerotraj.slam.map_placement), fused with its
GNSS placement (aerotraj.slam.placement)."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aerotraj.slam.map_placement import MapPlacementConfig, ReconMap, build_map, measure
from aerotraj.slam.placement import Placement, Priors, refine_placement

PAD = np.array([-10.0, -10.0, 0.3])
RNG = np.random.default_rng(0)


def _plane(n, origin, u, v, a, b):
    s = RNG.uniform(0.0, 1.0, (n, 2))
    return np.asarray(origin, float) + s[:, :1] * a * u + s[:, 1:] * b * v


def _box(x0, y0, w, d, h):
    e, n, up = np.eye(3)
    return np.vstack([_plane(4000, [x0, y0, 0], e, up, w, h), _plane(4000, [x0, y0 + d, 0], e, up, w, h), _plane(4000, [x0, y0, 0], n, up, d, h),
                      _plane(4000, [x0 + w, y0, 0], n, up, d, h), _plane(6000, [x0, y0, h], e, n, w, d)])


def _ground(half):
    return _plane(20000, [-half, -half, 0.0], *np.eye(3)[:2], 2 * half, 2 * half)


WORLD = np.vstack([_ground(60.0), _box(0, 0, 20, 12, 10), _box(30, -20, 8, 8, 6)]) + RNG.normal(0.0, 0.02, (20000 + 2 * 22000, 3))
RECON = ReconMap(WORLD.astype(np.float32), np.zeros(3), np.diag([math.radians(0.05) ** 2] * 3 + [0.03**2] * 3))


def _identity(pivot=PAD):
    return Placement(np.eye(3), np.zeros(3), np.asarray(pivot, float), np.zeros(3), np.zeros(3), 0.0, 0.0, 0)


def _session():
    """What a collection session sees: the ground within 40 m of the origin and both buildings."""
    return np.vstack([_ground(40.0), _box(0, 0, 20, 12, 10), _box(30, -20, 8, 8, 6)])


def _placed_wrong(points, rotvec_deg, shift):
    return (points - PAD) @ Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix().T + PAD + shift


def test_registration_onto_the_recon_map_recovers_a_known_tilt_and_heading():
    session = _session() + RNG.normal(0.0, 0.02, (20000 + 2 * 22000, 3))
    error = np.array([0.3, -0.25, 0.4])  # deg: tilt about east and north, heading
    shift = np.array([0.05, -0.04, 0.03])
    m = measure(_placed_wrong(session, error, shift), _identity(), RECON, MapPlacementConfig())
    assert m.applied and m.reason is None and m.inlier_fraction > 0.9
    left = Rotation.from_matrix(m.rotation @ Rotation.from_rotvec(np.radians(error)).as_matrix()).as_rotvec(degrees=True)
    assert np.abs(left).max() < 0.03  # the correction undoes the error
    assert np.abs(m.rotation @ shift + m.translation).max() < 0.005  # the pad back where it was surveyed
    sigma = np.sqrt(np.diag(m.covariance))
    # At least the map's own floor and the recon's placement (0.05 deg, 3 cm), carried to the pad.
    assert np.all(sigma[:3] >= math.radians(0.05)) and np.all(sigma[3:] >= math.hypot(0.03, 0.03)) and np.all(sigma < 0.1)
    assert m.summary()["applied"] and len(m.summary()["sigma_deg"]) == 3


def test_a_badly_constrained_or_implausible_registration_is_refused():
    flat = _placed_wrong(_ground(40.0), [0.3, -0.25, 0.4], 0.0)  # slides along the ground
    m = measure(flat, _identity(), RECON, MapPlacementConfig())
    assert not m.applied and m.reason.startswith("constraint") and m.constraint < 0.012
    assert np.allclose(m.rotation, np.eye(3)) and not np.isfinite(m.covariance).any()
    session = _session()
    turned = measure(_placed_wrong(session, [0.0, 0.0, 0.8], 0.0), _identity(), RECON, MapPlacementConfig(max_rotation_deg=0.5))
    assert not turned.applied and turned.reason.startswith("rotation")
    far = measure(session + [500.0, 0.0, 0.0], _identity(), RECON, MapPlacementConfig())
    assert not far.applied and far.reason == "the recon map does not reach the session"


def test_the_map_measurement_fuses_with_the_gnss_placement_by_its_covariance():
    t = np.linspace(0.0, 300.0, 600)
    truth = np.column_stack([20 * np.cos(t / 50), 20 * np.sin(t / 50), 5 + t / 30])
    slam = _placed_wrong(truth, [0.3, -0.2, 1.0], 0.0)
    fixes = np.column_stack([t, truth + 1.0, np.full(len(t), 1.5), np.full(len(t), 3.0)])  # a metre of code bias: little of the rotation
    priors = Priors(math.radians(1.5), math.radians(0.5), 0.03)
    gnss = refine_placement(t, slam, fixes, PAD, priors)
    undo = Rotation.from_rotvec(np.radians([0.3, -0.2, 1.0])).as_matrix().T
    sharp = (undo, np.zeros(3), np.diag([math.radians(0.01) ** 2] * 3 + [0.005**2] * 3))
    fused = refine_placement(t, slam, fixes, PAD, priors, measurement=sharp)
    assert np.abs(fused.points(slam) - truth).max() < 0.02 < np.abs(gnss.points(slam) - truth).max()
    assert np.all(fused.rotation_sigma < math.radians(0.011)) and fused.covariance.shape == (6, 6)
    vague = refine_placement(t, slam, fixes, PAD, priors, measurement=(undo, np.zeros(3), np.eye(6) * 1e6))
    assert np.allclose(vague.rotation, gnss.rotation, atol=1e-6) and np.allclose(vague.translation, gnss.translation, atol=1e-6)


def test_the_recon_map_is_its_keyframes_placed_and_thinned(tmp_path):
    cloud = _box(0, 0, 20, 12, 10).astype(np.float32)
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, :3, 3] = [0.1, 0.0, 0.0]
    placement = refine_placement(*_still_track(), PAD, Priors(math.radians(1.5)))
    assert placement is not None and placement.covariance is not None
    recon = build_map([cloud, cloud], poses, placement, 0.3)
    assert len(recon.points) < 2 * len(cloud) and np.allclose(recon.pivot, PAD)
    assert np.abs(recon.points.min(axis=0) - placement.points(cloud).min(axis=0)).max() < 0.3
    back = ReconMap.load(recon.save(tmp_path / "recon_map.npz"))
    assert np.array_equal(back.points, recon.points) and np.array_equal(back.covariance, recon.covariance)
    assert build_map([], np.zeros((0, 4, 4)), placement, 0.3) is None


def _still_track():
    t = np.linspace(0.0, 100.0, 200)
    xyz = np.column_stack([15 * np.cos(t / 10), 15 * np.sin(t / 10), np.full(len(t), 5.0)])
    return t, xyz, np.column_stack([t, xyz, np.full(len(t), 1.5), np.full(len(t), 3.0)])


def test_a_recon_map_setting_must_be_a_session_id():
    from aerotraj.cloud.frameloop import PipelineConfig

    assert PipelineConfig(recon_map="recon").recon_map == "recon"
    with pytest.raises(ValueError, match="recon_map"):
        PipelineConfig(recon_map="../other/recon")


def test_a_session_loads_the_recon_map_its_settings_name_beside_it(tmp_path):
    from aerotraj.cloud.frameloop import FrameLoop, PipelineConfig

    loop = FrameLoop(PipelineConfig(positioning="gps", recon_map="recon"), tmp_path / "building-0")
    assert loop._recon_map() is None  # not written (yet): the GNSS placement alone, and an event says so
    assert [e["event"] for e in loop.events] == ["recon_map_missing"]
    (tmp_path / "recon").mkdir()
    RECON.save(tmp_path / "recon" / "recon_map.npz")
    assert np.array_equal(loop._recon_map().points, RECON.points)
    assert FrameLoop(PipelineConfig(positioning="gps"), tmp_path / "building-1")._recon_map() is None
