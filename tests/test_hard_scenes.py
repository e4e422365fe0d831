"""Issue 19 item 5, scenes where SLAM struggles: the curtain-wall and warehouse presets, glass in
the ray caster (statistically), wind that pushes the drone off its track, GNSS beside tall walls,
the flight conditions by name and the opt-in `hard` experiments table."""

import math

import numpy as np
import pytest

from aerotraj.errors import InputError
from aerotraj.lidar import preset
from aerotraj.plan.flightplan import FlightPlan
from aerotraj.sim.glass import GlassConfig
from aerotraj.sim.kinematics import GRAVITY, KinematicsConfig, simulate_motion
from aerotraj.sim.multipath import MultipathConfig, sky_errors
from aerotraj.sim.raycast import Raycaster
from aerotraj.sim.wind import WindConfig, deviation, height_profile, turbulence
from aerotraj.world.building import Building
from aerotraj.world.facades import MULLION_DEPTH, interior_mesh
from aerotraj.world.mesh import FACADE_DETAIL, GLASS, INTERIOR, TERRAIN, WALL, SceneMesh
from aerotraj.world.presets import building_preset, rect, scene_preset
from aerotraj.world.scene import make_scene

SPEC = preset("ouster-os1-64")


@pytest.fixture(scope="module")
def tower():
    return scene_preset("glass-tower")


def test_the_glass_tower_is_a_curtain_wall_round_an_interior_the_truth_leaves_out(tower):
    b = tower.buildings[0]
    assert (np.ptp(b.footprint, axis=0).tolist(), b.top) == ([20.0, 20.0], 45.0)
    mesh = tower.mesh()
    labels = set(np.unique(mesh.labels).tolist())
    assert {GLASS, INTERIOR, FACADE_DETAIL} <= labels and WALL not in labels  # the walls are panes, mullions hold them
    glass = mesh.select([GLASS])
    assert np.allclose(mesh.vertices[glass.triangles][..., 2].max(), 45.0)
    inside = interior_mesh(b, "curtain-wall")
    assert inside.vertices[:, :2].min() >= -10.0 and inside.vertices[:, 2].max() <= 45.0 + 1e-9
    # The truth is the facade (panes, mullions, transoms) and the roof: nothing deeper inside than the caps stand proud.
    truth = tower.truth_points(0.5)
    walls = truth[truth[:, 2] < b.top - 0.01]
    depth = 10.0 - np.abs(walls[:, :2]).max(axis=1)  # inside the 20 x 20 footprint, metres from its outline
    assert len(walls) and depth.max() < 1e-6 and depth.min() > -MULLION_DEPTH - 1e-6


def test_the_warehouse_is_a_long_facade_with_few_features():
    b = building_preset("warehouse")
    assert (np.ptp(b.footprint, axis=0).tolist(), b.top) == ([120.0, 30.0], 10.0)
    plain = [bx for bx in scene_preset("warehouse").boxes if bx.label == FACADE_DETAIL]
    detailed = [bx for bx in make_scene([b], "w").boxes if bx.label == FACADE_DETAIL]
    assert 5 <= len(plain) < len(detailed) / 10  # downpipes and dock-door heads, no ledges, pilasters or windows
    with pytest.raises(InputError) as e:
        make_scene([b], "w", facades={"warehouse": "brutalist"})
    assert e.value.field == "facades.warehouse"
    with pytest.raises(InputError):
        make_scene([b], "w", facades={"tower": "plain"})


def _pane_scene() -> SceneMesh:
    """A 60 x 60 m glass pane at x = 10 facing the sensor at the origin, an interior wall 4 m behind
    it, and ground (z = -5) in front of it only, so a return from beyond the pane's plane at z = -5
    is a mirror ghost of the ground."""
    def quad(p0, p1, p2, p3, label):
        return SceneMesh(np.array([p0, p1, p2, p3], float), [[0, 1, 2], [0, 2, 3]], [label, label])

    return SceneMesh.concatenate([
        quad([10, -30, -30], [10, -30, 30], [10, 30, 30], [10, 30, -30], GLASS),
        quad([14, -30, -30], [14, -30, 30], [14, 30, 30], [14, 30, -30], INTERIOR),
        quad([-60, -60, -5], [10, -60, -5], [10, 60, -5], [-60, 60, -5], TERRAIN)])


