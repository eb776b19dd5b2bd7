"""Point-cloud files in, mesh files out: the formats the CLI and the HTTP API accept.

Clouds: PLY (ascii and binary; the vertex positions, and ``red green blue`` when present), XYZ
and PTS text (one point per line, x y z first; whitespace or commas; ``#`` comments; the count
line a PTS file may start with; a header line naming the columns, such as ``x,y,z,r,g,b``; colour
columns, below), NPY (a numeric [P, ≥3] array; never unpickled), and the survey formats LAS and
LAZ (``surfr.io.las``). Colours come back as float32 [P, 3] in 0..1 (``surfr.colour``). Meshes:
GLB, PLY (binary), OBJ, STL (binary), written by ``surfr.io.mesh_files``.

Text colours: the columns a header line names r, g, b (or red, green, blue); without a header,
columns 4–6 of a line with six or more numbers (5–7 of a PTS line with seven: x y z intensity r g
b) when every value there is an integer in 0..255, or a fraction in 0..1 and not a unit vector
(x y z nx ny nz files hold normals there, which are left alone).

Readers are written for hostile input: the size a header declares (PLY ``element vertex N``, an
NPY shape) is checked against the bytes actually present and against ``max_points`` before any
array is allocated, binary bodies are viewed in place (``np.frombuffer``), and text is parsed in
bounded windows (``surfr.io.text``), so a parse never holds Python's GIL (and hence a server's
event loop) for long, nor allocates more than the points it returns, whatever the lines are.
Parsing only checks that a file holds an array of points; the engine checks the points themselves.
"""
from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path, PurePath
from typing import TYPE_CHECKING

import numpy as np

from surfr.colour import unit_colours
from surfr.errors import InputError
from surfr.io.cloud import COLOUR_NAMES, Cloud, TooManyPoints, check_count  # API: here
from surfr.io.mesh_files import mesh_bytes
from surfr.io.text import has_text_after, parse_rows, read_text_cloud

if TYPE_CHECKING:
    from surfr.result import Mesh

CLOUD_FORMATS: tuple[str, ...] = ("ply", "xyz", "pts", "npy")
"""Cloud formats read everywhere: the command, the library and the HTTP API's uploads."""
SURVEY_FORMATS: tuple[str, ...] = ("las", "laz")
"""Survey formats, read by the command and the library (not uploaded over HTTP yet)."""
READ_FORMATS: tuple[str, ...] = CLOUD_FORMATS + SURVEY_FORMATS
MESH_FORMATS: tuple[str, ...] = ("glb", "ply", "obj", "stl")

MESH_MEDIA_TYPES: dict[str, str] = {
    "glb": "model/gltf-binary",
    "ply": "application/ply",
    "obj": "model/obj",
    "stl": "model/stl",
}
"""Media type of each mesh format (IANA-registered where one exists; PLY has none)."""

MAX_HEADER_BYTES = 64 * 1024
"""A PLY header must end (``end_header``) within this many bytes; an NPY header is far shorter.
It is also how much of an upload the API looks at to refuse an over-limit cloud early."""

NPY_MAGIC = b"\x93NUMPY"
PLY_TYPES: dict[str, str] = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
"""PLY scalar property types and their numpy dtype codes (byte order added per file)."""

def format_from_name(name: str) -> str:
    """The format a file name's extension names (lower case, no dot), or InputError."""
    suffix = PurePath(name).suffix.lower().lstrip(".")
    if suffix not in READ_FORMATS + MESH_FORMATS:
        known = ", ".join(f".{f}" for f in sorted(set(READ_FORMATS + MESH_FORMATS)))
        raise InputError(f"unknown file format {suffix or '(no extension)'!r} in {name!r}: "
                         f"use one of {known}")
    return suffix


