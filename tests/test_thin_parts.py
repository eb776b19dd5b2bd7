"""Thin parts never come back empty: a blade (1 × 0.1 × 0.01) and a rod (radius 0.01, length 1),
sparsely sampled, mesh to a surface near the truth."""
import numpy as np
import pytest
import trimesh

from tests.conftest import chamfer_distance


def blade() -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(1.0, 0.1, 0.01))


def rod() -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=0.01, height=1.0, sections=32)


@pytest.mark.parametrize("make,num_points", [
    (blade, 800), (blade, 2500), (rod, 800), (rod, 2500)],
    ids=["blade-800", "blade-2500", "rod-800", "rod-2500"])
@pytest.mark.parametrize("resolution", [64, 256])  # 256: its finest level interpolated
def test_thin_part_meshes_near_the_truth(engine, make, num_points, resolution):
    truth = make()
    points, _ = trimesh.sample.sample_surface(truth, num_points, seed=np.random.default_rng(0))
    mesh = engine.mesh(engine.encode(points), resolution).to_trimesh()
    assert len(mesh.faces) > 50
    # spans the part's length and stays within a few 64-voxels of its surface
    assert mesh.extents.max() > 0.9 * truth.extents.max()
    assert chamfer_distance(mesh, truth) < 0.05
