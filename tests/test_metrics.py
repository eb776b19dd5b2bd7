"""The benchmark metrics (bench/metrics.py) on cases whose answer is known analytically."""
import math

import numpy as np
import pytest
import trimesh

from training.metrics import F_SCORE_TAU, SurfaceSamples, compare, score_mesh

RADIUS = 0.4


def sphere(radius: float) -> trimesh.Trimesh:
    """An icosphere fine enough (20k faces) that its facets sit within 1e-4 of the true sphere."""
    return trimesh.creation.icosphere(subdivisions=5, radius=radius)


@pytest.fixture(scope="module")
def ground_truth() -> SurfaceSamples:
    return SurfaceSamples.from_trimesh(sphere(RADIUS))


def test_identical_meshes_score_perfectly(ground_truth):
    mesh = sphere(RADIUS)
    scores = score_mesh(mesh.vertices, mesh.faces, ground_truth)
    assert not scores.failed
    assert scores.chamfer_x100 == pytest.approx(0.0, abs=1e-9)
    assert scores.normal_consistency == pytest.approx(1.0, abs=1e-9)
    assert scores.f_score == 1.0


def test_winding_does_not_change_normal_consistency(ground_truth):
    mesh = sphere(RADIUS)
    scores = score_mesh(mesh.vertices, mesh.faces[:, ::-1], ground_truth)
    assert scores.normal_consistency > 0.999   # inward normals, same surface: |n·n'| ≈ 1


@pytest.mark.parametrize("offset", [0.03, 0.05])
def test_concentric_spheres_give_twice_the_offset(ground_truth, offset):
    """Every sample of one sphere is ``offset`` from the other surface, so CD×100 ≈ 200·offset.

    The nearest *sample* also lies a tangential step t away (sample spacing ≈ 0.014 on this
    sphere), adding about t²/(2·offset) ≤ 0.003 per direction: within 5 % of 200·offset.
    """
    scaled = sphere(RADIUS + offset)
    scores = compare(SurfaceSamples.from_trimesh(scaled, seed=1), ground_truth)
    assert scores.chamfer_x100 == pytest.approx(200.0 * offset, rel=0.05)
    assert scores.chamfer_x100 >= 200.0 * offset * 0.999
    assert scores.normal_consistency > 0.999   # concentric spheres: parallel normals


def test_f_score_drops_to_zero_beyond_tau(ground_truth):
    """Offsets beyond tau put every sample farther than tau from the other surface."""
    same = compare(SurfaceSamples.from_trimesh(sphere(RADIUS), seed=1), ground_truth)
    beyond = compare(SurfaceSamples.from_trimesh(sphere(RADIUS + 2 * F_SCORE_TAU), seed=1),
                     ground_truth)
    assert same.f_score > 0.5   # independent samples of one surface: most within tau
    assert beyond.precision == 0.0 and beyond.recall == 0.0 and beyond.f_score == 0.0


def test_half_surface_loses_recall_not_precision(ground_truth):
    """Only the upper hemisphere: its samples all lie on the truth, but it covers only the truth's
    z > -tau band, a share 0.5 + tau/(2·radius) = 0.5125 of the sphere's area: recall ≤ that
    (+0.01 for sampling noise), while precision, which depends only on the truth's sample density,
    stays at the same-surface level (±0.03, ~7 standard errors of a 10k-sample share)."""
    mesh = sphere(RADIUS)
    upper = mesh.faces[mesh.triangles_center[:, 2] > 0]
    scores = score_mesh(mesh.vertices, upper, ground_truth)
    same = compare(SurfaceSamples.from_trimesh(mesh, seed=1), ground_truth)
    assert 0.4 < scores.recall < 0.5 + F_SCORE_TAU / (2 * RADIUS) + 0.01
    assert scores.precision == pytest.approx(same.precision, abs=0.03)
    assert scores.f_score < same.f_score


@pytest.mark.parametrize("vertices, faces", [
    (None, None),
    (np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)),
    (np.zeros((3, 3)), np.array([[0, 1, 2]])),                           # zero area
    (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]])),
])
def test_empty_or_broken_reconstruction_is_a_failure(ground_truth, vertices, faces):
    scores = score_mesh(vertices, faces, ground_truth)
    assert scores.failed and scores.failure
    assert math.isnan(scores.chamfer_x100) and math.isnan(scores.f_score)


def test_failures_are_counted_in_the_table_not_skipped(ground_truth):
    """bench.quality's means: a failed shape adds to ``failures`` and to ``shapes``, and the
    figures average the shapes that reconstructed."""
    from bench.quality import mean_rows

    mesh = sphere(RADIUS)
    good = score_mesh(mesh.vertices, mesh.faces, ground_truth)
    failed = score_mesh(None, None, ground_truth)
    records = [{"set": "famous", "variant": "no-noise", "method": "surfr", "resolution": 128,
                "shape": shape, **scores.to_dict(), "seconds": seconds}
               for shape, scores, seconds in [("a", good, 1.0), ("b", good, 3.0),
                                              ("c", failed, math.nan)]]
    (row,) = mean_rows(records)
    assert row["shapes"] == 3 and row["failures"] == 1
    assert row["seconds"] == pytest.approx(2.0)
    assert row["chamfer_x100"] == pytest.approx(0.0, abs=1e-9)