def test_glass_returns_from_the_pane_near_normal_from_behind_it_or_as_mirror_ghosts():
    caster, cfg = Raycaster(_pane_scene()), GlassConfig()
    pose = np.eye(4)
    raw = caster.cast(pose, SPEC)
    on_pane = np.isfinite(raw.t_hit) & (caster.mesh.labels[np.where(np.isfinite(raw.t_hit), raw.triangle, 0)] == GLASS)
    theta = np.degrees(np.arccos(np.abs(raw.direction[on_pane, 0])))
    near, far = np.sum(theta < 2.0), np.sum(theta > 20.0)
    pane = {"near": 0, "far": 0}
    behind = ghosts = 0
    for seed in range(4):
        scan = caster.scan(pose, SPEC, np.random.default_rng(seed))
        d = scan.points / np.linalg.norm(scan.points, axis=1, keepdims=True)
        th = np.degrees(np.arccos(np.abs(d[:, 0])))
        on = scan.label == GLASS
        tol = 6 * SPEC.range_noise
        assert np.allclose(scan.points[on, 0], 10.0, atol=tol)
        pane["near"] += np.sum(on & (th < 2.0))
        pane["far"] += np.sum(on & (th > 20.0))
        inner = scan.label == INTERIOR
        assert np.allclose(scan.points[inner, 0], 14.0, atol=tol)  # through the pane: the whole path's range, along the beam
        behind += inner.sum()
        ghost = (scan.label == TERRAIN) & (scan.points[:, 0] > 10.0 + tol)
        assert np.allclose(scan.points[ghost, 2], -5.0, atol=tol)  # the ground mirrored in the pane's plane
        ghosts += ghost.sum()
    assert pane["near"] / (4 * near) > 0.9 and pane["far"] / (4 * far) < 2 * cfg.dust
    # Of the beams the pane does not return, transmittance² come back from behind it.
    expected = 4 * on_pane.sum() * (1 - cfg.dust) * cfg.transmittance**2
    assert abs(behind - expected) < 0.15 * expected
    assert ghosts > 0.5 * 4 * np.sum(raw.direction[on_pane, 2] < -0.01) * cfg.reflectance**2 * (1 - cfg.dust) * 0.9
    with pytest.raises(ValueError, match="glass.transmittance"):
        GlassConfig(transmittance=0.7, reflectance=0.5)


def test_opaque_scenes_cast_as_before():
    ground = SceneMesh(np.array([[-50, -50, -2], [50, -50, -2], [50, 50, -2], [-50, 50, -2]], float), [[0, 1, 2], [0, 2, 3]],
                       [TERRAIN, TERRAIN])
    scans = [Raycaster(ground).scan(np.eye(4), SPEC, np.random.default_rng(7)) for _ in range(2)]
    assert scans[0].points.shape == scans[1].points.shape and np.array_equal(scans[0].intensity, scans[1].intensity)


def _line_plan() -> FlightPlan:
    return FlightPlan(waypoints=[[0, 0, 20], [150, 0, 20]], speed=1.0)


