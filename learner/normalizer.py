"""Running mean/variance normalisation (observations, value targets) as a torch module of buffers.

The statistics are buffers, so they travel inside every `state_dict`: with the weights a rollout worker
gets the normaliser it must apply, and a checkpoint restores exactly the policy that was trained. Only the
learner calls `update` (with the raw observations of the fragments it trains on); everyone else just
applies it. Statistics use the parallel (Chan et al.) merge of batch moments, in float64.
"""

from __future__ import annotations

import torch
from torch import nn


class RunningNorm(nn.Module):
    """y = clip((x - mean) / sqrt(var + eps)); the statistics are over the leading dims of `update`'s input."""

    def __init__(self, shape: int | tuple[int, ...], clip: float = 10.0, eps: float = 1e-8, enabled: bool = True):
        super().__init__()
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        self.register_buffer("mean", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))
        self.clip, self.eps, self.enabled = clip, eps, enabled

    @torch.no_grad()
    def update(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Merge the moments of `x` (..., *shape); `mask` (same leading dims) selects the rows that count."""
        if not self.enabled:
            return
        x = x.reshape(-1, *self.mean.shape).to(torch.float64)
        if mask is not None:
            x = x[mask.reshape(-1).bool()]
        n = x.shape[0]
        if n == 0:
            return
        self._merge(x.mean(0), x.var(0, unbiased=False), torch.tensor(float(n), dtype=torch.float64))

    def _merge(self, mean: torch.Tensor, var: torch.Tensor, n: torch.Tensor) -> None:
        """Chan et al.'s merge of a batch's moments (`n` samples: a scalar, or one count per entry; entries
        with n = 0 keep their statistics)."""
        delta = mean - self.mean
        total = self.count + n
        m2 = self.var * self.count + var * n + delta.pow(2) * self.count * n / total
        seen = n > 0
        self.mean.copy_(torch.where(seen, self.mean + delta * n / total, self.mean))
        self.var.copy_(torch.where(seen, m2 / total, self.var))
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return x
        std = torch.sqrt(self.var + self.eps).to(x.dtype)
        y = (x - self.mean.to(x.dtype)) / std
        return y.clamp(-self.clip, self.clip) if self.clip else y

    def denormalize(self, y: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return y
        return y * torch.sqrt(self.var + self.eps).to(y.dtype) + self.mean.to(y.dtype)

    def stats(self) -> dict[str, torch.Tensor]:
        return {"mean": self.mean.clone(), "var": self.var.clone(), "count": self.count.clone()}


class PaddedNorm(RunningNorm):
    """RunningNorm of zero-padded vectors (D,): entry i of a vector is real when i < its `size`.

    Each entry has its own count and its statistics merge only the vectors in which it is real, so a body
    with fewer entries does not drag the statistics of the others towards its padding zeros; on output,
    the padding stays exactly 0 (a bare RunningNorm would give it -mean / std).
    """

    def __init__(self, dim: int, clip: float = 10.0, eps: float = 1e-8, enabled: bool = True):
        super().__init__(dim, clip, eps, enabled)
        self.register_buffer("count", torch.full((dim,), 1e-4, dtype=torch.float64))

    def valid(self, x: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
        """(..., D) bool: entries below each vector's size (`size` has x's leading dims)."""
        return torch.arange(x.shape[-1], device=x.device) < size.unsqueeze(-1).to(x.device)

    @torch.no_grad()
    def update(self, x: torch.Tensor, size: torch.Tensor) -> None:
        if not self.enabled:
            return
        valid = self.valid(x, size).reshape(-1, x.shape[-1]).to(torch.float64)
        x = x.reshape(-1, x.shape[-1]).to(torch.float64) * valid
        n = valid.sum(0)
        if not n.any():
            return
        safe = n.clamp(min=1.0)
        mean = x.sum(0) / safe
        self._merge(mean, ((x - mean) * valid).pow(2).sum(0) / safe, n)

    def forward(self, x: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
        return torch.where(self.valid(x, size), super().forward(x), torch.zeros((), dtype=x.dtype, device=x.device))
