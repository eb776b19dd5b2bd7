"""Cloud files in (PLY ascii/binary, XYZ, PTS, NPY without pickles) and mesh files out (GLB, PLY,
OBJ, STL), each read back by trimesh; every malformed file is an InputError."""
from __future__ import annotations

import io

import numpy as np
import pytest
import trimesh

from surfr.result import Mesh
from surfr.errors import InputError
from surfr.io.formats import (CLOUD_FORMATS, MESH_FORMATS, MESH_MEDIA_TYPES, format_from_name,
                             read_cloud, write_mesh)

POINTS = np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32).astype(np.float64)


def npy(array: np.ndarray, allow_pickle: bool = False) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=allow_pickle)
    return buffer.getvalue()


@pytest.mark.parametrize("encoding", ["ascii", "binary"])
def test_ply_clouds_are_read(encoding):
    data = trimesh.PointCloud(POINTS).export(file_type="ply", encoding=encoding)
    np.testing.assert_allclose(read_cloud(data, "ply"), POINTS, atol=1e-6)


def test_ply_mesh_file_gives_its_vertices():
    box = trimesh.creation.box()
    data = box.export(file_type="ply")
    np.testing.assert_allclose(read_cloud(data, "ply"), box.vertices, atol=1e-6)


def test_xyz_text_with_comments_commas_and_extra_columns():
    lines = ["# x y z r g b"] + [f"{x},{y},{z},255,0,0" for x, y, z in POINTS]
    np.testing.assert_allclose(read_cloud("\n".join(lines).encode(), "xyz"), POINTS, atol=1e-6)


def test_pts_text_with_count_line_and_intensity():
    lines = [str(len(POINTS))] + [f"{x:.9g} {y:.9g} {z:.9g} 0.5" for x, y, z in POINTS]
    np.testing.assert_allclose(read_cloud("\r\n".join(lines).encode(), "pts"), POINTS, atol=1e-6)


@pytest.mark.parametrize("array", [POINTS.astype(np.float32), POINTS,
                                   np.hstack([POINTS, POINTS])])
def test_npy_numeric_arrays_are_read(array):
    np.testing.assert_allclose(read_cloud(npy(array), "npy"), POINTS, atol=1e-6)


def npz() -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, points=POINTS)
    return buffer.getvalue()


def test_npy_pickles_are_refused():
    objects = np.array([{"x": 1.0}] * 20, dtype=object)
    with pytest.raises(InputError, match="pickle"):
        read_cloud(npy(objects, allow_pickle=True), "npy")


@pytest.mark.parametrize("data, fmt", [
    (b"definitely not a ply", "ply"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\n", "ply"),
    (b"1 2\n3 4\n", "xyz"),
    (b"1 2 three\n", "xyz"),
    (b"\xff\xfe\x00garbage", "pts"),
    (b"", "xyz"),
    (b"not npy", "npy"),
    (npy(np.zeros((10, 2))), "npy"),
    (npy(np.zeros(30)), "npy"),
    (npy(np.array([["a", "b", "c"]])), "npy"),
    (npz(), "npy"),
    (b"1 2 3\n", "las"),
])
def test_malformed_files_are_refused(data, fmt):
    with pytest.raises(InputError):
        read_cloud(data, fmt)


@pytest.mark.parametrize("name, fmt", [("scan.PLY", "ply"), ("a/b/c.xyz", "xyz"),
                                       ("x.pts", "pts"), ("cloud.npy", "npy"), ("m.glb", "glb"),
                                       ("m.obj", "obj"), ("m.Stl", "stl")])
def test_format_from_name(name, fmt):
    assert format_from_name(name) == fmt


@pytest.mark.parametrize("name", ["cloud", "cloud.txt", "mesh.fbx", "archive.ply.gz"])
def test_unknown_extensions_are_refused(name):
    with pytest.raises(InputError, match="format"):
        format_from_name(name)


def test_every_mesh_format_has_a_media_type():
    assert set(MESH_MEDIA_TYPES) == set(MESH_FORMATS)
    assert set(CLOUD_FORMATS) == {"ply", "xyz", "pts", "npy"}


@pytest.mark.parametrize("fmt", MESH_FORMATS)
def test_meshes_are_written_and_read_back(fmt):
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    result = Mesh(vertices=sphere.vertices + [1.0, 2.0, 3.0],
                        faces=sphere.faces.astype(np.int64), timings={})
    loaded = trimesh.load(io.BytesIO(write_mesh(result, fmt)), file_type=fmt, force="mesh")
    loaded.merge_vertices()
    assert len(loaded.faces) == len(sphere.faces) and len(loaded.vertices) == len(sphere.vertices)
    assert loaded.is_watertight
    assert loaded.volume == pytest.approx(sphere.volume, rel=1e-5)  # winding kept
    np.testing.assert_allclose(loaded.bounds, sphere.bounds + [1.0, 2.0, 3.0], atol=1e-5)


def test_unknown_mesh_format_is_refused():
    result = Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), {})
    with pytest.raises(InputError):
        write_mesh(result, "fbx")


@pytest.mark.parametrize("encoding", ["ascii", "binary"])
def test_truncated_ply_is_refused(encoding):
    data = trimesh.PointCloud(POINTS).export(file_type="ply", encoding=encoding)
    with pytest.raises(InputError, match="truncated|readable"):
        read_cloud(data[: len(data) * 2 // 3], "ply")
