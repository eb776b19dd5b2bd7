"""onnxruntime sessions as the engine runs them, and the decoder's per-cloud inputs."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import onnxruntime as ort

from surfr.core import contract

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
