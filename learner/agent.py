"""A trained policy in one's own loop, as SB3's `PPO.load`: `jsonwalker.load_policy(MODEL)`.

    import jsonwalker
    agent = jsonwalker.load_policy("zoo:table1-mlp")   # zoo:NAME, a .pt file, an MLflow run id or models:/ URI
    env = agent.make_env("bipedal-s11-k1")            # a JSONWalker padded and observed as the policy was trained
    obs, _ = env.reset(seed=0)
    agent.reset(env)                                  # at each episode's start: binds the env, clears the memory
    done = False
    while not done:
        obs, reward, terminated, truncated, _ = env.step(agent.act(obs))
        done = terminated or truncated

`act` is deterministic (the mean action, as the evaluation protocol) unless `deterministic=False`. The env is
a plain Gymnasium env (`jsonwalker/JSONWalker-v0` with the policy's padding and obs_mode); any body the
policy fits works, a bundled name, a file or a `Body`.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from jsonwalker.bodies import Body, load_body
from jsonwalker.bodies.tokens import TokenObservations, tokens_bound
from jsonwalker.learner.envs import make_env, policy_env_config, resolve_bodies
from jsonwalker.learner.evaluate import check_fits, policy_sizes
from jsonwalker.learner.models import Policy
from jsonwalker.learner.observations import obs_to_torch, with_flat_size


class Agent:
    """A policy with its memory, acting in one JSONWalker at a time."""

    def __init__(self, policy: Policy, obs_mode: str = "flat", name: str = "policy") -> None:
        self.policy, self.obs_mode, self.name = policy.eval(), obs_mode, name
        self._body: Body | None = None
        self._tokens: TokenObservations | None = None
        self._mask: torch.Tensor | None = None
        self._state: Any = None
        self._starts = torch.ones(1, dtype=torch.bool)

    def body(self, body: str | Body) -> Body:
        """`body` loaded (a bundled or dataset body name, a file, a Body); ValueError when the policy cannot drive it."""
        if isinstance(body, str):
            found = resolve_bodies(body)
            if len(found) != 1:
                raise ValueError(f"{body!r} names {len(found)} bodies; give one")
            body = found[0]
        body = load_body(body)
        check_fits(self.policy.spec, [body], self.name)
        return body

    def make_env(self, body: str | Body, hardcore: bool = False, max_episode_steps: int = 1600,
                 **kwargs: Any) -> gym.Env:
        """A JSONWalker of `body`, padded and observed as the policy was built (kwargs: render_mode, render_grid)."""
        body = self.body(body)
        cfg = policy_env_config(self.policy.spec, hardcore=hardcore, max_episode_steps=max_episode_steps,
                                obs_mode=self.obs_mode)
        return make_env(cfg, body, policy_sizes(self.policy.spec, [body]), **kwargs)

    def reset(self, env: gym.Env) -> None:
        """Start an episode in `env` (after its `reset`): its body is the one acted for, the memory is cleared."""
        walker = env.unwrapped
        self._body = walker.body
        motors = policy_sizes(self.policy.spec, [walker.body]).action   # padded motors (tokens: the body's)
        self._mask = torch.as_tensor(np.arange(motors)[None] < walker.body.action_size)
        self._tokens = TokenObservations([walker], tokens_bound([walker.body])) if self.obs_mode == "tokens" else None
        self._state = self.policy.initial_state(1)
        self._starts = torch.ones(1, dtype=torch.bool)

    @torch.no_grad()
    def act(self, obs: Any, deterministic: bool = True) -> np.ndarray:
        """The action (the env's action shape, in [-1, 1]) for the observation `obs` of the env given to `reset`."""
        if self._body is None:
            raise RuntimeError("call agent.reset(env) at the start of each episode, after env.reset()")
        body = self._body
        if self._tokens is not None:
            obs_t = obs_to_torch(self._tokens.observe(np.asarray(obs)[None]))
        else:
            o = obs if isinstance(obs, dict) else {"flat": obs}
            obs_t = obs_to_torch(with_flat_size({k: np.asarray(v)[None] for k, v in o.items()}, body.obs_size))
        if deterministic:
            actions, self._state = self.policy.act_mean(obs_t, self._state, self._starts)
        else:
            step = self.policy.act(obs_t, self._state, self._starts, self._mask)
            actions, self._state = step.actions, step.state
        self._starts = torch.zeros(1, dtype=torch.bool)
        return np.clip(actions[0].numpy(), -1.0, 1.0)


def load_policy(model: str, device: str = "cpu") -> Agent:
    """The policy of `model` (zoo:NAME, a .pt checkpoint, an MLflow run id or a models:/ URI) as an `Agent`."""
    from jsonwalker.learner.checkpoint import policy_from_checkpoint, resolve_checkpoint

    policy, cfg = policy_from_checkpoint(resolve_checkpoint(model), device=device, what=model)
    return Agent(policy, cfg.env.obs_mode, model)
