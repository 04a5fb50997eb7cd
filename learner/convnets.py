"""Grid policies: body space in, motor space out (`cnn`, `resnet`, `convlstm`).

Input: the dense body grid `obs["body_grid"]` (T x N x C x H x W, C = 20 by default) and the motor-space index
map `obs["motor_cells"]` (T x N x M x 3: depth, row, col of each action entry's motor; padding rows are cleared
in `obs["motor_mask"]`). The network maps the grid to three output grids of Q = 2 channels (one per depth
group) and H' x W' cells (23 x 23 with the paper's first kernel 4, padding 1): the action mean, the log std and
the value. `gather_motors` reads motor i's mean and log std from the cell of its position in its depth channel;
the value is the mean of the value grid over the body's motors' cells, those set in `obs["motor_mask"]` (the
gathers are learner.grids'). So one network drives bodies with any number of motors: M only sizes the index
map. The heads are convolved at the motors' cells only (each motor's 3 x 3 window of the last features: a
body's few motors of the grid's 2 x 121 cells), the same numbers as the whole output grids read there;
`heads(x)` without cells gives the grids (for a picture or a test). With `std_grid: false` the log std is no
output of the network but a learned Q x H' x W' parameter, one log std per motor cell (state-independent, as
the MLP's default).

Families (ModelConfig fields: `channels`, `first_kernel`, `kernel`):
- `cnn`: conv(first_kernel, padding 1) then 3x3 convs, `channels` wide, ReLU; three 3x3 heads.
- `resnet`: the first conv, then per entry of `channels` a residual block (two 3x3 convs, 1x1 projection
  when the width changes); three 3x3 heads.
- `convlstm`: ConvLSTM layers of `channels` (the paper's 32-64-128-128: first kernel 4, then 3, padding 1;
  about 2.4M parameters), recurrent state (h, c) per layer, reset at episode starts; three 3x3 heads on
  the last layer's h. The first layer's input convolution does not depend on the state, so it runs once
  for all T x N grids before the recurrence, on CPU from the grids' occupied cells only (learner.sparse_conv);
  each later layer convolves [x, h] in one call (`fused_gates`; 1.24x the learner's samples/s on 2 cores,
  `benchmarks/learner_speed.py --variants unfused occupied`). `gate_init`: `torch` (PyTorch's default conv
  init; the presets') or `orthogonal` (`ConvLSTMCell.orthogonal_init`: features an order of magnitude larger
  at the start, where the default's shrink through the layers). On CPU the cells' tanh is `fast_tanh`
  (2 sigmoid(2x) - 1; in a profiled PPO update this torch build's tanh took 5x the time of sigmoid on the
  same tensors, 9% of the update): `benchmarks/learner_speed.py --presets table1/convlstm --variants
  torch-tanh occupied`, 3 rounds on 2 cores: learner 1.09x, sampler 0.92x, serial 1.04x.

Grid normalisation (`obs_norm`, C channels): running statistics of the occupied cells' values per
channel; inputs are divided by the channels' RMS (empty cells stay 0).
"""

from __future__ import annotations

import torch
from torch import nn

from jsonwalker.learner.config import ModelConfig
from jsonwalker.learner.grids import gather_motors, masked_mean, motor_value
from jsonwalker.learner.models import ModelSpec, Policy, State
from jsonwalker.learner.normalizer import RunningNorm
from jsonwalker.learner.sparse_conv import occupied_conv2d


