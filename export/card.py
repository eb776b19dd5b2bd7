"""The model card ``model.json``: this module is its one writer.

``python -m export`` writes it with the graphs (``write_model_card``), ``python -m
export.quantize`` records the int8 graphs on it (``record_graph``), and

    python -m export.card --benchmark bench/results/quality.json bench/results/quality_abc.json

puts benchmark figures (the rows of every run given) on it without touching the graphs (their hashes stay valid);
``--fit-gap model_artifacts/training/fit_gap.json`` puts ``training.fit_gap``'s table there too:
where training flattens and why, checkpoint by checkpoint; ``--scenes`` the rows of
``bench.scenes`` runs (each with its tile grid's shift).
"""
from __future__ import annotations

import argparse
import datetime
import hashlib
import json
from pathlib import Path

from surfr.model.artifacts import CARD_FILE
from surfr.core.features import MODEL_EXTENT

CARD = Path(__file__).resolve().parents[1] / "model_artifacts" / CARD_FILE
FIGURES = ("chamfer_x100", "normal_consistency", "f_score", "seconds")


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def graph_entry(path: Path) -> dict:
    """What the card records of a graph: its file name (beside the card) and sha256."""
    return {"file": Path(path).name, "sha256": sha256(path)}


VALIDATION_SET = ("training.validation: val-abc + fixed procedural shapes, clean and σ 0.01 "
                  "scans; sign accuracy at ±d along the true normal, mesh CD×100 at 64")


def checkpoint_validation(ckpt: dict) -> dict | None:
    """The validation figures of the exported weights: the checkpoint's own (``best``, as
    ``training.train`` stores them), else the last validation row of the training log."""
    state = ckpt.get("state", {})
    best = state.get("best")
    if best and best.get("samples_seen") == state.get("samples_seen"):
        return {"set": VALIDATION_SET, **best}
    log_path = ckpt.get("log_path")
    if log_path is None or not Path(log_path).exists():
        return None
    rows = [json.loads(line) for line in Path(log_path).read_text().splitlines()]
    rows = [r for r in rows if "val_mesh_cd" in r]
    return {"set": VALIDATION_SET, **rows[-1]} if rows else None


def portable_config(config: dict | None) -> dict | None:
    """The training configuration as the card publishes it: the validation meshes by their data
    set's name (the folder's), not by a path of the machine that trained the model."""
    if not config or not config.get("val_meshes"):
        return config
    return {**config, "val_meshes": Path(config["val_meshes"]).name}


def write_model_card(out: Path, architecture: dict, parameters: int, ckpt: dict,
                     paths: dict[str, Path], opset: int, extra: dict | None = None) -> Path:
    """model.json: what the graphs are (the architecture holds the scales and K the engine
    reads), how they were trained, and their sha256 hashes."""
    state = ckpt.get("state", {})
    card = {
        "name": "surfr",
        "version": f"{datetime.date.today():%Y.%m.%d}-{state.get('samples_seen', 0)}",
        "architecture": architecture,
        "parameters": parameters,
        "normalisation": {"centre": "bounding-box centre", "largest_side": MODEL_EXTENT},
        "sdf_sign": "negative inside",
        "opset": opset,
        "training": {"samples_seen": state.get("samples_seen"),
                     "minutes": round(state.get("elapsed_s", 0.0) / 60, 1),
                     "config": portable_config(ckpt.get("train_config"))},
        "graphs": {name: graph_entry(path) for name, path in paths.items()},
    }
    card["validation"] = checkpoint_validation(ckpt)
    card.update(extra or {})
    path = Path(out) / CARD_FILE
    path.write_text(json.dumps(card, indent=1))
    return path


def record_graph(card_path: Path, name: str, graph: Path) -> None:
    """Add (or replace) graph ``name`` on the card at ``card_path``."""
    card = json.loads(Path(card_path).read_text())
    card["graphs"][name] = graph_entry(graph)
    Path(card_path).write_text(json.dumps(card, indent=1))


def benchmark_summary(*runs: dict) -> dict:
    """Mean figures per set, variant, method and resolution from one or more ``bench.quality``
    JSONs (e.g. the famous and the abc runs), dated by the latest run; a row that an earlier
    run already gave (the same set, variant, method and resolution) is left out."""
    rows, seen = [], set()
    for quality in runs:
        for row in quality["means"]:
            name = (row["set"], row["variant"], row["method"], row["resolution"])
            if name in seen:
                continue
            seen.add(name)
            rows.append({key: row[key] for key in ("set", "variant", "method", "resolution",
                                                   "shapes", "failures")}
                        | {key: round(row[key], 4) for key in FIGURES if row.get(key) is not None})
    latest = max(runs, key=lambda quality: quality["meta"]["date"])
    return {"date": latest["meta"]["date"], "machine": latest["meta"]["machine"],
            "metrics": "CD×100, NC, F1@0.01 as the benchmark data set's README defines them "
                       "(training.metrics)",
            "means": rows}


SCENE_FIGURES = ("accuracy_cm", "completeness_cm", "f_score@2cm", "f_score@5cm", "seconds",
                 "peak_mb")


def scene_summary(*runs: dict) -> dict:
    """The rows of one or more ``bench.scenes`` JSONs, each with its run's tile grid shift,
    dated by the latest run."""
    rows = [{"scene": row["scene"], "method": row["method"], "points": row["points"],
             "voxel_cm": row.get("voxel_cm"),
             "grid_shift": run["settings"].get("surfr_grid_shift", [0.0, 0.0, 0.0])}
            | {key: round(row[key], 4) for key in SCENE_FIGURES if row.get(key) is not None}
            for run in runs for row in run["rows"]]
    latest = max(runs, key=lambda run: run["date"])
    return {"date": latest["date"], "machine": latest["machine"],
            "metrics": "accuracy and completeness in cm, F-scores at 2 and 5 cm against the "
                       "true surfaces (training.scene_metrics)", "rows": rows}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--benchmark", type=Path, nargs="+",
                        help="bench.quality JSONs (their rows are kept side by side)")
    parser.add_argument("--fit-gap", type=Path, help="training.fit_gap's JSON")
    parser.add_argument("--scenes", type=Path, nargs="+", help="bench.scenes JSONs")
    parser.add_argument("--card", type=Path, default=CARD)
    args = parser.parse_args(argv)
    if not (args.benchmark or args.fit_gap or args.scenes):
        parser.error("give --benchmark, --fit-gap, --scenes or several")
    card = json.loads(args.card.read_text())
    if args.benchmark:
        card["benchmark"] = benchmark_summary(*(json.loads(path.read_text())
                                                for path in args.benchmark))
    if args.scenes:
        card["scene_benchmark"] = scene_summary(*(json.loads(path.read_text())
                                                  for path in args.scenes))
    if args.fit_gap:
        from training.fit_gap import card_summary  # torch: only where the card gets one
        card["fit_gap"] = card_summary(json.loads(args.fit_gap.read_text()))
    args.card.write_text(json.dumps(card, indent=1))


if __name__ == "__main__":
    main()
