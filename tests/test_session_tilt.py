"""Cross-session alignment (aerotraj.slam.session_align): a later session started tilted at the pad
is turned back onto the earlier ones when the registration pins it, and left alone when not."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aerotraj.slam.session_align import SessionAlignConfig, align_session, align_sessions

PAD = np.array([-40.0, -32.0, -1.7])


def hall(spacing: float = 0.25, seed: int = 0) -> np.ndarray:
    """Points on a 40 x 24 m hall with 10 m walls and a gabled roof (ridge 16 m) and the ground around it."""
    rng = np.random.default_rng(seed)

    def grid(u, v):
        a, b = np.meshgrid(np.arange(0, u, spacing), np.arange(0, v, spacing))
        return a.ravel(), b.ravel()

    parts = []
    for x0, y0, dx, dy, length in ((-20, -12, 1, 0, 40), (-20, 12, 1, 0, 40), (-20, -12, 0, 1, 24), (20, -12, 0, 1, 24)):
        s, z = grid(length, 10.0)
        parts.append(np.column_stack([x0 + dx * s, y0 + dy * s, z]))
    s, w = grid(40.0, 12.0)
    for side in (-1, 1):  # the roof's two planes rise from the eaves to the ridge along y = 0
        parts.append(np.column_stack([s - 20, side * (12 - w), 10 + 6 * w / 12]))
    gx, gy = grid(70.0, 60.0)
    ground = np.column_stack([gx - 45, gy - 35, np.zeros_like(gx)])
    parts.append(ground[(np.abs(ground[:, 0]) > 20) | (np.abs(ground[:, 1]) > 12)])
    points = np.concatenate(parts)
    return points + rng.normal(0, 0.01, points.shape)


def tilted(points: np.ndarray, degrees: float, axis=(1.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """The points turned `degrees` about `axis` (east: a tilt; up: a heading) through the pad, as a
    session relocalised turned there sees them; and that turn (4 x 4)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(degrees) * np.asarray(axis, float)).as_matrix()
    T[:3, 3] = PAD - T[:3, :3] @ PAD
    return points @ T[:3, :3].T + T[:3, 3], T


# A tilt about east; and a heading about up, as issue 23's courtyard-hipped roof tour relocalised
# 0.16 deg turned from its sides tour, which the one placement over both sessions spread into a
# tilt of both (docs/measurements.md, the shapes table).
@pytest.mark.parametrize("degrees, axis", [(-0.33, (1.0, 0.0, 0.0)), (0.16, (0.0, 0.0, 1.0))], ids=["tilt", "heading"])
def test_a_turned_roof_session_is_turned_back_onto_the_sides_session(degrees, axis):
    truth = hall()
    sides = truth[truth[:, 2] < 11.0]  # the sides tour: walls, ground, the roof's lowest strip
    roof = truth[truth[:, 2] > 6.0]  # the roof tour: the roof and the walls' upper parts
    seen, T = tilted(roof, degrees, axis)
    a = align_session(1, sides, seen, SessionAlignConfig())
    assert a.applied, a.reason
    err = Rotation.from_matrix(a.transform[:3, :3] @ T[:3, :3]).as_rotvec(degrees=True)
    assert np.abs(err).max() < 0.03
    moved = seen @ a.transform[:3, :3].T + a.transform[:3, 3]
    assert np.abs(moved - roof).max() < 0.03  # the roof 40 m from the pad back where it is (tilt: 0.23 m low before)


def test_a_registration_that_does_not_pin_the_session_leaves_it_alone():
    truth = hall()
    ground = truth[truth[:, 2] < 0.5]  # only the flat ground in common: slides along it
    a = align_session(1, ground, tilted(ground, -0.33)[0], SessionAlignConfig())
    assert not a.applied and "constraint" in a.reason
    assert np.array_equal(a.transform, np.eye(4))
    walls = truth[(truth[:, 2] > 6.0) & (np.abs(truth[:, 1]) > 11.9)]  # two parallel walls: slides along them
    assert not align_session(1, walls, tilted(walls, 0.2)[0], SessionAlignConfig()).applied
    lane = truth[(truth[:, 2] < 0.5) | ((np.abs(truth[:, 1]) > 11.9) & (truth[:, 2] < 10.0))]  # and the ground between them
    assert not align_session(1, lane, tilted(lane, 0.2)[0], SessionAlignConfig()).applied


