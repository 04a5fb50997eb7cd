"""The central learner as a Ray actor: packed fragments in, metrics and versioned weights out.

    learner = LearnerActor.options(num_gpus=1).remote(to_dict(cfg), body_names, ckpt=None)
    metrics_ref, weights_ref = learner.update.remote(*fragment_refs)   # one update; version += 1
    ckpt = ray.get(learner.checkpoint.remote())                        # learner.checkpoint's dict

It wraps `learner.learner.Learner` (the same object the serial mode trains) and adds only transport: the
fragments arrive as the packed object-store buffers of `service.rollout` straight from the rollout
workers (Ray resolves the refs; the driver never touches the data), and each update returns two
objects, the metrics for the driver and the new weights (a CPU state dict) that stay in the object store
and are handed to workers by reference. Running in its own actor is what lets the learner sit on the
cluster's GPU node (`num_gpus=1`; `train.device: auto` then picks CUDA) while the driver and the rollout
workers live elsewhere, and it keeps the driver's loop free to collect fragments and validation results
while an update runs. Actor calls run in submission order, so `checkpoint()` called right after an
update's result is the state after exactly that update.
"""

from __future__ import annotations

from typing import Any, Sequence

import ray
import torch

from jsonwalker.learner.config import config_from_dict
from jsonwalker.learner.learner import Learner
from jsonwalker.service.rollout import Packed, unpack


class CentralLearner:
    def __init__(self, config: dict[str, Any], body_names: Sequence[str], ckpt: dict[str, Any] | None = None,
                 threads: int = 0, version: int | None = None):
        self.cfg = config_from_dict(config, "learner config")
        threads = threads or self.cfg.train.threads
        if threads:
            torch.set_num_threads(int(threads))
        self.body_names = tuple(body_names)
        self.learner = Learner(self.cfg)
        if ckpt is not None:
            self.learner.restore(ckpt)
        if version is not None:  # a replacement learner: versions stay above those of the one that died
            self.learner.version = int(version)

    def info(self) -> dict[str, Any]:
        lr = self.learner
        return {"device": str(lr.device), "version": lr.version, "env_steps": lr.env_steps,
                "iteration": lr.iteration, "threads": torch.get_num_threads(),
                "cuda": torch.cuda.get_device_name(0) if lr.device.type == "cuda" else None}

    def weights(self) -> dict[str, torch.Tensor]:
        return self.learner.weights()[1]

    @ray.method(num_returns=2)
    def update(self, *packed: Packed) -> tuple[dict[str, float], dict[str, torch.Tensor]]:
        """One update on the fragments (joined along the env axis): (metrics, new CPU state dict)."""
        frags = [unpack(p, self.body_names) for p in packed]
        metrics = self.learner.update(frags)
        metrics["env_steps_total"] = float(self.learner.env_steps)
        metrics["iteration"] = float(self.learner.iteration)
        return metrics, self.learner.weights()[1]

    def checkpoint(self) -> dict[str, Any]:
        return self.learner.checkpoint()


LearnerActor = ray.remote(max_restarts=0, max_task_retries=0)(CentralLearner)