def test_wind_pushes_the_drone_off_its_track_and_the_controller_brings_it_back():
    sigma, length = turbulence(WindConfig(speed=11.0))
    assert sigma[0] == sigma[1] > sigma[2] > 0 and length[0] > length[2] == pytest.approx(20.0)
    dt = 0.005
    step = np.zeros((int(60 / dt), 3))
    step[int(1 / dt):, 0] = 1.0  # a 1 m/s gust from t = 1 s on
    off = deviation(WindConfig(), step, dt)
    peak = np.argmax(off[:, 0])
    assert 0.05 < off[peak, 0] < 0.5 and 0.5 < peak * dt - 1 < 5  # pushed downwind, with a lag
    assert abs(off[-1, 0]) < 0.02 * off[peak, 0] and np.allclose(off[:, 1:], 0)  # the integrator brings it back
    calm = simulate_motion(_line_plan(), KinematicsConfig(), np.random.default_rng(1))
    windy = simulate_motion(_line_plan(), KinematicsConfig(wind=WindConfig(speed=11.0, from_deg=270.0)), np.random.default_rng(1))
    d = windy.position - calm.position
    rms = np.sqrt(np.mean(d**2, axis=0))
    assert 0.05 < rms[0] < 1.0 and 0.05 < rms[1] < 1.0 and rms[2] < rms[0]
    # Into the wind from the west: the thrust axis leans west, by about atan(drag * 11 / g).
    up = windy.rotation[:, :, 2]
    lean = math.degrees(math.atan2(-np.mean(up[:, 0]), np.mean(up[:, 2])))
    assert abs(lean - math.degrees(math.atan(0.38 * 11.0 / GRAVITY))) < 3.0
    np.testing.assert_array_equal(calm.position, simulate_motion(_line_plan(), KinematicsConfig(), np.random.default_rng(1)).position)
    # From the pad (the ground 0.5 m under the track's start): none on the pad, all of it at 20 m.
    assert height_profile(WindConfig(), [0.0, 2.0, 20.0]).round(2).tolist() == [0.0, 0.62, 1.0]
    up_plan = FlightPlan(waypoints=[[0, 0, 0.5], [0, 0, 20.5], [150, 0, 20.5]], speed=1.0)
    calm, windy = (simulate_motion(up_plan, KinematicsConfig(wind=WindConfig(speed=s)), np.random.default_rng(1), rest_z=0.5) for s in (0.0, 11.0))
    rest = calm.t < 0.5  # what the take-off AHRS averages (aerotraj.sim.sensors.simulate_take_off)
    assert np.abs(windy.position[rest] - calm.position[rest]).max() < 1e-3 and np.allclose(windy.rotation[rest], calm.rotation[rest], atol=1e-3)


def _wall(height: float) -> SceneMesh:
    """A 300 m long, 2 m thick wall of `height` along x, its south face at y = 0."""
    return Building("wall", rect(300, 2, 0, 1), height).mesh()


def test_gnss_degrades_beside_tall_walls():
    cfg = MultipathConfig(enabled=True)
    x = np.linspace(-40, 40, 150)

    def at(mesh, distance, z):
        sky = [sky_errors(cfg, mesh, np.column_stack([x, np.full_like(x, -distance), np.full_like(x, z)]), 5.0, np.random.default_rng(s))
               for s in range(12)]
        err = np.concatenate([s.error for s in sky])
        return np.sqrt(np.mean(err[:, :2] ** 2)), np.mean([s.in_use.mean() for s in sky]), np.mean([s.dop_ratio[:, 1].mean() for s in sky])

    tall = _wall(40.0)
    near, mid, far = at(tall, 5.0, 10.0), at(tall, 20.0, 10.0), at(tall, 150.0, 10.0)
    assert near[1] < mid[1] < far[1] <= cfg.satellites  # the wall hides the sky: less of it the nearer
    assert near[2] > mid[2] > 1.0 and far[2] < 1.05  # the cross-wall axis loses the most (DOP)
    assert mid[0] > 3 * far[0] and mid[0] > 0.1  # reflections off the facade
    low = at(_wall(12.0), 20.0, 10.0)
    assert low[0] < mid[0] and low[1] > mid[1]  # a lower wall hides less and reflects fewer satellites
    above = at(tall, 5.0, 60.0)
    assert above[0] < 0.05 * mid[0] and above[1] == cfg.satellites
    open_sky = sky_errors(cfg, SceneMesh(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)), np.zeros((3, 3)), 5.0, np.random.default_rng(0))
    assert not open_sky.error.any() and open_sky.fix.all()


