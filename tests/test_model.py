"""The PyTorch network: feature dimensions, empty cells, permutation invariance, a training step."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from surfr.core.features import MODEL_EXTENT, InCellKNN  # noqa: E402
from training.model import (LossWeights, SurfR, SurfRConfig, surfr_loss,  # noqa: E402
                            unscanned_query_weight)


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
    from surfr.core.features import cell_index, flat_cell_id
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


def test_cell_max_gradient_matches_autograd_scatter_reduce():
    """The hand-written backward of the per-cell max gives autograd's gradient at the input of
    the ReLU that always precedes it (ties at 0 pass no gradient there)."""
    from training.model import cell_max
    torch.manual_seed(0)
    x = torch.randn(500, 16, requires_grad=True)
    cell = torch.randint(0, 40, (500,))
    cell[:40] = torch.arange(40)
    upstream = torch.randn(40, 16)
    (cell_max(torch.relu(x), cell, 40) * upstream).sum().backward()
    ours = x.grad.clone()
    x.grad = None
    features = torch.relu(x)
    reference = features.new_zeros(40, 16).scatter_reduce(
        0, cell[:, None].expand_as(features), features, "amax", include_self=True)
    (reference * upstream).sum().backward()
    torch.testing.assert_close(cell_max(torch.relu(x), cell, 40), reference)
    torch.testing.assert_close(ours, x.grad)
    assert (ours != 0).sum() > 100


def test_cross_scale_attention_is_a_post_norm_transformer_layer():
    """Same weights, same answers as torch's own one-head post-norm encoder layer."""
    from training.model import CrossScaleAttention
    torch.manual_seed(0)
    ours = CrossScaleAttention(198, 512).eval()
    layer = torch.nn.TransformerEncoderLayer(198, 1, 512, dropout=0.0, batch_first=True).eval()
    with torch.no_grad():
        layer.self_attn.in_proj_weight.copy_(ours.qkv.weight)
        layer.self_attn.in_proj_bias.copy_(ours.qkv.bias)
        layer.self_attn.out_proj.weight.copy_(ours.proj.weight)
        layer.self_attn.out_proj.bias.copy_(ours.proj.bias)
        layer.linear1.load_state_dict(ours.ffn[0].state_dict())
        layer.linear2.load_state_dict(ours.ffn[2].state_dict())
        layer.norm1.load_state_dict(ours.norm1.state_dict())
        layer.norm2.load_state_dict(ours.norm2.state_dict())
        tokens = torch.randn(64, 3, 198)
        torch.testing.assert_close(ours(tokens), layer(tokens), atol=1e-5, rtol=1e-5)


def test_training_forward_matches_the_reference_formulation():
    """The training-speed rewrites (index_select gathers, bmm InterpNN sums) compute what plain
    indexing and broadcast sums compute."""
    points, queries, index, weight, _ = cloud_batch()
    model = SurfR().eval()
    with torch.no_grad():
        sdf, _, _ = model(points, queries, index, weight)
        encoding = model.encode(points)
        b, q = queries.shape[:2]
        p = points.shape[1]
        s, (point_features, _) = model.cfg.scales[2], encoding[2]
        neighbour = (index[2] + (torch.arange(b) * p)[:, None, None]).reshape(-1)
        w = weight[2].reshape(b * q, -1, 1)
        expected = (point_features.reshape(b * p, -1)[neighbour].view(b * q, -1, 64) * w).sum(1)
        got = torch.bmm(w.transpose(1, 2), point_features.reshape(b * p, -1).index_select(
            0, neighbour).view(b * q, -1, 64)).squeeze(1)
        torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
        assert torch.isfinite(sdf).all() and sdf.shape == (b, q)


def test_expected_sdf_loss_asks_for_a_field_that_crosses_zero():
    """The expected-SDF term is |tanh(m·tanh(l/2)) − tanh(d)|: 0 for a confident, right answer;
    for an undecided sign (l = 0) it is the whole |d| whatever the magnitude; off by default."""
    model = SurfR()
    sdf = torch.tensor([0.05, -0.03, 0.01, -0.2])
    confident = surfr_loss(model, 40.0 * torch.sign(sdf), sdf.abs(), sdf)[1]
    assert confident["expected"] < 1e-6
    undecided = surfr_loss(model, torch.zeros(4), torch.full((4,), 0.3), sdf)[1]
    assert abs(undecided["expected"] - torch.tanh(sdf.abs()).mean().item()) < 1e-6
    logit, magnitude = torch.tensor([3.0, -1.0, 0.5, -2.0]), torch.tensor([0.1, 0.0, 0.2, 0.1])
    off, parts = surfr_loss(model, logit, magnitude, sdf)
    on, _ = surfr_loss(model, logit, magnitude, sdf, weights=LossWeights(expected=2.0))
    assert abs((on - off).item() - 2.0 * parts["expected"]) < 1e-5 and parts["expected"] > 0.01


