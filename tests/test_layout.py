"""The house rules that keep the code readable: one installed package, small runtime modules, a
pipeline that fits on a screen, imports that only go downward (surfr ← training ← export ←
bench), documents that speak to users, and Python API examples that run."""
from __future__ import annotations

import ast
import doctest
import inspect
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import surfr.model.engine
import surfr.pipeline

REPO = Path(__file__).resolve().parents[1]
MAX_RUNTIME_MODULE_LINES = 400
MAX_PIPELINE_LINES = 60
LAYERS = ("surfr", "training", "export", "bench")
"""Each may import the ones before it, never one after it."""
FOLDERS = {"surfr": "service", "training": "training", "export": "export", "bench": "bench"}


def imported_packages(folder: Path) -> set[str]:
    """The top-level names every module under ``folder`` imports."""
    names = set()
    for path in folder.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names


def test_the_wheel_installs_one_package(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                    "-q", "-w", str(tmp_path), str(REPO)], check=True, capture_output=True)
    wheel = next(tmp_path.glob("surfr-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    top = {name.split("/")[0] for name in names}
    assert top == {"surfr", f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info"}
    assert "surfr/model_artifacts/model.json" in names and "surfr/api/web/index.html" in names
    for package in (REPO / "service").rglob("__init__.py"):  # every subpackage is shipped
        inside = package.relative_to(REPO / "service").as_posix()
        assert f"surfr/{inside}" in names, inside
    assert not any(name.endswith(".pt") for name in names)  # training checkpoints stay out


def test_runtime_modules_are_small():
    sizes = {str(path.relative_to(REPO)): len(path.read_text().splitlines())
             for path in (REPO / "service").rglob("*.py")}
    assert sizes and all(lines <= MAX_RUNTIME_MODULE_LINES for lines in sizes.values()), {
        path: lines for path, lines in sizes.items() if lines > MAX_RUNTIME_MODULE_LINES}


def test_the_mesh_pipeline_fits_on_a_screen():
    for function in (surfr.pipeline.mesh_encoding, surfr.pipeline.reconstruct):
        assert len(inspect.getsource(function).splitlines()) <= MAX_PIPELINE_LINES


@pytest.mark.parametrize("layer", LAYERS)
def test_imports_only_go_downward(layer):
    above = set(LAYERS[LAYERS.index(layer) + 1:])
    assert not imported_packages(REPO / FOLDERS[layer]) & above


def test_the_runtime_does_not_import_torch():
    assert "torch" not in imported_packages(REPO / "service")


def test_the_repository_speaks_to_its_users():
    """No numbered chapters of the project's history, no citations of files outside it."""
    # \u00a7 is the section sign, spelt so that this line does not match its own pattern
    pattern = re.compile(r"session [0-9]|issue [0-9]|DESIGN \u00a7|\.\./shared", re.IGNORECASE)
    tracked = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True,
                             check=True).stdout.split()
    found = []
    for name in tracked:
        path = REPO / name
        if path.suffix in {".png", ".onnx", ".pt", ".jpg", ".glb", ".ply"} or "vendor" in name:
            continue
        try:
            text = path.read_text()
        except (UnicodeDecodeError, FileNotFoundError):
            continue
        found += [f"{name}:{i}" for i, line in enumerate(text.splitlines(), 1)
                  if pattern.search(line)]
    assert not found, found[:20]


@pytest.mark.parametrize("module", [surfr.pipeline, surfr.model.engine])
def test_the_python_api_examples_run(module):
    failures, tried = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert tried > 0 and failures == 0
