"""The central learner: fragments in, metrics out, versioned weights.

    learner = Learner(cfg)                        # builds the policy and Adam; CUDA when present
    version, weights = learner.weights()          # CPU state dict (normaliser statistics included)
    metrics = learner.update([frag, ...])         # one PPO/A2C update; version += 1
    ckpt = learner.checkpoint()                   # plain dict (learner.checkpoint saves/loads it)
    learner.restore(ckpt)                         # same weights, optimizer, normaliser, step counts

`update` accepts fragments sampled with any weights version: the loss weights them through the behaviour
log-probs they carry, and `policy_lag` (this learner's version minus the fragment's) is reported. On
fragments of its own current version (lag 0) that carry them (`algo.reuse_values`), the update takes the
sampler's values and BPTT chunk states instead of recomputing them (metric `values_reused`: 1). The
observation normaliser merges the fragments' raw observations after the update on them: the loss sees the
statistics the data was sampled with (on-policy ratio exactly 1), the next version acts with the new ones.
Counters: `version` (weights updates so far), `env_steps` (steps trained on), `iteration`.
`learner_cpu_wait_threads` (Linux): the seconds the learner process's threads spent runnable but waiting for
a CPU, per second of the update: how many of its threads waited on average. It counts every thread of the
process (torch's, and in an actor Ray's own), so it is no share of torch's threads and can pass 1 (1.38 was
seen, once named a "share"); above a few tenths other processes are taking the learner's cores (its parallel
regions wait for the slowest thread, so a little stolen CPU costs it more).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from jsonwalker.bodies.body import unique_names
from jsonwalker.learner.config import Config, config_from_dict, to_dict
from jsonwalker.learner.envs import EnvSizes, model_spec, resolve_bodies
from jsonwalker.learner.fragments import Fragment, concat
from jsonwalker.learner.models import ModelSpec, Policy, build_model
from jsonwalker.learner.observations import obs_to_torch
from jsonwalker.learner.ppo import Batch, chunked, ppo_update

CHECKPOINT_FORMAT = "jsonwalker-checkpoint/1"


def cpu_wait_seconds() -> float | None:
    """Seconds this process's threads have spent runnable but not running (Linux schedstat); None elsewhere."""
    tasks = Path("/proc/self/task")
    if not tasks.is_dir():
        return None
    total = 0
    for task in tasks.iterdir():
        try:
            total += int((task / "schedstat").read_text().split()[1])
        except (OSError, IndexError, ValueError):  # a thread that ended meanwhile, or no schedstats
            pass
    return total / 1e9


def pick_device(name: str = "auto") -> torch.device:
    """`train.device` as a torch device; ValueError when CUDA is asked for and torch finds none."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"train.device is {name}, but torch finds no CUDA device here (torch {torch.__version__}, "
                         f"CUDA {torch.version.cuda or 'not built in'}); use train.device=auto or cpu")
    return torch.device(name)


def build_policy(cfg: Config, bodies=None) -> Policy:
    """The policy a config describes, sized for its bodies (padded sizes)."""
    bodies = resolve_bodies(bodies if bodies is not None else cfg.env.bodies)
    return build_model(cfg.model, model_spec(cfg.env, EnvSizes.of(cfg.env, bodies)),
                       cfg.algo.normalize_obs, cfg.algo.normalize_value)


def model_spec_dict(spec: ModelSpec) -> dict[str, Any]:
    """The sizes a policy was built for, as checkpoint content (lists, ints)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(spec).items()}


def to_batch(frag: Fragment, device: torch.device, grid_shape: tuple[int, int, int] | None = None) -> Batch:
    """The fragment as tensors on `device`; compact grids densified (`grid_shape`: the policy's C x H x W)."""
    def t(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, device=device)

    return Batch(obs=obs_to_torch(frag.obs, device, grid_shape), next_obs=obs_to_torch(frag.next_obs, device, grid_shape),
                 actions=t(frag.actions), action_mask=t(frag.action_mask), logp=t(frag.logp),
                 rewards=t(frag.rewards), terminated=t(frag.terminated), truncated=t(frag.truncated),
                 bootstrap_values=t(frag.bootstrap_values), starts=t(frag.starts),
                 state={k: t(v) for k, v in frag.state.items()}, body_ids=t(frag.body_ids))


def restored_learner(cfg: Config, ckpt: dict[str, Any], run_id: str, **kw: Any) -> "Learner":
    """A Learner for `cfg` restored from run `run_id`'s checkpoint (`--resume`); a ValueError naming the run when
    the config does not fit the checkpoint (other sizes, another model), before anything else is touched."""
    learner = Learner(cfg, **kw)
    try:
        learner.restore(ckpt)
    except (RuntimeError, KeyError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"--resume {run_id}: the config does not fit the run's checkpoint ({first})") from None
    return learner


