"""The ``surfr`` command: reconstruct a cloud file into a mesh file, show the model card, serve.

    surfr reconstruct examples/example.ply -o example.glb --resolution 128 --verbose
    surfr reconstruct survey.laz -o mesh.ply
    surfr info
    surfr serve --host 0.0.0.0 --port 8000
    SURFR_REDIS_URL=redis://localhost:6379/0 surfr worker
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from surfr.model.artifacts import DEFAULT_PRECISION, PRECISION_GRAPHS
from surfr.errors import InputError
from surfr.memory import peak_memory_mib
from surfr.mesh.region import Region
from surfr.options import (DEFAULT_CLEANUP, DEFAULT_MESH, DEFAULT_PREPARE, SURFACES,
                           CleanupOptions, MeshOptions, PrepareOptions)

log = logging.getLogger("surfr.cli")

PROGRESS_DELAY_S = 2.0
"""Seconds of work before the progress bar appears (short work shows none)."""
SPILL_COLOURS_ABOVE = 1_000_000
"""Points above which a cloud's colours wait in a temporary file while the mesh is made (a
20M-point survey's are 240 MB)."""


class ProgressBar:
    """The command's progress on a terminal (tqdm, on standard error): the stage, and the
    tiles of a scene as they are refined; shown once the work has taken PROGRESS_DELAY_S,
    never when quiet or not a terminal."""

    def __init__(self, quiet: bool):
        from tqdm import tqdm

        self.started = time.monotonic()
        self.bar = tqdm(total=None, unit="tile", delay=PROGRESS_DELAY_S, leave=False,
                        disable=True if quiet else None, dynamic_ncols=True,
                        bar_format="{desc} [{elapsed}]")

    def stage(self, name: str) -> None:
        log.info("%s (peak memory so far: %.0f MiB)", name, peak_memory_mib())
        self.bar.set_description_str(name, refresh=False)
        if time.monotonic() - self.started >= PROGRESS_DELAY_S:
            self.bar.refresh()

    def tiles(self, done: int, total: int) -> None:
        self.bar.bar_format = "{l_bar}{bar}| {n_fmt}/{total_fmt} tiles [{elapsed}<{remaining}]"
        self.bar.total = total
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        self.bar.close()