def read_cloud(data: bytes | bytearray, fmt: str, max_points: int | None = None) -> np.ndarray:
    """The points [P, 3] (float64, the file's own frame) of a cloud file's bytes.

    InputError for an unknown format or bytes that do not hold a cloud in that format;
    TooManyPoints (an InputError) as soon as the file declares or holds more than ``max_points``.
    Float64 keeps the precision of georeferenced coordinates (12 MB at 500k points).
    """
    return _read(data, fmt, max_points, colours=False).points


def read_cloud_with_colours(data: bytes | bytearray, fmt: str,
                            max_points: int | None = None) -> Cloud:
    """The points and, when the file has them, the colours of a cloud file's bytes (the errors
    of :func:`read_cloud`, and InputError for colour values out of every range)."""
    return _read(data, fmt, max_points, colours=True)


def read_cloud_file(path: str | os.PathLike, max_points: int | None = None) -> Cloud:
    """The points and colours of a cloud file, format from its extension. LAS and LAZ are
    streamed from the file in chunks; the other formats are read whole."""
    path = Path(path)
    fmt = format_from_name(path.name)
    if fmt not in READ_FORMATS:
        raise InputError(f"{path} is not a point-cloud file: use one of "
                         f"{', '.join(f'.{f}' for f in READ_FORMATS)}")
    try:
        if fmt in SURVEY_FORMATS:
            from surfr.io.las import read_las  # laspy is imported only for these files

            return read_las(path, max_points, colours=True)
        return read_cloud_with_colours(path.read_bytes(), fmt, max_points)
    except OSError as error:
        raise InputError(f"cannot read {path}: {error.strerror or error}") from None


def _read(data: bytes | bytearray, fmt: str, max_points: int | None, colours: bool) -> Cloud:
    if fmt not in READ_FORMATS:
        raise InputError(f"cannot read point clouds in {fmt!r}: use one of "
                         f"{', '.join(READ_FORMATS)}")
    if fmt == "ply":
        return _read_ply(data, max_points, colours)
    if fmt == "npy":
        return Cloud(_read_npy(data, max_points))
    if fmt in SURVEY_FORMATS:
        from surfr.io.las import read_las

        return read_las(data, max_points, colours)
    if b"\x00" in data[:MAX_HEADER_BYTES]:
        raise InputError(f"the .{fmt} file is binary, not text")
    return read_text_cloud(data, fmt, max_points, colours)


def declared_point_count(prefix: bytes) -> int | None:
    """The point count a PLY, NPY or LAS/LAZ header at the start of ``prefix`` declares, or
    None (another format, or a header not complete or not valid: the full parse reports that)."""
    try:
        if prefix.startswith(b"LASF"):
            return _las_declared_count(prefix)
        if prefix.startswith(b"ply"):
            return _ply_header(prefix).vertex.count
        if prefix.startswith(NPY_MAGIC):
            shape = _npy_header(prefix)[0]
            return shape[0] if shape else None
    except InputError:
        return None
    return None


def _las_declared_count(prefix: bytes) -> int | None:
    """A LAS header's point count: the legacy 32-bit field (offset 107), or from LAS 1.4 the
    64-bit one (offset 247) when the legacy field is 0."""
    if len(prefix) < 111:
        return None
    legacy = int.from_bytes(prefix[107:111], "little")
    version = (prefix[24], prefix[25])
    if legacy == 0 and version >= (1, 4) and len(prefix) >= 255:
        return int.from_bytes(prefix[247:255], "little")
    return legacy


# --- PLY ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PlyElement:
    name: str
    count: int
    properties: tuple[tuple[str, str], ...]
    """(name, PLY type) of each scalar property, in file order."""
    has_list: bool


@dataclass(frozen=True)
class PlyHeader:
    encoding: str
    elements: tuple[PlyElement, ...]
    body_offset: int
    """Byte offset of the first body byte (after ``end_header`` and its newline)."""

    @property
    def vertex(self) -> PlyElement:
        return self.elements[0]


