"""The rules of meshing — lines of sight (``surfr.mesh.sight``: ``seen_empty``,
``hidden_cavities``), the surface level (``surfr.mesh.surface_level``) and the dense clouds' plane projection
(``surfr.prepare.denoise``) — against their settings, on held-apart validation shapes, not the test
sets.

    python -m bench.visibility [--settings 27/1/0,4/1/0,6/1/0,9/1/0,4/0.2/0,6/0.2/0,9/0.2/0,6/0.2/1]
                               [--resolution 128] [--groups abc,procedural]
                               [--scans clean,noisy,sparse,dense,max]

Shapes: ``training.validation``'s (the val-abc meshes and its fixed procedural organic, genus,
thin, narrow-gap and sheet shapes, drawn with the validation seed), each scanned with the
benchmark's scanner: *clean* (10 views), *noisy* (10 views, σ 0.01) and *sparse* (5 views,
σ 0.01, at most 3,000 points) by default, and on request *dense* (30 views, σ 0.01, at most
50,000) and *max* (10 views, σ 0.05), the dev sets' other set-ups. Each cloud is encoded once
by the shipped graphs (``Engine``) and meshed at every setting
``min_open_directions/max_far_cut/fill_hidden_cavities[/mesh_surface_level[/project_dense_clouds]]``
(``MeshOptions`` and ``PrepareOptions`` fields)
(a threshold above 26 turns the web rule off, a far-cut share of 1 its guard, 0 the cavity rule,
a fourth field 0 the surface level, a fifth 0 the projection; both are on when left out), or at
each ``--overrides`` setting: ``;``-separated sets of ``field=value,...`` of other
``MeshOptions`` fields, each on the default setting (e.g.
``open_space_spacings=0;open_space_spacings=3``); the
cloud is encoded once per projection setting, and the decoder's values are reused between the
other settings through the cloud's value cache, which those rules do not touch. Prints mean CD×100 /
NC per group and scan, writes ``bench/results/visibility.json``.
"""
from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from training.metrics import Scores, SurfaceSamples, score_mesh
from bench.testsets import RESULTS
from surfr.model.engine import Engine
from surfr.options import DEFAULT_MESH, DEFAULT_PREPARE
from surfr.errors import NoSurfaceError
from training.samples import DEFAULT_VAL_MESHES
from training.scanner import scan
from training.validation import VALIDATION_SEED, validation_shapes

SCANS = {"clean": (10, 0.0, 8000), "noisy": (10, 0.01, 8000), "sparse": (5, 0.01, 3000),
         "dense": (30, 0.01, 50000), "max": (10, 0.05, 8000)}
"""Scan set-ups: views, noise σ (unit frame), most points kept."""


def parse_setting(text: str) -> tuple[int, float, bool, bool, bool]:
    """``t/f/c``, ``t/f/c/l`` or ``t/f/c/l/p`` as (min_open_directions, max_far_cut,
    fill_hidden_cavities, mesh_surface_level, project_dense_clouds); the last two are on when
    left out."""
    fields = text.split("/")
    if len(fields) not in (3, 4, 5):
        raise SystemExit(f"a setting is t/f/c, t/f/c/l or t/f/c/l/p, got {text!r}")
    switches = [bool(int(f)) for f in fields[3:]] + [True] * (5 - len(fields))
    return int(fields[0]), float(fields[1]), bool(int(fields[2])), *switches


def label(setting: tuple) -> str:
    return "%d/%g/%d/%d/%d" % setting[:5] + "".join(f" {k}={v}" for k, v in setting[5:])


