"""The PyTorch network: feature dimensions, empty cells, permutation invariance, a training step."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from service.features import InCellKNN  # noqa: E402
from training.model import SurfR, SurfRConfig, surfr_loss  # noqa: E402


def cloud_batch(b=2, p=600, q=200, seed=0):
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(b, p, 3))
    points = (0.6 * directions / np.linalg.norm(directions, axis=2, keepdims=True)).astype(np.float32)
    queries = rng.uniform(-0.9, 0.9, (b, q, 3)).astype(np.float32)
    sdf = np.linalg.norm(queries, axis=2) - 0.6
    index, weight = [[] for _ in range(3)], [[] for _ in range(3)]
    for i in range(b):
        for s, n in enumerate(InCellKNN(points[i]).query(queries[i])):
            index[s].append(n.index)
            weight[s].append(n.weight)
    return (torch.from_numpy(points), torch.from_numpy(queries),
            [torch.from_numpy(np.stack(x)) for x in index],
            [torch.from_numpy(np.stack(x)) for x in weight], torch.from_numpy(sdf.astype(np.float32)))


@pytest.mark.parametrize("feature_transform", [False, True])
def test_feature_dimensions(feature_transform):
    cfg = SurfRConfig(feature_transform=feature_transform)
    assert cfg.query_dim == 198
    model = SurfR(cfg).eval()
    points, queries, index, weight, _ = cloud_batch()
    encoding = model.encode(points)
    for s, (point_features, cell_features) in zip(cfg.scales, encoding):
        assert point_features.shape == (2, 600, 64)
        assert cell_features.shape == (2, s ** 3, 128)
    sdf, logit, magnitude = model.decode(queries, points, encoding, index, weight)
    assert sdf.shape == logit.shape == magnitude.shape == (2, 200)
    assert model.head[0].in_features == 594


def test_empty_cells_have_zero_features():
    model = SurfR().eval()
    points = torch.full((1, 50, 3), 0.5) + 0.01 * torch.rand(1, 50, 3)  # all in one octant
    with torch.no_grad():
        _, cells16 = model.encode(points)[2]
    occupied = torch.zeros(16 ** 3, dtype=torch.bool)
    from service.features import cell_index, flat_cell_id
    occupied[flat_cell_id(cell_index(points[0], 16), 16).long()] = True
    assert torch.all(cells16[0][~occupied] == 0)
    assert torch.any(cells16[0][occupied] != 0)


@pytest.mark.parametrize("feature_transform", [False, True])
def test_permuting_points_leaves_cell_features_unchanged(feature_transform):
    model = SurfR(SurfRConfig(feature_transform=feature_transform)).eval()
    points = cloud_batch(b=1)[0]
    perm = torch.randperm(points.shape[1])
    with torch.no_grad():
        a, b = model.encode(points), model.encode(points[:, perm])
    for (pf_a, cf_a), (pf_b, cf_b) in zip(a, b):
        torch.testing.assert_close(cf_a, cf_b)
        torch.testing.assert_close(pf_a[:, perm], pf_b)


def test_one_training_step_lowers_the_loss_on_a_fixed_batch():
    torch.manual_seed(0)
    model = SurfR()
    points, queries, index, weight, sdf = cloud_batch(b=4)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)

    def loss_value():
        _, logit, magnitude = model(points, queries, index, weight)
        return surfr_loss(model, logit, magnitude, sdf)[0]

    model.train()
    before = loss_value()
    optimizer.zero_grad()
    before.backward()
    optimizer.step()
    with torch.no_grad():
        after = loss_value()
    assert after.item() < before.item()