class GridNorm(RunningNorm):
    """Per-channel scale of a grid by the RMS of its occupied cells (no shift: empty cells stay zero)."""

    def update_grid(self, grid: torch.Tensor) -> None:
        """Merge the statistics of the occupied cells (any channel non-zero), gathered before the float64
        cast: a body covers a few percent of the grid."""
        self.update(grid.movedim(-3, -1)[(grid != 0).any(-3)])

    def forward(self, grid: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return grid
        return (grid / self._rms(grid.dtype)[:, None, None]).clamp(-self.clip, self.clip)

    def cells(self, values: torch.Tensor) -> torch.Tensor:
        """`forward` of cells' values given channels last (... x C): the same numbers, for the few occupied
        cells of a grid instead of the whole grid (`occupied_conv2d`'s `cells`)."""
        if not self.enabled:
            return values
        return (values / self._rms(values.dtype)).clamp(-self.clip, self.clip)

    def _rms(self, dtype: torch.dtype) -> torch.Tensor:
        return torch.sqrt(self.var + self.mean.pow(2) + self.eps).to(dtype)


class _Heads(nn.Module):
    """Mean, log std and value grids from the last features; `std_shape` (Q, H', W'): the log std is a learned
    parameter of that shape instead of a convolution of the features."""

    def __init__(self, inputs: int, depths: int, kernel: int, init_log_std: float,
                 std_shape: tuple[int, int, int] | None = None):
        super().__init__()
        pad = kernel // 2
        self.std_from_features = std_shape is None
        self.mean = nn.Conv2d(inputs, depths, kernel, padding=pad)
        if self.std_from_features:
            self.log_std = nn.Conv2d(inputs, depths, kernel, padding=pad)
        else:
            self.log_std_cells = nn.Parameter(torch.full(std_shape, init_log_std))
        self.value = nn.Conv2d(inputs, depths, kernel, padding=pad)
        stds = [(self.log_std, 0.01)] if self.std_from_features else []
        for conv, gain in [(self.mean, 0.01), *stds, (self.value, 1.0)]:
            nn.init.orthogonal_(conv.weight.flatten(1), gain)
            nn.init.zeros_(conv.bias)
        if self.std_from_features:
            nn.init.constant_(self.log_std.bias, init_log_std)

    def forward(self, x: torch.Tensor, cells: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x (B x F x H' x W') -> the mean, log std and value grids (B x Q x H' x W'), or with `cells`
        (B x M x 3: depth, row, col) their entries at those cells only (B x M each): the same numbers
        (within float rounding) as `gather_motors` of the grids, computed from each motor's kernel window
        of x (a few cells of the grid's hundreds)."""
        if cells is None:
            if self.std_from_features:
                log_std = self.log_std(x)
            else:
                log_std = self.log_std_cells.expand(x.shape[0], *self.log_std_cells.shape)
            return self.mean(x), log_std, self.value(x)
        convs = [self.mean, self.log_std, self.value] if self.std_from_features else [self.mean, self.value]
        out = _conv_at(x, cells, torch.cat([c.weight for c in convs]), torch.cat([c.bias for c in convs]))
        if self.std_from_features:
            mean, log_std, value = out.chunk(3, dim=-1)
        else:
            (mean, value), log_std = out.chunk(2, dim=-1), None
        depth = cells[..., :1].long()
        pick = lambda g: g.gather(-1, depth).squeeze(-1)  # noqa: E731
        if log_std is None:
            return pick(mean), gather_motors(self.log_std_cells.expand(x.shape[0], -1, -1, -1), cells), pick(value)
        return pick(mean), pick(log_std), pick(value)


def _conv_at(x: torch.Tensor, cells: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """conv2d(x, weight, bias, stride 1, padding k // 2) of x (B x F x H x W) at the cells' (row, col) only
    (cells B x M x 3, their depth unused; odd kernel k): B x M x out_channels."""
    b, f, h, w = x.shape
    k = weight.shape[-1]
    pad = k // 2
    xp = nn.functional.pad(x, (pad, pad, pad, pad)).flatten(2)      # B x F x S
    taps = torch.arange(k, device=x.device)
    rows = cells[..., 1].long()[..., None] + taps                   # B x M x k (padded coordinates)
    cols = cells[..., 2].long()[..., None] + taps
    where = (rows[..., :, None] * (w + 2 * pad) + cols[..., None, :]).flatten(-2)  # B x M x k*k
    m = where.shape[1]
    patch = xp.gather(2, where.flatten(1)[:, None, :].expand(b, f, -1)).view(b, f, m, k * k)
    return torch.einsum("bfmt,oft->bmo", patch, weight.flatten(2)) + bias


class GridPolicy(Policy):
    """Shared plumbing: normalise the grid, run `body` (B x C x H x W -> B x F x H' x W'), read the motors.
    `heads_at_motors`: the heads convolve the motors' cells only (False: the whole output grids, then gather;
    the same numbers; `benchmarks/learner_speed.py --variants full-heads occupied`)."""

    heads_at_motors = True

    def __init__(self, cfg: ModelConfig, spec: ModelSpec, **kw):
        super().__init__(cfg, spec, **kw)
        c, h, w = spec.grid_shape
        if c == 0:
            raise ValueError(f"model '{cfg.name}' needs grid observations: set env.obs_mode to grid or flat+grid")
        self.obs_norm = GridNorm(c, enabled=self.obs_norm.enabled)
        self.depths = spec.motor_shape[0]
        self.build(c)
        out = (h + 2 - cfg.first_kernel + 1, w + 2 - cfg.first_kernel + 1)
        self.heads = _Heads(cfg.channels[-1], self.depths, cfg.kernel, cfg.init_log_std,
                            None if cfg.std_grid else (self.depths, *out))
        if spec.motor_shape[1:] != out:
            raise ValueError(f"model '{cfg.name}' with first_kernel {cfg.first_kernel} gives {out[0]} x {out[1]} "
                             f"motor cells but the grid's motor map is {spec.motor_shape[1]} x {spec.motor_shape[2]}")

    def build(self, channels: int) -> None:
        raise NotImplementedError

    def update_normalizers(self, obs):
        self.obs_norm.update_grid(obs["body_grid"])

    def read_out(self, feat: torch.Tensor, obs: dict[str, torch.Tensor]):
        """feat (T x N x F x H' x W') -> mean, log_std (T x N x M), value (T x N)."""
        t, n = feat.shape[:2]
        cells = obs["motor_cells"]
        if self.heads_at_motors:
            mean, log_std, value = (v.unflatten(0, (t, n)) for v in self.heads(feat.flatten(0, 1),
                                                                                 cells.flatten(0, 1)))
            value = masked_mean(value, obs["motor_mask"])
        else:
            mean_g, std_g, value_g = self.heads(feat.flatten(0, 1))
            shape = (t, n, self.depths, *mean_g.shape[-2:])
            mean = gather_motors(mean_g.view(shape), cells)
            log_std = gather_motors(std_g.reshape(shape), cells)
            value = motor_value(value_g.view(shape), cells, obs["motor_mask"])
        return mean, log_std.clamp(self.cfg.log_std_min, self.cfg.log_std_max), value


class CNNPolicy(GridPolicy):
    def build(self, c: int) -> None:
        cfg = self.cfg
        layers: list[nn.Module] = [nn.Conv2d(c, cfg.channels[0], cfg.first_kernel, padding=1), nn.ReLU()]
        for a, b in zip(cfg.channels[:-1], cfg.channels[1:]):
            layers += [nn.Conv2d(a, b, cfg.kernel, padding=cfg.kernel // 2), nn.ReLU()]
        self.body = nn.Sequential(*layers)

    def core(self, obs, state, starts):
        x = self.obs_norm(obs["body_grid"])
        t, n = x.shape[:2]
        feat = self.body(x.flatten(0, 1))
        mean, log_std, value = self.read_out(feat.view(t, n, *feat.shape[1:]), obs)
        return mean, log_std, value, state


class _Residual(nn.Module):
    def __init__(self, a: int, b: int, kernel: int):
        super().__init__()
        self.conv1 = nn.Conv2d(a, b, kernel, padding=kernel // 2)
        self.conv2 = nn.Conv2d(b, b, kernel, padding=kernel // 2)
        self.skip = nn.Identity() if a == b else nn.Conv2d(a, b, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.skip(x) + self.conv2(torch.relu(self.conv1(x))))


class ResNetPolicy(CNNPolicy):
    def build(self, c: int) -> None:
        cfg = self.cfg
        blocks: list[nn.Module] = [nn.Conv2d(c, cfg.channels[0], cfg.first_kernel, padding=1), nn.ReLU()]
        for a, b in zip(cfg.channels[:1] + cfg.channels[:-1], cfg.channels):
            blocks.append(_Residual(a, b, cfg.kernel))
        self.body = nn.Sequential(*blocks)


class _SigmoidTanh(torch.autograd.Function):
    """tanh(x) computed as 2 sigmoid(2x) - 1, with tanh's own backward (1 - y^2) from the saved output."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        y = torch.sigmoid(x * 2).mul_(2).sub_(1)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)


def fast_tanh(x: torch.Tensor) -> torch.Tensor:
    """tanh within float rounding (3e-7 in float32, tests/test_models.py), on CPU as 2 sigmoid(2x) - 1 with
    tanh's backward (the speed: the module docstring). CUDA tensors take torch.tanh."""
    return torch.tanh(x) if x.is_cuda else _SigmoidTanh.apply(x)


class ConvLSTMCell(nn.Module):
    """h, c = ConvLSTM(x, (h, c)): the four gates (i, f, g, o) from the convolutions of x and of h.
    `tanh_by_sigmoid` (class attribute): its tanh is `fast_tanh` (False: torch.tanh)."""

    tanh_by_sigmoid = True

    def __init__(self, inputs: int, hidden: int, kernel: int, padding: int, hidden_kernel: int = 3):
        super().__init__()
        self.hidden = hidden
        self.x_conv = nn.Conv2d(inputs, 4 * hidden, kernel, padding=padding)
        self.h_conv = nn.Conv2d(hidden, 4 * hidden, hidden_kernel, padding=hidden_kernel // 2, bias=False)

    def orthogonal_init(self, gain: float = 2.0, forget_bias: float = 1.0) -> None:
        """Each gate's block of x_conv's and h_conv's weights orthogonal (rows of norm `gain`), biases 0 but the
        forget gate's (`forget_bias`). With PyTorch's default init the features shrink layer by layer (each
        layer's h is about sigmoid(o) * sigmoid(i) * g, a quarter of its gates): on bipedal grids the last h has
        a std of 0.035 and the value head's output of 0.004; with this init 0.32 and 0.16."""
        with torch.no_grad():
            for conv in (self.x_conv, self.h_conv):
                for block in conv.weight.chunk(4, dim=0):
                    nn.init.orthogonal_(block.flatten(1), gain)
            self.x_conv.bias.zero_()
            self.x_conv.bias[self.hidden:2 * self.hidden] = forget_bias

    @property
    def fusable(self) -> bool:
        """Whether x_conv and h_conv can run as one convolution of [x, h] (same kernel and padding)."""
        return (self.x_conv.kernel_size, self.x_conv.padding) == (self.h_conv.kernel_size, self.h_conv.padding)

    def fused_weight(self) -> torch.Tensor:
        """The weight of the one convolution over [x, h]: x_conv's and h_conv's side by side (the parameters
        stay two, so checkpoints keep their keys)."""
        return torch.cat([self.x_conv.weight, self.h_conv.weight], dim=1)

    def forward(self, x: torch.Tensor | None, h: torch.Tensor, c: torch.Tensor,
                x_gates: torch.Tensor | None = None, fused: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step. `x_gates`: `x_conv(x)` computed by the caller (then x is unused); `fused`: the
        `fused_weight()`, one convolution of [x, h] instead of two (the same sum in another order; one
        oneDNN call on twice the inputs runs faster than two, and one addition less)."""
        if x_gates is not None:
            gates = self.h_conv(h) + x_gates       # h_conv's first: the sum takes its layout, not x_gates' view
        elif fused is not None:
            gates = nn.functional.conv2d(torch.cat([x, h], dim=1), fused, self.x_conv.bias,
                                         padding=self.x_conv.padding)
        else:
            gates = self.x_conv(x) + self.h_conv(h)
        i, f, g, o = gates.chunk(4, dim=1)
        tanh = fast_tanh if self.tanh_by_sigmoid else torch.tanh
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * tanh(g)
        return torch.sigmoid(o) * tanh(c), c


class ConvLSTMPolicy(GridPolicy):
    recurrent = True
    occupied_first_layer = True
    fused_gates = True

    def build(self, c: int) -> None:
        cfg = self.cfg
        cells, inputs = [], c
        for k, width in enumerate(cfg.channels):
            kernel = cfg.first_kernel if k == 0 else cfg.kernel
            cells.append(ConvLSTMCell(inputs, width, kernel, padding=1 if k == 0 else cfg.kernel // 2))
            inputs = width
        self.cells = nn.ModuleList(cells)
        if cfg.gate_init == "orthogonal":
            for cell in self.cells:
                cell.orthogonal_init()
        elif cfg.gate_init != "torch":
            raise ValueError(f"model.gate_init must be 'torch' or 'orthogonal', not {cfg.gate_init!r}")

    def initial_state(self, n, device=None):
        _, h, w = self.spec.motor_shape
        state = {}
        for k, width in enumerate(self.cfg.channels):
            state[f"h{k}"] = torch.zeros(n, width, h, w, device=device)
            state[f"c{k}"] = torch.zeros(n, width, h, w, device=device)
        return state

    def _input_gates(self, obs) -> torch.Tensor:
        """The first layer's input convolution for all T x N grids at once; on CPU from their occupied cells
        only (`learner.sparse_conv`: the grid is ~95% empty; the same function as the dense convolution; a
        GPU runs the dense one, which needs no host sync for the cells' count), normalised there too."""
        x = obs["body_grid"]
        grids, conv = x.flatten(0, 1), self.cells[0].x_conv
        if self.occupied_first_layer and not x.is_cuda:
            gates = occupied_conv2d(grids, conv.weight, conv.bias, conv.padding[0], cells=self.obs_norm.cells)
        else:
            gates = conv(self.obs_norm(grids))
        return gates.unflatten(0, x.shape[:2])

    def _step(self, x_gates: torch.Tensor, state: State, keep: torch.Tensor | None,
              fused: list[torch.Tensor | None]) -> State:
        """One step of all layers; `keep` None: no episode starts at this step (the state carries over)."""
        new, x = {}, None
        for k, cell in enumerate(self.cells):
            h, c = state[f"h{k}"], state[f"c{k}"]
            if keep is not None:
                h, c = h * keep, c * keep
            h, c = cell(x, h, c, x_gates if k == 0 else None, fused[k])
            new[f"h{k}"], new[f"c{k}"] = h, c
            x = h
        return new

    def core(self, obs, state, starts, along: list[State] | None = None):
        """`along`: a list that receives the state before each step (`states_along`)."""
        gates = self._input_gates(obs)
        keep = (1.0 - starts.to(gates.dtype))[..., None, None, None]
        any_start = starts.any(1).tolist()  # one host sync; most steps start no episode
        fused = [cell.fused_weight() if k > 0 and self.fused_gates and cell.fusable else None
                 for k, cell in enumerate(self.cells)]
        last = len(self.cells) - 1
        outs = []
        for g, k, s in zip(gates.unbind(0), keep.unbind(0), any_start):
            if along is not None:
                along.append(state)
            state = self._step(g, state, k if s else None, fused)
            outs.append(state[f"h{last}"])
        mean, log_std, value = self.read_out(torch.stack(outs), obs)
        return mean, log_std, value, state

    def states_along(self, obs, state, starts):
        along: list[State] = []
        self.core(obs, state, starts, along)
        return along

    def evaluate_along(self, obs, state, starts, actions, action_mask=None):
        along: list[State] = []
        mean, log_std, value, _ = self.core(obs, state, starts, along)
        return self._evaluation(mean, log_std, value, actions, action_mask), along


def build_grid_model(cfg: ModelConfig, spec: ModelSpec, **kw) -> Policy:
    cls = {"cnn": CNNPolicy, "resnet": ResNetPolicy, "convlstm": ConvLSTMPolicy}[cfg.name]
    return cls(cfg, spec, **kw)
