"""The sampler: N JSONWalkers stepped together with batched policy inference, producing `Fragment`s.

    sampler = Sampler(cfg, seed=0)              # builds N envs and a local copy of the policy
    sampler.set_weights(state_dict, version)    # from Learner.weights()
    frag = sampler.sample()                     # T = cfg.algo.fragment_length steps of every env

Each episode's body is drawn from the config's body list by a seeded stream (`numpy.random.Generator`
seeded with `seed`; uniform, or prioritised toward bodies with low returns: `env.body_sampling`,
learner.body_sampling), together with the terrain seed of that episode, and set with
`env.reset(seed=..., options={"body": ...})`; so a sampler with the same seed, weights and body list
produces the same fragments. Envs keep running across `sample()` calls (fragments cut episodes anywhere):
each fragment records the recurrent state at its start, where episodes start, the behaviour log-probs and
values, and, for episodes cut by the time limit, the value of their final observation; with
`record_values` (default: `algo.reuse_values`) also the value after its last step and the state at each BPTT
chunk's start, what an update of the same weights would otherwise recompute (learner.ppo; a rollout actor
sampling beside the learner, whose fragments arrive a version late, records none). Episodes that ended
inside the fragment are summarised in `frag.episodes` (body id, return, length).

In the grid observation modes the envs themselves run in obs_mode "flat" and `bodies.grid_observations` encodes
all N grids in one batched pass, straight into the compact form fragments carry (the same grids, bit for
bit, as the envs' own grid mode: far cheaper than N single encodes plus N dense 46 KB copies), on the
config's grid (`learner.envs.grid_spec`: with `env.grid_lidar`, the lidar channel too). In obs_mode "tokens"
(the transformer) `bodies.tokens.TokenObservations` gathers all N envs' limb tokens from their flat
observations in one pass, padded to the most tokens any of the bodies has. The N envs' lidar rays are cast
together too (`bodies.lidar.LidarBatch`: Box2D's fractions bit for bit, for a fraction of its cost).

No Ray here: a rollout actor of the service holds one Sampler and calls `sample()`.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from jsonwalker.bodies.grid_observations import GridObservations
from jsonwalker.bodies.body import unique_names
from jsonwalker.bodies.lidar import LidarBatch
from jsonwalker.bodies.tokens import TokenObservations, tokens_bound
from jsonwalker.learner.body_sampling import BodyChooser
from jsonwalker.learner.config import Config
from jsonwalker.learner.envs import EnvSizes, grid_spec, make_env, model_spec, resolve_bodies
from jsonwalker.learner.fragments import Fragment
from jsonwalker.learner.models import Policy, build_model
from jsonwalker.learner.observations import compact, obs_to_torch, with_flat_size
from jsonwalker.learner.ppo import chunked


class Sampler:
    def __init__(self, cfg: Config, seed: int | None = None, bodies=None, policy: Policy | None = None,
                 device: str | torch.device = "cpu"):
        self.cfg = cfg
        self.bodies = resolve_bodies(bodies if bodies is not None else cfg.env.bodies)
        self.body_names = tuple(unique_names(self.bodies))
        self.sizes = EnvSizes.of(cfg.env, self.bodies)
        self.device = torch.device(device)
        self.policy = policy if policy is not None else build_model(
            cfg.model, model_spec(cfg.env, self.sizes), cfg.algo.normalize_obs, cfg.algo.normalize_value)
        self.policy.to(self.device).eval()
        self.version = 0
        self.record_values = cfg.algo.reuse_values   # next_value and chunk states in each fragment (see sample)
        self.rng = np.random.default_rng(cfg.env.seed if seed is None else seed)
        e = cfg.env
        self.chooser = BodyChooser(len(self.bodies), self.rng, e.body_sampling, e.body_priority_mix,
                                   e.body_priority_beta)
        n = cfg.env.num_envs
        self.envs = [make_env(cfg.env, self.bodies[0], self.sizes, flat=True) for _ in range(n)]
        self.lidar = LidarBatch(self.envs)
        self._motors = np.array([b.action_size for b in self.bodies])
        self._obs_sizes = np.array([b.obs_size for b in self.bodies])
        self.body_ids = np.zeros(n, np.int32)
        self.grid_width = 0  # fixed width of the compact grids (the most entries any of the bodies can have)
        self.grids: GridObservations | None = None
        self.grid_shape: tuple[int, int, int] | None = None
        self.tokens: TokenObservations | None = None
        if cfg.env.obs_mode == "tokens":
            self.tokens = TokenObservations([e.unwrapped for e in self.envs], tokens_bound(self.bodies))
        elif cfg.env.obs_mode != "flat":
            from jsonwalker.bodies.grid_layout import entries_bound

            self.grid_width = entries_bound(self.bodies, grid_spec(cfg.env))
            self.grids = GridObservations([e.unwrapped for e in self.envs], cfg.env.obs_mode, self.grid_width)
            self.grid_shape = self.grids.grid_shape
        self.flat = np.stack([self._reset(i) for i in range(n)])
        self.obs = self._observe()
        self.starts = np.ones(n, bool)
        self.state = self.policy.initial_state(n, self.device)
        self.ep_return = np.zeros(n)
        self.ep_length = np.zeros(n, np.int64)
        self.total_steps = 0

    # -- weights ------------------------------------------------------------------------------------------

    def set_weights(self, state_dict: dict[str, torch.Tensor], version: int) -> None:
        self.policy.load_state_dict(state_dict)
        self.version = int(version)

    # -- episodes -----------------------------------------------------------------------------------------

    def _reset(self, i: int) -> np.ndarray:
        k = self.chooser.draw()
        seed = int(self.rng.integers(2**31 - 1))
        self.body_ids[i] = k
        opts = {"body": self.bodies[k]} if len(self.bodies) > 1 else None
        obs, _ = self.envs[i].reset(seed=seed, options=opts)
        return obs

    def _observe(self) -> dict[str, np.ndarray]:
        """The model's observation of every env's current state (`self.flat`, and the grids if any)."""
        if self.tokens is not None:
            return self.tokens.observe(self.flat)
        obs = {"flat": self.flat.copy()} if self.grids is None else self.grids.observe(self.flat)
        return with_flat_size(obs, self._obs_sizes[self.body_ids])

    def _final_obs(self, i: int, flat: np.ndarray) -> dict[str, np.ndarray]:
        if self.tokens is not None:
            return self.tokens.observe_one(i, flat)
        obs = {"flat": flat} if self.grids is None else self.grids.observe_one(i)
        return with_flat_size(obs, self._obs_sizes[self.body_ids[i]])

    def action_mask(self, body_ids: np.ndarray) -> np.ndarray:
        return np.arange(self.sizes.action)[None, :] < self._motors[body_ids][:, None]

    # -- sampling -----------------------------------------------------------------------------------------

    @torch.inference_mode()
    def sample(self) -> Fragment:
        """Step every env `cfg.algo.fragment_length` times; returns the fragment (envs keep running). In
        inference mode: nothing it computes reaches autograd (the fragment is numpy), and a policy step
        skips autograd's version counting and views (12% of an MLP's act at 32 envs)."""
        t_len, n = self.cfg.algo.fragment_length, len(self.envs)
        a_dim = self.sizes.action
        obs_buf = {k: np.empty((t_len, *v.shape), v.dtype) for k, v in self.obs.items()}
        actions = np.empty((t_len, n, a_dim), np.float32)
        masks = np.empty((t_len, n, a_dim), bool)
        logp = np.empty((t_len, n), np.float32)
        values = np.empty((t_len, n), np.float32)
        rewards = np.empty((t_len, n), np.float32)
        terminated = np.zeros((t_len, n), bool)
        truncated = np.zeros((t_len, n), bool)
        boot = np.zeros((t_len, n), np.float32)
        starts = np.empty((t_len, n), bool)
        body_ids = np.empty((t_len, n), np.int32)
        start_state = self._state_arrays()
        ep_body, ep_ret, ep_len = [], [], []
        record = self.record_values
        bptt = self.cfg.algo.bptt_length
        chunk_at = bptt if record and chunked(self.policy, bptt, t_len) else 0
        chunk_states: list[dict[str, np.ndarray]] = []

        for t in range(t_len):
            if chunk_at and t and t % chunk_at == 0:
                chunk_states.append(self._state_arrays())
            mask = self.action_mask(self.body_ids)
            for k, v in self.obs.items():
                obs_buf[k][t] = v
            starts[t], body_ids[t], masks[t] = self.starts, self.body_ids, mask
            obs_t = obs_to_torch(self.obs, self.device, self.grid_shape)
            step = self.policy.act(obs_t, self.state, torch.as_tensor(self.starts, device=self.device),
                                   torch.as_tensor(mask, device=self.device))
            self.state = step.state
            act = step.actions.cpu().numpy()
            actions[t], logp[t], values[t] = act, step.logp.cpu().numpy(), step.value.cpu().numpy()
            clipped = np.clip(act, -1.0, 1.0)
            cut = []  # (env, final obs) for episodes ended by the time limit
            for i, (o, r, term, trunc, _) in enumerate(self.lidar.step(self.envs, clipped)):
                rewards[t, i] = r
                self.ep_return[i] += r
                self.ep_length[i] += 1
                if term or trunc:
                    terminated[t, i], truncated[t, i] = term, trunc and not term
                    if trunc and not term:
                        cut.append((i, self._final_obs(i, o), int(self.body_ids[i])))
                    ep_body.append(self.body_ids[i])
                    ep_ret.append(self.ep_return[i])
                    self.chooser.record(int(self.body_ids[i]), float(self.ep_return[i]))
                    ep_len.append(self.ep_length[i])
                    self.ep_return[i], self.ep_length[i] = 0.0, 0
                    o = self._reset(i)
                    self.starts[i] = True
                else:
                    self.starts[i] = False
                self.flat[i] = o
            self.obs = self._observe()
            if cut:
                boot[t, [c[0] for c in cut]] = self._final_values(cut)
        self.total_steps += t_len * n
        return Fragment(
            next_value=self._next_value() if record else None,
            chunk_states={k: np.stack([c[k] for c in chunk_states]) for k in start_state} if chunk_states else {},
            obs=compact(obs_buf, self.grid_width), next_obs=compact({k: v.copy() for k, v in self.obs.items()},
                                                                    self.grid_width),
            actions=actions, action_mask=masks, logp=logp, values=values, rewards=rewards,
            terminated=terminated, truncated=truncated, bootstrap_values=boot,
            starts=starts, body_ids=body_ids, state=start_state,
            versions=np.full(n, self.version, np.int64),
            episodes={"body_id": np.asarray(ep_body, np.int32), "return": np.asarray(ep_ret, np.float32),
                      "length": np.asarray(ep_len, np.int64)},
            body_names=self.body_names,
        )

    def _state_arrays(self) -> dict[str, np.ndarray]:
        """The recurrent state now, as numpy copies."""
        return {k: v.cpu().numpy().copy() for k, v in self.state.items()}

    def _next_value(self) -> np.ndarray:
        """V(the observation after the fragment) with the state after its last step: what the update's value
        pass computes at step T (the state is not advanced; no noise is drawn)."""
        obs_t = obs_to_torch(self.obs, self.device, self.grid_shape)
        mask = torch.as_tensor(self.action_mask(self.body_ids), device=self.device)
        starts = torch.as_tensor(self.starts, device=self.device)
        return self.policy.act(obs_t, self.state, starts, mask, deterministic=True).value.cpu().numpy()

    def _final_values(self, cut: list[tuple[int, dict[str, np.ndarray], int]]) -> np.ndarray:
        """V(final observation) of episodes cut by the time limit, with the state after their last step."""
        idx = [c[0] for c in cut]
        obs = {k: np.stack([c[1][k] for c in cut]) for k in cut[0][1]}
        obs_t = obs_to_torch(obs, self.device, self.grid_shape)
        ids = np.array([c[2] for c in cut])
        mask = torch.as_tensor(self.action_mask(ids), device=self.device)
        state = {k: v[idx] for k, v in self.state.items()}
        starts = torch.zeros(len(idx), dtype=torch.bool, device=self.device)
        return self.policy.act(obs_t, state, starts, mask, deterministic=True).value.cpu().numpy()

    def close(self) -> None:
        for env in self.envs:
            env.close()


def sampling_speed(sampler: Sampler, fragments: int = 3) -> float:
    """Env steps per second of `sampler.sample()` (a quick benchmark helper)."""
    start, steps = time.perf_counter(), 0
    for _ in range(fragments):
        steps += sampler.sample().env_steps
    return steps / (time.perf_counter() - start)
