"""onnxruntime sessions as the engine runs them, and the decoder's per-cloud inputs."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import onnxruntime as ort

from surfr.core import contract
from surfr.model.artifacts import (NETWORKS, ModelIntegrityError, check_graph_interface,
                                   network_graph)

if TYPE_CHECKING:
    from surfr.model.encoding import Encoding


def session_options(intra_op_threads: int) -> ort.SessionOptions:
    """onnxruntime options of the engine's sessions, with ``intra_op_threads`` (0: all cores)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = intra_op_threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3  # the encoder's harmless shape-inference warning
    # Idle pool threads sleep instead of spinning: with the cores shared (training, other
    # requests) spinning threads take time from working ones (faster decoding on a loaded
    # machine; docs/results.md, "Speed").
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


def cloud_feed(encoding: Encoding, scales: tuple[int, ...]) -> dict[str, np.ndarray]:
    """The decoder graph's inputs that depend on the cloud alone (every batch shares them)."""
    feed = {contract.POINTS: encoding.points}
    for i, s in enumerate(scales):
        feed[contract.point_features(s)] = encoding.point_features[i]
        feed[contract.cell_rows(s)] = encoding.cell_rows[i]
        feed[contract.cell_features(s)] = encoding.cell_features[i]
        feed[contract.cell_projections(s)] = encoding.cell_projections[i]
    return feed


@dataclass
class NetworkSessions:
    """The encoder, cells and decoder sessions of one of the model's networks."""

    encoder: ort.InferenceSession
    cells: ort.InferenceSession
    decoder: ort.InferenceSession


def network_graph_names(encoder: str, decoder: str) -> dict[str, tuple[str, str, str]]:
    """Per network, the card names of its encoder, cells and decoder graphs, given the object
    network's encoder and decoder (the precision's)."""
    return {network: tuple(network_graph(name, network) for name in (encoder, "cells", decoder))
            for network in NETWORKS}


def load_networks(graphs: dict[str, bytes], names: dict[str, tuple[str, str, str]],
                  threads: int | None, scales: tuple[int, ...]) -> dict[str, NetworkSessions]:
    """Sessions for every network whose three graphs ``graphs`` holds (the object network's
    always); the encoder and decoder single-threaded (the engine runs chunks side by side), the
    cells graph on ``threads`` (None: all cores). ModelIntegrityError when onnxruntime cannot
    load one, a network has only some of its graphs or one's interface is not the contract's."""
    per_worker, whole = session_options(1), session_options(threads or 0)
    networks = {}
    for network, roles in names.items():
        present = [name in graphs for name in roles]
        if not any(present):
            continue
        if not all(present):
            raise ModelIntegrityError(f"the model card lists only some of the {network} "
                                      f"network's graphs {roles}: re-export the model")
        try:
            sessions = [ort.InferenceSession(graphs[name], options,
                                             providers=["CPUExecutionProvider"])
                        for name, options in zip(roles, (per_worker, whole, per_worker))]
        except Exception as error:  # onnxruntime raises its own untyped failures
            raise ModelIntegrityError(f"onnxruntime cannot load the graphs: {error}") from error
        for role, session in zip(("encoder", "cells", "decoder"), sessions):
            check_graph_interface(role, [i.name for i in session.get_inputs()],
                                  [o.name for o in session.get_outputs()], scales)
        networks[network] = NetworkSessions(*sessions)
    return networks
