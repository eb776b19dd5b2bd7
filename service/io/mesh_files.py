"""Mesh files out: a Mesh as GLB, PLY, OBJ or STL bytes, exact for georeferenced coordinates and
with the vertex colours each format can hold.

A survey's mesh lies far from the origin (UTM: 500 km east, 4,200 km north), where float32 steps
0.25–0.5 m. When storing a vertex as float32 would move it by more than
:data:`FLOAT32_TOLERANCE`, the mesh is *georeferenced* and each format keeps it exact its own
way: GLB stores float32 positions relative to its node's float64 ``translation`` (the glTF way;
the offset is the bounding box's centre rounded to whole units), PLY stores doubles, OBJ's text
always has 8 decimals, and STL, which has only float32, is written relative to the offset with
the offset in its 80-byte header (and a warning in the log). A mesh near the origin is written
exactly as before, byte for byte. Colours (uint8 [V, 3]) go into GLB (``COLOR_0``, with vertex
``NORMAL``), PLY (``red green blue`` uchar) and OBJ (``v x y z r g b``); STL has none.
"""
from __future__ import annotations

import logging
import re
from typing import TYPE_CHECKING

import numpy as np
import trimesh

from surfr.memory import collect_cycles

if TYPE_CHECKING:
    from surfr.result import Mesh

log = logging.getLogger("surfr.io")

FLOAT32_TOLERANCE = 1e-4
"""Input units (0.1 mm in metres): a mesh whose vertices float32 would move further than this is
written georeferenced (above)."""

PLY_COMMENT = "comment https://github.com/mikedh/trimesh\n"
"""The PLY header's comment line: that of the writer these files came from before, kept so a
mesh writes to the same bytes as it always did."""

STL_HEADER = "surfr: vertices relative to offset {} {} {} (add it)"
"""The 80-byte header of an STL written relative to an offset, which :func:`stl_offset` reads."""
_STL_OFFSET = re.compile(rb"relative to offset ([-+.e\d]+) ([-+.e\d]+) ([-+.e\d]+)")


def georeference_offset(vertices: np.ndarray) -> np.ndarray | None:
    """The offset (float64 [3], whole units: the bounding box's centre rounded) that a mesh's
    float32 positions are stored relative to, or None when float32 keeps every vertex within
    :data:`FLOAT32_TOLERANCE` (a mesh near the origin)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if len(vertices) == 0:
        return None
    lost = np.abs(vertices.astype(np.float32).astype(np.float64) - vertices).max()
    if not lost > FLOAT32_TOLERANCE:
        return None
    return np.round((vertices.min(axis=0) + vertices.max(axis=0)) / 2.0)


def stl_offset(data: bytes) -> np.ndarray | None:
    """The offset a binary STL written here states in its header (add it to every vertex), or
    None for an STL in its own coordinates."""
    found = _STL_OFFSET.search(bytes(data[:80]))
    return None if found is None else np.array([float(v) for v in found.groups()])


def mesh_bytes(mesh: Mesh, fmt: str) -> bytes:
    """The mesh as the bytes of a ``fmt`` file (glb, ply, obj or stl; the caller checks it)."""
    offset = georeference_offset(mesh.vertices)
    colours = mesh_colours(mesh)
    if fmt == "ply":
        return _ply(mesh.vertices, mesh.faces, colours, double=offset is not None)
    if fmt == "glb":
        return _glb(mesh, colours, offset)
    if fmt == "stl":
        return _stl(mesh, offset)
    exported = trimesh.Trimesh(vertices=mesh.vertices, faces=mesh.faces, vertex_colors=colours,
                               process=False).export(file_type=fmt)
    return exported.encode() if isinstance(exported, str) else bytes(exported)


def mesh_colours(mesh: Mesh) -> np.ndarray | None:
    """The mesh's colours as uint8 [V, 3] (floats in 0..1 are converted), or None."""
    from surfr.colour import to_uint8

    if mesh.colors is None:
        return None
    colours = np.asarray(mesh.colors)
    if colours.shape != (len(mesh.vertices), 3):
        raise ValueError(f"Mesh.colors must be [V, 3] with V = {len(mesh.vertices)}, got "
                         f"{colours.shape}")
    return colours if colours.dtype == np.uint8 else to_uint8(colours)


def _ply(vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray | None,
         double: bool) -> bytes:
    """Binary little-endian PLY: x y z (float, or double when ``double``), red green blue uchar
    when coloured, then the triangles."""
    kind = "double" if double else "float"
    header = ["ply\nformat binary_little_endian 1.0\n", PLY_COMMENT,
              f"element vertex {len(vertices)}\n",
              *(f"property {kind} {axis}\n" for axis in "xyz")]
    fields = [("xyz", "<f8" if double else "<f4", (3,))]
    if colours is not None:
        header += [f"property uchar {channel}\n" for channel in ("red", "green", "blue")]
        fields.append(("rgb", "u1", (3,)))
    header += [f"element face {len(faces)}\n", "property list uchar int vertex_indices\n",
               "end_header\n"]
    rows = np.zeros(len(vertices), dtype=fields)
    rows["xyz"] = vertices
    if colours is not None:
        rows["rgb"] = colours
    triangles = np.zeros(len(faces), dtype=[("count", "u1"), ("index", "<i4", (3,))])
    triangles["count"], triangles["index"] = 3, faces
    return "".join(header).encode("ascii") + rows.tobytes() + triangles.tobytes()


def _glb(mesh: Mesh, colours: np.ndarray | None, offset: np.ndarray | None) -> bytes:
    """GLB by trimesh: float32 positions relative to the node's ``translation`` when
    georeferenced; with colours, ``COLOR_0`` and vertex normals."""
    shift = np.zeros(3) if offset is None else offset
    geometry = trimesh.Trimesh(vertices=mesh.vertices - shift, faces=mesh.faces,
                               vertex_colors=colours, process=False)

    def translate(tree: dict) -> None:
        if offset is not None:
            for node in tree["nodes"]:
                if "mesh" in node:
                    node["translation"] = [float(value) for value in offset]

    data = bytes(trimesh.Scene(geometry).export(file_type="glb",
                                                include_normals=colours is not None,
                                                tree_postprocessor=translate))
    del geometry
    collect_cycles()
    return data


def _stl(mesh: Mesh, offset: np.ndarray | None) -> bytes:
    """Binary STL by trimesh; relative to ``offset``, stated in the header, when georeferenced."""
    shift = np.zeros(3) if offset is None else offset
    data = bytearray(trimesh.Trimesh(vertices=mesh.vertices - shift, faces=mesh.faces,
                                     process=False).export(file_type="stl"))
    if offset is not None:
        words = [f"{value:.17g}" for value in offset]
        text = STL_HEADER.format(*words).encode("ascii")[:80]  # the words fit: whole units
        data[:80] = text.ljust(80, b"\0")
        log.warning("STL holds float32 only: the mesh is written relative to the offset %s "
                    "(input units), stated in the file's header; add it to every vertex",
                    " ".join(words))
    return bytes(data)