def _region(text: str) -> Region:
    """``--region``: parsed once into the engine's Region; argparse reports what is wrong."""
    try:
        return Region.parse(text)
    except InputError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="surfr", description="Watertight meshes from raw, "
                                     "unoriented point clouds (SurfR on CPU).")
    commands = parser.add_subparsers(dest="command", required=True)

    rec = commands.add_parser("reconstruct", help="mesh a point-cloud file")
    rec.add_argument("input", type=Path,
                     help="cloud file: .ply (ascii or binary), .xyz, .pts, .npy, .las, .laz "
                          "(colours, when it has them, colour the mesh)")
    rec.add_argument("-o", "--output", type=Path, required=True,
                     help="mesh file, format by extension: .glb, .ply, .obj, .stl")
    rec.add_argument("--resolution", type=int, default=128,
                     help="voxels along the largest side of the meshed box, 32..512 (default 128)")
    rec.add_argument("--voxel", type=float, default=None, metavar="SIZE",
                     help="mesh at this voxel size (the cloud's units) instead of a "
                          "resolution: a scene at 0.03 for 3 cm in metres")
    rec.add_argument("--region", type=_region, default=None,
                     metavar="XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX",
                     help="mesh only this box (the cloud's units) at its own resolution")
    rec.add_argument("--ensemble", type=int, default=1, metavar="N",
                     help="average the SDF of N rotated encodings (1..8; N× the decoding, "
                          "smoother and fewer sign errors; default 1)")
    rec.add_argument("--raw", action="store_true",
                     help="keep the raw marching-cubes mesh: no Taubin smoothing, tiny "
                          "disconnected pieces kept")
    rec.add_argument("--keep-outliers", action="store_true",
                     help="encode every point: no stray points left out (PrepareOptions)")
    rec.add_argument("--no-denoise", action="store_true",
                     help="do not move dense, noisy clouds' points onto their local planes")
    rec.add_argument("--surface", choices=SURFACES, default="auto",
                     help="closed: a watertight mesh; open: faces far from every point trimmed; "
                          "auto (default): closed for an object, open for a scene meshed in tiles")
    rec.add_argument("--zero-level", action="store_true",
                     help="mesh the SDF's zero level, not the level at the points (MeshOptions)")
    rec.add_argument("--threads", type=int, default=None,
                     help="encoder chunks and decoder batches run side by side, one thread "
                          "each (default: all cores)")
    rec.add_argument("--precision", choices=sorted(PRECISION_GRAPHS),
                     default=DEFAULT_PRECISION,
                     help="encoder and decoder graphs: fp32 or int8 (faster, within the benchmark's "
                          "tolerance)")
    rec.add_argument("--artifacts", type=Path, default=None,
                     help="folder with encoder.onnx, decoder.onnx, model.json "
                          "(default: the graphs shipped with the package)")
    rec.add_argument("--verbose", action="store_true", help="log the time of each stage")
    rec.add_argument("--quiet", action="store_true",
                     help="no progress bar (it shows on a terminal once work takes over "
                          f"{PROGRESS_DELAY_S:g} s)")

    info = commands.add_parser("info", help="print the model card")
    info.add_argument("--artifacts", type=Path, default=None)

    serve = commands.add_parser("serve", help="run the HTTP API (uvicorn)")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)

    worker = commands.add_parser(
        "worker", help="run jobs of POST /v1/jobs from the queue on SURFR_REDIS_URL (RQ)")
    worker.add_argument("--burst", action="store_true",
                        help="stop once the queue is empty")
    return parser


def options_of(args: argparse.Namespace) -> tuple[PrepareOptions, MeshOptions, CleanupOptions]:
    """The option objects the ``reconstruct`` flags ask for (the defaults otherwise)."""
    prepare = DEFAULT_PREPARE.replace(remove_outliers=not args.keep_outliers,
                                      project_dense_clouds=not args.no_denoise)
    meshing = DEFAULT_MESH.replace(mesh_surface_level=not args.zero_level, surface=args.surface)
    return prepare, meshing, CleanupOptions.none() if args.raw else DEFAULT_CLEANUP


def reconstruct(args: argparse.Namespace) -> None:
    from surfr.io.formats import MESH_FORMATS, READ_FORMATS, format_from_name

    in_format, out_format = format_from_name(args.input.name), format_from_name(args.output.name)
    if in_format not in READ_FORMATS:
        raise InputError(f"{args.input} is not a point-cloud file: use one of "
                         f"{', '.join(f'.{f}' for f in READ_FORMATS)}")
    if out_format not in MESH_FORMATS:
        raise InputError(f"{args.output} is not a mesh file name: use .glb, .ply, .obj or .stl")

    from tqdm.contrib.logging import logging_redirect_tqdm

    progress = ProgressBar(args.quiet)
    try:
        with logging_redirect_tqdm():  # --verbose lines print above the bar, not through it
            run_reconstruct(args, out_format, progress)
    finally:
        progress.close()


