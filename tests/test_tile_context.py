"""The tile context: objects get exactly the shared network, tiles the shared weights plus the
tile deltas; training it moves nothing objects use; each context exports as its own graphs and
the engine runs a scene's tiles on the tile graphs."""
from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnx")

from export.__main__ import export_graphs, network_contexts  # noqa: E402
from export.card import write_model_card  # noqa: E402
from export.quantize import quantize_graphs  # noqa: E402
from surfr.core.contract import served_sdf  # noqa: E402
from surfr.core.features import Normalisation  # noqa: E402
from surfr.model.engine import Engine  # noqa: E402
from surfr.options import DEFAULT_TILES  # noqa: E402
from surfr.scene.tiles import TiledEncoding  # noqa: E402
from surfr.timing import StageTimer  # noqa: E402
from tests.test_export import torch_sdf  # noqa: E402
from tests.test_model import cloud_batch  # noqa: E402
from training.model import SurfR, SurfRConfig, surfr_loss  # noqa: E402
from training.tile_context import (context_network, freeze_shared, from_two_networks,  # noqa: E402
                                   is_tile_parameter, tile_context, with_tile_context)

REPO = Path(__file__).resolve().parents[1]
SMALL = SurfRConfig(point_dim=16, cell_dim=32, ffn_dim=64, head_dims=(64, 32, 16, 8))


def trained_like(cfg: SurfRConfig, seed: int) -> SurfR:
    """A network with random weights and norm statistics (not the identity init)."""
    torch.manual_seed(seed)
    model = SurfR(cfg)
    with torch.no_grad():
        for name, tensor in model.state_dict().items():
            if tensor.dtype.is_floating_point:
                tensor.add_(torch.randn_like(tensor) * 0.05)
                if name.endswith("running_var"):
                    tensor.abs_().add_(0.5)
    return model.eval()


def outputs(model, batch):
    with torch.no_grad():
        sdf, logit, _ = model(*batch[:4])
    return sdf, logit


def test_the_shared_context_is_the_object_network_and_the_tile_context_starts_there():
    shared = trained_like(SMALL, 0)
    model = with_tile_context(shared, rank=4)
    assert model.cfg.tile_rank == 4 and any(is_tile_parameter(k) for k in model.state_dict())
    batch = cloud_batch(b=2)
    for tensor in (*outputs(model, batch), *outputs(context_network(model, False), batch)):
        assert tensor.shape == batch[4].shape
    assert all(torch.equal(a, b) for a, b in zip(outputs(model, batch), outputs(shared, batch)))
    with tile_context(model):  # the deltas start at zero, the norms as copies
        assert all(torch.allclose(a, b, atol=1e-6)
                   for a, b in zip(outputs(model, batch), outputs(shared, batch)))


def test_training_the_tile_context_moves_tiles_only():
    shared = trained_like(SMALL, 1)
    model = with_tile_context(shared, rank=4)
    model.train()
    trainable = freeze_shared(model)
    assert 0 < trainable < sum(p.numel() for p in model.parameters())
    before = copy.deepcopy(model.state_dict())
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    batch = cloud_batch(b=2)
    with tile_context(model):
        for _ in range(3):
            _, logit, magnitude = model(*batch[:4])
            loss = surfr_loss(model, logit, magnitude, batch[4])[0]
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    after = model.state_dict()
    moved = {key for key in before if not torch.equal(before[key], after[key])}
    assert moved and all(is_tile_parameter(key) for key in moved)
    assert any(key.endswith("tile.running_mean") for key in moved)  # the tile norms learn
    model.eval()
    assert all(torch.equal(a, b) for a, b in zip(outputs(model, batch), outputs(shared, batch)))
    with tile_context(model):
        tiled = outputs(model, batch)
    assert not torch.allclose(tiled[1], outputs(shared, batch)[1])
    merged = outputs(context_network(model, True), batch)
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(tiled, merged))


