"""Survey-sized input: georeferenced coordinates exact in every mesh format, LAS and LAZ clouds
(written here with laspy), colours read from PLY, text and LAS and carried onto the mesh."""
from __future__ import annotations

import io
import json
import logging
import struct

import laspy
import numpy as np
import pytest
import trimesh

import surfr
from surfr.colour import COLOUR_NEIGHBOURS, check_colors, vertex_colours
from surfr.errors import InputError
from surfr.io import las as las_module
from surfr.io.formats import (TooManyPoints, read_cloud, read_cloud_file,
                              read_cloud_with_colours, write_mesh)
from surfr.io.mesh_files import FLOAT32_TOLERANCE, georeference_offset, stl_offset
from surfr.cli import main
from surfr.pipeline import colour_mesh
from surfr.result import Mesh

UTM = np.array([512345.0, 4212345.0, 150.0])
"""A georeferenced place: UTM easting and northing, height (metres)."""
RESOLUTION = 48


def sphere_cloud(count: int = 3000, radius: float = 5.0, seed: int = 0) -> np.ndarray:
    direction = np.random.default_rng(seed).normal(size=(count, 3))
    return radius * direction / np.linalg.norm(direction, axis=1, keepdims=True)


def halves_colours(points: np.ndarray) -> np.ndarray:
    """Red where x > 0, blue elsewhere (uint8)."""
    colours = np.zeros((len(points), 3), dtype=np.uint8)
    colours[points[:, 0] > 0, 0] = 255
    colours[points[:, 0] <= 0, 2] = 255
    return colours


def las_bytes(points: np.ndarray, colours: np.ndarray | None = None, compress: bool = False,
              point_format: int = 3, scale: float = 0.001) -> bytes:
    """A LAS (or LAZ) file of ``points`` with 16-bit ``colours``, by laspy."""
    header = laspy.LasHeader(point_format=point_format, version="1.2")
    header.scales = [scale] * 3
    header.offsets = np.floor(points.min(axis=0))
    data = laspy.LasData(header)
    data.x, data.y, data.z = points[:, 0], points[:, 1], points[:, 2]
    if colours is not None:
        data.red, data.green, data.blue = colours[:, 0], colours[:, 1], colours[:, 2]
    buffer = io.BytesIO()
    data.write(buffer, do_compress=compress)
    return buffer.getvalue()


def reloaded_triangles(data: bytes, fmt: str) -> np.ndarray:
    """The file's triangles [F, 3, 3] in absolute coordinates, read back by trimesh (the GLB
    node's transform applied; an STL's stated offset added)."""
    loaded = trimesh.load(io.BytesIO(data), file_type=fmt, force="mesh", process=False)
    offset = stl_offset(data) if fmt == "stl" else None
    return loaded.triangles + (0.0 if offset is None else offset)


def reloads_watertight(data: bytes, fmt: str) -> bool:
    loaded = trimesh.load(io.BytesIO(data), file_type=fmt, force="mesh")
    loaded.merge_vertices()
    return loaded.is_watertight


# --- georeferenced coordinates ----------------------------------------------------------------

@pytest.fixture(scope="module")
def near_and_far(engine) -> tuple[Mesh, Mesh]:
    """The same sphere of radius 5 m meshed at the origin and at ``UTM``."""
    cloud = sphere_cloud()
    near = engine.mesh(engine.encode(cloud), RESOLUTION)
    far = engine.mesh(engine.encode(cloud + UTM), RESOLUTION)
    return near, far


@pytest.mark.parametrize("fmt", ["glb", "ply", "obj", "stl"])
def test_georeferenced_mesh_is_exact_in_every_format(near_and_far, fmt):
    near, far = near_and_far
    assert len(far.faces) == len(near.faces) > 1000
    assert np.abs(far.vertices - UTM - near.vertices).max() < 1e-6  # float64 in memory
    data = write_mesh(far, fmt)
    triangles = reloaded_triangles(data, fmt)
    deviation = np.abs(triangles - UTM - near.vertices[near.faces]).max()
    assert deviation < 1e-3, f"{fmt}: {deviation:.3g} m"
    assert to_trimesh_watertight(near) and reloads_watertight(data, fmt)