def test_flight_conditions_by_name():
    from aerotraj.config import MissionConfig
    from aerotraj.sim.conditions import CONDITIONS, sim_config

    assert set(CONDITIONS) == {"windy", "gps-multipath"}
    both = sim_config(("windy", "gps-multipath"), sweep="instant")
    assert both.kinematics.wind.speed == 11.0 and both.gps.multipath.enabled and both.sweep == "instant"
    assert not sim_config().kinematics.wind.active and not sim_config().gps.multipath.enabled
    assert MissionConfig(conditions=["windy"]).conditions == ("windy",)
    with pytest.raises(ValueError) as e:
        MissionConfig(conditions=["foggy"])
    assert "conditions = 'foggy'" in str(e.value)


@pytest.mark.parametrize("name", ["glass-tower", "warehouse"])
def test_the_hard_presets_plan_and_fly(name):
    """At 0.4x size: the planner plans them, the simulator flies the first seconds of the plan
    and the LiDAR sees the building (the glass tower: its panes, mullions and interior)."""
    from aerotraj.eval.experiments import Case
    from aerotraj.eval.runs import case_scene
    from aerotraj.plan.collection import PlannerConfig, run_collection
    from aerotraj.sim.conditions import sim_config
    from aerotraj.sim.flight import fly
    from aerotraj.world.mesh import BUILDING_LABELS

    scene = case_scene(Case(building=name, scale=0.4))
    plan = run_collection(scene.buildings[0], SPEC, PlannerConfig()).plan
    assert plan.duration > 60
    flight = fly(scene, plan, SPEC, seed=1, config=sim_config(("windy", "gps-multipath"), duration=30.0))
    labels = np.concatenate([flight.simulate(k)[1].label for k in range(150, len(flight), 50)])
    assert np.isin(labels, BUILDING_LABELS).sum() > 1000
    if name == "glass-tower":
        assert {GLASS, INTERIOR, FACADE_DETAIL} <= set(np.unique(labels).tolist())


def test_the_hard_table_is_opt_in_and_judges_the_goal():
    from aerotraj.eval.experiments import HARD, plan_tables, select

    assert "hard" not in [t.name for t in select(plan_tables(False), None)]
    (hard,) = select(plan_tables(True), ["hard"])
    assert [r.label for r in hard.rows] == [f"{n} {w}" for n, _, _ in HARD for w in ("w/o", "w")]
    assert [r.case.config.get("recalibrate", True) for r in hard.rows] == [False, True] * len(HARD)
    assert [r.case.config.get("conditions") for r in hard.rows[4:]] == [["windy"]] * 2 + [["gps-multipath"]] * 2
    assert hard.rows[0].paper["accuracy_m"] == 0.53 and hard.rows[1].paper["accuracy_m"] == 0.12
    assert hard.verdict({}) == "not run yet"
    res = {"glass-tower w/o": {"accuracy_m": 0.5, "flight_time_s": 600.0}, "glass-tower w": {"accuracy_m": 0.2, "flight_time_s": 780.0, "recalibrations": 2},
           "warehouse w/o": {"accuracy_m": 0.3, "flight_time_s": 500.0}, "warehouse w": {"accuracy_m": 0.3, "flight_time_s": 500.0, "recalibrations": 0}}
    v = hard.verdict(res)
    assert v.startswith("does NOT hold: recalibration improves accuracy by >= 30 % on 1 of 2")
    assert "glass-tower: 0.500 -> 0.200 m (60 %), flight +30 %, 2 recalibration(s)" in v and "warehouse" in v and "did not fire" in v
    assert hard.verdict({k: v for k, v in res.items() if k.startswith("glass")}).startswith("holds")


