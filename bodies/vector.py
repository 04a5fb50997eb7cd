"""JSONWalker's vector environment: gymnasium's SyncVectorEnv, with the grids of all envs encoded at once.

    envs = gymnasium.make_vec("jsonwalker/JSONWalker-v0", num_envs=16, body="dog", obs_mode="grid")
    obs, info = envs.reset(seed=0)          # obs["body_grid"]: (16, 20, 24, 24) float32
    # grid=GridSpec(lidar=True) (or {"lidar": True}), for every env: (16, 21, 24, 24), the lidar channel last
    obs, rewards, terminated, truncated, info = envs.step(envs.action_space.sample())

`make_vec` comes here (the registered `vector_entry_point`). In obs_mode "flat" the result is a plain
`SyncVectorEnv`. In the grid modes its envs run flat and `GridVectorEnv` turns their batched flat
observations into the grid observations in one `bodies.grid_batch.GridBatch` pass: the same observations,
bit for bit, as a SyncVectorEnv of envs in that obs_mode (`vectorization_mode="sync"`), for a fraction of the
cost (`benchmarks/grid_speed.py`: one env's own grid encode is ~1.3x its flat step, a batch of 16 under 10%).
Autoreset is SyncVectorEnv's (next step); bodies switched by `reset(options={"body": ...})` are followed.
In obs_mode "tokens" `TokenVectorEnv` gathers all envs' limb tokens (`bodies.tokens`) in one pass, padded to
`max_tokens` (default: the most tokens of the envs' first bodies).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import SyncVectorEnv, VectorObservationWrapper
from gymnasium.vector.utils import batch_space

from jsonwalker.bodies.grid import GridSpec
from jsonwalker.bodies.grid_observations import GridObservations
from jsonwalker.bodies.tokens import TokenObservations, tokens_bound
from jsonwalker.bodies.walker import OBS_MODES, observation_space

ENV_ID = "jsonwalker/JSONWalker-v0"


class GridVectorEnv(VectorObservationWrapper):
    """A SyncVectorEnv of JSONWalkers in obs_mode "flat", observed in `obs_mode` "grid" or "flat+grid"."""

    def __init__(self, env: SyncVectorEnv, obs_mode: str):
        super().__init__(env)
        walkers = [e.unwrapped for e in env.envs]
        first = walkers[0]
        width = max(w.grid_layout.max_entries for w in walkers)  # grows with a bigger body at a reset
        self.grids = GridObservations(walkers, obs_mode, width, grow=True)
        self.single_observation_space = observation_space(obs_mode, first.observation_space.shape[0],
                                                          first.action_space.shape[0], first.grid_spec)
        self.observation_space = batch_space(self.single_observation_space, env.num_envs)

    def observations(self, observations: np.ndarray) -> dict[str, np.ndarray]:
        return self.grids.dense(self.grids.observe(observations))


class TokenVectorEnv(VectorObservationWrapper):
    """A SyncVectorEnv of JSONWalkers in obs_mode "flat", observed as limb tokens (`bodies.tokens`), all envs in
    one gather; `max_tokens` (default: the most tokens of the envs' first bodies) must hold every later body."""

    def __init__(self, env: SyncVectorEnv, max_tokens: int | None = None):
        super().__init__(env)
        walkers = [e.unwrapped for e in env.envs]
        first = walkers[0]
        width = max_tokens if max_tokens is not None else tokens_bound([w.body for w in walkers])
        self.tokens = TokenObservations(walkers, width)
        self.single_observation_space = observation_space("tokens", first.observation_space.shape[0],
                                                          first.action_space.shape[0], first.grid_spec, width)
        self.observation_space = batch_space(self.single_observation_space, env.num_envs)

    def observations(self, observations: np.ndarray) -> dict[str, np.ndarray]:
        return self.tokens.observe(observations)


def make_vector(num_envs: int = 1, obs_mode: str = "flat", grid: GridSpec | dict | None = None,
                **kwargs: Any) -> gym.vector.VectorEnv:
    """`gymnasium.make_vec`'s constructor for JSONWalker: `kwargs` are JSONWalker's (and `max_episode_steps`)."""
    if obs_mode not in OBS_MODES:
        raise ValueError(f"obs_mode must be one of {', '.join(OBS_MODES)}, not {obs_mode!r}")

    def one() -> gym.Env:
        return gym.make(ENV_ID, obs_mode="flat", grid=grid, **kwargs)

    env = SyncVectorEnv([one for _ in range(num_envs)])
    if obs_mode == "tokens":
        return TokenVectorEnv(env, kwargs.get("max_tokens"))
    return env if obs_mode == "flat" else GridVectorEnv(env, obs_mode)
