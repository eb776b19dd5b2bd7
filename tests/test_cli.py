"""``surfr``: every cloud format in and every mesh format out, read back by trimesh; stage times
with --verbose; regions; the model card; refused inputs and graphs, with their exit codes."""
from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from conftest import REPO

from surfr.cli import main


def cloud_file(points: np.ndarray, kind: str) -> tuple[bytes, str]:
    """The cloud as the bytes of a file of ``kind``, and that file's extension."""
    if kind in ("ply-ascii", "ply-binary"):
        data = trimesh.PointCloud(points).export(file_type="ply", encoding=kind[4:])
        return data, "ply"
    if kind == "npy":
        buffer = io.BytesIO()
        np.save(buffer, points.astype(np.float32))
        return buffer.getvalue(), "npy"
    lines = [f"{x:.7f} {y:.7f} {z:.7f}" for x, y, z in points]
    if kind == "pts":
        lines.insert(0, str(len(points)))
    return "\n".join(lines).encode(), kind


@pytest.fixture(scope="module")
def cloud(sphere) -> np.ndarray:
    """A sphere of radius 2 around (1, 2, 3): the CLI must keep the file's own frame."""
    return sphere.points[:3000] * 4.0 + [1.0, 2.0, 3.0]


@pytest.mark.parametrize("kind, out_format", [("ply-ascii", "glb"), ("ply-binary", "ply"),
                                              ("xyz", "obj"), ("pts", "stl"), ("npy", "glb")])
def test_reconstruct_round_trips_each_format(tmp_path, cloud, kind, out_format):
    data, extension = cloud_file(cloud, kind)
    source = tmp_path / f"cloud.{extension}"
    source.write_bytes(data)
    target = tmp_path / f"mesh.{out_format}"
    assert main(["reconstruct", str(source), "-o", str(target), "--resolution", "32",
                 "--threads", "2"]) == 0
    mesh = trimesh.load(target, force="mesh")
    mesh.merge_vertices()
    assert len(mesh.faces) > 100 and mesh.is_watertight
    lo, hi = cloud.min(axis=0), cloud.max(axis=0)
    margin = 4 * (hi - lo).max() / 32  # the padding of the grid, in the file's units
    assert np.all(mesh.bounds[0] >= lo - margin) and np.all(mesh.bounds[1] <= hi + margin)


