"""Deterministic evaluation on a fixed list of (body, seed) pairs.

    pairs = evaluation_pairs(bodies, episodes=100, seed=1_000_000)   # the same terrains for every checkpoint
    result = evaluate(policy, bodies, pairs, max_episode_steps=1600, num_envs=16)
    result.per_body["bipedal"]   # {"mean", "std", "min", "max", "episodes", "solved", "success_rate"}
                                 # keyed by bodies.body.unique_names: the name, or the path where names repeat
    result.returns               # one return per pair, in pair order
    result.write("eval.csv")     # or .json

Episodes use the policy's mean action and start from a reset recurrent state; pair k of a body uses terrain
seed `seed + k`, so every body is judged on the same terrains. The same policy, pairs and `num_envs`
give the same numbers, bit for bit; another `num_envs` changes only the float rounding of batched
inference (which a walker's episode can amplify into another trajectory: compare means, not episodes).
`num_envs` envs step together, one policy forward and one lidar cast (`bodies.lidar`) for all of them (the
service and `jsonwalker evaluate` use `eval.num_envs`, 64); once the pairs run out, the forward covers only
the envs still in an episode.
A body is **solved** when its mean return exceeds 200 (the paper's Table 1);
`success_rate` is the fraction of its episodes with return >= 300 (Gymnasium's threshold).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from jsonwalker.bodies import Body
from jsonwalker.bodies.body import unique_names
from jsonwalker.bodies.grid_observations import GridObservations
from jsonwalker.bodies.lidar import LidarBatch
from jsonwalker.bodies.tokens import TokenObservations, tokens_bound
from jsonwalker.learner.envs import EnvSizes, grid_spec, make_env, policy_env_config
from jsonwalker.learner.models import Policy
from jsonwalker.learner.observations import obs_to_torch, with_flat_size

SOLVED = 200.0
SUCCESS = 300.0


def evaluation_pairs(bodies: Sequence[Body], episodes: int, seed: int = 1_000_000) -> list[tuple[int, int]]:
    """(body index, terrain seed) for `episodes` episodes of each body."""
    return [(b, seed + k) for b in range(len(bodies)) for k in range(episodes)]


@dataclass
class EvalResult:
    body_names: list[str]
    pairs: list[tuple[int, int]]
    returns: list[float]
    lengths: list[int]
    per_body: dict[str, dict[str, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if len(set(self.body_names)) != len(self.body_names):  # a shared key would merge two bodies' rows
            twice = next(n for n in self.body_names if self.body_names.count(n) > 1)
            raise ValueError(f"two bodies share the key {twice!r}: per-body results need unique keys "
                             "(bodies.body.unique_names)")
        r = np.asarray(self.returns, float)
        ids = np.asarray([b for b, _ in self.pairs])
        for i, name in enumerate(self.body_names):
            x = r[ids == i]
            if len(x):
                self.per_body[name] = {"mean": float(x.mean()), "std": float(x.std()), "min": float(x.min()),
                                       "max": float(x.max()), "episodes": int(len(x)),
                                       "solved": bool(x.mean() > SOLVED), "success_rate": float((x >= SUCCESS).mean())}

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def solved_fraction(self) -> float:
        return float(np.mean([v["solved"] for v in self.per_body.values()]))

    def summary(self) -> dict[str, float]:
        return {"eval/return_mean": self.mean, "eval/return_std": float(np.std(self.returns)),
                "eval/solved_fraction": self.solved_fraction,
                "eval/success_rate": float(np.mean([v["success_rate"] for v in self.per_body.values()]))}

    def rows(self) -> list[dict[str, object]]:
        return [{"body": name, **stats} for name, stats in self.per_body.items()]

    def write(self, path: str | Path) -> Path:
        """Per-body table as .csv, or everything (per body, per episode) as .json; ValueError for another suffix."""
        path = Path(path)
        if path.suffix.lower() not in (".csv", ".json"):
            raise ValueError(f"{path}: results are written as .csv or .json, not {path.suffix or 'a file without one'}")
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix.lower() == ".json":
            episodes = [{"body": self.body_names[b], "seed": s, "return": r, "length": n}
                        for (b, s), r, n in zip(self.pairs, self.returns, self.lengths)]
            path.write_text(json.dumps({"summary": self.summary(), "per_body": self.per_body,
                                        "episodes": episodes}, indent=1))
        else:
            with path.open("w", newline="") as f:
                rows = self.rows()
                writer = csv.DictWriter(f, fieldnames=list(rows[0]))
                writer.writeheader()
                writer.writerows(rows)
        return path


def policy_sizes(spec: Any, bodies: Sequence[Body]) -> EnvSizes:
    """The padded sizes of envs a policy of `spec` drives `bodies` in: the spec's, or for a token policy
    (no weight depends on the sizes) at least the bodies' own, so it drives bodies larger than it trained on."""
    if not getattr(spec, "tokens", False):
        return EnvSizes(spec.obs_dim, spec.action_dim)
    return EnvSizes(max([spec.obs_dim] + [b.obs_size for b in bodies]),
                    max([spec.action_dim] + [b.action_size for b in bodies]))