def _ply_header(data: bytes) -> PlyHeader:
    """The header of a PLY file whose vertex element comes first; InputError otherwise."""
    if not data.startswith(b"ply"):
        raise InputError("not a PLY file: it does not start with 'ply'")
    end = data.find(b"end_header", 0, MAX_HEADER_BYTES)
    if end < 0:
        raise InputError(f"no 'end_header' line in the first {MAX_HEADER_BYTES} bytes: the PLY "
                         "header is truncated or not a header")
    newline = data.find(b"\n", end)
    if newline < 0:
        raise InputError("the PLY file ends right after its header: it holds no vertices")
    encoding, elements = None, []
    for number, raw in enumerate(data[:end].decode("ascii", "replace").splitlines()[1:], 2):
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                encoding = words[1]
            elif words[0] == "element":
                elements.append(PlyElement(words[1], int(words[2]), (), False))
            elif words[0] == "property" and elements:
                last = elements[-1]
                if words[1] == "list":
                    elements[-1] = PlyElement(last.name, last.count, last.properties, True)
                elif words[1] in PLY_TYPES:
                    elements[-1] = PlyElement(last.name, last.count,
                                              last.properties + ((words[2], words[1]),),
                                              last.has_list)
                else:
                    raise InputError(f"PLY header line {number}: unknown type {words[1]!r}")
            else:
                raise InputError(f"PLY header line {number} is not a header line: {raw[:60]!r}")
        except (IndexError, ValueError):
            raise InputError(f"PLY header line {number} is malformed: {raw[:60]!r}") from None
    if encoding not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"unknown PLY format {encoding!r}: ascii, binary_little_endian or "
                         "binary_big_endian")
    if not elements or elements[0].name != "vertex":
        raise InputError("the PLY file's first element must be 'vertex'")
    vertex = elements[0]
    names = [name for name, _ in vertex.properties]
    if vertex.count < 0 or not {"x", "y", "z"} <= set(names):
        raise InputError("the PLY vertex element needs a count and x, y, z properties")
    if vertex.has_list:
        raise InputError("the PLY vertex element has a list property: only scalar vertex "
                         "properties are supported")
    return PlyHeader(encoding, tuple(elements), newline + 1)


def _ply_colour_columns(vertex: PlyElement) -> tuple[list[int], int | None] | None:
    """(columns, largest value of their integer type, None for floats) of the vertex's colour
    properties (``COLOUR_NAMES``), or None when it has none."""
    names = [name for name, _ in vertex.properties]
    for channels in COLOUR_NAMES:
        if set(channels) <= set(names):
            columns = [names.index(channel) for channel in channels]
            code = PLY_TYPES[vertex.properties[columns[0]][1]]
            return columns, (int(np.iinfo(code).max) if code[0] in "iu" else None)
    return None


def _read_ply(data: bytes, max_points: int | None, colours: bool = False) -> Cloud:
    header = _ply_header(data)
    vertex = header.vertex
    check_count(vertex.count, max_points, declared=True)
    names = [name for name, _ in vertex.properties]
    columns = [names.index(axis) for axis in "xyz"]
    colour = _ply_colour_columns(vertex) if colours else None
    if colour is not None:
        columns += colour[0]
    only_vertices = len(header.elements) == 1
    if header.encoding == "ascii":
        rows = _read_ply_ascii(data, header, columns, only_vertices)
        return Cloud(np.ascontiguousarray(rows[:, :3]),
                     None if colour is None else unit_colours(rows[:, 3:], colour[1]))
    order = "<" if header.encoding == "binary_little_endian" else ">"
    dtype = np.dtype([(f"p{i}", order + PLY_TYPES[kind])
                      for i, (_, kind) in enumerate(vertex.properties)])
    body = len(data) - header.body_offset
    needed = vertex.count * dtype.itemsize
    if body < needed:
        raise InputError(f"the PLY file is truncated: its header declares {vertex.count} "
                         f"vertices ({needed} bytes), the body has {body} bytes")
    if only_vertices and body > needed:
        raise InputError(f"the PLY body has {body - needed} bytes more than the {vertex.count} "
                         "vertices its header declares: fix the vertex count")
    rows = np.frombuffer(data, dtype=dtype, count=vertex.count, offset=header.body_offset)
    points = np.empty((vertex.count, 3), dtype=np.float64)
    for axis, column in enumerate(columns[:3]):
        points[:, axis] = rows[f"p{column}"]
    if colour is None:
        return Cloud(points)
    stored = np.stack([rows[f"p{column}"] for column in colour[0]], axis=1)
    return Cloud(points, unit_colours(stored, colour[1]))