@pytest.mark.parametrize("leading, features", [((37,), (198, 594)), ((5, 3), (198, 198)),
                                               ((50,), (512, 198)), ((40,), (3, 64)),
                                               ((30,), (64, 2)), ((20,), (128, 128))])
@pytest.mark.parametrize("bf16", [False, True])
def test_aligned_linear_gives_nn_linear_values_and_gradients(leading, features, bf16):
    """The padded GEMMs (zero rows/columns sliced off) are the same sums as nn.Linear's."""
    from training.model import AlignedLinear
    torch.manual_seed(0)
    aligned = AlignedLinear(*features)
    plain = torch.nn.Linear(*features)
    plain.load_state_dict(aligned.state_dict())
    x = torch.randn(*leading, features[0], requires_grad=True)
    x_plain = x.detach().clone().requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        out, out_plain = aligned(x), plain(x_plain)
    assert out.shape == out_plain.shape == (*leading, features[1])
    assert out.dtype == out_plain.dtype
    torch.testing.assert_close(out, out_plain, rtol=0, atol=1e-6)
    grad = torch.randn(out.shape)
    (out.float() * grad).sum().backward()
    (out_plain.float() * grad).sum().backward()
    tolerance = {"rtol": 1e-2, "atol": 1e-2} if bf16 else {"rtol": 1e-5, "atol": 1e-5}
    torch.testing.assert_close(x.grad, x_plain.grad, **tolerance)
    torch.testing.assert_close(aligned.weight.grad, plain.weight.grad, **tolerance)
    torch.testing.assert_close(aligned.bias.grad, plain.bias.grad, **tolerance)
    assert aligned.weight.grad.dtype == torch.float32


def test_mlp_relus_work_in_place_and_train():
    """BatchNorm keeps its input for backward, so the ReLU after it may overwrite its output;
    an MLP's 2-D output is no view, so autograd allows it and gives nn.Linear's gradients."""
    from training.model import mlp
    torch.manual_seed(0)
    network = mlp([3, 64, 198])
    reference = torch.nn.Sequential(*(torch.nn.Linear(m.in_features, m.out_features)
                                      if isinstance(m, torch.nn.Linear) else
                                      torch.nn.ReLU() if isinstance(m, torch.nn.ReLU) else
                                      torch.nn.BatchNorm1d(m.num_features) for m in network))
    reference.load_state_dict(network.state_dict())
    x = torch.randn(300, 3)
    network(x).square().sum().backward()
    reference(x).square().sum().backward()
    for mine, theirs in zip(network.parameters(), reference.parameters()):
        torch.testing.assert_close(mine.grad, theirs.grad, rtol=1e-4, atol=1e-3)


def test_unscanned_query_weight_marks_near_surface_queries_away_from_the_scan():
    """A cloud on the top half of a sphere (radius 0.45, unit frame): queries 0.01 off the
    surface weigh ``weight`` on the bottom half (no point within 0.025) and 1 on the top;
    queries far from the surface weigh 1 wherever they are."""
    rng = np.random.default_rng(0)
    def on_sphere(n, radius):
        v = rng.normal(size=(n, 3))
        return radius * v / np.linalg.norm(v, axis=1, keepdims=True)

    points = on_sphere(20000, 0.45)
    points = points[points[:, 2] > 0][:6000]
    near = on_sphere(400, 0.46)
    far = on_sphere(100, 0.2)
    queries = np.concatenate([near, far])
    sdf = np.linalg.norm(queries, axis=1) - 0.45
    model_points, model_queries = points * MODEL_EXTENT, queries * MODEL_EXTENT
    knn = InCellKNN(model_points.astype(np.float32), k=8, scales=(1, 4, 16))
    nearest = knn.query(model_queries.astype(np.float32))[0].index[:, 0]
    weight = unscanned_query_weight(
        torch.tensor(model_points, dtype=torch.float32)[None],
        torch.tensor(model_queries, dtype=torch.float32)[None],
        torch.from_numpy(nearest)[None], torch.tensor(sdf * MODEL_EXTENT)[None], 3.0)[0].numpy()
    top, bottom = near[:, 2] > 0.05, near[:, 2] < -0.05
    assert (weight[:400][top] == 1.0).all()
    assert (weight[:400][bottom] == 3.0).all()
    assert (weight[400:] == 1.0).all()