def to_trimesh_watertight(mesh: Mesh) -> bool:
    return mesh.to_trimesh().is_watertight


def test_each_format_keeps_the_offset_its_own_way(near_and_far, caplog):
    _, far = near_and_far
    offset = georeference_offset(far.vertices)
    np.testing.assert_array_equal(offset, np.round(far.vertices.min(0) / 2
                                                   + far.vertices.max(0) / 2))
    glb = write_mesh(far, "glb")
    tree = json.loads(glb[20:20 + struct.unpack("<I", glb[12:16])[0]])
    assert [node["translation"] for node in tree["nodes"] if "mesh" in node] == [list(offset)]
    assert b"property double x" in write_mesh(far, "ply")[:400]
    with caplog.at_level(logging.WARNING, logger="surfr.io"):
        stl = write_mesh(far, "stl")
    assert not stl.startswith(b"solid")  # a binary STL's header must not look like ASCII STL
    np.testing.assert_array_equal(stl_offset(stl), offset)
    assert "relative to the offset 512345 4212345 150" in caplog.text


def test_a_mesh_near_the_origin_is_written_as_before(near_and_far):
    """Today's writer (trimesh's, float32) for a mesh that float32 holds within the tolerance;
    the pinned example hashes in test_mesh_hashes hold the same for the shipped model."""
    near, _ = near_and_far
    assert georeference_offset(near.vertices) is None
    assert georeference_offset(near.vertices + 1000.0) is None  # 1 km: float32 steps 61 µm
    for fmt in ("glb", "ply", "obj", "stl"):
        legacy = trimesh.Trimesh(near.vertices, near.faces, process=False).export(file_type=fmt)
        legacy = legacy.encode() if isinstance(legacy, str) else bytes(legacy)
        assert write_mesh(near, fmt) == legacy, fmt
    assert stl_offset(write_mesh(near, "stl")) is None


