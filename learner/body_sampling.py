"""Which body an episode gets: uniform over the training bodies, or prioritised toward the ones not yet walking.

    chooser = BodyChooser(n_bodies, rng, mode="prioritized", mix=0.5, beta=0.3)
    k = chooser.draw()                 # a body index for the next episode
    chooser.record(k, episode_return)  # after each finished episode

`uniform` (the paper's, and the default) draws `rng.integers(n)`, exactly the stream earlier versions drew.
`prioritized` is Prioritized Level Replay's sampling (Jiang et al. 2021) with bodies as levels and the
negated return as the score: each body keeps an exponential moving average of its episodes' returns
(`ema`); bodies are ranked by it, lowest first, and drawn with probability

    P(k) = (1 - mix) / n + mix * h(rank_k) / sum_j h(rank_j),   h(r) = r ** (-1 / beta)

so a share `mix` of the episodes goes to the bodies furthest from walking and every body keeps at least
`(1 - mix) / n`. Bodies never seen yet rank first. The stream depends only on the seed and on the returns
recorded, so the same seed and weights give the same bodies. A body no policy can walk (see
results/table1/ceiling) keeps a low return and so a share of the episodes: `mix` bounds what that costs.
"""

from __future__ import annotations

import numpy as np

MODES = ("uniform", "prioritized")


class BodyChooser:
    def __init__(self, n: int, rng: np.random.Generator, mode: str = "uniform", mix: float = 0.5,
                 beta: float = 0.3, ema: float = 0.2):
        if mode not in MODES:
            raise ValueError(f"unknown body sampling '{mode}' ({', '.join(MODES)})")
        self.n, self.rng, self.mode, self.mix, self.beta, self.ema = n, rng, mode, mix, beta, ema
        self.score = np.full(n, np.nan)        # EMA of each body's episode returns (NaN: not seen yet)

    def probabilities(self) -> np.ndarray:
        """P(k) for every body (uniform: 1 / n)."""
        if self.mode == "uniform" or self.n == 1:
            return np.full(self.n, 1.0 / self.n)
        key = np.where(np.isnan(self.score), -np.inf, self.score)
        rank = np.empty(self.n)
        rank[np.argsort(key, kind="stable")] = np.arange(1, self.n + 1)
        h = rank ** (-1.0 / self.beta)
        return (1.0 - self.mix) / self.n + self.mix * h / h.sum()

    def draw(self) -> int:
        if self.mode == "uniform":
            return int(self.rng.integers(self.n))
        return int(self.rng.choice(self.n, p=self.probabilities()))

    def record(self, body: int, episode_return: float) -> None:
        s = self.score[body]
        self.score[body] = episode_return if np.isnan(s) else (1 - self.ema) * s + self.ema * episode_return
