"""`transformer`: a limb-token transformer policy, one network for bodies with any number of parts and motors.

Input: the token observation of `bodies.tokens` (env.obs_mode "tokens"): a hull token ("hull", T x N x 18:
the Hull's readings, the lidar, its size) and K limb tokens ("tokens", T x N x K x 22: each part with the
joint that attaches it to its parent in the joint tree; readings, then where it sits at rest relative to
the Hull, its size, depth and joint limits), "token_mask" (T x N x K) the real ones, "motor_tokens"
(T x N x M) each motor's token and "motor_mask" (T x N x M) the body's motors.

Why a token per part (the part with its parent joint) and not per joint: a motor moves one limb, so its
token holds both what the motor reads (joint angle, speed) and what it moves (the limb's angle, velocity,
ground contact), as MetaMorph's limb tokens; and a body has about as many tokens as parts instead of parts
plus joints (with the hull's: 5 for the canonical walker and every paper-bipedal body, whose passive hull
segments have nothing to read and get none; 21 for the centipede), and attention costs the square of that.
A hinge that closes a loop of the tree gets a token of its own, so every motor has one. There are no learned position embeddings: a
token's place in the body is in its features (rest position relative to the Hull, size), what the grid
encodes by place, so nothing is tied to a token index and any body can be read.

Network (ModelConfig fields `d_model`, `layers`, `heads`, `ff`, `lstm`, `init_log_std`): the hull token
and the limb tokens are embedded by two linear maps (readings normalised by running statistics, static
entries as they are), then `layers` pre-norm self-attention blocks (`heads` heads, feed-forward `ff`, GELU)
over the K + 1 tokens of each body, with the padding tokens masked out of the keys (so a body's outputs
do not depend on what else is in the batch: tests/test_transformer.py). Memory: an LSTM of `lstm` on the
hull token's output (the body's summary, attended from all its tokens), as the MLP's late fusion: one
state per env of fixed size (a state per token would change shape with the body), so the rows differ in
their encoding, not their memory. Heads: per motor token, [token output, LSTM output] -> the action mean;
the same -> a value per motor, averaged over the body's motors ("motor_mask"), as the paper's grid models
average their value grid at the motors. The log std is state-independent (as the MLP's default: with a
predicted std the ConvLSTM row's entropy ran away, configs/table1/convlstm.yaml) and per token: a linear
map of the motor token's static entries (weights 0 at the start, bias `init_log_std`), so a hip and a knee
may explore differently in any body without tying the std to an action index. Attention is written out
(softmax of masked scores; no fused kernel), so sampling (no grad) and training compute the same numbers.
"""

from __future__ import annotations

import torch
from torch import nn

from jsonwalker.bodies.tokens import HULL_FEATURES, HULL_READINGS, TOKEN_FEATURES, TOKEN_READINGS
from jsonwalker.learner.config import ModelConfig
from jsonwalker.learner.grids import masked_mean
from jsonwalker.learner.models import LSTMStack, ModelSpec, Policy, State, _init
from jsonwalker.learner.normalizer import RunningNorm


