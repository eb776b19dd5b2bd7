"""Put benchmark figures on the model card without touching the graphs (their hashes stay valid).

    python -m export.card --benchmark bench/results/quality.json
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

CARD = Path(__file__).resolve().parents[1] / "model_artifacts" / "model.json"
FIGURES = ("chamfer_x100", "normal_consistency", "f_score", "seconds")


def benchmark_summary(quality: dict) -> dict:
    """Mean figures per set, variant, method and resolution from a ``bench.quality`` JSON."""
    rows = [{key: row[key] for key in ("set", "variant", "method", "resolution", "shapes",
                                       "failures")}
            | {key: round(row[key], 4) for key in FIGURES if row.get(key) is not None}
            for row in quality["means"]]
    return {"date": quality["meta"]["date"], "machine": quality["meta"]["machine"],
            "metrics": "CD×100, NC, F1@0.01 as ../shared/data/README.md defines them",
            "means": rows}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--benchmark", type=Path, required=True, help="a bench.quality JSON")
    parser.add_argument("--card", type=Path, default=CARD)
    args = parser.parse_args(argv)
    card = json.loads(args.card.read_text())
    card["benchmark"] = benchmark_summary(json.loads(args.benchmark.read_text()))
    args.card.write_text(json.dumps(card, indent=1))


if __name__ == "__main__":
    main()
