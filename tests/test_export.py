"""The ONNX split: the shipped graphs match the shipped checkpoint (through the engine's own
encode, per-cell max and decode), the exact algebra is exact, and the export command works."""
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
import onnxruntime as ort  # noqa: E402
import trimesh  # noqa: E402

from export.__main__ import (GRAPH_FILES, OPSET, decoder_feed, example_inputs,  # noqa: E402
                             export_graphs, load_checkpoint, network_contexts)
from export.card import sha256  # noqa: E402
from export.wrappers import DecoderGraph, fold_batchnorm  # noqa: E402
from surfr.core import contract  # noqa: E402
from surfr.options import DEFAULT_MESH  # noqa: E402
from surfr.model.encoding import CellMaxima  # noqa: E402
from surfr.core.features import Normalisation, cell_ids  # noqa: E402
from surfr.timing import StageTimer  # noqa: E402
from surfr.model.engine import Engine  # noqa: E402
from surfr.core.features import InCellKNN  # noqa: E402
from training.model import cell_max  # noqa: E402
from training.scanner import scan  # noqa: E402

ARTIFACTS = Path(__file__).resolve().parents[1] / "model_artifacts"
CHECKPOINT = ARTIFACTS / "training" / "checkpoint.pt"


@pytest.fixture(scope="module")
def model():
    """The shipped checkpoint's object network (the object graphs are exported from it)."""
    return network_contexts(load_checkpoint(CHECKPOINT)[0])["object"]


def scanned_torus(num_points=5000, seed=0) -> tuple[np.ndarray, np.ndarray]:
    """A time-of-flight scan of a torus with 1% noise and queries near it (input frame)."""
    mesh = trimesh.creation.torus(0.35, 0.12)
    rng = np.random.default_rng(seed)
    cloud = scan(mesh, 8, 0.01, rng)
    cloud = cloud[rng.choice(len(cloud), min(num_points, len(cloud)), replace=False)]
    queries = cloud[rng.integers(0, len(cloud), 3000)] + rng.normal(0, 0.017, (3000, 3))
    return cloud, queries


def torch_sdf(model, points, queries):
    """The checkpoint's own forward pass (model frame), with the serving kNN."""
    neighbours = InCellKNN(points, k=model.cfg.k, scales=model.cfg.scales).query(queries)
    with torch.no_grad():
        sdf, logit, _ = model(torch.from_numpy(points)[None], torch.from_numpy(queries)[None],
                              [torch.from_numpy(n.index)[None] for n in neighbours],
                              [torch.from_numpy(n.weight)[None] for n in neighbours])
    return sdf[0].numpy(), logit[0].numpy()


@pytest.mark.parametrize("cloud", ["random", "scanned_torus"])
def test_shipped_graphs_match_the_checkpoint(model, cloud, monkeypatch):
    """The engine (chunked encoder graph, per-cell max in numpy, cells graph, decoder graph) on
    the shipped artifacts against PyTorch: max |Δsdf| ≤ 1e-4, no sign flips. The decoder's own
    SDF: without the cloud's surface level, which ``Engine.sdf`` subtracts."""
    if cloud == "random":
        points, queries, _ = example_inputs(model, 4000, 3000, seed=7)
    else:
        points, queries = scanned_torus()
    engine = Engine(threads=2, precision="fp32")  # the checkpoint's own arithmetic
    encoding = engine.encode(points)
    model_queries = encoding.normalisation.to_model(queries)
    # outside the model cube the engine answers a distance bound, not the network
    model_queries = model_queries[np.abs(model_queries).max(axis=1) <= 1.0]
    assert len(model_queries) > 1000
    zero_level = DEFAULT_MESH.replace(mesh_surface_level=False)
    sdf = (engine.sdf(encoding, encoding.normalisation.to_input(model_queries),
                      meshing=zero_level) * encoding.normalisation.scale)
    ref_sdf, ref_logit = torch_sdf(model, encoding.points, model_queries)
    ref_sdf = contract.served_sdf(ref_sdf, ref_logit)  # the field Engine.sdf answers
    assert np.abs(sdf - ref_sdf).max() <= 1e-4
    assert np.array_equal(sdf > 0, ref_sdf > 0)


def test_shipped_tile_graphs_match_the_checkpoints_tile_context():
    """The shipped tile graphs are the checkpoint's tile context (shared weights plus its
    deltas, its norms), through the engine: max |Δsdf| ≤ 1e-4, no sign flips; and they are not
    the object graphs."""
    tile = network_contexts(load_checkpoint(CHECKPOINT)[0])["tile"]
    engine = Engine(threads=2, precision="fp32")
    assert engine.tile_network == "tile"
    points, queries, _ = example_inputs(tile, 4000, 3000, seed=7)
    frame = Normalisation(centre=np.zeros(3), scale=1.0)
    answers = {}
    for network in ("tile", "object"):
        encoding = engine.encode_model_points(points, frame, network=network)
        timer = StageTimer()
        answers[network] = engine.model_sdf(encoding, queries, timer,
                                            engine.lazy_knn(encoding, timer))
        if network == "tile":  # the engine keeps the points in its own order
            reference = contract.served_sdf(*torch_sdf(tile, encoding.points, queries))
    assert np.abs(answers["tile"] - reference).max() <= 1e-4
    assert np.array_equal(answers["tile"] > 0, reference > 0)
    assert np.abs(answers["tile"] - answers["object"]).max() > 1e-2


