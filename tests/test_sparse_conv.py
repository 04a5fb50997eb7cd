"""learner.sparse_conv: the convolution from the occupied cells is conv2d's function, outputs and gradients."""

import pytest
import torch
import torch.nn.functional as F

from jsonwalker.learner.sparse_conv import occupied_conv2d

from test_models import SMALL, episode_obs, spec_for

torch.set_num_threads(1)


def sparse_grids(b: int, c: int, h: int, w: int, cells: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.zeros(b, c, h, w)
    for i in range(b):
        rows, cols = torch.randint(0, h, (cells,), generator=g), torch.randint(0, w, (cells,), generator=g)
        chans = torch.randint(0, c, (cells, 3), generator=g)
        for r, col, ch in zip(rows, cols, chans):
            x[i, ch, r, col] = torch.randn(3, generator=g)
    return x


@pytest.mark.parametrize("kernel,padding", [(4, 1), (3, 1), (3, 0), (5, 2), (1, 0)])
@pytest.mark.parametrize("cells", [0, 1, 6, 200])
def test_equals_conv2d_with_its_gradients(kernel, padding, cells):
    """Sparse, empty and dense inputs (200 draws fill most of a 9 x 10 grid), edges and corners included."""
    x = sparse_grids(5, 7, 9, 10, cells, seed=kernel + cells)
    x[0, 2, 0, 0], x[0, 3, -1, -1] = 1.5, -2.0                       # corners: taps fall outside the output
    weight = torch.randn(6, 7, kernel, kernel, requires_grad=True)
    bias = torch.randn(6, requires_grad=True)
    dense = F.conv2d(x, weight, bias, padding=padding)
    ours = occupied_conv2d(x, weight, bias, padding)
    assert ours.shape == dense.shape
    torch.testing.assert_close(ours, dense, rtol=1e-5, atol=1e-5)
    probe = torch.randn_like(dense)
    want = torch.autograd.grad((dense * probe).sum(), (weight, bias))
    got = torch.autograd.grad((ours * probe).sum(), (weight, bias))
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(occupied_conv2d(x, weight.detach(), None, padding),
                               F.conv2d(x, weight.detach(), None, padding=padding), rtol=1e-5, atol=1e-5)


def test_its_own_backward_passes_gradcheck_and_its_result_feeds_the_cells_in_their_layout():
    """The hand-written backward against finite differences (float64; taps falling outside at the corners);
    the result is a channels-last view, not a copy, and a ConvLSTM cell fed with it as its first layer's input
    gates still computes in N x C x H x W (its gate slices ran 2x slower channels last)."""
    from jsonwalker.learner.convnets import ConvLSTMCell

    x = sparse_grids(3, 4, 6, 7, 5, seed=3).double()
    x[0, 1, 0, 0], x[2, 0, -1, -1] = 1.0, -1.0
    weight = torch.randn(8, 4, 4, 4, dtype=torch.float64, requires_grad=True)
    bias = torch.randn(8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda w, b: occupied_conv2d(x, w, b, 1), (weight, bias))
    out = occupied_conv2d(x, weight, bias, 1)
    assert out.is_contiguous(memory_format=torch.channels_last) and not out.is_contiguous()
    cell = ConvLSTMCell(4, 2, 4, padding=1).double()
    h = c = torch.randn(3, 2, *out.shape[-2:], dtype=torch.float64)
    h, c = cell(None, h, c, x_gates=out)
    assert h.is_contiguous() and c.is_contiguous()


def test_convlstm_from_occupied_cells_equals_the_dense_model():
    """The ConvLSTM's first layer from the occupied cells: the same actions, values and gradients as the
    dense convolution, on real body grids (the 24 x 24 paper grid and the 12 x 12 centre)."""
    from jsonwalker.learner.config import EnvConfig
    from jsonwalker.learner.convnets import ConvLSTMPolicy
    from jsonwalker.learner.models import build_model
    from jsonwalker.learner.envs import env_kwargs
    from jsonwalker.learner.observations import grid_model_spec

    from test_models import SIZES

    for spec in (spec_for("grid"), grid_model_spec(EnvConfig(obs_mode="grid", grid_cells=12), SIZES)):
        torch.manual_seed(0)
        model = build_model(SMALL["convlstm"], spec)
        env_cfg = EnvConfig(obs_mode="grid", grid_cells=spec.grid_shape[1])
        obs = episode_obs("bipedal", "grid", 10, **{k: v for k, v in env_kwargs(env_cfg, SIZES).items()
                                                   if k == "grid"})
        assert 0 < (obs["body_grid"] != 0).any(2).float().mean() < 0.2          # the grids are sparse
        starts = torch.zeros(10, 1, dtype=torch.bool)
        starts[0] = True
        state = model.initial_state(1)
        out = {}
        for occupied in (False, True):
            model.occupied_first_layer = occupied
            mean, log_std, value, _ = model.core(obs, state, starts)
            grads = torch.autograd.grad((mean.square().sum() + value.square().sum()),
                                        (model.cells[0].x_conv.weight, model.cells[0].h_conv.weight))
            out[occupied] = (mean, log_std, value, *grads)
        assert ConvLSTMPolicy.occupied_first_layer                             # the default path is the fast one
        for got, want in zip(out[True], out[False]):
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
        assert out[True][0].abs().max() > 0


def test_the_normaliser_on_the_occupied_cells_is_the_dense_normaliser_bit_for_bit():
    """The grid normaliser's statistics are the occupied cells' (empty cells left out), and the ConvLSTM
    normalises only the occupied cells' values (GridNorm.cells inside occupied_conv2d): the first layer's
    gates equal, bit for bit, those from the whole normalised grid, clipped values included."""
    from jsonwalker.learner.config import EnvConfig
    from jsonwalker.learner.models import build_model
    from jsonwalker.learner.envs import env_kwargs
    from jsonwalker.learner.observations import grid_model_spec

    from test_models import SIZES

    env_cfg = EnvConfig(obs_mode="grid", grid_cells=12)
    torch.manual_seed(0)
    model = build_model(SMALL["convlstm"], grid_model_spec(env_cfg, SIZES))
    obs = episode_obs("bipedal", "grid", 12, grid=env_kwargs(env_cfg, SIZES)["grid"])
    first = obs["body_grid"][:4].numpy().astype("float64") * 0.05
    model.update_normalizers({"body_grid": obs["body_grid"][:4] * 0.05})     # small RMS: later frames clip
    norm = model.obs_norm
    occupied = first.transpose(0, 1, 3, 4, 2)[(first != 0).any(2)]           # cells x C, empty cells left out
    assert 0 < len(occupied) < 0.2 * first[:, :, 0].size
    assert norm.count.item() == pytest.approx(len(occupied) + 1e-4)
    torch.testing.assert_close(norm.mean, torch.from_numpy(occupied.mean(0)), rtol=1e-4, atol=1e-9)
    assert (norm(obs["body_grid"]).abs() == norm.clip).any()
    conv = model.cells[0].x_conv
    old = occupied_conv2d(norm(obs["body_grid"]).flatten(0, 1), conv.weight, conv.bias, conv.padding[0])
    assert torch.equal(model._input_gates(obs), old.unflatten(0, obs["body_grid"].shape[:2]))
    values = torch.randn(50, norm.mean.shape[0]) * 100
    assert torch.equal(norm.cells(values), norm(values[:, :, None, None])[:, :, 0, 0])
