"""Gaussian policies with a value head, built from config by name: `build_model(cfg.model, spec)`.

Every model is a `Policy`: a torch module that maps observations to an action mean and log std (one per
action entry) and a value, optionally through a recurrent state. Inputs are time-major: each observation
tensor is T x N x ... (T steps of N envs) and `starts` (T x N, 1 where a step begins a new episode) resets
the recurrent state *before* that step is processed, both while sampling (T = 1) and while training on a
fragment (T = its length, starting from the state stored with it). Feed-forward models have an empty state.

    policy = build_model(cfg.model, ModelSpec(obs_dim=24, action_dim=4))
    state = policy.initial_state(n)                      # {} or {"h": ..., "c": ...}
    step = policy.act(obs, state, starts, action_mask)   # sampling: actions, logp, value, next state
    actions, state = policy.act_mean(obs, state, starts)  # evaluation: the mean action, next state
    out = policy.evaluate(obs, state, starts, actions, action_mask)   # training: logp, entropy, values

`action_mask` (N x A or T x N x A, bool) says which action entries the envs' bodies have: log-probs and
entropies sum over those only. It is an argument, never a key of the observation dict. What a model needs
of the body's structure to compute its outputs is part of the observation: the grid models average their
value over `obs["motor_mask"]`, the MLPs zero the padding of `obs["flat"]` past `obs["flat_size"]`.

Observations are a dict of tensors (`learner.observations` turns a fragment's numpy arrays into them):
"flat" (T x N x D) and "flat_size" (T x N, the body's real entries; the rest is padding) for the MLPs; the grid models read "body_grid" (T x N x C x H x W, dense) and the
motor-space index map "motor_cells". Normalisation lives inside the model (`obs_norm`, `value_norm`: running statistics as buffers,
so they are part of the weights and of every checkpoint); the value head predicts the normalised return and
`value` is in reward units.

Families (the fields of `ModelConfig` each reads):
- `mlp`: per frame `hidden` (256-256-128-128) LeakyReLU, then an LSTM cell of `lstm` (128; 0 makes it
  feed-forward) - "late fusion"; value and mean heads read [features, LSTM output]; state-independent
  log std (or predicted, `state_dependent_std`).
- `flatmlp`: the same on [flat state, flattened occupancy channels of the body grid].
- `cnn`, `resnet`, `convlstm`: convolutions over the body grid with value / mean / std grids read through the
  motor-space index maps (learner.convnets); `std_grid: false` swaps the std grid for a learned log std per
  motor cell (state-independent, as the MLP's).
- `transformer`: self-attention over limb tokens (`bodies.tokens`, env.obs_mode "tokens"), an LSTM on the
  hull token, the mean and value read from the motors' tokens (learner.transformer).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import nn

from jsonwalker.learner.config import ModelConfig
from jsonwalker.learner.normalizer import PaddedNorm, RunningNorm

State = dict[str, torch.Tensor]


@dataclass(frozen=True)
class ModelSpec:
    """Sizes a model is built for (from the env, not the body: padded sizes)."""

    obs_dim: int
    action_dim: int
    grid_shape: tuple[int, int, int] = (0, 0, 0)      # C, H, W of the body grid (grid models, flatmlp)
    motor_shape: tuple[int, int, int] = (0, 0, 0)     # Q, H', W' of the motor grid (grid models)
    occupancy_channels: tuple[int, ...] = field(default=())  # the grid's indicator channels (flatmlp)
    grid_lidar: bool = False                          # the body grid has the lidar channel (env.grid_lidar)
    tokens: bool = False                              # token observations (env.obs_mode tokens: transformer)


class Step(NamedTuple):
    actions: torch.Tensor   # N x A (unclipped samples; the env clips)
    logp: torch.Tensor      # N
    value: torch.Tensor     # N, reward units
    state: State


class Evaluation(NamedTuple):
    logp: torch.Tensor        # T x N
    entropy: torch.Tensor     # T x N
    value_head: torch.Tensor  # T x N, normalised (what the value loss compares)
    value: torch.Tensor       # T x N, reward units
    mean: torch.Tensor        # T x N x A


def masked_normal(mean: torch.Tensor, log_std: torch.Tensor, actions: torch.Tensor,
                  mask: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Log-prob and entropy of a diagonal Gaussian, summed over the action entries where mask is set."""
    log_std = log_std.expand_as(mean)
    z = (actions - mean) * torch.exp(-log_std)
    logp = -0.5 * z.pow(2) - log_std - 0.5 * torch.log(torch.tensor(2 * torch.pi, dtype=mean.dtype))
    ent = log_std + 0.5 + 0.5 * torch.log(torch.tensor(2 * torch.pi, dtype=mean.dtype))
    if mask is not None:
        m = mask.to(mean.dtype)
        return (logp * m).sum(-1), (ent * m).sum(-1)
    return logp.sum(-1), ent.sum(-1)