def test_the_tolerance_is_what_float32_loses():
    step = np.array([[4096.0 + 2 * FLOAT32_TOLERANCE, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert georeference_offset(step) is not None  # float32 steps 0.49 mm at 4 km
    assert georeference_offset(step / 4) is None  # 0.12 mm at 1 km: loses at most 0.06


# --- LAS and LAZ --------------------------------------------------------------------------------

@pytest.mark.parametrize("compress, fmt", [(False, "las"), (True, "laz")])
def test_las_and_laz_give_points_and_16_bit_colours(compress, fmt, tmp_path, monkeypatch):
    monkeypatch.setattr(las_module, "LAS_CHUNK_POINTS", 700)  # several chunks
    points = sphere_cloud(2500) + UTM
    colours = np.random.default_rng(1).integers(0, 65536, (len(points), 3))
    path = tmp_path / f"survey.{fmt}"
    path.write_bytes(las_bytes(points, colours, compress))
    cloud = read_cloud_file(path)
    assert cloud.points.dtype == np.float64 and cloud.points.shape == points.shape
    assert np.abs(cloud.points - points).max() <= 0.0005 + 1e-9  # the file's 1 mm scale
    assert cloud.colors.dtype == np.float32
    np.testing.assert_allclose(cloud.colors, colours / 65535, atol=1e-6)
    from_bytes = read_cloud_with_colours(path.read_bytes(), fmt)
    np.testing.assert_array_equal(from_bytes.points, cloud.points)


def test_8_bit_colours_in_16_bit_fields_and_formats_without_colour():
    points = sphere_cloud(100)
    colours = np.random.default_rng(2).integers(0, 256, (len(points), 3))
    read = read_cloud_with_colours(las_bytes(points, colours), "las")
    np.testing.assert_allclose(read.colors, colours / 255, atol=1e-6)
    assert read_cloud_with_colours(las_bytes(points, point_format=1), "las").colors is None


@pytest.mark.parametrize("compress", [False, True])
def test_damaged_las_files_are_input_errors(compress):
    data = las_bytes(sphere_cloud(3000), compress=compress)
    for damaged in (data[:len(data) // 2], data[:200], b"1 2 3\n" * 50):
        with pytest.raises(InputError, match="LAS|LAZ"):
            read_cloud(damaged, "laz" if compress else "las")
    more = bytearray(data)
    struct.pack_into("<I", more, 107, 3100)  # the LAS 1.2 point count: a lie
    with pytest.raises(InputError, match="declares 3100"):
        read_cloud(bytes(more), "las")
    if not compress:  # an uncompressed file's records tell its true count
        fewer = bytearray(data)
        struct.pack_into("<I", fewer, 107, 2900)
        with pytest.raises(InputError, match="holds 3000 points"):
            read_cloud(bytes(fewer), "las")
    with pytest.raises(TooManyPoints):
        read_cloud(data, "las", max_points=1000)


def test_cli_meshes_a_coloured_laz_in_place(tmp_path):
    points = sphere_cloud() + UTM
    colours = halves_colours(points - UTM).astype(np.uint16) * 257  # 16-bit
    source, target = tmp_path / "survey.laz", tmp_path / "mesh.ply"
    source.write_bytes(las_bytes(points, colours, compress=True))
    assert main(["reconstruct", str(source), "-o", str(target), "--resolution", "32",
                 "--threads", "2"]) == 0
    data = target.read_bytes()
    assert b"property double x" in data[:400] and b"property uchar red" in data[:400]
    cloud = read_cloud_with_colours(data, "ply")
    relative = cloud.points - UTM
    assert np.abs(np.linalg.norm(relative, axis=1) - 5.0).max() < 0.5
    east = relative[:, 0] > 1.0
    assert np.all(cloud.colors[east, 0] > 0.9) and np.all(cloud.colors[east, 2] < 0.1)
    assert reloads_watertight(data, "ply")


# --- colours in PLY and text ------------------------------------------------------------------

def ply_with_colours(points: np.ndarray, colours: np.ndarray, kind: str, ascii: bool) -> bytes:
    encoding = "ascii" if ascii else "binary_little_endian"
    header = (f"ply\nformat {encoding} 1.0\nelement vertex {len(points)}\n"
              "property double x\nproperty double y\nproperty double z\n"
              + "".join(f"property {kind} {c}\n" for c in ("red", "green", "blue"))
              + "end_header\n").encode()
    code = {"uchar": "u1", "float": "<f4"}[kind]
    if ascii:
        return header + "".join(" ".join(map(repr, [*p, *c])) + "\n" for p, c in
                                zip(points.tolist(), colours.astype(code).tolist())).encode()
    rows = np.zeros(len(points), dtype=[("p", "<f8", (3,)), ("c", code, (3,))])
    rows["p"], rows["c"] = points, colours
    return header + rows.tobytes()


@pytest.mark.parametrize("kind", ["uchar", "float"])
@pytest.mark.parametrize("ascii", [False, True])
def test_ply_colours_are_read(kind, ascii):
    points = sphere_cloud(50) + UTM
    eight_bit = np.random.default_rng(3).integers(0, 256, (50, 3))
    stored = eight_bit if kind == "uchar" else eight_bit / 255
    cloud = read_cloud_with_colours(ply_with_colours(points, stored, kind, ascii), "ply")
    np.testing.assert_array_equal(cloud.points, points)
    np.testing.assert_allclose(cloud.colors, eight_bit / 255, atol=1e-6)
    assert read_cloud(ply_with_colours(points, stored, kind, ascii), "ply").shape == (50, 3)


@pytest.mark.parametrize("text, expected", [
    ("x,y,z,r,g,b\n{rows_255}", "255"),
    ("//X Y Z Red Green Blue\n{rows_255}", "255"),
    ("Z,Y,X\n{rows_zyx}", None),
    ("{rows_255}", "255"),
    ("{rows_fraction}", "fraction"),
    ("{rows_normals}", None),
])
def test_text_colour_columns(text, expected):
    points = np.round(sphere_cloud(40, seed=4), 6)
    colours = np.random.default_rng(5).integers(0, 256, (40, 3))
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    rows = {"rows_255": np.hstack([points, colours]),
            "rows_fraction": np.hstack([points, colours / 255]),
            "rows_normals": np.hstack([points, normals]),
            "rows_zyx": points[:, ::-1]}
    data = text.format(**{name: "\n".join(",".join(map(repr, row)) for row in values.tolist())
                          for name, values in rows.items()}).encode()
    cloud = read_cloud_with_colours(data, "xyz")
    np.testing.assert_allclose(cloud.points, points, atol=1e-12)
    if expected is None:
        assert cloud.colors is None
    else:
        np.testing.assert_allclose(cloud.colors, colours / 255, atol=1e-6)


def test_pts_intensity_then_colours():
    points = np.round(sphere_cloud(30, seed=6), 6)
    colours = np.random.default_rng(7).integers(0, 256, (30, 3))
    lines = [str(len(points))] + [" ".join(map(str, [*p, -1200, *c])) for p, c in
                                  zip(points.tolist(), colours.tolist())]
    cloud = read_cloud_with_colours("\n".join(lines).encode(), "pts")
    np.testing.assert_allclose(cloud.colors, colours / 255, atol=1e-6)


def test_declared_colours_out_of_range_are_refused():
    with pytest.raises(InputError, match="colour"):
        read_cloud_with_colours(b"x y z r g b\n" + b"0 0 0 -3 1 1\n" * 20, "xyz")
    with pytest.raises(InputError, match="x, y and z"):
        read_cloud_with_colours(b"a b c\n" + b"0 0 0\n" * 20, "xyz")


# --- colours onto the mesh and into the files -------------------------------------------------

def test_vertex_colours_blend_the_nearest_points():
    points = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [5, 5, 5]])
    colours = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1], [1, 1, 1]])
    on_point, between = vertex_colours(np.array([[0.0, 0, 0], [0.5, 0.0, 0.0]]), points, colours)
    assert COLOUR_NEIGHBOURS == 4
    np.testing.assert_array_equal(on_point, [255, 0, 0])  # a vertex on a point takes its colour
    assert between[0] == between[1] > between[2] > 0  # two at 0.5, two at √1.25; (5,5,5) far