class Learner:
    def __init__(self, cfg: Config, device: str | torch.device | None = None, bodies=None):
        self.cfg = cfg
        self.device = pick_device(cfg.train.device) if device is None else torch.device(device)
        torch.manual_seed(cfg.train.seed)
        self.generator = torch.Generator().manual_seed(cfg.train.seed)
        self.bodies = resolve_bodies(bodies if bodies is not None else cfg.env.bodies)
        self.policy = build_policy(cfg, self.bodies).to(self.device)
        a = cfg.algo
        self.optimizer = torch.optim.Adam(self.policy.parameters(), lr=a.lr, eps=a.adam_eps, amsgrad=a.amsgrad)
        self.version = 0
        self.env_steps = 0
        self.iteration = 0

    # -- weights ------------------------------------------------------------------------------------------

    def weights(self) -> tuple[int, dict[str, torch.Tensor]]:
        """(version, CPU state dict): what samplers load with `set_weights(state_dict, version)`."""
        return self.version, {k: v.detach().cpu().clone() for k, v in self.policy.state_dict().items()}

    # -- training -----------------------------------------------------------------------------------------

    def _lr(self) -> float:
        a = self.cfg.algo
        if a.lr_schedule == "linear":
            return a.lr * max(0.0, 1.0 - self.env_steps / max(1, self.cfg.train.total_steps))
        return a.lr

    def update(self, fragments: Fragment | Sequence[Fragment]) -> dict[str, float]:
        """One update on the fragments (joined along the env axis); returns its metrics."""
        frag = fragments if isinstance(fragments, Fragment) else concat(list(fragments))
        start, wait0 = time.perf_counter(), cpu_wait_seconds()
        self.policy.train()
        batch = to_batch(frag, self.device, self.policy.spec.grid_shape)
        if type(self.policy).model_inputs is not Policy.model_inputs:  # one call: one layout for both parts
            joined = self.policy.model_inputs({k: torch.cat([v, batch.next_obs[k].unsqueeze(0)])
                                               for k, v in batch.obs.items()})
            batch = dataclasses.replace(batch, obs={k: v[:-1] for k, v in joined.items()},
                                        next_obs={k: v[-1] for k, v in joined.items()})
        reuse = self._reusable(frag)
        if reuse:
            batch = dataclasses.replace(batch, values=torch.as_tensor(frag.values, device=self.device),
                                        next_value=torch.as_tensor(frag.next_value, device=self.device),
                                        chunk_states={k: torch.as_tensor(v, device=self.device)
                                                      for k, v in frag.chunk_states.items()})
        lr = self._lr()
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        metrics = ppo_update(self.policy, self.optimizer, batch, self.cfg.algo, self.generator)
        self.policy.update_normalizers(batch.obs)
        self.policy.eval()
        lag = self.version - frag.versions
        self.version += 1
        self.iteration += 1
        self.env_steps += frag.env_steps
        seconds = time.perf_counter() - start
        metrics.update(lr=lr, policy_lag_mean=float(lag.mean()), policy_lag_max=float(lag.max()),
                       learner_seconds=seconds, learner_samples_per_s=frag.env_steps / max(seconds, 1e-9),
                       version=float(self.version), values_reused=float(reuse))
        if wait0 is not None:
            metrics["learner_cpu_wait_threads"] = (cpu_wait_seconds() - wait0) / max(seconds, 1e-9)
        return metrics

    def _reusable(self, frag: Fragment) -> bool:
        """Whether the fragment carries the value pass's numbers for this learner's weights (`algo.reuse_values`,
        every column sampled with the current version, and the BPTT chunks' states where the update needs them)."""
        a = self.cfg.algo
        return (a.reuse_values and frag.next_value is not None and bool((frag.versions == self.version).all())
                and (bool(frag.chunk_states) or not chunked(self.policy, a.bptt_length, frag.shape[0])))

    # -- checkpoints --------------------------------------------------------------------------------------

    def checkpoint(self) -> dict[str, Any]:
        """Framework-neutral content: tensors, numbers, strings (loads with torch.load(weights_only=True))."""
        _, weights = self.weights()
        return {
            "format": CHECKPOINT_FORMAT,
            "config": to_dict(self.cfg),
            "model_spec": model_spec_dict(self.policy.spec),
            "bodies": dict(zip(unique_names(self.bodies), (b.to_dict() for b in self.bodies))),
            "model": weights,
            "normalizer": {"obs": self.policy.obs_norm.stats(), "value": self.policy.value_norm.stats()},
            "optimizer": self.optimizer.state_dict(),
            "step": self.env_steps,
            "iteration": self.iteration,
            "version": self.version,
            "rng": {"torch": torch.get_rng_state(), "generator": self.generator.get_state()},
        }

    def restore(self, ckpt: dict[str, Any]) -> None:
        self.policy.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.env_steps, self.iteration, self.version = int(ckpt["step"]), int(ckpt["iteration"]), int(ckpt["version"])
        if "rng" in ckpt:
            torch.set_rng_state(ckpt["rng"]["torch"])
            self.generator.set_state(ckpt["rng"]["generator"])

    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any], device: str | torch.device | None = None) -> "Learner":
        learner = cls(config_from_dict(ckpt["config"], "checkpoint"), device)
        learner.restore(ckpt)
        return learner
