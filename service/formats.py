"""Point-cloud files in, mesh files out: the formats the CLI and the HTTP API accept.

Clouds: PLY (ascii and binary, via trimesh; only the vertex positions are used), XYZ and PTS text
(one point per line, the first three columns are x y z; whitespace or commas; ``#`` comments; the
count line a PTS file may start with), NPY (a numeric [P, ≥3] array, read with
``allow_pickle=False``). Meshes: GLB, PLY (binary), OBJ, STL (binary), written by trimesh.
Parsing only checks that a file holds an array of points; the engine checks the points themselves.
"""
from __future__ import annotations

import io
import re
from pathlib import PurePath
from typing import TYPE_CHECKING

import numpy as np
import trimesh

from service.errors import InputError

if TYPE_CHECKING:
    from service.engine import MeshResult

CLOUD_FORMATS: tuple[str, ...] = ("ply", "xyz", "pts", "npy")
MESH_FORMATS: tuple[str, ...] = ("glb", "ply", "obj", "stl")

MESH_MEDIA_TYPES: dict[str, str] = {
    "glb": "model/gltf-binary",
    "ply": "application/ply",
    "obj": "model/obj",
    "stl": "model/stl",
}
"""Media type of each mesh format (IANA-registered where one exists; PLY has none)."""


def format_from_name(name: str) -> str:
    """The format a file name's extension names (lower case, no dot), or InputError."""
    suffix = PurePath(name).suffix.lower().lstrip(".")
    if suffix not in CLOUD_FORMATS + MESH_FORMATS:
        known = ", ".join(f".{f}" for f in sorted(set(CLOUD_FORMATS + MESH_FORMATS)))
        raise InputError(f"unknown file format {suffix or '(no extension)'!r} in {name!r}: "
                         f"use one of {known}")
    return suffix


def read_cloud(data: bytes, fmt: str) -> np.ndarray:
    """The points [P, 3] (float64, the file's own frame) of a cloud file's bytes.

    InputError for an unknown format or bytes that do not hold a cloud in that format.
    """
    if fmt not in CLOUD_FORMATS:
        raise InputError(f"cannot read point clouds in {fmt!r}: use one of "
                         f"{', '.join(CLOUD_FORMATS)}")
    if fmt == "ply":
        points = _read_ply(data)
    elif fmt == "npy":
        points = _read_npy(data)
    else:
        points = _read_text(data, fmt)
    return np.ascontiguousarray(points, dtype=np.float64)


def _read_ply(data: bytes) -> np.ndarray:
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type="ply", process=False)
    except Exception as error:  # trimesh raises many types for malformed files
        raise InputError(f"not a readable PLY file: {error}") from error
    vertices = getattr(loaded, "vertices", None)
    if vertices is None:
        raise InputError("the PLY file has no vertex element")
    declared = _declared_vertex_count(data)
    if declared is not None and declared != len(vertices):
        raise InputError(f"the PLY file is truncated: its header declares {declared} vertices, "
                         f"the body holds {len(vertices)}")
    return np.asarray(vertices)


def _declared_vertex_count(data: bytes) -> int | None:
    """The ``element vertex N`` of a PLY header (trimesh reads short ascii bodies silently)."""
    header = data[:data.find(b"end_header")] if b"end_header" in data else b""
    match = re.search(rb"^element\s+vertex\s+(\d+)", header, flags=re.MULTILINE)
    return int(match.group(1)) if match else None


def _read_npy(data: bytes) -> np.ndarray:
    try:
        array = np.load(io.BytesIO(data), allow_pickle=False)
    except ValueError as error:
        if "allow_pickle" in str(error):
            raise InputError("the .npy file holds Python objects (a pickle); only numeric "
                             "arrays are accepted") from error
        raise InputError(f"not a readable .npy file: {error}") from error
    except (OSError, EOFError) as error:
        raise InputError(f"not a readable .npy file: {error}") from error
    if not isinstance(array, np.ndarray):
        raise InputError("not a .npy file (an .npz archive?): save one array with numpy.save")
    if array.dtype.kind not in "iuf":
        raise InputError(f"the .npy array must be numeric, got dtype {array.dtype}")
    if array.ndim != 2 or array.shape[1] < 3:
        raise InputError(f"the .npy array must have shape [P, 3] (extra columns are ignored), "
                         f"got {array.shape}")
    return array[:, :3]


def _read_text(data: bytes, fmt: str) -> np.ndarray:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise InputError(f"the .{fmt} file is not UTF-8 text: {error}") from error
    lines = [line.replace(",", " ") for line in text.splitlines()]
    lines = [line for line in lines if line.strip() and not line.lstrip().startswith("#")]
    if lines and len(lines[0].split()) == 1:  # a PTS count line
        lines = lines[1:]
    if not lines:
        raise InputError(f"the .{fmt} file holds no points")
    try:
        return np.loadtxt(lines, usecols=(0, 1, 2), ndmin=2, comments="#")
    except ValueError as error:
        raise InputError(f"the .{fmt} file must hold one point per line, 'x y z' first: "
                         f"{error}") from error


def write_mesh(mesh: MeshResult, fmt: str) -> bytes:
    """The mesh as a file's bytes in ``fmt`` (glb, ply, obj or stl)."""
    if fmt not in MESH_FORMATS:
        raise InputError(f"cannot write meshes as {fmt!r}: use one of {', '.join(MESH_FORMATS)}")
    exported = mesh.to_trimesh().export(file_type=fmt)
    return exported.encode() if isinstance(exported, str) else bytes(exported)