class TokenNorm(nn.Module):
    """Running statistics of the readings of the real limb tokens and of the hull token; static entries
    pass as they are (a feature constant over the training bodies would otherwise blow up on a new body)."""

    def __init__(self, enabled: bool = True):
        super().__init__()
        self.enabled = enabled
        self.tokens = RunningNorm(TOKEN_READINGS, enabled=enabled)
        self.hull = RunningNorm(HULL_READINGS, enabled=enabled)

    @torch.no_grad()
    def update(self, obs: dict[str, torch.Tensor]) -> None:
        self.tokens.update(obs["tokens"][..., :TOKEN_READINGS], obs["token_mask"])
        self.hull.update(obs["hull"][..., :HULL_READINGS])

    def forward(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        tok, hull = obs["tokens"], obs["hull"]
        real = obs["token_mask"].unsqueeze(-1).to(tok.dtype)
        tok = torch.cat([self.tokens(tok[..., :TOKEN_READINGS]) * real, tok[..., TOKEN_READINGS:]], -1)
        hull = torch.cat([self.hull(hull[..., :HULL_READINGS]), hull[..., HULL_READINGS:]], -1)
        return hull, tok

    def stats(self) -> dict[str, torch.Tensor]:
        return {f"tokens.{k}": v for k, v in self.tokens.stats().items()} | {
            f"hull.{k}": v for k, v in self.hull.stats().items()}


class Block(nn.Module):
    """A pre-norm transformer block: x + attention(norm(x)), then x + feed-forward(norm(x)). `keep` (B x S
    bool) masks the keys: a query attends to the real tokens of its own body only."""

    def __init__(self, width: int, heads: int, ff: int):
        super().__init__()
        if width % heads:
            raise ValueError(f"model.d_model {width} must be a multiple of model.heads {heads}")
        self.heads = heads
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)
        self.ff = nn.Sequential(nn.Linear(width, ff), nn.GELU(), nn.Linear(ff, width))

    def forward(self, x: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        b, s, w = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(b, s, 3, self.heads, w // self.heads).permute(2, 0, 3, 1, 4)
        scores = q @ k.transpose(-1, -2) * (w // self.heads) ** -0.5               # B x H x S x S
        scores = scores.masked_fill(~keep[:, None, None, :], float("-inf"))
        att = torch.softmax(scores, -1) @ v                                      # B x H x S x w/H
        x = x + self.out(att.transpose(1, 2).reshape(b, s, w))
        return x + self.ff(self.norm2(x))


class TransformerPolicy(Policy):
    """Limb tokens -> self-attention -> LSTM on the hull token -> per-motor heads (module docstring)."""

    def __init__(self, cfg: ModelConfig, spec: ModelSpec, **kw):
        super().__init__(cfg, spec, **kw)
        if not spec.tokens:
            raise ValueError(f"model '{cfg.name}' needs token observations: set env.obs_mode to tokens")
        self.obs_norm = TokenNorm(enabled=self.obs_norm.enabled)
        d = cfg.d_model
        self.recurrent = cfg.lstm > 0
        self.embed_hull = nn.Linear(HULL_FEATURES, d)
        self.embed_tokens = nn.Linear(TOKEN_FEATURES, d)
        self.blocks = nn.ModuleList(Block(d, cfg.heads, cfg.ff) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(d)
        self.lstm = LSTMStack(d, cfg.lstm) if self.recurrent else None
        head_in = d + (cfg.lstm if self.recurrent else d)
        self.mean_head = nn.Linear(head_in, 1)
        self.value_head = nn.Linear(head_in, 1)
        self.log_std_head = nn.Linear(TOKEN_FEATURES - TOKEN_READINGS, 1)
        for m in (self.embed_hull, self.embed_tokens):
            _init(m, 2 ** 0.5)
        _init(self.mean_head, 0.01)
        _init(self.value_head, 1.0)
        nn.init.zeros_(self.log_std_head.weight)
        nn.init.constant_(self.log_std_head.bias, cfg.init_log_std)

    def initial_state(self, n: int, device: torch.device | str | None = None) -> State:
        if not self.recurrent:
            return {}
        z = torch.zeros(n, self.cfg.lstm, device=device)
        return {"h": z, "c": z.clone()}

    def update_normalizers(self, obs: dict[str, torch.Tensor]) -> None:
        self.obs_norm.update(obs)

    def encode(self, obs: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """The attention blocks' outputs for every frame: the hull token's (T x N x d) and the limb tokens'
        (T x N x K x d)."""
        hull, tok = self.obs_norm(obs)
        t, n, k = tok.shape[:3]
        x = torch.cat([self.embed_hull(hull).unsqueeze(2), self.embed_tokens(tok)], 2).flatten(0, 1)
        keep = torch.cat([torch.ones(t * n, 1, dtype=torch.bool, device=x.device),
                          obs["token_mask"].flatten(0, 1).bool()], 1)
        for block in self.blocks:
            x = block(x, keep)
        x = self.norm(x).unflatten(0, (t, n))
        return x[:, :, 0], x[:, :, 1:]

    def core(self, obs, state, starts):
        pooled, tokens = self.encode(obs)
        if self.lstm is not None:
            memory, state = self.lstm(pooled, state, starts)
        else:
            memory = pooled
        return self._heads(tokens, memory, obs) + (state,)

    def _heads(self, tokens: torch.Tensor, memory: torch.Tensor, obs: dict[str, torch.Tensor]):
        """Mean, log std (T x N x M) and value (T x N) from the motors' tokens."""
        idx = obs["motor_tokens"].long()                                             # T x N x M
        motors = tokens.gather(2, idx.unsqueeze(-1).expand(*idx.shape, tokens.shape[-1]))
        feat = torch.cat([motors, memory.unsqueeze(2).expand(*idx.shape, memory.shape[-1])], -1)
        static = obs["tokens"][..., TOKEN_READINGS:].gather(
            2, idx.unsqueeze(-1).expand(*idx.shape, TOKEN_FEATURES - TOKEN_READINGS))
        log_std = self.log_std_head(static).squeeze(-1).clamp(self.cfg.log_std_min, self.cfg.log_std_max)
        value = masked_mean(self.value_head(feat).squeeze(-1), obs["motor_mask"])
        return self.mean_head(feat).squeeze(-1), log_std, value

    def states_along(self, obs, state, starts):
        if self.lstm is None:
            return [{} for _ in range(starts.shape[0])]
        return self.lstm.step_states(self.encode(obs)[0], state, starts)