def test_a_full_rank_tile_context_from_two_networks_is_the_second():
    shared, scene = trained_like(SMALL, 2), trained_like(SMALL, 3)
    model = from_two_networks(shared, scene, rank=max(SMALL.head_dims) * 16)
    batch = cloud_batch(b=2)
    assert all(torch.equal(a, b) for a, b in zip(outputs(model, batch), outputs(shared, batch)))
    with tile_context(model):
        tiled = outputs(model, batch)
    assert all(torch.allclose(a, b, atol=1e-4) for a, b in zip(tiled, outputs(scene, batch)))
    assert not torch.allclose(tiled[0], outputs(shared, batch)[0], atol=1e-3)


def test_each_context_exports_and_the_engine_runs_tiles_on_the_tile_graphs(tmp_path):
    shared, scene = trained_like(SurfRConfig(), 4), trained_like(SurfRConfig(), 5)
    model = from_two_networks(shared, scene, rank=8)
    paths = {}
    for network, plain in network_contexts(model).items():
        paths.update(export_graphs(plain, tmp_path, network))
    paths.update(quantize_graphs(tmp_path, paths))
    write_model_card(tmp_path, model.cfg.to_dict(), 0, {"state": {"samples_seen": 1}}, paths, 18)
    card = json.loads((tmp_path / "model.json").read_text())
    assert {"tile_encoder", "tile_cells", "tile_decoder", "tile_encoder_int8",
            "tile_decoder_int8"} <= set(card["graphs"])
    engine = Engine(artifacts=tmp_path, threads=1, precision="fp32")
    assert engine.tile_network == "tile"
    rng = np.random.default_rng(0)
    points = rng.uniform(-0.9, 0.9, (3000, 3)).astype(np.float32)
    queries = rng.uniform(-0.95, 0.95, (500, 3)).astype(np.float32)
    frame = Normalisation(centre=np.zeros(3), scale=1.0)
    answers = {}
    for network, reference in network_contexts(model).items():
        encoding = engine.encode_model_points(points, frame, network=network)
        assert encoding.network == network
        timer = StageTimer()
        sdf = engine.model_sdf(encoding, queries, timer, engine.lazy_knn(encoding, timer))
        ref_sdf, ref_logit = torch_sdf(reference, encoding.points, queries)
        assert np.abs(sdf - served_sdf(ref_sdf, ref_logit)).max() < 1e-4, network
        answers[network] = sdf
    assert np.abs(answers["tile"] - answers["object"]).max() > 1e-2  # not the object graphs

    # a cloud the plan cuts into tiles encodes them with the tile graphs, an object with the
    # object graphs
    tiled = Engine(artifacts=tmp_path, threads=1, precision="fp32",
                   tiles=DEFAULT_TILES.replace(tile_above_points=1000, target_model_spacing=0.09))
    ground = rng.uniform(-2.0, 2.0, (6000, 3)) * [1.0, 1.0, 0.0]
    encoding = tiled.encode(ground)
    assert isinstance(encoding, TiledEncoding) and len(encoding.plan.tiles) > 1
    tile_encoding, _ = encoding.tile_encoding(tiled, encoding.plan.tiles[0], StageTimer())
    assert tile_encoding.network == "tile"
    assert tiled.encode(points[:800]).network == "object"



def test_the_validation_yard_is_meshed_through_the_tiles_with_the_tile_context():
    """The training validation's scene mesh: the shipped checkpoint's tile context meshes the
    validation yard (tiled, decoded in torch) with F@5cm above 0.9 (measured 0.922)."""
    from training.model import load_checkpoint
    from training.scene_mesh_validation import build_scene_mesh_validation, validate_scene_mesh

    model, _ = load_checkpoint(REPO / "model_artifacts" / "training" / "checkpoint.pt")
    figures = validate_scene_mesh(model, build_scene_mesh_validation())
    assert figures["val_scene_mesh_f5"] > 0.9
    assert 0.0 < figures["val_scene_mesh_completeness_cm"] < 5.0