def test_sessions_align_in_order_onto_all_before_them():
    truth = hall()
    poses = np.tile(np.eye(4), (2, 1, 1))
    sides, roof = truth[truth[:, 2] < 11.0], truth[truth[:, 2] > 6.0]
    seen1, T1 = tilted(roof, -0.3)
    seen2, T2 = tilted(roof, 0.2)
    clouds = {0: [sides[::2], sides[1::2]], 1: [seen1[::2], seen1[1::2]], 2: [seen2], 3: []}
    out = align_sessions(clouds, {0: poses, 1: poses, 2: poses[:1], 3: poses[:0]}, SessionAlignConfig())
    assert [a.session for a in out] == [1, 2] and all(a.applied for a in out)
    for a, T in zip(out, (T1, T2)):
        assert np.abs(Rotation.from_matrix(a.transform[:3, :3] @ T[:3, :3]).as_rotvec(degrees=True)).max() < 0.03


def test_the_t_houses_roof_tour_relocalised_tilted_at_the_pad_is_turned_back():
    """Issue 23's full-size t-gabled, simulated: 8 frames of its plan's sides tour and 8 of its roof
    tour (terrain, trees, the true poses), the roof tour turned about the pad as the flight's roof
    session was relocalised there. Without the alignment that session keeps the turn and the one
    placement over both sessions spreads it into both (docs/measurements.md, the shapes table)."""
    from aerotraj.defaults import DEFAULT_LIDAR
    from aerotraj.lidar import preset
    from aerotraj.plan.collection import PlannerConfig, default_origin, run_collection
    from aerotraj.sim.flight import fly, pad_height
    from aerotraj.world.presets import building_preset
    from aerotraj.world.scene import make_scene

    house = building_preset("t-gabled")
    scene, spec, cfg = make_scene([house], house.name), preset(DEFAULT_LIDAR), PlannerConfig()
    xy = default_origin(house, cfg.distance)[:2]
    pad = np.array([*xy, pad_height(scene, *xy)])
    plan = run_collection(house, spec, cfg, origin=pad).plan
    flight = fly(scene, plan, spec, seed=0)
    legs = flight.motion.leg[[flight.motion.index(t) for t in flight.frame_times]]
    tour = np.array([plan.tours.index(plan.tour_of_leg(int(leg))) for leg in legs])

    def seen(tour_index: int, frames: int = 8) -> np.ndarray:  # the tour's frames at their true poses, deskewed by the truth
        ks = np.flatnonzero(tour == tour_index)
        out = []
        for k in ks[:: len(ks) // frames]:
            f = flight.simulate(int(k))[0]
            p = flight.true_points(f)
            p = p[np.einsum("ij,ij->i", p, p) <= 60.0**2]
            out.append(p @ f.pose_true[:3, :3].T + f.pose_true[:3, 3])
        return np.concatenate(out)

    sides, roof = seen(0), seen(1)
    T = np.eye(4)  # the roof session's start as the flight relocalised it, about the pad
    T[:3, :3] = Rotation.from_rotvec(np.radians([-0.285, 0.312, -0.020])).as_matrix()
    T[:3, 3] = pad - T[:3, :3] @ pad
    a = align_session(1, sides, roof @ T[:3, :3].T + T[:3, 3], SessionAlignConfig())
    assert a.applied, a.reason
    assert np.abs(Rotation.from_matrix(a.transform[:3, :3] @ T[:3, :3]).as_rotvec(degrees=True)).max() < 0.01
    back = a.transform @ T
    moved = roof @ back[:3, :3].T + back[:3, 3]
    assert np.abs(moved - roof).max() < 0.02  # the far ends of the roof tour's view: 0.8 m off before


def test_surface_normals_without_an_eigensolver_are_eighs_smallest_axis():
    """small_gicp's regularised covariances give their normal in closed form (up to sign), and one
    not of that form (a point with too few neighbours: small_gicp's identity) falls back to eigh."""
    from aerotraj.slam.session_align import matched, prepare, surface_normals

    target = prepare(hall(), 0.3)
    covs = np.asarray(target.cloud.covs())
    want = np.linalg.eigh(covs[:, :3, :3])[1][:, :, 0]
    got = surface_normals(covs)
    assert np.abs(np.abs(np.einsum("ni,ni->n", got, want)) - 1.0).max() < 1e-9
    odd = covs.copy()
    odd[:5, :3, :3] = np.eye(3)
    odd[5, :3, :3] = np.diag([0.2, 1.0, 3.0])
    assert np.array_equal(surface_normals(odd)[:6], np.linalg.eigh(odd[:6, :3, :3])[1][:, :, 0])
    # The matched points, and the normals of the target points they matched.
    rng = np.random.default_rng(2)
    query = np.concatenate([hall(0.5, 1)[::7], rng.uniform(200, 300, (50, 3))])
    points, normals = matched(target, query, 1.0)
    assert 0 < len(points) <= len(query) - 50 and np.allclose(np.linalg.norm(normals, axis=1), 1.0)