def _read_ply_ascii(data: bytes, header: PlyHeader, columns: list[int],
                    only_vertices: bool) -> np.ndarray:
    count = header.vertex.count
    points, after_vertices = parse_rows(data, header.body_offset, columns, "PLY vertex",
                                        lines=count)
    if len(points) != count:
        raise InputError(f"the PLY file is truncated or has blank lines: its header declares "
                         f"{count} vertices, {len(points)} vertex lines were read")
    if only_vertices and has_text_after(data, after_vertices):
        raise InputError(f"the PLY body has more vertex lines than the {count} its header "
                         "declares: fix the vertex count")
    return points  # [P, len(columns)]


# --- NPY ------------------------------------------------------------------------------------

def _npy_header(data: bytes) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """(shape, fortran_order, dtype, data offset) of an NPY file; InputError if it is none."""
    if data.startswith(b"PK\x03\x04"):
        raise InputError("not an NPY file but a zip (an .npz archive?): save one array with "
                         "numpy.save")
    if not data.startswith(NPY_MAGIC):
        raise InputError("not an NPY file: it does not start with the NPY magic string "
                         "(\\x93NUMPY); save the array with numpy.save")
    stream = io.BytesIO(bytes(data[:MAX_HEADER_BYTES]))
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(stream)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(stream)
        else:
            raise InputError(f"NPY format version {version} is not supported (1.0 or 2.0: "
                             "numpy.save of a numeric array)")
    except InputError:
        raise
    except Exception as error:  # numpy raises ValueError, SyntaxError, EOFError, TypeError ...
        raise InputError(f"not a readable NPY header: {str(error)[:200]}") from None
    return tuple(int(n) for n in shape), bool(fortran), dtype, stream.tell()


def _read_npy(data: bytes, max_points: int | None) -> np.ndarray:
    shape, fortran, dtype, offset = _npy_header(data)
    if dtype.hasobject:
        raise InputError("the NPY file holds Python objects (a pickle); only numeric arrays "
                         "are accepted")
    if dtype.kind not in "iuf" or dtype.fields is not None:
        raise InputError(f"the NPY array must be numeric, got dtype {dtype}")
    if len(shape) != 2 or shape[1] < 3:
        raise InputError(f"the NPY array must have shape [P, 3] (extra columns are ignored), "
                         f"got {shape}")
    check_count(shape[0], max_points, declared=True)
    needed = shape[0] * shape[1] * dtype.itemsize  # Python ints: no overflow
    present = len(data) - offset
    if present != needed:
        raise InputError(f"the NPY header declares shape {shape} ({needed} bytes of data), the "
                         f"file holds {present}: it is truncated or corrupt")
    array = np.frombuffer(data, dtype=dtype, count=shape[0] * shape[1], offset=offset)
    array = array.reshape(shape, order="F" if fortran else "C")
    return np.array(array[:, :3], dtype=np.float64, order="C")  # a copy: never a view of data


def write_mesh(mesh: Mesh, fmt: str) -> bytes:
    """The mesh as a file's bytes in ``fmt`` (glb, ply, obj or stl; georeferenced meshes and
    colours as ``surfr.io.mesh_files`` says)."""
    if fmt not in MESH_FORMATS:
        raise InputError(f"cannot write meshes as {fmt!r}: use one of {', '.join(MESH_FORMATS)}")
    return mesh_bytes(mesh, fmt)