def check_fits(spec: Any, bodies: Sequence[Body], what: str = "") -> None:
    """ValueError naming the first body of `bodies` that a policy of `spec` (a ModelSpec) cannot drive (a token
    policy drives any)."""
    if getattr(spec, "tokens", False):
        return
    for b in bodies:
        if b.obs_size > spec.obs_dim or b.action_size > spec.action_dim:
            raise ValueError(f"{what + ': ' if what else ''}body '{b.name}' ({b.obs_size} obs, {b.action_size} motors) "
                             f"does not fit this policy ({spec.obs_dim} obs, {spec.action_dim} motors)")


@torch.inference_mode()
def evaluate(policy: Policy, bodies: Sequence[Body], pairs: Sequence[tuple[int, int]],
             max_episode_steps: int = 1600, hardcore: bool = False, num_envs: int = 16,
             obs_mode: str = "flat", device: str | torch.device = "cpu",
             progress: Callable[[int], None] | None = None) -> EvalResult:
    """Run every pair's episode with deterministic actions; `progress(k)` as the env steps go: 1 per step, and
    an episode ended before `max_episode_steps` its remaining steps, so the total is len(pairs) * max_episode_steps
    and a progress bar's ETA moves even while every env is mid-episode.
    The envs are padded, and their grids laid out (lidar channel or not), as the policy was built (`policy.spec`)."""
    if not pairs:
        raise ValueError("no (body, seed) pairs to evaluate")
    policy.eval()
    device = torch.device(device)
    spec = policy.spec
    sizes = policy_sizes(spec, bodies)
    check_fits(spec, bodies)
    env_cfg = policy_env_config(spec, hardcore=hardcore, max_episode_steps=max_episode_steps, obs_mode=obs_mode)
    n = max(1, min(num_envs, len(pairs)))
    envs = [make_env(env_cfg, bodies[0], sizes, flat=True) for _ in range(n)]
    lidar = LidarBatch(envs)
    grids = None  # grid modes: all envs' grids encoded in one batch, as the sampler does (the same grids)
    tokens = TokenObservations([e.unwrapped for e in envs], tokens_bound(bodies)) if obs_mode == "tokens" else None
    if obs_mode in ("grid", "flat+grid"):
        from jsonwalker.bodies.grid_layout import entries_bound

        grids = GridObservations([e.unwrapped for e in envs], obs_mode, entries_bound(bodies, grid_spec(env_cfg)))
    returns = [0.0] * len(pairs)
    lengths = [0] * len(pairs)
    job = [-1] * n                       # which pair each env is running
    next_pair = 0
    flat = np.zeros((n, sizes.obs), np.float32)  # finished envs observe zeros
    obs_sizes = np.zeros(n, int)

    def start(i: int) -> None:
        nonlocal next_pair
        if next_pair >= len(pairs):
            job[i] = -1
            return
        b, seed = pairs[next_pair]
        flat[i], _ = envs[i].reset(seed=int(seed), options={"body": bodies[b]})
        obs_sizes[i] = bodies[b].obs_size
        job[i] = next_pair
        next_pair += 1

    for i in range(n):
        start(i)
    state = policy.initial_state(n, device)
    starts = np.ones(n, bool)
    while any(j >= 0 for j in job):
        if tokens is not None:
            batch = tokens.observe(flat)
        else:
            batch = with_flat_size({"flat": flat.copy()} if grids is None else grids.observe(flat), obs_sizes)
        obs_t = obs_to_torch(batch, device, None if grids is None else grids.grid_shape)
        starts_t = torch.as_tensor(starts, device=device)
        live = np.flatnonzero(np.asarray(job) >= 0)
        if len(live) == n:
            mean, state = policy.act_mean(obs_t, state, starts_t)
        else:  # the last episodes: the policy runs on the envs still in one, not on the finished ones' zeros
            idx = torch.as_tensor(live, device=device)
            mean, step_state = policy.act_mean({k: x[idx] for k, x in obs_t.items()},
                                               {k: x[idx] for k, x in state.items()}, starts_t[idx])
            for k, x in step_state.items():
                state[k][idx] = x
        actions = np.zeros((n, sizes.action), np.float32)
        actions[live] = np.clip(mean.cpu().numpy(), -1.0, 1.0)
        advanced = 0
        for i, result in enumerate(lidar.step(envs, actions, [j >= 0 for j in job])):
            if result is None:
                continue
            o, r, term, trunc, _ = result
            returns[job[i]] += float(r)
            lengths[job[i]] += 1
            starts[i] = term or trunc
            advanced += max_episode_steps - lengths[job[i]] + 1 if starts[i] else 1
            if starts[i]:
                start(i)
                if job[i] < 0:
                    flat[i] = 0.0
            else:
                flat[i] = o
        if progress:
            progress(advanced)
    for env in envs:
        env.close()
    return EvalResult(unique_names(bodies), list(pairs), returns, lengths)
