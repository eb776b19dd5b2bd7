"""The weight EMA of training: it moves toward the trained weights, checkpoints keep both sets,
and a resume continues the average instead of restarting it."""
import pytest

torch = pytest.importorskip("torch")

from training.model import SurfR, surfr_loss  # noqa: E402
from training.train import TrainConfig, build_model, save_checkpoint, weight_average  # noqa: E402
from tests.test_model import cloud_batch  # noqa: E402


def steps(model, optimizer, ema, batch, n):
    points, queries, index, weight, sdf = batch
    model.train()
    for _ in range(n):
        _, logit, magnitude = model(points, queries, index, weight)
        loss = surfr_loss(model, logit, magnitude, sdf)[0]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        ema.update_parameters(model)


def flat(state: dict) -> torch.Tensor:
    return torch.cat([v.float().flatten() for k, v in state.items() if "num_batches" not in k])


def test_ema_lags_the_weights_and_survives_a_resume(tmp_path):
    torch.manual_seed(0)
    model = SurfR()
    start = flat(model.state_dict()).clone()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    ema = weight_average(model, 0.9, None)
    batch = cloud_batch(b=2)
    steps(model, optimizer, ema, batch, 4)
    trained, averaged = flat(model.state_dict()), flat(ema.module.state_dict())
    # the average lies strictly between the start and the trained weights
    moved, lag = (trained - start).norm(), (trained - averaged).norm()
    assert 0 < lag < moved

    cfg = TrainConfig(out=str(tmp_path), ema_decay=0.9)
    save_checkpoint(tmp_path / "checkpoint.pt", model, optimizer,
                    {"samples_seen": 8, "steps": 4, "elapsed_s": 1.0, "best": None}, cfg, ema)
    saved = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    torch.testing.assert_close(flat(saved["model"]), averaged)       # what export ships
    torch.testing.assert_close(flat(saved["train_weights"]), trained)

    resumed, optimizer2, state, checkpoint = build_model(cfg, tmp_path / "checkpoint.pt")
    assert state["steps"] == 4
    torch.testing.assert_close(flat(resumed.state_dict()), trained)
    ema2 = weight_average(resumed, 0.9, checkpoint)
    torch.testing.assert_close(flat(ema2.module.state_dict()), averaged)
    # one more update moves the average a tenth of the way, not onto the weights
    ema2.update_parameters(resumed)
    expected = 0.9 * averaged + 0.1 * trained
    torch.testing.assert_close(flat(ema2.module.state_dict()), expected, rtol=1e-5, atol=1e-6)


def test_no_ema_when_the_decay_is_zero():
    assert weight_average(SurfR(), 0.0, None) is None
