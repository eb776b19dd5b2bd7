"""A frozen teacher that keeps a warm-started network's answers on objects while it learns scenes.

Learning without forgetting (Li and Hoiem, 2016): on batches of object clouds the loss adds how
far the network's sign logit and magnitude are from those of a frozen copy of a checkpoint
(normally the one the run starts from). Scene crops are learnt from their ground truth alone.
Fine-tuning on scene crops and object samples with ground truth alone moved the CAD parts'
figures by +0.1 to +0.4 CD (docs/results.md): a few thousand object samples pin down less of the
field than the teacher's answers at every query do.
"""
from __future__ import annotations

import logging
from pathlib import Path

import torch
import torch.nn.functional as F

from training.dataset import Batch
from training.model import LossWeights, SurfR, SurfRConfig

log = logging.getLogger("surfr.train")


class Teacher:
    """The network of checkpoint ``path`` (its ``model`` weights: the EMA when it has one), frozen."""

    def __init__(self, path: Path, weight: float = 1.0):
        if weight <= 0:
            raise ValueError(f"distillation weight must be positive, got {weight}")
        checkpoint = torch.load(path, weights_only=False)
        self.model = SurfR(SurfRConfig.from_dict(checkpoint["model_config"]))
        self.model.load_state_dict(checkpoint["model"])
        self.model.eval()
        for parameter in self.model.parameters():
            parameter.requires_grad_(False)
        self.weight = weight
        log.info("distilling object batches towards %s (weight %g)", path, weight)

    def loss(self, batch: Batch, sign_logit: torch.Tensor, magnitude: torch.Tensor,
             query_weight: torch.Tensor | None, weights: LossWeights) -> tuple[torch.Tensor, float]:
        """``weight`` × (λ_sgn · BCE towards the teacher's sign probability + λ_mag · |tanh m −
        tanh m_teacher|), averaged over queries like ``training.model.surfr_loss``; the term and its
        value."""
        with torch.no_grad():
            _, teacher_logit, teacher_magnitude = self.model(batch.points, batch.queries,
                                                             batch.knn_index, batch.knn_weight)
        sgn = F.binary_cross_entropy_with_logits(sign_logit, torch.sigmoid(teacher_logit),
                                                 reduction="none")
        # the soft BCE's floor is the teacher's own entropy: subtract it so the term reads 0 at a match
        sgn = sgn - F.binary_cross_entropy_with_logits(teacher_logit, torch.sigmoid(teacher_logit),
                                                       reduction="none")
        mag = (torch.tanh(magnitude) - torch.tanh(teacher_magnitude)).abs()
        if query_weight is None:
            query_weight = torch.ones_like(mag)
        norm = query_weight.sum()
        term = self.weight * (weights.sign * (sgn * query_weight).sum()
                              + weights.magnitude * (mag * query_weight).sum()) / norm
        return term, term.item()