def test_decoder_algebra_is_exact_in_torch(model):
    """The fused projections and gathered cell projections give the checkpoint's decode (in
    torch, before any export), sign logits included."""
    folded = fold_batchnorm(model)
    points, queries, neighbours = example_inputs(model, 1500, 800, seed=5)
    with torch.no_grad():
        sdf, logit = DecoderGraph(folded)(*decoder_feed(model, folded, points, queries,
                                                        neighbours))
    ref_sdf, ref_logit = torch_sdf(model, points, queries)
    assert np.abs(sdf.numpy() - ref_sdf).max() <= 1e-5
    assert np.array_equal(logit.numpy() >= 0, ref_logit >= 0)


def test_cell_max_outside_the_graph_equals_the_models(model):
    """``CellMaxima`` (sort + a max per cell, chunk by chunk) equals training's scatter max."""
    rng = np.random.default_rng(2)
    points = rng.uniform(-0.9, 0.9, (3000, 3)).astype(np.float32)
    features = np.maximum(rng.normal(size=(3000, 16)), 0).astype(np.float32)
    for s in model.cfg.scales:
        ids = cell_ids(points, s)
        maxima = CellMaxima(s, 16)
        for begin in range(0, 3000, 700):
            maxima.add(ids[begin:begin + 700], features[begin:begin + 700])
        rows, compact = maxima.compact()
        reference = cell_max(torch.from_numpy(features), torch.from_numpy(ids), s ** 3).numpy()
        np.testing.assert_array_equal(compact[rows], reference)
        assert (rows > 0).sum() == len(np.unique(ids)) == len(compact) - 1


def test_model_card_hashes_match_the_shipped_graphs():
    card = json.loads((ARTIFACTS / "model.json").read_text())
    assert set(GRAPH_FILES) <= set(card["graphs"])
    for graph in card["graphs"].values():
        assert sha256(ARTIFACTS / graph["file"]) == graph["sha256"]


