"""The tile context: one network for whole objects and for the tiles of a scene.

The shared weights are the object network. In the tile context every linear layer adds a
low-rank delta (``SurfRConfig.tile_rank`` columns, starting at zero) and a bias of its own, and
every norm layer uses its own copy (statistics, scale and shift). Training in the tile context on
scene crops with the shared weights frozen cannot move what objects get, and each context
exports as plain graphs (``context_network``).

    python -m training.tile_context --shared model_artifacts/training/checkpoint.pt \
        --tile model_artifacts/training/scene_candidate.pt --rank 32 --out runs/t1/init.pt

starts the tile context from a scene-trained checkpoint: the rank-``rank`` part of its weights'
difference from the shared ones, and its norms and biases.
"""
from __future__ import annotations

import argparse
import copy
import logging
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from training.model import AlignedLinear, SurfR, _AlignedLinearFunction

log = logging.getLogger("surfr.training.tile_context")


class TileLinear(AlignedLinear):
    """A linear layer whose tile context adds ``tile_up @ tile_down`` and ``tile_bias``."""

    def __init__(self, base: nn.Linear, rank: int):
        super().__init__(base.in_features, base.out_features)
        self.load_state_dict(base.state_dict())
        self.tile_down = nn.Parameter(torch.randn(rank, base.in_features) / base.in_features ** 0.5)
        self.tile_up = nn.Parameter(torch.zeros(base.out_features, rank))
        self.tile_bias = nn.Parameter(torch.zeros(base.out_features))
        self.tile_context = False

    def tile_weight_and_bias(self) -> tuple[torch.Tensor, torch.Tensor]:
        return self.weight + self.tile_up @ self.tile_down, self.bias + self.tile_bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.tile_context:
            return super().forward(x)
        weight, bias = self.tile_weight_and_bias()
        if torch.jit.is_tracing() or torch.onnx.is_in_onnx_export():
            return F.linear(x, weight, bias)
        return _AlignedLinearFunction.apply(x, weight, bias)


class _TileNorm:
    """A norm layer with a copy of itself (``tile``) used in the tile context."""

    tile_context = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.tile(x) if self.tile_context else super().forward(x)


class TileBatchNorm(_TileNorm, nn.BatchNorm1d):
    def __init__(self, base: nn.BatchNorm1d):
        nn.BatchNorm1d.__init__(self, base.num_features, base.eps, base.momentum)
        self.load_state_dict(base.state_dict())
        self.tile = copy.deepcopy(base)


class TileLayerNorm(_TileNorm, nn.LayerNorm):
    def __init__(self, base: nn.LayerNorm):
        nn.LayerNorm.__init__(self, base.normalized_shape, base.eps)
        self.load_state_dict(base.state_dict())
        self.tile = copy.deepcopy(base)


def add_tile_context(model: nn.Module, rank: int) -> None:
    """Give every linear and norm layer of ``model`` its tile context, in place; the shared
    weights keep their names, so an object checkpoint loads into the result."""
    for module in list(model.modules()):
        for name, child in list(module.named_children()):
            if isinstance(child, nn.Linear) and not isinstance(child, TileLinear):
                setattr(module, name, TileLinear(child, rank))
            elif isinstance(child, nn.BatchNorm1d) and not isinstance(child, TileBatchNorm):
                setattr(module, name, TileBatchNorm(child))
            elif isinstance(child, nn.LayerNorm) and not isinstance(child, TileLayerNorm):
                setattr(module, name, TileLayerNorm(child))


def has_tile_context(model: nn.Module) -> bool:
    return any(isinstance(m, TileLinear) for m in model.modules())


def set_tile_context(model: nn.Module, on: bool) -> None:
    """Run ``model`` in the tile context (``on``) or the shared one."""
    for module in model.modules():
        if isinstance(module, (TileLinear, _TileNorm)):
            module.tile_context = on


@contextmanager
def tile_context(model: nn.Module, on: bool = True):
    """``set_tile_context`` for a block, back to the shared context after it."""
    set_tile_context(model, on)
    try:
        yield model
    finally:
        set_tile_context(model, False)


def is_tile_parameter(name: str) -> bool:
    return ".tile_" in name or ".tile." in name


def freeze_shared(model: nn.Module) -> int:
    """Only the tile context trains: the shared weights stop taking gradients and the shared
    norms keep their statistics (eval mode). The tile parameters' count."""
    count = 0
    for name, parameter in model.named_parameters():
        parameter.requires_grad_(is_tile_parameter(name))
        count += parameter.numel() if parameter.requires_grad else 0
    keep_shared_norms_frozen(model)
    return count


