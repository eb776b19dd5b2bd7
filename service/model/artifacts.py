"""Loading the model artifacts: the model card, the graphs' bytes checked against its hashes,
and the model contract (scales, K) read from the card with no fallback values."""
from __future__ import annotations

import hashlib
import importlib.resources
import json
import os
from dataclasses import dataclass
from importlib.resources.abc import Traversable
from pathlib import Path

from surfr.core import contract

CARD_FILE = "model.json"
EXPORT_HINT = ("python -m export --checkpoint model_artifacts/training/checkpoint.pt "
               "--out model_artifacts")

NETWORKS = ("object", "tile")
"""The network's two contexts: a whole object in one cube, and a tile of a scene (a low-rank
tile context on the shared weights, ``training.tile_context``). A card whose model has no tile
context lists no tile graphs, and its tiles run the object graphs."""
TILE_PREFIX = "tile_"
"""Card names and files of the tile context's graphs: the object graph's with this prefix."""


def network_graph(name: str, network: str) -> str:
    """The card name of graph ``name`` (an object graph's card name) in ``network``."""
    if network not in NETWORKS:
        raise ValueError(f"network must be one of {NETWORKS}, got {network!r}")
    return name if network == "object" else TILE_PREFIX + name


PRECISION_GRAPHS = {"fp32": {"encoder": "encoder", "decoder": "decoder"},
                    "int8": {"encoder": "encoder_int8", "decoder": "decoder_int8"}}
"""The model card's encoder and decoder graphs for each precision (int8: ``python -m
export.quantize``); the cells graph is float32 at both."""

DEFAULT_PRECISION = "int8"
"""What the engine, the CLI and the server run unless told otherwise; chosen by measurement with
each new model (int8 only if it moves famous@128 CD by at most 0.05 on every variant;
docs/results.md, "int8 and fp32"). fp32 stays one option away (``--precision fp32``,
``SURFR_PRECISION=fp32``); its values do not depend on their batch-mates (int8 quantises
activations per graph run)."""


class ModelIntegrityError(RuntimeError):
    """The model artifacts are missing, unreadable, or differ from what the model card records."""


@dataclass(frozen=True)
class ModelContract:
    """What the graphs were exported for: the scales and K of ``surfr.core.contract``'s names."""

    scales: tuple[int, ...]
    k: int


def default_artifacts() -> Traversable:
    """The graphs shipped as package data (``model_artifacts``)."""
    return importlib.resources.files("surfr.model_artifacts")


def model_contract(card: dict) -> ModelContract:
    """The card's scales and K; ModelIntegrityError when it does not record them."""
    try:
        scales = tuple(int(s) for s in card["architecture"]["scales"])
        k = int(card["architecture"]["k"])
    except (KeyError, TypeError, ValueError) as error:
        raise ModelIntegrityError(f"the model card records no scales and k ({error}): "
                                  f"re-export the model ({EXPORT_HINT})") from error
    if not scales or k < 1:
        raise ModelIntegrityError(f"the model card's scales {scales} or k {k} are not usable")
    return ModelContract(scales=scales, k=k)


def check_graph_interface(role: str, inputs: list[str], outputs: list[str],
                          scales: tuple[int, ...]) -> None:
    """ModelIntegrityError unless graph ``role`` ("encoder", "cells", "decoder") has the input
    and output names ``surfr.core.contract`` gives for ``scales``."""
    expected_in = contract.GRAPH_INPUTS[role](scales)
    expected_out = contract.GRAPH_OUTPUTS[role](scales)
    if set(inputs) != set(expected_in) or set(outputs) != set(expected_out):
        raise ModelIntegrityError(
            f"the {role} graph's inputs {sorted(inputs)} and outputs {sorted(outputs)} do not "
            f"match the model contract for scales {scales}: re-export the model ({EXPORT_HINT})")


def load_artifacts(artifacts: str | os.PathLike | Traversable | None = None,
                   names: tuple[str, ...] = ("encoder", "cells", "decoder"),
                   optional: tuple[str, ...] = ()) -> tuple[dict, dict[str, bytes]]:
    """The model card and the bytes of the graphs it names ``names`` (and those of ``optional``
    it lists), after checking each sha256 against the card.

    Raises ModelIntegrityError when the card lacks a graph, a file is missing or a hash differs.
    """
    if artifacts is None:
        root = default_artifacts()
    elif isinstance(artifacts, (str, os.PathLike)):
        root = Path(artifacts)  # a folder named by the caller, e.g. a candidate export
    else:
        root = artifacts
    card_file = root / CARD_FILE
    if not card_file.is_file():
        raise ModelIntegrityError(f"no model card at {card_file}: export the model first "
                                  f"({EXPORT_HINT})")
    try:
        card = json.loads(card_file.read_text())
        listed = card["graphs"]
        missing = [name for name in names if name not in listed]
        graphs_on_card = {name: listed[name] for name in (*names, *optional) if name in listed}
    except (ValueError, KeyError, TypeError) as error:
        raise ModelIntegrityError(f"unreadable model card {card_file}: {error}") from error
    if missing:
        raise ModelIntegrityError(
            f"the model card {card_file} lists no {', '.join(missing)} graph: export it first "
            f"({EXPORT_HINT}; python -m export.quantize makes the int8 graphs)")
    graphs = {}
    for name, entry in graphs_on_card.items():
        graph_file = root / entry["file"]
        if not graph_file.is_file():
            raise ModelIntegrityError(f"the {name} graph {graph_file} is missing")
        data = graph_file.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        if digest != entry["sha256"]:
            raise ModelIntegrityError(
                f"the {name} graph {graph_file} has sha256 {digest}, but the model card records "
                f"{entry['sha256']}: the file is corrupt or was replaced; reinstall or re-export "
                "the model artifacts")
        graphs[name] = data
    return card, graphs
