"""training.fit_gap: which validation queries are unambiguous (their offset's side is the truth)."""
import numpy as np
import pytest
import trimesh

pytest.importorskip("torch")
pytest.importorskip("open3d")

from surfr.core.features import Normalisation  # noqa: E402
from training.fit_gap import (COVERAGE_OFFSET, coverage_figures, over_scanned_surface,  # noqa: E402
                              unambiguous)
from training.validation import ValCloud  # noqa: E402


def offset_cloud(mesh: trimesh.Trimesh, d: float, samples: int = 400) -> ValCloud:
    """Queries s ± d·n at surface samples of ``mesh``, as ``build_validation`` makes them."""
    surface, face = trimesh.sample.sample_surface(mesh, samples, seed=np.random.default_rng(0))
    normals = mesh.face_normals[face]
    offsets = np.concatenate([d * np.ones(samples), -d * np.ones(samples)])
    queries = np.concatenate([surface + d * normals, surface - d * normals])
    norm = Normalisation.fit(mesh.vertices)
    return ValCloud("shape", "abc", 0.0, mesh, norm, norm.to_model(mesh.vertices),
                    norm.to_model(queries), offsets, truth=None)


def test_offsets_from_a_sphere_are_unambiguous():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    clear = unambiguous(offset_cloud(sphere, 0.02))
    assert clear.mean() > 0.99


def test_inward_offsets_through_a_thin_plate_are_ambiguous():
    """A plate 0.01 thick: s − 0.02·n on a face lies beyond the opposite face (nearer it, and
    outside), so the offset's side is not the truth; outward offsets stay unambiguous."""
    plate = trimesh.creation.box(extents=(1.0, 1.0, 0.01))
    cloud = offset_cloud(plate, 0.02)
    clear = unambiguous(cloud)
    broad = np.abs(cloud.normalisation.to_input(cloud.queries)[:, :2]).max(axis=1) < 0.45
    inward, outward = (cloud.offset < 0) & broad, (cloud.offset > 0) & broad
    assert not clear[inward].any()
    assert clear[outward].mean() > 0.99


def test_queries_over_the_unscanned_half_of_a_sphere_are_unscanned():
    """A scan of the top half only: offsets from the top lie over scanned surface, offsets from
    the bottom (more than SCANNED_RADIUS below the equator) do not."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    cloud = offset_cloud(sphere, COVERAGE_OFFSET, samples=600)
    top = trimesh.sample.sample_surface(sphere, 100000, seed=np.random.default_rng(1))[0]
    top = top[top[:, 2] > 0]
    cloud.points = cloud.normalisation.to_model(top)
    scanned = over_scanned_surface(cloud)
    height = cloud.normalisation.to_input(cloud.queries)[:, 2]
    assert scanned[height > 0.05].all()
    assert not scanned[height < -0.05].any()


def test_coverage_figures_split_errors_by_coverage_and_shape():
    """Two shapes: the first wrong on all 4 of its unscanned queries, the second on 1 of its 10
    scanned ones."""
    wrong = [np.array([True] * 4 + [False] * 6), np.array([True] + [False] * 9)]
    scanned = [np.array([False] * 4 + [True] * 6), np.ones(10, bool)]
    figures = coverage_figures("abc", wrong, scanned)
    assert figures["scanned_abc"] == pytest.approx(1 - 1 / 16)
    assert figures["unscanned_abc"] == 0.0
    assert figures["unscanned_queries_abc"] == pytest.approx(4 / 20)
    assert figures["unscanned_errors_abc"] == pytest.approx(4 / 5)
    assert figures["worst_quarter_errors_abc"] == pytest.approx(4 / 5)