def test_verbose_logs_each_stage_time(tmp_path, cloud):
    """As installed: ``python -m surfr.cli`` in a fresh process, from another directory."""
    source, target = tmp_path / "cloud.xyz", tmp_path / "mesh.ply"
    source.write_bytes(cloud_file(cloud, "xyz")[0])
    run = subprocess.run([sys.executable, "-m", "surfr.cli", "reconstruct", str(source),
                          "-o", str(target), "--resolution", "32", "--verbose"],
                         capture_output=True, text=True, cwd=tmp_path,
                         env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"}, timeout=300)
    assert run.returncode == 0, run.stderr
    for stage in ("encode", "knn", "decode", "sign_propagation", "marching_cubes", "total"):
        assert f"{stage}: " in run.stderr and " s" in run.stderr, stage
    assert target.stat().st_size > 0


def test_region_option_meshes_only_the_region(tmp_path, cloud):
    source, target = tmp_path / "cloud.npy", tmp_path / "part.ply"
    source.write_bytes(cloud_file(cloud, "npy")[0])
    assert main(["reconstruct", str(source), "-o", str(target), "--resolution", "32",
                 "--region", "0,0,3,3,4,6"]) == 0
    mesh = trimesh.load(target, force="mesh")
    voxel = 4.0 / 32  # the clipped region [0, 3] x [0, 4] x [3, 5.2]: largest side 4
    assert np.all(mesh.vertices >= np.array([0, 0, 3]) - voxel)
    assert np.all(mesh.vertices <= np.array([3, 4, 5.2]) + voxel)


def test_a_voxel_size_gives_the_resolution_of_that_voxel(tmp_path, cloud):
    """The sphere's box is 4 wide: a voxel of 0.125 is resolution 32, the same bytes."""
    source = tmp_path / "cloud.npy"
    source.write_bytes(cloud_file(cloud, "npy")[0])
    by_voxel, by_resolution = tmp_path / "voxel.ply", tmp_path / "resolution.ply"
    assert main(["reconstruct", str(source), "-o", str(by_voxel), "--voxel", "0.125"]) == 0
    assert main(["reconstruct", str(source), "-o", str(by_resolution), "--resolution", "32"]) == 0
    assert by_voxel.read_bytes() == by_resolution.read_bytes()
    # a region's own box: [0, 2] × [0, 2] × [3, 5] of the cloud, 2 wide, so 0.0625 is 32 again
    region = ["--region", "0,0,3,2,2,9"]
    assert main(["reconstruct", str(source), "-o", str(by_voxel), "--voxel", "0.0625",
                 *region]) == 0
    assert main(["reconstruct", str(source), "-o", str(by_resolution), "--resolution", "32",
                 *region]) == 0
    assert by_voxel.read_bytes() == by_resolution.read_bytes()


def test_info_prints_the_model_card(capsys):
    assert main(["info"]) == 0
    card = json.loads(capsys.readouterr().out)
    assert card == json.loads((REPO / "model_artifacts" / "model.json").read_text())


@pytest.mark.parametrize("content, name, message", [
    (b"1 2 3\n" * 10, "few.xyz", "at least 16"),
    (b"1 2 3\n", "cloud.e57", "unknown file format"),
    (b"1 2 3\n", "cloud.las", "not a readable LAS/LAZ file"),
    (b"ply\nnonsense", "bad.ply", "PLY"),
])
def test_bad_input_exits_2_with_a_message(tmp_path, capsys, content, name, message):
    source = tmp_path / name
    source.write_bytes(content)
    assert main(["reconstruct", str(source), "-o", str(tmp_path / "m.glb")]) == 2
    assert message in capsys.readouterr().err


def test_npy_pickle_is_refused(tmp_path, capsys):
    source = tmp_path / "objects.npy"
    buffer = io.BytesIO()
    np.save(buffer, np.array([object()] * 20, dtype=object), allow_pickle=True)
    source.write_bytes(buffer.getvalue())
    assert main(["reconstruct", str(source), "-o", str(tmp_path / "m.glb")]) == 2
    assert "pickle" in capsys.readouterr().err


@pytest.mark.parametrize("arguments, message", [
    (["--resolution", "31"], "resolution"),
    (["--resolution", "513"], "resolution"),
    (["--region", "10,10,10,11,11,11"], "region"),
    (["--voxel", "0.001"], "choose one between"),
    (["--voxel", "0"], "positive"),
])
def test_bad_options_exit_2(tmp_path, capsys, cloud, arguments, message):
    source = tmp_path / "cloud.npy"
    source.write_bytes(cloud_file(cloud, "npy")[0])
    assert main(["reconstruct", str(source), "-o", str(tmp_path / "m.glb"), *arguments]) == 2
    assert message in capsys.readouterr().err


def test_output_must_be_a_mesh_format(tmp_path, capsys, cloud):
    source = tmp_path / "cloud.npy"
    source.write_bytes(cloud_file(cloud, "npy")[0])
    assert main(["reconstruct", str(source), "-o", str(tmp_path / "out.xyz")]) == 2
    assert "mesh file" in capsys.readouterr().err


def test_malformed_region_is_a_usage_error(tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        main(["reconstruct", "a.ply", "-o", "b.glb", "--region", "1,2,3"])
    assert exit_info.value.code == 2


def test_tampered_graph_exits_1(tmp_path, capsys, cloud):
    artifacts = tmp_path / "artifacts"
    shutil.copytree(REPO / "model_artifacts", artifacts,
                    ignore=shutil.ignore_patterns("__pycache__", "*.py"))
    graph = artifacts / "cells.onnx"  # loaded at every precision
    data = bytearray(graph.read_bytes())
    data[-10] ^= 0xFF
    graph.write_bytes(bytes(data))
    source = tmp_path / "cloud.npy"
    source.write_bytes(cloud_file(cloud, "npy")[0])
    assert main(["reconstruct", str(source), "-o", str(tmp_path / "m.glb"),
                 "--artifacts", str(artifacts)]) == 1
    assert "sha256" in capsys.readouterr().err
    assert main(["info", "--artifacts", str(artifacts)]) == 1


def run_in_terminal(args: list[str]) -> tuple[int, str]:
    """``surfr`` with its standard streams on a pseudo-terminal; exit status and what it drew."""
    import fcntl
    import os
    import pty
    import struct
    import termios

    main_end, child_end = pty.openpty()
    fcntl.ioctl(child_end, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # 100 wide
    process = subprocess.Popen([sys.executable, "-m", "surfr.cli", *args], cwd=REPO,
                               stdin=child_end, stdout=child_end, stderr=child_end)
    os.close(child_end)
    drawn = b""
    while True:
        try:
            chunk = os.read(main_end, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        drawn += chunk
    os.close(main_end)
    return process.wait(), drawn.decode(errors="replace")


def test_a_terminal_sees_the_stages_and_tiles_and_quiet_sees_nothing(tmp_path):
    from test_tiles import scanned_ground

    source = tmp_path / "ground.npy"
    np.save(source, scanned_ground(70_000))
    command = ["reconstruct", str(source), "-o", str(tmp_path / "ground.ply"),
               "--resolution", "48", "--threads", "2"]
    status, drawn = run_in_terminal(command)
    assert status == 0, drawn
    frames = re.findall(r"(\d+)/(\d+) tiles", drawn)  # tiles done / all, as they grow
    assert "mesh:" in drawn and frames, drawn
    done, total = (int(n) for n in frames[-1])
    assert done == total >= 16, drawn  # the 16 planned tiles and the neighbours they reached
    status, drawn = run_in_terminal(command + ["--quiet"])
    assert status == 0 and drawn.strip() == "", drawn
