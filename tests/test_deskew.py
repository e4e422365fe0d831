"""Deskewing a rolling sweep (aerotraj.slam.deskew) against a flat wall, with the simulator's ray
caster firing each column from its own pose while the drone flies and turns."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aerotraj.lidar import preset
from aerotraj.sim.raycast import Raycaster
from aerotraj.slam.deskew import SweepState, deskew, sweep_motion
from aerotraj.world.mesh import WALL, SceneMesh

G = 9.80665
WALL_X = 12.0


def _wall() -> Raycaster:
    v = [[WALL_X, -200, -50], [WALL_X, 200, -50], [WALL_X, 200, 80], [WALL_X, -200, 80]]
    return Raycaster(SceneMesh(np.array(v, float), np.array([[0, 1, 2], [0, 2, 3]]), np.array([WALL, WALL])), nthreads=1)


def _motion(t, speed, yaw_rate):
    """world <- sensor along y at `speed`, turning about z at `yaw_rate` (mount = identity)."""
    t = np.atleast_1d(t)
    R = Rotation.from_rotvec(np.outer(yaw_rate * t, [0, 0, 1])).as_matrix()
    p = np.column_stack([np.zeros_like(t), speed * t, np.full_like(t, 20.0)])
    return R, p


def _imu(t0, t1, speed, yaw_rate, rate=200.0):
    """Exact IMU rows (t, specific force, gyro) in the body frame for `_motion` (no acceleration)."""
    t = np.arange(np.floor(t0 * rate), np.ceil(t1 * rate) + 1) / rate
    R, _ = _motion(t, speed, yaw_rate)
    force = np.einsum("nji,j->ni", R, [0, 0, G])
    return np.column_stack([t, force, np.zeros_like(t), np.zeros_like(t), np.full_like(t, yaw_rate)])


@pytest.mark.parametrize("stamp_end", [False, True])
def test_sweep_beside_a_wall_flying_and_turning_is_flat_only_once_deskewed(stamp_end):
    speed, yaw_rate = 2.0, np.radians(45.0)
    spec = preset("ouster-os1-64")
    tau = spec.column_times() - (spec.column_times().max() if stamp_end else 0.0)
    t_ref = 1.0
    scan = _wall().scan(np.eye(4), spec, np.random.default_rng(1), column_poses=_motion(t_ref + tau, speed, yaw_rate))
    time = tau[scan.column]
    assert np.allclose(scan.time, spec.column_times()[scan.column])
    R0, p0 = _motion(t_ref, speed, yaw_rate)
    state = SweepState(velocity=R0[0].T @ [0, speed, 0], gravity=R0[0].T @ [0, 0, -G])
    imu = _imu(t_ref - 0.2, t_ref + 0.2, speed, yaw_rate)
    fixed = deskew(scan.points, time, imu, t_ref, np.eye(3), state)
    hit = scan.label == WALL
    raw_x = (scan.points[hit] @ R0[0].T + p0[0])[:, 0]
    fixed_x = (fixed[hit] @ R0[0].T + p0[0])[:, 0]
    # Range noise is 1.5 cm (1 sigma): deskewed points hold the wall within 3 cm.
    assert np.abs(fixed_x - WALL_X).max() < 0.03 + 4 * spec.range_noise
    assert np.percentile(np.abs(fixed_x - WALL_X), 95) < 0.03
    far = np.abs(time[hit] - (tau.min() if stamp_end else tau.max())) < 0.01  # the sweep's end away from its stamp
    assert np.abs(raw_x[far] - WALL_X).mean() > 0.10


def test_sweep_motion_matches_the_true_motion_both_sides_of_the_stamp():
    speed, yaw_rate = 1.5, np.radians(30.0)
    tau = np.linspace(-0.1, 0.1, 41)
    t_ref = 2.0
    R0, p0 = _motion(t_ref, speed, yaw_rate)
    state = SweepState(velocity=R0[0].T @ [0, speed, 0], gravity=R0[0].T @ [0, 0, -G])
    R, p = sweep_motion(tau, _imu(1.5, 2.5, speed, yaw_rate), t_ref, np.eye(3), state)
    Rt, pt = _motion(t_ref + tau, speed, yaw_rate)
    want_R = np.einsum("ji,njk->nik", R0[0], Rt)
    want_p = (pt - p0) @ R0[0]
    assert np.abs(R - want_R).max() < 1e-9
    assert np.abs(p - want_p).max() < 1e-6


def test_without_imu_the_sweep_follows_the_given_rate_and_velocity():
    tau = np.array([0.0, 0.05, 0.1])
    state = SweepState(velocity=np.array([1.0, 0, 0]), gravity=np.array([0, 0, -G]), rate=np.array([0, 0, 0.5]))
    R, p = sweep_motion(tau, np.zeros((0, 7)), 0.0, np.eye(3), state)
    assert np.allclose(Rotation.from_matrix(R).as_rotvec()[:, 2], 0.5 * tau)
    assert np.allclose(p[:, 0], tau, atol=1e-4)


def test_the_frame_loop_drops_points_whose_time_is_not_finite(tmp_path):
    from aerotraj.cloud.frameloop import FrameLoop, PipelineConfig
    from aerotraj.frame import Frame

    loop = FrameLoop(PipelineConfig(positioning="gps"))
    times = np.array([0.0, np.nan, 0.05, np.inf])
    frame = Frame(seq=0, t=1.0, points=np.ones((4, 3)), column=np.arange(4), point_time=times)
    loop._clean(frame)
    assert len(frame) == 2 and np.array_equal(frame.point_time, [0.0, 0.05]) and np.array_equal(frame.column, [0, 2])
    assert loop.skipped["nonfinite_points"] == 2
