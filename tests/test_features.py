"""The shared feature steps: normalisation, cell coordinates, in-cell kNN and InterpNN weights."""
import numpy as np
import pytest

from surfr.core.features import (DEFAULT_K, MODEL_EXTENT, SCALES, InCellKNN, Normalisation, bounds,
                              cell_index, cell_local, flat_cell_id)


def brute_force_in_cell_knn(points, queries, s, k):
    """Reference: for each query, the k nearest points that share its cell at scale s."""
    p_cell = flat_cell_id(cell_index(points, s), s)
    q_cell = flat_cell_id(cell_index(queries, s), s)
    result = []
    for q, c in zip(queries, q_cell):
        members = np.flatnonzero(p_cell == c)
        d = np.linalg.norm(points[members] - q, axis=1)
        result.append(members[np.argsort(d, kind="stable")[:k]])
    return result


def test_normalisation_maps_bbox_to_model_cube_and_back():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(500, 3)) * [3.0, 1.0, 0.5] + [100.0, -20.0, 7.0]
    norm = Normalisation.fit(points)
    model = norm.to_model(points)
    extent = model.max(0) - model.min(0)
    assert extent.max() == pytest.approx(MODEL_EXTENT, rel=1e-5)
    np.testing.assert_allclose((model.max(0) + model.min(0)) / 2, 0.0, atol=1e-5)
    np.testing.assert_allclose(norm.to_input(model), points, atol=1e-4)


def test_normalisation_refuses_zero_extent():
    with pytest.raises(ValueError, match="zero extent"):
        Normalisation.fit(np.ones((20, 3)))


def test_cell_coordinates_are_in_range_and_invert():
    rng = np.random.default_rng(1)
    x = rng.uniform(-1, 1, (2000, 3)).astype(np.float32)
    for s in SCALES:
        c = cell_index(x, s)
        t = cell_local(x, s, c)
        assert c.min() >= 0 and c.max() <= s - 1
        assert np.all(np.abs(t) <= 1 + 1e-5)
        np.testing.assert_allclose((t + 2 * c + 1) / s - 1, x, atol=1e-5)


def test_cell_coordinates_agree_between_numpy_and_torch():
    torch = pytest.importorskip("torch")
    x = np.random.default_rng(2).uniform(-1.05, 1.05, (1000, 3)).astype(np.float32)
    for s in SCALES:
        np.testing.assert_array_equal(cell_index(torch.from_numpy(x), s).numpy(), cell_index(x, s))
        np.testing.assert_allclose(cell_local(torch.from_numpy(x), s).numpy(), cell_local(x, s),
                                   atol=1e-6)


@pytest.mark.parametrize("num_points", [1, 5, 40, 3000])
def test_in_cell_knn_equals_brute_force_restricted_to_the_cell(num_points):
    """Clustered clouds, so that cells hold 0, 1, fewer than K and many points."""
    rng = np.random.default_rng(num_points)
    centres = rng.uniform(-0.9, 0.9, (6, 3))
    points = (centres[rng.integers(0, 6, num_points)] +
              rng.normal(0, 0.05, (num_points, 3))).clip(-0.9, 0.9).astype(np.float32)
    queries = np.concatenate([rng.uniform(-1, 1, (300, 3)),
                              points[:100] + rng.normal(0, 0.02, (min(100, num_points), 3))
                              ]).astype(np.float32)
    sizes_seen = set()
    for s, neighbours in zip(SCALES, InCellKNN(points).query(queries)):
        assert neighbours.index.shape == (len(queries), DEFAULT_K) == neighbours.weight.shape
        for j, members in enumerate(brute_force_in_cell_knn(points, queries, s, DEFAULT_K)):
            got = neighbours.index[j][neighbours.weight[j] > 0]
            assert sorted(got) == sorted(members), (s, j)
            sizes_seen.add(min(len(members), DEFAULT_K))
            if len(members):
                assert neighbours.weight[j].sum() == pytest.approx(1.0, abs=1e-5)
            else:
                assert np.all(neighbours.weight[j] == 0)
    assert 0 in sizes_seen and 1 in sizes_seen
    if num_points >= 40:
        assert DEFAULT_K in sizes_seen


def test_interpnn_weights_are_inverse_square_distance():
    points = np.array([[0.1, 0.1, 0.1], [0.3, 0.1, 0.1], [0.1, 0.5, 0.1]], np.float32)
    query = np.array([[0.2, 0.2, 0.1]], np.float32)
    neighbours = InCellKNN(points, k=3, scales=(1,)).query(query)[0]
    d2 = ((points[neighbours.index[0]] - query) ** 2).sum(1)
    expected = (1 / d2) / (1 / d2).sum()
    np.testing.assert_allclose(neighbours.weight[0], expected, rtol=1e-4)


def test_query_on_a_point_gets_finite_weights():
    points = np.random.default_rng(3).uniform(-0.5, 0.5, (50, 3)).astype(np.float32)
    neighbours = InCellKNN(points).query(points[:5])
    for n in neighbours:
        assert np.all(np.isfinite(n.weight))
        np.testing.assert_allclose(n.weight.sum(1), 1.0, atol=1e-5)


def test_a_finer_scale_reuses_the_neighbours_that_lie_in_its_cell(monkeypatch):
    """Queries whose K neighbours at one scale all lie in their cell of the next keep them
    there (the same points and weights a search of the next tree finds); only the others
    search it."""
    rng = np.random.default_rng(11)
    direction = rng.normal(size=(8000, 3))
    points = (0.8 * direction / np.linalg.norm(direction, axis=1, keepdims=True)
              ).astype(np.float32)                       # a sphere's surface, densely sampled
    queries = (points[:2000] * rng.uniform(0.97, 1.03, (2000, 1))).astype(np.float32)
    knn = InCellKNN(points)
    searched = []
    search = knn._search

    def counted(scale_index, batch, workers):
        searched.append(len(batch))
        return search(scale_index, batch, workers)

    monkeypatch.setattr(knn, "_search", counted)
    reused = knn.query(queries)
    assert searched[0] == len(queries) and 0 < searched[1] < 0.5 * len(queries)
    assert 0 < searched[2] < len(queries)
    for i, neighbours in enumerate(reused):
        direct = search(i, queries, 1)
        order, direct_order = np.argsort(neighbours.index, 1), np.argsort(direct.index, 1)
        index = np.take_along_axis(neighbours.index, order, 1)
        direct_index = np.take_along_axis(direct.index, direct_order, 1)
        # the same K points, but where the K-th and the next are equally far within float32
        # rounding of the two scales' coordinates (a handful in a thousand at most)
        same = np.all(index == direct_index, axis=1)
        assert same.mean() > 0.998
        np.testing.assert_allclose(np.take_along_axis(neighbours.weight, order, 1)[same],
                                   np.take_along_axis(direct.weight, direct_order, 1)[same],
                                   atol=1e-4)


def test_bounds_are_the_per_axis_minimum_and_maximum():
    points = (np.random.default_rng(4).normal(size=(1000, 3)) * [1, 5, 0.1]).astype(np.float32)
    lo, hi = bounds(points)
    np.testing.assert_array_equal(lo, points.min(axis=0))
    np.testing.assert_array_equal(hi, points.max(axis=0))
    assert lo.dtype == hi.dtype == np.float32