def parse_overrides(text: str) -> list[tuple]:
    """``--overrides``: settings of the default thresholds with ``MeshOptions`` fields set."""
    settings = []
    for item in filter(None, text.split(";")):
        fields = []
        for pair in item.split(","):
            name, _, value = pair.partition("=")
            default = getattr(DEFAULT_MESH, name.strip())
            fields.append((name.strip(), bool(int(value)) if isinstance(default, bool)
                           else type(default)(value)))
        settings.append((DEFAULT_MESH.min_open_directions, DEFAULT_MESH.max_far_cut,
                         DEFAULT_MESH.fill_hidden_cavities, True, True, *fields))
    return settings


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--settings",
                        default="27/1/0,4/1/0,6/1/0,9/1/0,4/0.2/0,6/0.2/0,9/0.2/0,6/0.2/1",
                        help="min_open_directions/max_far_cut/fill_hidden_cavities[/level[/projection]]")
    parser.add_argument("--overrides", default="",
                        help="';'-separated field=value,... sets of MeshOptions (replace --settings)")
    parser.add_argument("--resolution", type=int, default=128)
    parser.add_argument("--groups", default="abc,procedural")
    parser.add_argument("--scans", default="clean,noisy,sparse", help=f"of {', '.join(SCANS)}")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=RESULTS / "visibility.json")
    args = parser.parse_args(argv)
    settings = (parse_overrides(args.overrides) if args.overrides else
                [parse_setting(text) for text in args.settings.split(",")])
    scans = {name: SCANS[name] for name in args.scans.split(",")}
    groups = args.groups.split(",")
    engines = {projection: Engine(threads=args.threads,
                                  prepare=DEFAULT_PREPARE.replace(project_dense_clouds=projection))
               for projection in sorted({setting[4] for setting in settings})}
    rng = np.random.default_rng(VALIDATION_SEED + 7)
    shapes = [s for s in validation_shapes(DEFAULT_VAL_MESHES, procedural="procedural" in groups)
              if s[1] in groups]
    rows = []
    for name, group, mesh in tqdm(shapes, desc="shapes"):
        truth = SurfaceSamples.from_trimesh(mesh)
        for scan_name, (views, noise, most) in scans.items():
            cloud = scan(mesh, views, noise, rng)
            if len(cloud) > most:
                cloud = cloud[rng.choice(len(cloud), most, replace=False)]
            encodings = {}
            for projection, engine in engines.items():
                encodings[projection] = engine.encode(cloud)
            for setting in settings:
                meshing = DEFAULT_MESH.replace(
                    min_open_directions=setting[0], max_far_cut=setting[1],
                    fill_hidden_cavities=setting[2], mesh_surface_level=setting[3],
                    **dict(setting[5:]))
                encoding = encodings[setting[4]]
                try:
                    result = engines[setting[4]].mesh(encoding, args.resolution, meshing=meshing)
                    scores = score_mesh(result.vertices, result.faces, truth)
                except NoSurfaceError as error:
                    scores = Scores.failed_because(str(error))
                rows.append({"shape": name, "group": group, "scan": scan_name,
                             "points": len(cloud), "setting": label(setting),
                             "chamfer_x100": scores.chamfer_x100,
                             "normal_consistency": scores.normal_consistency,
                             "failure": scores.failure})
    table = defaultdict(list)
    for row in rows:
        table[(row["setting"], row["group"], row["scan"])].append(row)
    columns = [(g, s) for g in groups for s in scans]
    print("setting    " + "  ".join(f"{g}/{s:<8}" for g, s in columns) + "  (CD×100 / NC)")
    means = []
    for setting in map(label, settings):
        cells = []
        for group, scan_name in columns:
            picked = table[(setting, group, scan_name)]
            ok = [r for r in picked if r["failure"] is None]
            cd = float(np.mean([r["chamfer_x100"] for r in ok])) if ok else float("nan")
            nc = float(np.mean([r["normal_consistency"] for r in ok])) if ok else float("nan")
            means.append({"setting": setting, "group": group, "scan": scan_name,
                          "chamfer_x100": cd, "normal_consistency": nc,
                          "failures": len(picked) - len(ok), "clouds": len(picked)})
            cells.append(f"{cd:6.3f}/{nc:.3f}" + (f" ({len(picked) - len(ok)}F)"
                                                   if len(ok) < len(picked) else ""))
        print(f"{setting:>9}  " + "  ".join(f"{c:<16}" for c in cells))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"resolution": args.resolution, "means": means,
                                    "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
