"""Accuracy and completeness on cases whose answer is known in closed form."""

import numpy as np
import pytest

from aerotraj.errors import InputError
from aerotraj.model.metrics import accuracy, completeness, evaluate


def grid(nx, ny, h=0.1, z=0.0):
    x, y = np.meshgrid(np.arange(nx) * h, np.arange(ny) * h, indexing="ij")
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)])


@pytest.mark.parametrize("d", [0.03, 0.05, 0.2])
def test_plane_shifted_by_d_gives_d_both_ways(d):
    truth = grid(60, 40)  # the nearest point is always the one straight below (d < spacing-diagonal)
    model = truth + [0, 0, d]
    q = evaluate(model, truth)
    for stats in (q.accuracy, q.completeness):
        assert stats.rmse == pytest.approx(d, abs=1e-12)
        assert stats.mean == pytest.approx(d, abs=1e-12) and stats.max == pytest.approx(d, abs=1e-12)
        assert stats.count == len(truth)


def test_half_model_completeness_is_dominated_by_missing_half():
    n, h = 100, 0.1
    truth = grid(n, 30, h)
    m = n // 2 - 1  # model keeps columns 0..m
    model = truth[truth[:, 0] <= m * h + 1e-9]
    # A truth point in column j > m is (j - m) h from the model's last column, on the same row.
    k = n - 1 - m
    expected = np.sqrt(h**2 * k * (k + 1) * (2 * k + 1) / 6 / n)
    comp = completeness(model, truth)
    assert comp.rmse == pytest.approx(expected, rel=1e-12)
    assert comp.max == pytest.approx(k * h)
    assert comp.median == pytest.approx(h / 2)  # 1500 zeros then 300 at h: the middle pair is (0, h)
    assert accuracy(model, truth).rmse == pytest.approx(0.0, abs=1e-12)


def test_empty_and_nan_inputs_are_rejected():
    truth = grid(5, 5)
    with pytest.raises(InputError, match="model"):
        accuracy(np.zeros((0, 3)), truth)
    with pytest.raises(InputError, match="truth"):
        completeness(truth, [])
    bad = truth.copy()
    bad[3, 1] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        evaluate(bad, truth)
    with pytest.raises(InputError, match="shape"):
        accuracy(truth[:, :2], truth)


def test_result_serialises():
    q = evaluate(grid(4, 4) + [0, 0, 0.1], grid(4, 4))
    d = q.to_dict()
    assert set(d) == {"accuracy", "completeness"} and d["accuracy"]["count"] == 16


def test_points_nearest_a_tree_are_not_counted_as_building():
    from aerotraj.model.metrics import nearest_surface_labels, on_buildings
    from aerotraj.world.mesh import TREE, WALL, SceneMesh

    # A wall in the plane x = 0 and a tree crown (a flat square) at x = 3 beside it.
    wall = SceneMesh([[0, -5, 0], [0, 5, 0], [0, 5, 10], [0, -5, 10]], [[0, 1, 2], [0, 2, 3]], [WALL] * 2)
    crown = SceneMesh([[3, -1, 8], [5, -1, 8], [5, 1, 8], [3, 1, 8]], [[0, 1, 2], [0, 2, 3]], [TREE] * 2)
    mesh = SceneMesh.concatenate([wall, crown])
    pts = np.array([[0.05, 0, 5], [-0.1, 2, 1], [4, 0, 8.1], [3.2, 0.5, 7.9], [1.2, 0, 8]])
    np.testing.assert_array_equal(nearest_surface_labels(pts, mesh), [WALL, WALL, TREE, TREE, WALL])
    np.testing.assert_array_equal(on_buildings(pts, mesh), [True, True, False, False, True])


def test_surface_distance_is_to_the_triangles_not_their_corners():
    from aerotraj.model.metrics import surface_distance
    from aerotraj.world.mesh import WALL, SceneMesh

    wall = SceneMesh([[0, -5, 0], [0, 5, 0], [0, 5, 10], [0, -5, 10]], [[0, 1, 2], [0, 2, 3]], [WALL] * 2)
    pts = np.array([[0.3, 0, 5], [-2, 1, 1], [3, 0, 14], [0, 2, 2]])
    np.testing.assert_allclose(surface_distance(pts, wall), [0.3, 2, 5, 0], atol=1e-5)