def test_reconstruct_colours_the_mesh(tmp_path):
    points = sphere_cloud() + UTM
    colours = halves_colours(points - UTM)
    mesh = surfr.reconstruct(points, resolution=RESOLUTION, colors=colours, threads=2,
                             output=tmp_path / "mesh.glb")
    assert mesh.colors.dtype == np.uint8 and mesh.colors.shape == mesh.vertices.shape
    east = mesh.vertices[:, 0] - UTM[0] > 1.0
    assert np.all(mesh.colors[east] == [255, 0, 0]) and "colour" in mesh.timings
    with pytest.raises(InputError, match="colors"):
        surfr.reconstruct(points, resolution=RESOLUTION, colors=colours[:10], threads=2)


def test_colours_go_into_glb_ply_and_obj(near_and_far):
    near, _ = near_and_far
    mesh = Mesh(near.vertices, near.faces)
    colour_mesh(mesh, near.vertices, check_colors(halves_colours(near.vertices),
                                                  len(near.vertices)))
    glb = write_mesh(mesh, "glb")
    tree = json.loads(glb[20:20 + struct.unpack("<I", glb[12:16])[0]])
    attributes = tree["meshes"][0]["primitives"][0]["attributes"]
    assert {"POSITION", "NORMAL", "COLOR_0"} <= set(attributes)
    for fmt in ("glb", "ply", "obj"):
        loaded = trimesh.load(io.BytesIO(write_mesh(mesh, fmt)), file_type=fmt, force="mesh",
                              process=False)
        np.testing.assert_array_equal(loaded.visual.vertex_colors[:, :3], mesh.colors, fmt)
    assert b"property uchar red" in write_mesh(mesh, "ply")[:400]
    assert len(write_mesh(mesh, "stl")) == 84 + 50 * len(mesh.faces)  # STL has no colours


def test_colors_are_checked():
    assert check_colors(np.full((2, 3), 255, np.uint8), 2).max() == 1.0
    assert check_colors(np.full((2, 3), 0.5), 2).dtype == np.float32
    for bad in (np.zeros((2, 4)), np.full((2, 3), 2.0), np.full((2, 3), -1), [["a"] * 3] * 2):
        with pytest.raises(InputError):
            check_colors(bad, 2)