def keep_shared_norms_frozen(model: nn.Module) -> None:
    """The shared norms in eval mode, their ``tile`` copies as they are (``model.train()``
    turns them back: call again after it)."""
    for module in model.modules():
        if isinstance(module, _TileNorm):
            module.training = False


def context_network(model: nn.Module, tile: bool) -> nn.Module:
    """A plain network (no tile context) computing ``model`` in one context: the shared weights,
    or the tile context's merged ones (the export writes each as its own graphs)."""
    plain = SurfR(replace(model.cfg, tile_rank=0))
    state = {}
    for name, module in model.named_modules():
        prefix = f"{name}." if name else ""
        if isinstance(module, TileLinear):
            weight, bias = (module.tile_weight_and_bias() if tile
                            else (module.weight, module.bias))
            state[prefix + "weight"], state[prefix + "bias"] = weight.detach(), bias.detach()
        elif isinstance(module, _TileNorm):
            source = module.tile if tile else module
            for key, value in source.state_dict().items():
                if not key.startswith("tile."):
                    state[prefix + key] = value.detach().clone()
    plain.load_state_dict(state)
    return plain.eval()


def with_tile_context(shared: nn.Module, rank: int) -> nn.Module:
    """``shared`` (a network without one) with a tile context of ``rank`` that starts as
    ``shared`` does: zero deltas, copies of its norms."""
    model = SurfR(replace(shared.cfg, tile_rank=rank))
    missing = model.load_state_dict(shared.state_dict(), strict=False).missing_keys
    if not all(is_tile_parameter(key) for key in missing):
        raise ValueError(f"not the same architecture: {missing[:3]} missing")
    for module in model.modules():
        if isinstance(module, _TileNorm):
            module.tile.load_state_dict({key: value for key, value in module.state_dict().items()
                                         if not key.startswith("tile.")})
    return model.eval()


def from_two_networks(shared: nn.Module, tiled: nn.Module, rank: int) -> nn.Module:
    """A network with ``shared``'s weights and a tile context of ``rank`` that approximates
    ``tiled`` (same architecture): per linear layer the rank-``rank`` SVD of the weights'
    difference, ``tiled``'s biases and norms."""
    model = with_tile_context(shared, rank)
    tiled_modules = dict(tiled.named_modules())
    with torch.no_grad():
        for name, module in model.named_modules():
            if isinstance(module, TileLinear):
                other = tiled_modules[name]
                u, s, vh = torch.linalg.svd((other.weight - module.weight).double(),
                                            full_matrices=False)
                r = min(rank, len(s))
                module.tile_up.zero_()
                module.tile_down.zero_()
                module.tile_up[:, :r] = (u[:, :r] * s[:r].sqrt()).float()
                module.tile_down[:r] = (s[:r].sqrt()[:, None] * vh[:r]).float()
                module.tile_bias.copy_(other.bias - module.bias)
            elif isinstance(module, _TileNorm):
                module.tile.load_state_dict(tiled_modules[name].state_dict())
    return model.eval()


def main(argv: list[str] | None = None) -> None:
    from training import tile_context  # not __main__'s classes: the network's are these
    from training.model import load_checkpoint
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--shared", type=Path, required=True, help="the object checkpoint")
    parser.add_argument("--tile", type=Path, default=None,
                        help="a scene-trained checkpoint of the same architecture to start the "
                             "tile context from (default: start it as the shared network)")
    parser.add_argument("--rank", type=int, default=32)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    shared, shared_ckpt = load_checkpoint(args.shared)
    if args.tile is None:
        model, seen = tile_context.with_tile_context(shared, args.rank), shared_ckpt["state"]
    else:
        tiled, tiled_ckpt = load_checkpoint(args.tile)
        model = tile_context.from_two_networks(shared, tiled, args.rank)
        seen = tiled_ckpt["state"]
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": model.state_dict(), "model_config": model.cfg.to_dict(),
                "state": {"samples_seen": seen["samples_seen"]},
                "sources": {"shared": str(args.shared), "tile": str(args.tile or args.shared)}},
               args.out)
    log.info("wrote %s: %s's weights, a rank-%d tile context from %s", args.out, args.shared,
             args.rank, args.tile or "them")


if __name__ == "__main__":
    main()
