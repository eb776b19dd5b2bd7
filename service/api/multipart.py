"""The file field of a ``multipart/form-data`` body, found without copying the rest.

Starlette's form parser spools every file to a temporary file and runs on the event loop; an
upload needs one field only, so it is located here with ``bytes.find`` (in the worker thread
that then parses it): one copy of the file's bytes, nothing else.
"""
from __future__ import annotations

try:
    from python_multipart.multipart import parse_options_header
except ImportError:  # python-multipart < 0.0.13
    from multipart.multipart import parse_options_header

from surfr.api.errors import MalformedFile

MAX_PARTS = 16
"""Parts looked at before the form is refused (a form is a file and a few fields)."""


def form_file(body: bytes | bytearray, content_type: str, field: str) -> tuple[bytearray, str]:
    """(bytes, file name) of the part named ``field`` that carries a file; MalformedFile for a
    form without a boundary, with a part that does not end, or without that field."""
    _, options = parse_options_header(content_type)
    boundary = options.get(b"boundary")
    if not boundary:
        raise MalformedFile("malformed multipart form: the Content-Type has no boundary")
    delimiter = b"--" + boundary
    position = body.find(delimiter)
    if position < 0:
        raise MalformedFile("malformed multipart form: the boundary never appears in the body")
    for _ in range(MAX_PARTS):
        position += len(delimiter)
        if body[position:position + 2] == b"--":
            break  # the closing delimiter
        headers_end = body.find(b"\r\n\r\n", position)
        part_end = body.find(b"\r\n" + delimiter, headers_end + 4) if headers_end >= 0 else -1
        if part_end < 0:
            raise MalformedFile("malformed multipart form: a part does not end with the boundary "
                                "(truncated body?)")
        name, filename = _disposition(body[position:headers_end])
        if name == field and filename is not None:
            return body[headers_end + 4:part_end], filename
        position = part_end + 2
    raise MalformedFile(f"the multipart form has no file field named {field!r}")


def _disposition(headers: bytes | bytearray) -> tuple[str | None, str | None]:
    """(name, filename) of a part's Content-Disposition header (None where absent)."""
    for line in bytes(headers).split(b"\r\n"):
        key, _, value = line.partition(b":")
        if key.strip().lower() == b"content-disposition":
            _, options = parse_options_header(value.strip())
            name, filename = options.get(b"name"), options.get(b"filename")
            return (name.decode("utf-8", "replace") if name is not None else None,
                    filename.decode("utf-8", "replace") if filename is not None else None)
    return None, None