class Policy(nn.Module):
    """Base class: subclasses set `recurrent` and implement `core` (and `initial_state` if recurrent)."""

    recurrent = False

    def __init__(self, cfg: ModelConfig, spec: ModelSpec, normalize_obs: bool = True, normalize_value: bool = True):
        super().__init__()
        self.cfg, self.spec = cfg, spec
        self.obs_norm: RunningNorm = PaddedNorm(spec.obs_dim, enabled=normalize_obs)
        self.value_norm = RunningNorm((), clip=0.0, enabled=normalize_value)

    def initial_state(self, n: int, device: torch.device | str | None = None) -> State:
        return {}

    def core(self, obs: dict[str, torch.Tensor], state: State, starts: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, State]:
        """(mean T x N x A, log_std broadcastable to it, value head T x N, state after the last step)."""
        raise NotImplementedError

    def model_inputs(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The observation entries this model reads, in the form it reads them (idempotent): the learner applies
        it to a batch once, before copying it into minibatches every epoch, so a model that reads a few grid
        channels does not carry all of them through the update."""
        return obs

    def update_normalizers(self, obs: dict[str, torch.Tensor]) -> None:
        """Learner only, after training on `obs`: merge the raw observations' statistics (so the data is
        trained on with the statistics it was sampled with)."""
        self.obs_norm.update(obs["flat"], obs["flat_size"])

    @torch.no_grad()
    def act(self, obs: dict[str, torch.Tensor], state: State, starts: torch.Tensor,
            action_mask: torch.Tensor | None = None, deterministic: bool = False) -> Step:
        """One step for N envs: obs values are N x ..., starts N, action_mask N x A (None: all entries)."""
        mean, log_std, v, state = self.core({k: x.unsqueeze(0) for k, x in obs.items()}, state, starts.unsqueeze(0))
        mean, v = mean[0], v[0]
        log_std = log_std.expand_as(mean) if log_std.dim() == 1 else log_std[0]
        actions = mean if deterministic else mean + torch.randn_like(mean) * log_std.exp()
        logp, _ = masked_normal(mean, log_std, actions, action_mask)
        return Step(actions, logp, self.value_norm.denormalize(v), state)

    @torch.no_grad()
    def act_mean(self, obs: dict[str, torch.Tensor], state: State, starts: torch.Tensor
                 ) -> tuple[torch.Tensor, State]:
        """`act`'s deterministic actions (the mean, N x A) and next state, without the log-prob and value an
        evaluation has no use for (a fifth of `act`'s time for an MLP at 32 envs)."""
        mean, _, _, state = self.core({k: x.unsqueeze(0) for k, x in obs.items()}, state, starts.unsqueeze(0))
        return mean[0], state

    def evaluate(self, obs: dict[str, torch.Tensor], state: State, starts: torch.Tensor,
                 actions: torch.Tensor, action_mask: torch.Tensor | None = None) -> Evaluation:
        """Whole sequences (T x N) from `state`: log-probs of `actions`, entropy and values, with gradients."""
        return self._evaluation(*self.core(obs, state, starts)[:3], actions, action_mask)

    def evaluate_along(self, obs: dict[str, torch.Tensor], state: State, starts: torch.Tensor,
                       actions: torch.Tensor, action_mask: torch.Tensor | None = None
                       ) -> tuple[Evaluation, list[State]]:
        """`evaluate` and `states_along` of the same steps; a model whose step loop yields both overrides it
        with one pass (PPO's value pass gives the BPTT chunks' start states for free)."""
        return self.evaluate(obs, state, starts, actions, action_mask), self.states_along(obs, state, starts)

    def _evaluation(self, mean: torch.Tensor, log_std: torch.Tensor, v: torch.Tensor, actions: torch.Tensor,
                    action_mask: torch.Tensor | None) -> Evaluation:
        logp, ent = masked_normal(mean, log_std, actions, action_mask)
        return Evaluation(logp, ent, v, self.value_norm.denormalize(v.detach()), mean)

    def states_along(self, obs: dict[str, torch.Tensor], state: State, starts: torch.Tensor) -> list[State]:
        """The recurrent state before each of the T steps (before that step's reset), without gradients:
        the start states of BPTT chunks when `algo.bptt_length` cuts fragments shorter."""
        return [{} for _ in range(starts.shape[0])]


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.LeakyReLU()]
    return nn.Sequential(*layers)


