"""Every model family on every bundled body: shapes, gradients, motor-space gathers, recurrent resets."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from jsonwalker import bodies
from jsonwalker.learner.config import ModelConfig
from jsonwalker.learner.convnets import ConvLSTMPolicy
from jsonwalker.learner.grids import gather_motors
from jsonwalker.learner.envs import EnvSizes
from jsonwalker.learner.models import ModelSpec, build_model
from jsonwalker.learner.observations import grid_model_spec

torch.set_num_threads(1)
BODIES = bodies.list_bodies()
ALL = [bodies.load_body(b) for b in BODIES]
SIZES = EnvSizes(max(b.obs_size for b in ALL), max(b.action_size for b in ALL))
SMALL = {  # CPU-sized presets of each family (the paper sizes are checked once below)
    "mlp": ModelConfig(name="mlp", hidden=[32, 32], lstm=16),
    "mlp-ff": ModelConfig(name="mlp", hidden=[32, 32], lstm=0),
    "flatmlp": ModelConfig(name="flatmlp", hidden=[32, 32], lstm=16),
    "cnn": ModelConfig(name="cnn", channels=[8, 8]),
    "resnet": ModelConfig(name="resnet", channels=[8, 8]),
    "convlstm": ModelConfig(name="convlstm", channels=[8, 8]),
}
MODE = {"mlp": "flat", "mlp-ff": "flat", "flatmlp": "flat+grid", "cnn": "grid", "resnet": "grid", "convlstm": "grid"}


def spec_for(mode: str) -> ModelSpec:
    if mode == "flat":
        return ModelSpec(obs_dim=SIZES.obs, action_dim=SIZES.action)
    from jsonwalker.learner.config import EnvConfig

    return grid_model_spec(EnvConfig(obs_mode=mode), SIZES)


def episode_obs(body: str, mode: str, steps: int, seed: int = 0, **kw) -> dict[str, torch.Tensor]:
    """T = steps observations (1 env) of a real JSONWalker with random actions: T x 1 x ... tensors."""
    env = gym.make("jsonwalker/JSONWalker-v0", body=body, pad_obs=SIZES.obs, pad_action=SIZES.action, obs_mode=mode,
                   **kw)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    out = []
    for _ in range(steps):
        out.append(obs if isinstance(obs, dict) else {"flat": obs})
        obs, *_ = env.step(env.action_space.sample())
    env.close()
    size = bodies.load_body(body).obs_size
    return {k: torch.as_tensor(np.stack([o[k] for o in out]))[:, None] for k in out[0]} | (
        {"flat_size": torch.full((steps, 1), size, dtype=torch.int16)} if "flat" in out[0] else {})


def mask_for(body: str, t: int) -> torch.Tensor:
    n = bodies.load_body(body).action_size
    return (torch.arange(SIZES.action) < n).expand(t, 1, SIZES.action)


@pytest.mark.parametrize("family", list(SMALL))
def test_shapes_and_gradients_on_every_bundled_body(family):
    torch.manual_seed(0)
    model = build_model(SMALL[family], spec_for(MODE[family]))
    for body in BODIES:
        t = 3
        obs = episode_obs(body, MODE[family], t)
        mask = mask_for(body, t)
        actions = torch.randn(t, 1, SIZES.action)
        starts = torch.tensor([[True], [False], [False]])
        model.zero_grad()
        out = model.evaluate(obs, model.initial_state(1), starts, actions, mask)
        assert out.logp.shape == out.entropy.shape == out.value.shape == (t, 1), (family, body)
        assert out.mean.shape == (t, 1, SIZES.action)
        (out.logp.sum() + out.value_head.sum() + out.entropy.sum()).backward()
        for name, p in model.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), (family, body, name)
        assert sum(float(p.grad.abs().sum()) > 0 for p in model.parameters()) >= 0.9 * len(list(model.parameters()))
        step = model.act({k: v[0] for k, v in obs.items()}, model.initial_state(1),
                         torch.ones(1, dtype=torch.bool), mask[0])
        assert step.actions.shape == (1, SIZES.action) and step.logp.shape == step.value.shape == (1,)


@pytest.mark.parametrize("family", list(SMALL))
def test_act_mean_is_acts_deterministic_step(family):
    """An evaluation's `act_mean` gives `act(deterministic=True)`'s actions and next state, bit for bit, over a
    few steps of a real episode with a reset in them (the recurrent state carried)."""
    torch.manual_seed(0)
    model = build_model(SMALL[family], spec_for(MODE[family]))
    obs = episode_obs("bipedal", MODE[family], 4)
    starts = torch.tensor([[True], [False], [True], [False]])
    a = b = model.initial_state(1)
    for t in range(4):
        frame = {k: v[t] for k, v in obs.items()}
        step = model.act(frame, a, starts[t], mask_for("bipedal", 4)[t], deterministic=True)
        mean, b = model.act_mean(frame, b, starts[t])
        assert torch.equal(mean, step.actions), (family, t)
        assert step.state.keys() == b.keys() and all(torch.equal(step.state[k], b[k]) for k in b), (family, t)
        a = step.state


def test_padded_action_entries_do_not_count():
    model = build_model(SMALL["mlp"], spec_for("flat"))
    obs = episode_obs("bipedal", "flat", 2)
    mask = mask_for("bipedal", 2)
    a = torch.zeros(2, 1, SIZES.action)
    b = a.clone()
    b[..., 4:] = 5.0  # junk in the padding
    state = model.initial_state(1)
    starts = torch.ones(2, 1, dtype=torch.bool)
    assert torch.equal(model.evaluate(obs, state, starts, a, mask).logp, model.evaluate(obs, state, starts, b, mask).logp)
    ref = torch.distributions.Normal(model.evaluate(obs, state, starts, a, mask).mean[..., :4], model.log_std[:4].exp())
    assert torch.allclose(model.evaluate(obs, state, starts, a, mask).logp, ref.log_prob(a[..., :4]).sum(-1), atol=1e-5)


def test_paper_sizes():
    mlp = build_model(ModelConfig(name="mlp"), ModelSpec(obs_dim=43, action_dim=4))
    assert [m.out_features for m in mlp.trunk if isinstance(m, torch.nn.Linear)] == [256, 256, 128, 128]
    assert mlp.lstm.size == 128 and isinstance(mlp.trunk[1], torch.nn.LeakyReLU)
    conv = build_model(ModelConfig(name="convlstm"), spec_for("grid"))
    n = sum(p.numel() for p in conv.parameters())
    assert 2.2e6 < n < 2.6e6, n  # the paper: about 2.4M
    assert [c.x_conv.kernel_size for c in conv.cells] == [(4, 4), (3, 3), (3, 3), (3, 3)]
    assert [c.hidden for c in conv.cells] == [32, 64, 128, 128]
    state = conv.initial_state(1)
    assert state["h0"].shape == (1, 32, 23, 23) and state["h3"].shape == (1, 128, 23, 23)
    with torch.no_grad():
        obs = episode_obs("dog", "grid", 1)
        mean, log_std, value, _ = conv.core(obs, state, torch.ones(1, 1, dtype=torch.bool))
    assert mean.shape == log_std.shape == (1, 1, SIZES.action) and value.shape == (1, 1)


def test_fast_tanh_is_tanh_with_tanh_s_gradient():
    """`fast_tanh` (2 sigmoid(2x) - 1) against torch.tanh: values within float rounding over the whole range
    (saturation at +-1, no nan far out), the gradient 1 - tanh^2, double-precision gradcheck."""
    from jsonwalker.learner.convnets import fast_tanh

    x = torch.cat([torch.linspace(-30, 30, 2001), torch.tensor([-1e4, -88.0, 0.0, 88.0, 1e4])])
    torch.testing.assert_close(fast_tanh(x), torch.tanh(x), rtol=0, atol=3e-7)
    assert fast_tanh(torch.tensor([-1e4, 1e4])).tolist() == [-1.0, 1.0]
    strided = torch.randn(4, 32, 5, 5)[:, 16:24]                    # a gate chunk, as the cells take it
    xa, xb = strided.clone().requires_grad_(), strided.clone().requires_grad_()
    probe = torch.randn(4, 8, 5, 5)
    (fast_tanh(xa) * probe).sum().backward()
    (torch.tanh(xb) * probe).sum().backward()
    torch.testing.assert_close(xa.grad, xb.grad, rtol=1e-5, atol=1e-6)
    assert torch.autograd.gradcheck(fast_tanh, torch.randn(3, 4, dtype=torch.float64, requires_grad=True))


def test_convlstm_with_fast_tanh_is_the_torch_tanh_model():
    """The cells' tanh through `fast_tanh` (the default) or torch.tanh: the same outputs and gradients
    within float rounding on real body grids."""
    from jsonwalker.learner.convnets import ConvLSTMCell

    torch.manual_seed(0)
    model = build_model(ModelConfig(name="convlstm", channels=[8, 8, 8]), spec_for("grid"))
    obs = episode_obs("bipedal", "grid", 12)
    starts = torch.zeros(12, 1, dtype=torch.bool)
    starts[0] = True
    out = {}
    try:
        for fast in (False, True):
            ConvLSTMCell.tanh_by_sigmoid = fast
            mean, log_std, value, last = model.core(obs, model.initial_state(1), starts)
            loss = mean.square().sum() + value.square().sum() + sum(v.square().sum() for v in last.values())
            out[fast] = (mean, value, *last.values(), *torch.autograd.grad(loss, list(model.parameters())))
    finally:
        ConvLSTMCell.tanh_by_sigmoid = True
    for got, want in zip(out[True], out[False]):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
    assert out[True][0].abs().max() > 0 and not torch.equal(out[True][2], out[False][2])


def test_convlstm_fused_gate_convolution_is_the_two_convolutions():
    """Layers after the first convolve [x, h] in one call (`fused_gates`): the outputs and every gradient
    are those of x_conv(x) + h_conv(h), up to the float sums' order. The state is reset only at steps with
    an episode start, and there only for the env that starts."""
    torch.manual_seed(0)
    model = build_model(ModelConfig(name="convlstm", channels=[8, 8, 8]), spec_for("grid"))
    assert [c.fusable for c in model.cells] == [False, True, True]        # the first layer's kernel is 4
    obs = {k: v.expand(v.shape[0], 3, *v.shape[2:]) for k, v in episode_obs("bipedal", "grid", 12).items()}
    starts = torch.zeros(12, 3, dtype=torch.bool)
    starts[0], starts[6, 1] = True, True                                   # one env starts again mid-way
    state = {k: torch.randn_like(v) for k, v in model.initial_state(3).items()}
    out = {}
    for fused in (False, True):
        model.fused_gates = fused
        mean, log_std, value, last = model.core(obs, state, starts)
        loss = (mean.square().sum() + log_std.square().sum() + value.square().sum()
                + sum(v.square().sum() for v in last.values()))
        out[fused] = (mean, value, *last.values(), *torch.autograd.grad(loss, list(model.parameters())))
    assert ConvLSTMPolicy.fused_gates                                      # the default path is the fused one
    for got, want in zip(out[True], out[False]):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    assert out[True][0].abs().max() > 0 and not torch.equal(out[True][0], out[False][0])
    fresh = torch.zeros(6, 3, dtype=torch.bool)
    fresh[0] = True
    with torch.no_grad():
        again = model.core({k: v[6:] for k, v in obs.items()}, state, fresh)[0]
    assert torch.equal(again[:, 1], out[True][0][6:, 1].detach())             # env 1 started afresh at step 6
    assert not torch.allclose(again[:, 0], out[True][0][6:, 0].detach())      # env 0 carried its state on


def test_motor_map_gather():
    q, h, w = 2, 5, 7
    grid = torch.arange(q * h * w, dtype=torch.float32).view(q, h, w).expand(3, q, h, w).clone()  # 3 in a batch
    cells = torch.tensor([[[0, 0, 0], [1, 4, 6], [0, 2, 3]]] * 3)
    out = gather_motors(grid, cells)
    expect = torch.tensor([grid[0, d, r, c] for d, r, c in cells[0].tolist()])
    assert torch.equal(out, expect.expand(3, 3))


@pytest.mark.parametrize("family", ["cnn", "convlstm"])
def test_model_reads_actions_and_value_at_the_motor_cells(family):
    """The mean of motor i is the mean grid at its (depth, row, col); the value is the motors' mean value cell."""
    torch.manual_seed(1)
    model = build_model(SMALL[family], spec_for("grid"))
    features = {}
    model.heads.register_forward_hook(lambda mod, inp, out: features.update(x=inp[0]))
    obs = episode_obs("humanoid", "grid", 1)
    mask = mask_for("humanoid", 1)
    with torch.no_grad():
        mean, log_std, value, _ = model.core(obs, model.initial_state(1), torch.ones(1, 1, dtype=torch.bool))
        mean_g, std_g, value_g = (g[0] for g in model.heads(features["x"]))  # the whole output grids
    cells = obs["motor_cells"][0, 0]
    n = int(mask.sum())
    assert n >= 8 and mean_g.shape == (2, 23, 23)
    for i in range(n):
        d, r, c = cells[i].tolist()
        torch.testing.assert_close(mean[0, 0, i], mean_g[d, r, c], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(log_std[0, 0, i], std_g[d, r, c], rtol=1e-5, atol=1e-6)
    v = torch.stack([value_g[tuple(cells[i].tolist())] for i in range(n)]).mean()
    torch.testing.assert_close(value[0, 0], v, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("family", ["cnn", "resnet", "convlstm"])
@pytest.mark.parametrize("std_grid", [True, False])
def test_heads_at_the_motor_cells_compute_the_whole_grid_heads_function(family, std_grid, monkeypatch):
    """The heads convolve only the motors' kernel windows (GridPolicy.heads_at_motors): the same actions,
    log stds, values and parameter gradients as the whole-grid heads read at the motor cells, for a body
    with padded motor rows (a bipedal's 4 motors in the humanoid's padding) and episode starts mid-way."""
    import dataclasses

    from jsonwalker.learner.convnets import GridPolicy

    torch.manual_seed(2)
    model = build_model(dataclasses.replace(SMALL[family], std_grid=std_grid), spec_for("grid"))
    humanoid, bipedal = episode_obs("humanoid", "grid", 6), episode_obs("bipedal", "grid", 6)
    obs = {k: torch.cat([humanoid[k], bipedal[k]], 1) for k in humanoid}
    assert obs["motor_mask"][0, 1].sum() == 4 < obs["motor_mask"][0, 0].sum()
    starts = torch.zeros(6, 2, dtype=torch.bool)
    starts[0] = starts[3] = True
    results = []
    for at_motors in (True, False):
        monkeypatch.setattr(GridPolicy, "heads_at_motors", at_motors)
        model.zero_grad()
        mean, log_std, value, _ = model.core(obs, model.initial_state(2), starts)
        (mean.square().sum() + log_std.sum() + value.sum()).backward()
        results.append(((mean, log_std, value), {k: p.grad.clone() for k, p in model.named_parameters()}))
    (ours, ours_grad), (full, full_grad) = results
    for a, b in zip(ours, full):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert ours_grad.keys() == full_grad.keys() and any(k.startswith("heads.") for k in ours_grad)
    for k in full_grad:
        torch.testing.assert_close(ours_grad[k], full_grad[k], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("family", ["cnn", "convlstm"])
def test_grid_models_std_is_an_output_grid_or_a_learned_cell_parameter(family):
    """std_grid (the default, the paper's): each motor's log std is read from an output grid, so it changes with
    the observation. std_grid false: it is the learned log_std_cells entry of its motor cell, the same for every
    observation, starting at init_log_std, and the loss's gradient reaches exactly the cells of the motors."""
    import dataclasses

    torch.manual_seed(3)
    obs = episode_obs("humanoid", "grid", 5)
    mask = mask_for("humanoid", 5)
    starts = torch.ones(5, 1, dtype=torch.bool)
    cfg = dataclasses.replace(SMALL[family], init_log_std=-0.7)
    by_features = build_model(cfg, spec_for("grid"))
    _, log_std, _, _ = by_features.core(obs, by_features.initial_state(1), starts)
    assert not torch.allclose(log_std[0], log_std[-1])

    cells_model = build_model(dataclasses.replace(cfg, std_grid=False), spec_for("grid"))
    assert not hasattr(cells_model.heads, "log_std")
    table = cells_model.heads.log_std_cells
    assert table.shape == (2, 23, 23) and torch.all(table == -0.7)
    with torch.no_grad():
        table.copy_(0.3 * torch.randn_like(table))  # inside the clamp: every motor cell gets a gradient
    mean, log_std, _, _ = cells_model.core(obs, cells_model.initial_state(1), starts)
    cells = obs["motor_cells"][0, 0]
    n = int(mask[0, 0].sum())
    expect = torch.stack([table[tuple(cells[i].tolist())] for i in range(n)])
    for t in range(5):
        assert torch.equal(log_std[t, 0, :n], expect)
    actions = torch.randn(5, 1, cells_model.spec.action_dim)
    out = cells_model.evaluate(obs, cells_model.initial_state(1), starts, actions, mask)
    (out.logp.sum() + out.entropy.sum()).backward()
    touched = {tuple(c) for c in table.grad.nonzero().tolist()}
    assert touched == {tuple(cells[i].tolist()) for i in range(n)}


@pytest.mark.parametrize("family", ["mlp", "flatmlp", "convlstm"])
def test_recurrent_state_resets_at_episode_starts(family):
    """After a start flag the outputs equal those of a fresh state; a sequence equals its step-by-step run."""
    torch.manual_seed(2)
    model = build_model(SMALL[family], spec_for(MODE[family]))
    assert model.recurrent
    t, k = 6, 3
    obs = episode_obs("raptor", MODE[family], t)
    mask = mask_for("raptor", t)
    starts = torch.zeros(t, 1, dtype=torch.bool)
    starts[k] = True
    random_state = {n: torch.randn_like(v) for n, v in model.initial_state(1).items()}
    with torch.no_grad():
        mean, _, value, _ = model.core(obs, random_state, starts)
        tail = {n: v[k:] for n, v in obs.items()}
        mean2, _, value2, _ = model.core(tail, model.initial_state(1), torch.zeros(t - k, 1, dtype=torch.bool))
        assert torch.allclose(mean[k:], mean2, atol=1e-6) and torch.allclose(value[k:], value2, atol=1e-6)
        # before the reset, the random start state matters
        mean3, _, _, _ = model.core(obs, model.initial_state(1), starts)
        assert not torch.allclose(mean[:k], mean3[:k])
        # the fused sequence equals T single steps that carry the state
        state, steps = random_state, []
        for i in range(t):
            m, _, _, state = model.core({n: v[i:i + 1] for n, v in obs.items()}, state, starts[i:i + 1])
            steps.append(m)
        assert torch.allclose(torch.cat(steps), mean, atol=1e-5)
        # states_along gives the state before each step: restarting from it reproduces the suffix
        along = model.states_along(obs, random_state, starts)
        m4, _, _, _ = model.core({n: v[2:] for n, v in obs.items()}, along[2], starts[2:])
        assert torch.allclose(m4, mean[2:], atol=1e-5)
        # evaluate_along (PPO's value pass) gives evaluate's numbers and states_along's states
        actions = torch.randn(t, 1, model.spec.action_dim)
        ev, along2 = model.evaluate_along(obs, random_state, starts, actions, mask)
        ev1 = model.evaluate(obs, random_state, starts, actions, mask)
        for a, b in zip(ev, ev1):
            assert torch.allclose(a, b, atol=1e-6)
        assert len(along2) == len(along) == t
        for s2, s1 in zip(along2, along):
            assert s2.keys() == s1.keys() and all(torch.allclose(s2[n], s1[n], atol=1e-6) for n in s1)


def test_flatmlp_sparse_first_layer_equals_the_dense_product():
    """FlatMLP sums its first layer over the occupied cells only: the same outputs and gradients as the dense
    product over [flat state, all occupancy cells], on real bodies, and model_inputs may be applied first."""
    torch.manual_seed(0)
    model = build_model(SMALL["flatmlp"], spec_for("flat+grid"))
    for body in ("bipedal", "centipede"):
        obs = episode_obs(body, "flat+grid", 12)
        dense = model.trunk(model.features(obs))
        sparse = model.embed(obs)
        assert dense.abs().max() > 0 and model.features(obs)[..., model.spec.obs_dim:].count_nonzero() > 0
        torch.testing.assert_close(sparse, dense, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(model.embed(model.model_inputs(obs)), sparse, rtol=0, atol=0)
        g_dense = torch.autograd.grad(dense.square().sum(), model.trunk[0].weight)[0]
        g_sparse = torch.autograd.grad(model.embed(obs).square().sum(), model.trunk[0].weight)[0]
        torch.testing.assert_close(g_sparse, g_dense, rtol=1e-4, atol=1e-5)


def test_unknown_model_name():
    with pytest.raises(ValueError, match="unknown model"):
        build_model(ModelConfig(name="perceiver"), ModelSpec(obs_dim=3, action_dim=1))


def test_orthogonal_gate_init_keeps_the_convlstm_features_at_scale():
    """model.gate_init orthogonal: each gate's block of weights has orthogonal rows of norm 2, the forget gate's
    bias is 1 and the others 0; on a real bipedal episode the last layer's features and the value come out an
    order of magnitude larger than with PyTorch's default init, whose features shrink layer by layer. An
    unknown name is an error that names the field."""
    import dataclasses

    obs = episode_obs("bipedal", "grid", 30)
    starts = torch.zeros(30, 1, dtype=torch.bool)
    starts[0] = True
    spread = {}
    for init in ("torch", "orthogonal"):
        torch.manual_seed(0)
        model = build_model(dataclasses.replace(SMALL["convlstm"], channels=[8, 8, 8], gate_init=init),
                            spec_for("grid"))
        along: list = []
        with torch.no_grad():
            _, _, value, _ = model.core(obs, model.initial_state(1), starts, along)
        spread[init] = (torch.stack([s["h2"] for s in along[5:]]).std(), value.std())
    for cell in model.cells:
        for conv in (cell.x_conv, cell.h_conv):
            for block in conv.weight.detach().chunk(4):
                rows = block.flatten(1)
                torch.testing.assert_close(rows @ rows.T, 4 * torch.eye(rows.shape[0]), atol=1e-4, rtol=0)
        h = cell.hidden
        assert torch.equal(cell.x_conv.bias.detach(), torch.cat([torch.zeros(h), torch.ones(h), torch.zeros(2 * h)]))
    (h_torch, v_torch), (h_orth, v_orth) = spread["torch"], spread["orthogonal"]
    assert h_orth > 5 * h_torch and v_orth > 5 * v_torch, spread
    with pytest.raises(ValueError, match="model.gate_init"):
        build_model(dataclasses.replace(SMALL["convlstm"], gate_init="xavier"), spec_for("grid"))
    from jsonwalker.learner.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="model.gate_init 'xavier'"):
        load_config(None, ["model.gate_init=xavier"])
