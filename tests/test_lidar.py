"""The analytic density model (aerotraj.lidar) against the simulator's ray-cast frames on a flat wall."""

import numpy as np
import pytest

from aerotraj.lidar import Orientation, frame_density, preset, scan_footprint
from aerotraj.sim.raycast import Raycaster
from aerotraj.world.mesh import WALL, SceneMesh

SPEC = preset("ouster-os1-64")  # 1% dropout: the analytic model carries the (1 - dropout) factor


@pytest.fixture(scope="module")
def wall_caster():
    """A 400 m x 300 m wall in the plane x = 0, facing -x; the sensor sits at (-h, 0, 0)."""
    v = np.array([[0, -200, -150], [0, 200, -150], [0, 200, 150], [0, -200, 150]], float)
    return Raycaster(SceneMesh(v, [[0, 1, 2], [0, 2, 3]], [WALL, WALL]), nthreads=1)


def _pose(h: float, orientation: Orientation) -> np.ndarray:
    # Surface coordinates: along = world y (the motion), across = world z. Sensor x faces the wall.
    T = np.eye(4)
    T[:3, 3] = [-h, 0, 0]
    if orientation is Orientation.PERPENDICULAR:  # spin axis along the motion
        T[:3, :3] = np.column_stack([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    return T


def _surface_points(caster, h, orientation, seed=0):
    scan = caster.scan(_pose(h, orientation), SPEC, np.random.default_rng(seed))
    pts = scan.points.astype(float) @ _pose(h, orientation)[:3, :3].T + [-h, 0, 0]
    assert np.abs(pts[:, 0]).max() < 0.1  # every return lies on the wall (noise 1.5 cm)
    return pts[:, 1], pts[:, 2]


# Patch centres as fractions of h, (along, across) for the parallel orientation; the perpendicular
# one swaps them. Patch sides are 0.3 h so that each holds ~24 scan lines whatever the distance
# (a patch of fixed m² would hold 4 lines at 40 m and its count would be set by where its edges fall).
CENTRES = [(0.0, 0.0), (0.5, 0.0), (1.0, 0.0), (0.0, 0.2), (0.6, 0.15), (-0.8, -0.1)]


@pytest.mark.parametrize("h", [10.0, 20.0, 40.0])
@pytest.mark.parametrize("orientation", list(Orientation))
def test_measured_density_matches_analytic(wall_caster, h, orientation):
    along, across = _surface_points(wall_caster, h, orientation)
    half = 0.15 * h
    for ca, cc in CENTRES:
        if orientation is Orientation.PERPENDICULAR:
            ca, cc = cc, ca
        ca, cc = ca * h, cc * h
        inside = (np.abs(along - ca) < half) & (np.abs(across - cc) < half)
        measured = inside.sum() / (2 * half) ** 2
        g = np.linspace(-half, half, 61)
        analytic = frame_density(SPEC, h, ca + g[:, None], cc + g[None, :], orientation).mean()
        assert measured == pytest.approx(analytic, rel=0.10), (h, orientation, ca, cc, measured, analytic)


@pytest.mark.parametrize("h", [10.0, 20.0, 40.0])
def test_scan_width_and_length_match_the_pattern(wall_caster, h):
    """Width: the beams' extent across the motion; length: where binned density stays >= target."""
    fp = scan_footprint(SPEC, h, density=0.5 * scan_footprint(SPEC, h, 1.0).peak_density)
    along, across = _surface_points(wall_caster, h, Orientation.PARALLEL)
    line = np.abs(along) < 0.02 * h
    assert across[line].max() - across[line].min() == pytest.approx(fp.scan_width, abs=2 * h * SPEC.beam_spacing)
    strip = np.abs(across) < 0.1 * h  # ~16 beams, so the count does not hinge on the strip's edges
    bin_width = 0.05 * h
    counts, _ = np.histogram(along[strip], np.arange(-1.5 * h, 1.5 * h + 1e-9, bin_width))
    density = counts / (bin_width * 0.2 * h)
    assert (density >= fp.target_density).sum() * bin_width == pytest.approx(fp.scan_length, rel=0.1)
    # And the analytic pattern has nothing at the target outside that length.
    assert frame_density(SPEC, h, 0.55 * fp.scan_length, 0.0) < fp.target_density
