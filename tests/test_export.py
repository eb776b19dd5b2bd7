"""The ONNX split: the shipped graphs match the shipped checkpoint, and the export command works."""
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
import onnxruntime as ort  # noqa: E402
import trimesh  # noqa: E402

from export.__main__ import OPSET, example_inputs, export_graphs, load_checkpoint, sha256  # noqa: E402
from export.wrappers import decoder_input_names, encoder_output_names  # noqa: E402
from service.features import InCellKNN, Normalisation  # noqa: E402
from training.scanner import scan  # noqa: E402

ARTIFACTS = Path(__file__).resolve().parents[1] / "model_artifacts"
CHECKPOINT = ARTIFACTS / "training" / "checkpoint.pt"


@pytest.fixture(scope="module")
def model():
    return load_checkpoint(CHECKPOINT)[0]


def scanned_torus(num_points=5000, seed=0):
    """A time-of-flight scan of a torus with 1% noise, in the model frame."""
    mesh = trimesh.creation.torus(0.35, 0.12)
    rng = np.random.default_rng(seed)
    cloud = scan(mesh, 8, 0.01, rng)
    cloud = cloud[rng.choice(len(cloud), min(num_points, len(cloud)), replace=False)]
    points = Normalisation.fit(cloud).to_model(cloud)
    queries = (points[rng.integers(0, len(points), 3000)] +
               rng.normal(0, 0.03, (3000, 3))).astype(np.float32)
    return points, queries, InCellKNN(points).query(queries)


def ort_sdf(folder: Path, scales, points, queries, neighbours):
    encoder = ort.InferenceSession(str(folder / "encoder.onnx"), providers=["CPUExecutionProvider"])
    decoder = ort.InferenceSession(str(folder / "decoder.onnx"), providers=["CPUExecutionProvider"])
    features = encoder.run(None, {"points": points})
    knn = [a for n in neighbours for a in (n.index, n.weight)]
    return decoder.run(None, dict(zip(decoder_input_names(scales), [queries, points, *features, *knn])))


def torch_sdf(model, points, queries, neighbours):
    with torch.no_grad():
        sdf, logit, _ = model(torch.from_numpy(points)[None], torch.from_numpy(queries)[None],
                              [torch.from_numpy(n.index)[None] for n in neighbours],
                              [torch.from_numpy(n.weight)[None] for n in neighbours])
    return sdf[0].numpy(), logit[0].numpy()


@pytest.mark.parametrize("cloud", ["random", "scanned_torus"])
def test_shipped_graphs_match_the_checkpoint(model, cloud):
    points, queries, neighbours = (example_inputs(model, 4000, 3000, seed=7) if cloud == "random"
                                   else scanned_torus())
    sdf, logit = ort_sdf(ARTIFACTS, model.cfg.scales, points, queries, neighbours)
    ref_sdf, ref_logit = torch_sdf(model, points, queries, neighbours)
    assert np.abs(sdf - ref_sdf).max() <= 1e-4
    assert np.array_equal(sdf > 0, ref_sdf > 0)
    assert np.array_equal(logit >= 0, ref_logit >= 0)


def test_model_card_hashes_match_the_shipped_graphs():
    card = json.loads((ARTIFACTS / "model.json").read_text())
    for graph in card["graphs"].values():
        assert sha256(ARTIFACTS / graph["file"]) == graph["sha256"]


def test_export_writes_single_file_folded_graphs_with_dynamic_sizes(model, tmp_path):
    paths = export_graphs(model, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["decoder.onnx", "encoder.onnx"]
    for path in paths.values():
        graph = onnx.load(path)
        assert graph.opset_import[0].version >= OPSET
        assert not any(n.op_type == "BatchNormalization" for n in graph.graph.node)
        assert all(not t.HasField("data_location") or t.data_location == 0
                   for t in graph.graph.initializer)
    encoder = onnx.load(paths["encoder"])
    assert [o.name for o in encoder.graph.output] == encoder_output_names(model.cfg.scales)
    # dynamic P and Q: a different size than the export example runs and matches torch.
    points, queries, neighbours = example_inputs(model, 777, 123, seed=3)
    sdf, _ = ort_sdf(tmp_path, model.cfg.scales, points, queries, neighbours)
    ref_sdf, _ = torch_sdf(model, points, queries, neighbours)
    assert np.abs(sdf - ref_sdf).max() <= 1e-4
