"""Where training flattens and why: sign accuracy of a run's checkpoints on shapes it trained on
against shapes it never saw.

    python -m training.fit_gap runs/v2/best.pt runs/v3/best.pt ... \
        [--out model_artifacts/training/fit_gap.json] [--png model_artifacts/training/fit_gap.png]

For each checkpoint (x: its samples seen): sign accuracy at ±0.005 and ±0.02 along the true
normal (``training.validation``) on clean scans of the train-cad meshes (shapes the training data
holds, scanned anew), of the val-abc meshes (CAD parts never trained on) and of the fixed
procedural validation shapes (unseen draws of the training families); over all queries, and over
the unambiguous ones: those whose nearest surface is their own sample's (distance to the mesh
within ``CLEAR_TOLERANCE`` of the offset), where the offset's side is surely the truth (on a
part thinner than 2d, or near an edge, s − d·n may lie nearer another face or outside). A gap
between seen and unseen CAD parts that grows while the unseen figure stays flat says the network
is learning the training shapes rather than CAD parts in general: more distinct shapes, not more
steps, is what it needs.

At ±0.02 the unambiguous queries are split by scan coverage (``over_scanned_surface``): those
with a scan point within ``SCANNED_RADIUS``, over surface the scanner saw, and the rest, over
surface no view reached (a bore, a cavity, the far side of a fold), where the sign must come from
the shape's context alone; and each group's errors are traced to its shapes (the share held by
the worst quarter of them).
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from tqdm import tqdm

from training.model import SCANNED_RADIUS, load_checkpoint
from training.samples import DEFAULT_TRAIN_MESHES, DEFAULT_VAL_MESHES
from training.curves import thousands
from training.validation import TorchSDF, ValCloud, build_validation

log = logging.getLogger("surfr.training.fit_gap")

GROUPS: dict[str, str] = {"train_cad": "train-cad meshes (trained on)",
                          "abc": "val-abc meshes (never trained on)",
                          "procedural": "procedural val shapes (unseen draws)"}
FIT_OFFSETS: tuple[float, ...] = (0.005, 0.02)
CLEAR_TOLERANCE = 0.1
"""A query is unambiguous when its distance to the mesh is within this share of its offset."""
COVERAGE_OFFSET = 0.02
"""Unit frame: the offset whose queries are split by scan coverage (``SCANNED_RADIUS``)."""


def unambiguous(cloud: ValCloud) -> np.ndarray:
    """Boolean [Q]: the queries whose distance to the true mesh is their offset (± the
    tolerance), i.e. whose nearest surface is the one they were offset from."""
    import open3d as o3d
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(cloud.mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(cloud.mesh.faces, np.uint32)))
    queries = cloud.normalisation.to_input(cloud.queries).astype(np.float32)
    distance = scene.compute_distance(o3d.core.Tensor(queries)).numpy()
    return np.abs(distance - np.abs(cloud.offset)) < CLEAR_TOLERANCE * np.abs(cloud.offset)


def over_scanned_surface(cloud: ValCloud) -> np.ndarray:
    """Boolean [Q]: the queries with a point of the cloud's scan within ``SCANNED_RADIUS``."""
    scan = cloud.normalisation.to_input(cloud.points)
    distance = cKDTree(scan).query(cloud.normalisation.to_input(cloud.queries))[0]
    return distance <= SCANNED_RADIUS


