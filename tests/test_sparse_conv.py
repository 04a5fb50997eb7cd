"""learner.sparse_conv: the convolution from the occupied cells is conv2d's function, outputs and gradients."""

import pytest
import torch
import torch.nn.functional as F

from learner.sparse_conv import occupied_conv2d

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


def test_convlstm_from_occupied_cells_equals_the_dense_model():
    """The ConvLSTM's first layer from the occupied cells: the same actions, values and gradients as the
    dense convolution, on real body grids (the 24 x 24 paper grid and the 12 x 12 centre)."""
    from learner.config import EnvConfig
    from learner.convnets import ConvLSTMPolicy
    from learner.models import build_model
    from learner.envs import env_kwargs
    from learner.observations import grid_model_spec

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