def run_reconstruct(args: argparse.Namespace, out_format: str, progress: ProgressBar) -> None:
    """read → load graphs → encode → mesh (tiles) → colour → write, each stage on the bar; a
    survey's colours wait on disk meanwhile (``spill_colours``)."""
    from surfr.io.formats import read_cloud_file, write_mesh
    from surfr.model.engine import Engine
    from surfr.pipeline import mesh_and_colour, resolution_for_voxel
    from surfr.scene.tiles import TiledEncoding

    progress.stage("read")
    start = time.perf_counter()
    cloud = read_cloud_file(args.input)  # before the graphs load: a bad file fails at once
    points, colours = cloud.points, cloud.colors
    del cloud
    log.info("read %d points%s: %.3f s", len(points),
             "" if colours is None else " with colours", time.perf_counter() - start)
    with tempfile.TemporaryDirectory(prefix="surfr-") as scratch:
        colours = spill_colours(colours, Path(scratch))
        progress.stage("load graphs")
        start = time.perf_counter()
        prepare, meshing, cleanup = options_of(args)
        engine = Engine(artifacts=args.artifacts, threads=args.threads,
                        precision=args.precision, prepare=prepare)
        log.info("load graphs: %.3f s", time.perf_counter() - start)
        progress.stage("encode")
        encoding = engine.encode(points)
        log.info("encode: %.3f s", encoding.timings["encode"])
        if args.voxel is not None:
            args.resolution = resolution_for_voxel(encoding, args.voxel, args.region)
            log.info("voxel %g: resolution %d", args.voxel, args.resolution)
        if isinstance(encoding, TiledEncoding):
            log.info("tiles: %s", json.dumps(encoding.plan.describe(args.resolution,
                                                                    engine.tile_network)))
            points = None  # the encoding holds the points its tiles and colours need
        else:
            log.info("tiles: none (one cube)")
        progress.stage("mesh")
        if isinstance(colours, Path):
            colours = np.load(colours, mmap_mode="r")
        mesh = mesh_and_colour(engine, encoding, points, colours, args.threads,
                               resolution=args.resolution, region=args.region,
                               ensemble=args.ensemble, meshing=meshing, cleanup=cleanup,
                               progress=progress.tiles)
        points = colours = encoding = None  # (a survey's) memory goes to writing the file
    for stage, seconds in mesh.timings.items():
        log.info("%s: %.3f s", stage, seconds)
    progress.stage("write")
    start = time.perf_counter()
    out = write_mesh(mesh, out_format)
    args.output.write_bytes(out)
    log.info("write %s: %.3f s", out_format, time.perf_counter() - start)
    log.info("%d vertices, %d faces, %d decoder queries -> %s (peak memory: %.0f MiB)",
             len(mesh.vertices), len(mesh.faces), mesh.num_queries, args.output,
             peak_memory_mib())


def spill_colours(colours: np.ndarray | None, scratch: Path) -> np.ndarray | Path | None:
    """A survey's colours (over ``SPILL_COLOURS_ABOVE`` points) written to a ``.npy`` in
    ``scratch`` (its path returned), so they are not held while the mesh is made; others as
    they are."""
    if colours is None or len(colours) <= SPILL_COLOURS_ABOVE:
        return colours
    path = scratch / "colours.npy"
    np.save(path, colours)
    return path


def info(args: argparse.Namespace) -> None:
    from surfr.model.engine import load_artifacts

    card, _ = load_artifacts(args.artifacts)
    print(json.dumps(card, indent=1))


def serve(args: argparse.Namespace) -> None:
    import uvicorn

    from surfr.api.app import app
    from surfr.api.server import uvicorn_options

    # Forwarded headers only from SURFR_TRUSTED_PROXIES, a deadline on request heads, bounded
    # connections (surfr.api.server).
    uvicorn.run(app, host=args.host, port=args.port,
                **uvicorn_options(app.state.settings))


def worker(args: argparse.Namespace) -> None:
    from surfr.api.worker import run_worker
    from surfr.api.settings import Settings

    logging.getLogger("surfr").setLevel(logging.INFO)
    run_worker(Settings(), burst=args.burst)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``surfr``; returns the exit status (2: bad input, 1: broken model files)."""
    from surfr.model.engine import ModelIntegrityError

    args = build_parser().parse_args(argv)
    logging.basicConfig(format="%(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("surfr").setLevel(
        logging.INFO if getattr(args, "verbose", False) else logging.WARNING)
    command = {"reconstruct": reconstruct, "info": info, "serve": serve,
               "worker": worker}[args.command]
    try:
        command(args)
    except InputError as error:
        print(f"surfr: error: {error}", file=sys.stderr)
        return 2
    except ModelIntegrityError as error:
        print(f"surfr: model artifacts: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