def coverage_figures(group: str, wrong: list[np.ndarray], scanned: list[np.ndarray]
                     ) -> dict[str, float]:
    """At ``COVERAGE_OFFSET``, over one group's clouds (per cloud: the unambiguous queries'
    errors and scan coverage): accuracy over scanned and unscanned surface, the unscanned
    share of the queries and of the errors, and the share of the errors in the worst quarter
    of the shapes."""
    errors, covered = np.concatenate(wrong), np.concatenate(scanned)
    per_shape = sorted((w.mean() if len(w) else 0.0, w.sum()) for w in wrong)[::-1]
    worst = per_shape[:max(1, len(per_shape) // 4)]
    total = max(int(errors.sum()), 1)
    return {f"scanned_{group}": float(1 - errors[covered].mean()),
            f"unscanned_{group}": float(1 - errors[~covered].mean()) if (~covered).any()
            else float("nan"),
            f"unscanned_queries_{group}": float((~covered).mean()),
            f"unscanned_errors_{group}": float(errors[~covered].sum() / total),
            f"worst_quarter_errors_{group}": float(sum(n for _, n in worst) / total)}


def fit_gap(checkpoints: list[Path], train_meshes: Path, val_meshes: Path) -> list[dict]:
    """One row per checkpoint (sorted by samples seen): samples_seen, sign_<group>_<d> (all
    queries) and clear_<group>_<d> (the unambiguous ones), means over the group's clouds, and
    ``coverage_figures`` per group."""
    clouds = (build_validation(train_meshes, 0, mesh_group="train_cad", procedural=False,
                               noise_levels=(0.0,))
              + build_validation(val_meshes, 0, noise_levels=(0.0,)))
    clear = [unambiguous(cloud) for cloud in clouds]
    # the unambiguous queries at COVERAGE_OFFSET, and which of them lie over scanned surface
    at_coverage = [np.isclose(np.abs(cloud.offset), COVERAGE_OFFSET) & is_clear
                   for cloud, is_clear in zip(clouds, clear)]
    covered: dict[str, list[np.ndarray]] = {}
    for cloud, at in zip(clouds, at_coverage):
        covered.setdefault(cloud.group, []).append(over_scanned_surface(cloud)[at])
    rows = []
    for path in tqdm(checkpoints, desc="checkpoints"):
        model, ckpt = load_checkpoint(path)
        seen = int(ckpt["state"]["samples_seen"])
        hits: dict[str, list[float]] = {}
        wrong: dict[str, list[np.ndarray]] = {}
        for cloud, is_clear, at in zip(clouds, clear, at_coverage):
            correct = (TorchSDF(model, cloud.points)(cloud.queries) > 0) == (cloud.offset > 0)
            wrong.setdefault(cloud.group, []).append(~correct[at])
            for d in FIT_OFFSETS:
                at_d = np.isclose(np.abs(cloud.offset), d)
                hits.setdefault(f"sign_{cloud.group}_{d:g}", []).append(correct[at_d].mean())
                if (at_d & is_clear).any():
                    hits.setdefault(f"clear_{cloud.group}_{d:g}", []).append(
                        correct[at_d & is_clear].mean())
        rows.append({"checkpoint": str(path), "samples_seen": seen,
                     **{key: float(np.mean(v)) for key, v in sorted(hits.items())}})
        for group in wrong:
            rows[-1].update(coverage_figures(group, wrong[group], covered[group]))
    return sorted(rows, key=lambda row: row["samples_seen"])


def card_summary(rows: list[dict]) -> dict:
    """The model card's view of the rows (``export.card --fit-gap``): per checkpoint, the
    unambiguous sign at ``COVERAGE_OFFSET``, over scanned and unscanned surface, and the
    unscanned share of the errors, per group, rounded."""
    keys = [f"clear_{group}_{COVERAGE_OFFSET:g}" for group in GROUPS] + [
        f"{kind}_{group}" for kind in ("scanned", "unscanned", "unscanned_errors")
        for group in GROUPS]
    return {"what": f"training.fit_gap: sign accuracy at ±{COVERAGE_OFFSET:g} along the true "
                    "normal, clean scans; train_cad trained on, abc and procedural never seen; "
                    f"scanned: a scan point within {SCANNED_RADIUS:g} of the query",
            "rows": [{"samples_seen": row["samples_seen"]}
                     | {key: round(row[key], 4) for key in keys if key in row} for row in rows]}


def plot(rows: list[dict], png: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(FIT_OFFSETS) + 1, figsize=(16, 4))
    for ax in axes[1:len(FIT_OFFSETS)]:
        ax.sharey(axes[0])
    seen = [row["samples_seen"] for row in rows]
    for ax, d in zip(axes, FIT_OFFSETS):
        for i, (group, label) in enumerate(GROUPS.items()):
            ax.plot(seen, [row[f"clear_{group}_{d:g}"] for row in rows], "o-", ms=4,
                    color=f"C{i}", label=f"{label}, unambiguous")
            ax.plot(seen, [row[f"sign_{group}_{d:g}"] for row in rows], "o:", ms=3,
                    color=f"C{i}", alpha=0.6, label=f"{label}, all")
        ax.set(xlabel="samples seen", title=f"sign accuracy at ±{d:g}, clean scans")
        ax.xaxis.set_major_formatter(thousands)
    for i, group in enumerate(GROUPS):
        for kind, style in (("scanned", "o-"), ("unscanned", "s--")):
            axes[-1].plot(seen, [row[f"{kind}_{group}"] for row in rows], style, ms=4,
                          color=f"C{i}", label=f"{group}, {kind} surface")
    axes[-1].set(xlabel="samples seen", title=f"unambiguous ±{COVERAGE_OFFSET:g}: a scan point "
                 f"within {SCANNED_RADIUS:g} or not")
    axes[-1].xaxis.set_major_formatter(thousands)
    axes[-1].legend(fontsize=7, loc="center right")
    axes[0].set(ylabel="sign accuracy")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def format_table(rows: list[dict]) -> str:
    keys = [f"{kind}_{group}_{d:g}" for d in FIT_OFFSETS for kind in ("clear", "sign")
            for group in GROUPS]
    keys += [f"{kind}_{group}" for kind in ("scanned", "unscanned", "unscanned_queries",
                                            "unscanned_errors", "worst_quarter_errors")
             for group in GROUPS]
    lines = ["samples  " + " ".join(f"{k:>20}" for k in keys)]
    lines += [f"{row['samples_seen']:>7}  " + " ".join(f"{row[k]:20.3f}" for k in keys)
              for row in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", type=Path, nargs="+")
    parser.add_argument("--train-meshes", type=Path, default=DEFAULT_TRAIN_MESHES)
    parser.add_argument("--val-meshes", type=Path, default=DEFAULT_VAL_MESHES)
    parser.add_argument("--out", type=Path, default=Path("model_artifacts/training/fit_gap.json"))
    parser.add_argument("--png", type=Path, default=Path("model_artifacts/training/fit_gap.png"))
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    missing = [str(p) for p in args.checkpoints if not p.is_file()]
    if missing:
        raise SystemExit(f"no such checkpoint: {', '.join(missing)}")
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = fit_gap(args.checkpoints, args.train_meshes, args.val_meshes)
    print(format_table(rows))
    args.out.write_text(json.dumps(rows, indent=1))
    plot(rows, args.png)
    log.info("wrote %s and %s", args.out, args.png)


if __name__ == "__main__":
    main()
