"""The upload's file field found in a multipart body (surfr.api.multipart): fields before it,
quoted names, and the malformed forms a client can send (each a 400 MalformedFile)."""
from __future__ import annotations

import pytest

from surfr.api.errors import MalformedFile
from surfr.api.multipart import form_file

CONTENT_TYPE = "multipart/form-data; boundary=XyZ"


def part(disposition: str, data: bytes) -> bytes:
    return (b"--XyZ\r\nContent-Disposition: " + disposition.encode()
            + b"\r\nContent-Type: application/octet-stream\r\n\r\n" + data + b"\r\n")


def test_the_file_field_is_found_after_other_fields():
    body = (part('form-data; name="note"', b"a note") + part(
        'form-data; name="file"; filename="my scan.ply"', b"ply\r\n--XY not the boundary\r\n")
        + b"--XyZ--\r\n")
    data, filename = form_file(body, CONTENT_TYPE, "file")
    assert bytes(data) == b"ply\r\n--XY not the boundary\r\n" and filename == "my scan.ply"


def test_a_form_field_named_file_without_a_file_name_is_not_the_file():
    body = part('form-data; name="file"', b"text") + b"--XyZ--\r\n"
    with pytest.raises(MalformedFile, match="no file field"):
        form_file(body, CONTENT_TYPE, "file")


@pytest.mark.parametrize("body, content_type, problem", [
    (part('form-data; name="file"; filename="a.xyz"', b"1 2 3") + b"--XyZ--\r\n",
     "multipart/form-data", "no boundary"),
    (b"no boundary here at all", CONTENT_TYPE, "never appears"),
    (b"--XyZ\r\nContent-Disposition: form-data; name=\"file\"; filename=\"a.xyz\"\r\n\r\n1 2",
     CONTENT_TYPE, "does not end"),
    (part('form-data; name="other"; filename="a.xyz"', b"1 2 3") + b"--XyZ--\r\n",
     CONTENT_TYPE, "no file field"),
])
def test_malformed_forms_are_refused(body, content_type, problem):
    with pytest.raises(MalformedFile, match=problem):
        form_file(body, content_type, "file")