def _init(module: nn.Module, gain: float) -> None:
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight, gain)
        nn.init.zeros_(module.bias)


class LSTMStack(nn.Module):
    """One LSTM layer unrolled over T steps with resets: the recurrent part of the MLP families.

    The T axis is cut at every step where some env starts an episode; each piece runs through the fused
    `nn.LSTM` with the state zeroed for the envs that start there (exactly the step-by-step cell with
    resets, several times faster on a CPU than a Python loop over `nn.LSTMCell`). A single step (`act`) runs
    the fused cell (`torch.lstm_cell`, the same weights): on a CPU nn.LSTM's set-up of a one-step
    sequence costs more than the step (act 1.6x faster for 16 envs; the same function within float rounding).
    """

    def __init__(self, inputs: int, size: int):
        super().__init__()
        self.lstm = nn.LSTM(inputs, size)
        self.size = size

    def forward(self, x: torch.Tensor, state: State, starts: torch.Tensor) -> tuple[torch.Tensor, State]:
        if x.shape[0] == 1:  # one step (act): the fused cell, without nn.LSTM's per-call sequence set-up
            h, c = self._cell(x[0], state, starts[0])
            return h.unsqueeze(0), {"h": h, "c": c}
        h, c = state["h"].unsqueeze(0), state["c"].unsqueeze(0)
        keep = (1.0 - starts.to(x.dtype)).unsqueeze(-1)  # T x N x 1
        t_len = x.shape[0]
        cuts = [0] + [int(t) for t in torch.nonzero(starts[1:].any(-1)).flatten() + 1] + [t_len]
        outs = []
        for a, b in zip(cuts[:-1], cuts[1:]):
            out, (h, c) = self.lstm(x[a:b], (h * keep[a], c * keep[a]))
            outs.append(out)
        return torch.cat(outs) if len(outs) > 1 else outs[0], {"h": h[0], "c": c[0]}

    def _cell(self, x: torch.Tensor, state: State, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step of the layer for N envs (x N x inputs, starts N): the state zeroed where an episode starts."""
        keep = (1.0 - starts.to(x.dtype)).unsqueeze(-1)
        m = self.lstm
        return torch.lstm_cell(x, (state["h"] * keep, state["c"] * keep), m.weight_ih_l0, m.weight_hh_l0,
                                   m.bias_ih_l0, m.bias_hh_l0)

    def step_states(self, x: torch.Tensor, state: State, starts: torch.Tensor) -> list[State]:
        """The state before each step (before its reset), without the outputs."""
        out = []
        for t in range(x.shape[0]):
            out.append(state)
            h, c = self._cell(x[t], state, starts[t])
            state = {"h": h, "c": c}
        return out


class MLPPolicy(Policy):
    """`mlp`: hidden LeakyReLU layers per frame, then an LSTM cell (late fusion), then the heads."""

    def __init__(self, cfg: ModelConfig, spec: ModelSpec, **kw):
        super().__init__(cfg, spec, **kw)
        self.recurrent = cfg.lstm > 0
        inputs = self.input_size()
        self.trunk = _mlp([inputs] + list(cfg.hidden))
        feat = cfg.hidden[-1] if cfg.hidden else inputs
        self.lstm = LSTMStack(feat, cfg.lstm) if self.recurrent else None
        head_in = feat + (cfg.lstm if self.recurrent else 0)
        self.mean_head = nn.Linear(head_in, spec.action_dim)
        self.value_head = nn.Linear(head_in, 1)
        if cfg.state_dependent_std:
            self.std_head = nn.Linear(head_in, spec.action_dim)
        else:
            self.log_std = nn.Parameter(torch.full((spec.action_dim,), cfg.init_log_std))
        self.apply(lambda m: _init(m, 2 ** 0.5))
        _init(self.mean_head, 0.01)
        _init(self.value_head, 1.0)
        if cfg.state_dependent_std:
            _init(self.std_head, 0.01)
            nn.init.constant_(self.std_head.bias, cfg.init_log_std)

    def input_size(self) -> int:
        return self.spec.obs_dim

    def features(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.obs_norm(obs["flat"], obs["flat_size"])

    def embed(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The hidden layers' output for each frame (T x N x hidden[-1])."""
        return self.trunk(self.features(obs))

    def initial_state(self, n: int, device: torch.device | str | None = None) -> State:
        if not self.recurrent:
            return {}
        z = torch.zeros(n, self.cfg.lstm, device=device)
        return {"h": z, "c": z.clone()}

    def core(self, obs, state, starts):
        feat = self.embed(obs)
        if self.lstm is not None:
            out, state = self.lstm(feat, state, starts)
            feat = torch.cat([feat, out], -1)
        mean = self.mean_head(feat)
        if self.cfg.state_dependent_std:
            log_std = self.std_head(feat).clamp(self.cfg.log_std_min, self.cfg.log_std_max)
        else:
            log_std = self.log_std.clamp(self.cfg.log_std_min, self.cfg.log_std_max)
        return mean, log_std, self.value_head(feat).squeeze(-1), state

    def states_along(self, obs, state, starts):
        """Recurrent state before each step (before its reset): the start states of BPTT chunks."""
        if self.lstm is None:
            return [{} for _ in range(starts.shape[0])]
        return self.lstm.step_states(self.embed(obs), state, starts)


class FlatMLPPolicy(MLPPolicy):
    """`flatmlp`: the MLP on [flat state, flattened occupancy (indicator) channels of the body grid]."""

    def input_size(self) -> int:
        c, h, w = self.spec.grid_shape
        return self.spec.obs_dim + len(self.spec.occupancy_channels) * h * w

    def model_inputs(self, obs):
        """The flat state and the occupied cells of the occupancy channels: `cells` (..., K) positions in the
        flattened channels and `weights` (..., K) their values, K the most any frame has (0 pads)."""
        if "body_grid" not in obs:
            return obs
        occ = obs["body_grid"][..., list(self.spec.occupancy_channels), :, :].flatten(-3)
        k = max(1, int((occ != 0).sum(-1).max()))
        weights, cells = occ.topk(k, -1)
        return {"flat": obs["flat"], "flat_size": obs["flat_size"], "cells": cells, "weights": weights}

    def features(self, obs):
        obs = self.model_inputs(obs)
        occ = obs["weights"].new_zeros(*obs["cells"].shape[:-1], self.input_size() - self.spec.obs_dim)
        occ.scatter_add_(-1, obs["cells"], obs["weights"])
        return torch.cat([self.obs_norm(obs["flat"], obs["flat_size"]), occ], -1)

    def embed(self, obs):
        """`features` through the trunk, the first layer's occupancy part summed over the occupied cells only
        (a body covers a few dozen of the 1,152 cells: the dense product was most of FlatMLP's update time)."""
        obs = self.model_inputs(obs)
        first, d = self.trunk[0], self.spec.obs_dim
        x = nn.functional.linear(self.obs_norm(obs["flat"], obs["flat_size"]), first.weight[:, :d], first.bias)
        k = obs["cells"].shape[-1]
        y = nn.functional.embedding_bag(obs["cells"].reshape(-1, k), first.weight[:, d:].T.contiguous(), mode="sum",
                                        per_sample_weights=obs["weights"].reshape(-1, k))
        return self.trunk[1:](x + y.reshape(x.shape))


def build_model(cfg: ModelConfig, spec: ModelSpec, normalize_obs: bool = True,
                normalize_value: bool = True) -> Policy:
    """The policy named by `cfg.name`, for observations and actions of `spec`'s sizes."""
    kw = dict(normalize_obs=normalize_obs, normalize_value=normalize_value)
    if cfg.name == "mlp":
        return MLPPolicy(cfg, spec, **kw)
    if cfg.name == "flatmlp":
        return FlatMLPPolicy(cfg, spec, **kw)
    if cfg.name in ("cnn", "resnet", "convlstm"):
        from jsonwalker.learner.convnets import build_grid_model

        return build_grid_model(cfg, spec, **kw)
    if cfg.name == "transformer":
        from jsonwalker.learner.transformer import TransformerPolicy

        return TransformerPolicy(cfg, spec, **kw)
    raise ValueError(f"unknown model '{cfg.name}' (mlp, flatmlp, cnn, resnet, convlstm, transformer)")
