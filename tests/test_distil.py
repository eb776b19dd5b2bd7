"""The distillation teacher: no pull where the network answers as the teacher does, a pull back
towards the teacher's answers once it has moved away."""
import copy

import pytest

torch = pytest.importorskip("torch")

from training.dataset import Batch  # noqa: E402
from training.distil import Teacher  # noqa: E402
from training.model import LossWeights, SurfR, surfr_loss  # noqa: E402
from training.train import TrainConfig, freeze_batch_norm, save_checkpoint  # noqa: E402
from tests.test_model import cloud_batch  # noqa: E402


def as_batch(points, queries, index, weight, sdf) -> Batch:
    return Batch(points=points, queries=queries, sdf=sdf, query_kind=torch.zeros_like(sdf),
                 knn_index=index, knn_weight=weight)


def test_teacher_term_is_zero_at_a_match_and_pulls_back_after_a_step(tmp_path):
    torch.manual_seed(0)
    model = SurfR()
    model.eval()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    state = {"samples_seen": 0, "steps": 0, "elapsed_s": 0.0, "best": None}
    save_checkpoint(tmp_path / "teacher.pt", model, optimizer, state, TrainConfig(out=str(tmp_path)))
    teacher = Teacher(tmp_path / "teacher.pt", weight=2.0)
    batch = as_batch(*cloud_batch(b=2))

    _, logit, magnitude = model(batch.points, batch.queries, batch.knn_index, batch.knn_weight)
    term, value = teacher.loss(batch, logit, magnitude, None, LossWeights())
    assert abs(value) < 1e-5

    for _ in range(3):  # move the network away on the ground truth alone
        _, logit, magnitude = model(batch.points, batch.queries, batch.knn_index, batch.knn_weight)
        loss = surfr_loss(model, logit, magnitude, batch.sdf)[0]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    _, logit, magnitude = model(batch.points, batch.queries, batch.knn_index, batch.knn_weight)
    term, moved = teacher.loss(batch, logit, magnitude, None, LossWeights())
    assert moved > 1e-4
    optimizer.zero_grad()
    term.backward()
    assert all(p.grad is None for p in teacher.model.parameters())  # the teacher stays frozen
    optimizer.step()
    _, logit, magnitude = model(batch.points, batch.queries, batch.knn_index, batch.knn_weight)
    assert teacher.loss(batch, logit, magnitude, None, LossWeights())[1] < moved


def test_teacher_refuses_a_weight_that_is_not_positive(tmp_path):
    with pytest.raises(ValueError, match="positive"):
        Teacher(tmp_path / "missing.pt", weight=0.0)


def test_with_frozen_norm_the_network_trains_as_it_is_served(tmp_path):
    """``freeze_batch_norm``: a training network normalises with the checkpoint's statistics
    (so it matches its eval-mode teacher exactly at the start, where batch statistics do not),
    and a step moves its weights but not those statistics."""
    torch.manual_seed(0)
    model = SurfR()
    points, queries, index, weight, sdf = cloud_batch(b=2)
    model.train()
    with torch.no_grad():  # running statistics away from their initial 0 / 1
        for _ in range(3):
            model(points, queries, index, weight)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    state = {"samples_seen": 0, "steps": 0, "elapsed_s": 0.0, "best": None}
    save_checkpoint(tmp_path / "teacher.pt", model, optimizer, state, TrainConfig(out=str(tmp_path)))
    teacher = Teacher(tmp_path / "teacher.pt")
    batch = as_batch(points, queries, index, weight, sdf)

    def teacher_term(network) -> float:
        _, logit, magnitude = network(points, queries, index, weight)
        return teacher.loss(batch, logit, magnitude, None, LossWeights())[1]

    # batch statistics (a copy: a forward in train mode moves the running ones too)
    assert teacher_term(copy.deepcopy(model)) > 1e-3
    freeze_batch_norm(model)
    assert abs(teacher_term(model)) < 1e-5
    buffers = {k: v.clone() for k, v in model.state_dict().items() if "running" in k}
    weights = [p.detach().clone() for p in model.parameters()]
    _, logit, magnitude = model(points, queries, index, weight)
    loss = surfr_loss(model, logit, magnitude, sdf)[0]
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in buffers.items())
    assert any(not torch.equal(a, b) for a, b in zip(weights, model.parameters()))