def test_returns_behind_the_glass_leave_the_model_and_the_facade_stays(tower, tmp_path):
    """A scan of the curtain wall 20 m off its south face: the interior's returns and the mirror
    ghosts behind the panes leave the model; no point of the truth (the facade and the roof) does."""
    from aerotraj.cloud.frameloop import FrameLoop, PipelineConfig
    from aerotraj.model.interior import InteriorConfig, interior_mask, solids_of

    b = tower.buildings[0]
    cfg = InteriorConfig(solids=solids_of(b))
    pose = np.eye(4)
    pose[:3, 3] = [0.0, -30.0, 20.0]  # the footprint is 20 x 20 about the origin
    scan = Raycaster(tower.mesh()).scan(pose, SPEC, np.random.default_rng(3))
    world = scan.points @ pose[:3, :3].T + pose[:3, 3]
    drop = interior_mask(world, cfg)
    deep = (np.abs(world[:, :2]).max(axis=1) < 10.0 - 1.0) & (world[:, 2] < b.top - 1.0)  # over 1 m behind the facade
    assert deep.sum() > 100 and drop[deep].all()
    truth = tower.truth_points(0.5)
    assert not interior_mask(truth, cfg).any()
    assert not interior_mask(world, cfg.model_copy(update={"enabled": False})).any()
    # A model turned about a pad 40 m off by 1.2 deg (a take-off heading error): the footprint is
    # fitted to its walls first, so the far wall (0.9-1.2 m off) keeps its points.
    c, s_ = math.cos(math.radians(1.2)), math.sin(math.radians(1.2))
    turn = lambda p: np.column_stack([c * p[:, 0] - s_ * (p[:, 1] + 40), s_ * p[:, 0] + c * (p[:, 1] + 40) - 40, p[:, 2]])  # noqa: E731
    assert not interior_mask(turn(truth), cfg).any() and interior_mask(turn(truth), cfg.model_copy(update={"fit": False})).any()
    # Tipped 1 deg about the pad's east axis (a take-off tilt): the roof's far edge lies 0.87 m low.
    tip = lambda p: p - np.outer(p[:, 1] + 40, [0, 0, math.tan(math.radians(1.0))])  # noqa: E731
    assert not interior_mask(tip(truth), cfg).any() and interior_mask(tip(truth), cfg.model_copy(update={"fit": False})).any()
    turned = interior_mask(turn(world), cfg)
    assert turned[deep].mean() > 0.95 and np.mean(turned != drop) < 0.02  # one wall in view: along it the fit is free
    # The hook: the frame loop's model at the end, in the pipeline's config (on by default), which
    # keeps only the box of the solids' outlines grown by model_margin (10 m).
    loop = FrameLoop(PipelineConfig(positioning="gps", interior={"solids": solids_of(b)}), tmp_path)
    loop.assembler.add(world, np.eye(4))
    result = loop.finish()
    kept = (np.abs(world[:, :2]) <= 20.0).all(axis=1)
    assert 0 < kept.sum() < len(world) and result.extra["points_outside_region"] == int((~kept).sum())
    assert result.extra["interior_points_dropped"] == int(drop[kept].sum()) and len(result.model) == (kept & ~drop).sum()
    everything = FrameLoop(PipelineConfig(positioning="gps", interior={"solids": solids_of(b)}, model_margin=None), tmp_path / "all")
    everything.assembler.add(world, np.eye(4))
    assert len(everything.finish().model) == len(world) - drop.sum()


def test_a_part_raised_on_another_bounds_its_interior_below():
    from aerotraj.model.interior import InteriorConfig, interior_mask, solids_of
    from aerotraj.world.parts import PartedBuilding

    parted = PartedBuilding("t", (Building("podium", rect(30, 20), 8.0), Building("tower", rect(10, 10), 20.0, base=8.0)))
    cfg = InteriorConfig(solids=solids_of(parted))
    pts = np.array([[0, 0, 4.0], [0, 0, 15.0], [12, 0, 4.0], [12, 0, 8.0], [12, 0, 12.0], [0, 0, 28.0], [0, 0, -3.0]])
    assert interior_mask(pts, cfg).tolist() == [True, True, True, False, False, False, True]
    with pytest.raises(ValueError, match="eave"):
        InteriorConfig(solids=[{"footprint": [[0, 0], [1, 0], [1, 1]], "base": 5.0, "eave": 2.0}])