def test_export_writes_single_file_folded_graphs_with_dynamic_sizes(model, tmp_path):
    paths = export_graphs(model, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(GRAPH_FILES.values())
    scales = model.cfg.scales
    for role, path in paths.items():
        graph = onnx.load(path)
        assert graph.opset_import[0].version >= OPSET
        assert not any(n.op_type == "BatchNormalization" for n in graph.graph.node)
        assert not any(n.op_type == "ScatterElements" for n in graph.graph.node)
        assert all(not t.HasField("data_location") or t.data_location == 0
                   for t in graph.graph.initializer)
        assert [i.name for i in graph.graph.input] == contract.GRAPH_INPUTS[role](scales)
        assert [o.name for o in graph.graph.output] == contract.GRAPH_OUTPUTS[role](scales)
    # Dynamic P, Q and cell counts: another size than the export example runs and matches torch.
    folded = fold_batchnorm(model)
    points, queries, neighbours = example_inputs(model, 777, 123, seed=3)
    feed = decoder_feed(model, folded, points, queries, neighbours)
    decoder = ort.InferenceSession(str(paths["decoder"]), providers=["CPUExecutionProvider"])
    sdf = decoder.run([contract.SDF], {name: t.numpy() for name, t in
                                       zip(contract.decoder_inputs(scales), feed)})[0]
    ref_sdf, _ = torch_sdf(model, points, queries)
    assert np.abs(sdf - ref_sdf).max() <= 1e-4


def test_card_benchmark_keeps_the_rows_of_every_run(tmp_path):
    """``python -m export.card --benchmark A B A`` puts both runs' rows on the card once each,
    dated by the later run, and leaves the graphs' entries alone."""
    from export.card import main as card_main

    def run(date: str, set_name: str, cd: float) -> dict:
        return {"meta": {"date": date, "machine": {"cpus": 2}},
                "means": [{"set": set_name, "variant": "no-noise", "method": "surfr-int8",
                           "resolution": 128, "shapes": 3, "failures": 0, "chamfer_x100": cd,
                           "normal_consistency": 0.9, "f_score": 0.8, "seconds": 1.23456}]}
    card = tmp_path / "model.json"
    card.write_text(json.dumps({"version": "x", "graphs": {"decoder": {"sha256": "abc"}}}))
    paths = []
    for date, set_name, cd in (("2026-12-18T05:00:00", "famous", 1.5), ("2026-12-18T06:00:00",
                                                                         "abc", 2.25)):
        paths.append(tmp_path / f"{set_name}.json")
        paths[-1].write_text(json.dumps(run(date, set_name, cd)))
    card_main(["--benchmark", *map(str, paths), str(paths[0]), "--card", str(card)])
    written = json.loads(card.read_text())
    assert written["graphs"] == {"decoder": {"sha256": "abc"}}
    assert written["benchmark"]["date"] == "2026-12-18T06:00:00"
    assert [(row["set"], row["chamfer_x100"]) for row in written["benchmark"]["means"]] == [
        ("famous", 1.5), ("abc", 2.25)]
    assert written["benchmark"]["means"][0]["seconds"] == 1.2346


def test_card_scene_benchmark_keeps_each_runs_rows_and_grid(tmp_path):
    """``--scenes A B``: every row of both bench.scenes runs, each with its run's grid shift."""
    from export.card import main as card_main

    def run(date: str, shift: list[float], accuracy: float) -> dict:
        return {"date": date, "machine": {"cpus": 2}, "settings": {"surfr_grid_shift": shift},
                "rows": [{"scene": "yard", "method": "surfr", "points": 10, "voxel_cm": 3.0,
                          "accuracy_cm": accuracy, "completeness_cm": 0.6,
                          "f_score@2cm": 0.9, "f_score@5cm": 0.97, "seconds": 95.04321,
                          "peak_mb": 1200.0}]}
    card = tmp_path / "model.json"
    card.write_text(json.dumps({"version": "x", "graphs": {"decoder": {"sha256": "abc"}}}))
    paths = [tmp_path / "a.json", tmp_path / "b.json"]
    paths[0].write_text(json.dumps(run("2026-12-25T11:50:00", [0.0, 0.0, 0.0], 0.73)))
    paths[1].write_text(json.dumps(run("2026-12-25T11:53:00", [0.0, 0.0, 0.5], 0.78)))
    card_main(["--scenes", *map(str, paths), "--card", str(card)])
    written = json.loads(card.read_text())
    assert written["graphs"] == {"decoder": {"sha256": "abc"}}
    assert written["scene_benchmark"]["date"] == "2026-12-25T11:53:00"
    assert [(row["grid_shift"][2], row["accuracy_cm"], row["seconds"])
            for row in written["scene_benchmark"]["rows"]] == [(0.0, 0.73, 95.0432),
                                                               (0.5, 0.78, 95.0432)]


def test_card_fit_gap_keeps_each_checkpoints_figures(tmp_path):
    """``python -m export.card --fit-gap F`` puts fit_gap's rows on the card (the ±0.02 and
    coverage figures, rounded) and leaves the benchmark and graphs alone."""
    from export.card import main as card_main

    card = tmp_path / "model.json"
    card.write_text(json.dumps({"version": "x", "graphs": {"decoder": {"sha256": "abc"}},
                                "benchmark": {"means": []}}))
    rows = [{"checkpoint": "a.pt", "samples_seen": 44208, "clear_abc_0.02": 0.890123,
             "scanned_abc": 0.93456, "unscanned_abc": 0.68912, "sign_abc_0.005": 0.8},
            {"checkpoint": "b.pt", "samples_seen": 421168, "clear_abc_0.02": 0.92444,
             "scanned_abc": 0.96211, "unscanned_abc": 0.70003, "sign_abc_0.005": 0.85}]
    fit_gap = tmp_path / "fit_gap.json"
    fit_gap.write_text(json.dumps(rows))
    card_main(["--fit-gap", str(fit_gap), "--card", str(card)])
    written = json.loads(card.read_text())
    assert written["graphs"] == {"decoder": {"sha256": "abc"}}
    assert written["benchmark"] == {"means": []}
    assert written["fit_gap"]["rows"] == [
        {"samples_seen": 44208, "clear_abc_0.02": 0.8901, "scanned_abc": 0.9346,
         "unscanned_abc": 0.6891},
        {"samples_seen": 421168, "clear_abc_0.02": 0.9244, "scanned_abc": 0.9621,
         "unscanned_abc": 0.7}]
    with pytest.raises(SystemExit):
        card_main(["--card", str(card)])


def test_card_names_the_validation_data_not_a_path(tmp_path):
    """The card records the validation meshes of the training configuration by their data set's
    name: a path of the machine that trained the model means nothing where the card is read."""
    from export.card import write_model_card

    graph = tmp_path / "decoder.onnx"
    graph.write_bytes(b"graph")
    ckpt = {"state": {"samples_seen": 5},
            "train_config": {"val_meshes": "/somewhere/data/meshes/val-abc", "lr": 1e-4}}
    path = write_model_card(tmp_path, {}, 1, ckpt, {"decoder": graph}, OPSET)
    assert json.loads(path.read_text())["training"]["config"] == {"val_meshes": "val-abc",
                                                                  "lr": 1e-4}
    shipped = json.loads((ARTIFACTS / "model.json").read_text())
    assert shipped["training"]["config"]["val_meshes"] == "val-abc"
