"""The checkpoint format, and finding a checkpoint from a file, a run or an MLflow model URI.

A checkpoint is one plain dict, written with `torch.save` and readable with `torch.load(weights_only=True)`
(tensors, numbers, strings, lists, dicts: no pickled classes):

    format      "jsonwalker-checkpoint/1"
    config      the resolved training config (learner.config.to_dict)
    model_spec  the sizes the policy was built for (learner.models.ModelSpec as a dict)
    bodies      {name: body dict} of the bodies it was trained on (bodies.Body.to_dict), so a checkpoint
                needs no body file to be rebuilt, evaluated or rendered
    model       the policy's state dict (normaliser statistics included, as buffers)
    normalizer  {"obs": {mean, var, count}, "value": {mean, var, count}} (the same statistics, spelled out)
    optimizer   Adam's state dict
    step        env steps trained on; iteration, version: learner counters; rng: torch RNG states

    ckpt = load_checkpoint("model.pt")                 # or resolve_checkpoint("models:/NAME@champion"),
                                                       # resolve_checkpoint("zoo:table1-mlp") (learner.zoo)
    policy, cfg = policy_from_checkpoint(ckpt)         # ready for evaluation or rendering
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from learner.config import Config, config_from_dict
from learner.learner import CHECKPOINT_FORMAT, build_policy
from learner.models import ModelSpec, Policy, build_model


def save_checkpoint(ckpt: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(ckpt, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    ckpt = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a jsonwalker checkpoint (format {CHECKPOINT_FORMAT})")
    return ckpt


def policy_from_checkpoint(ckpt: dict[str, Any], device: str | torch.device = "cpu") -> tuple[Policy, Config]:
    """The trained policy (eval mode) and its config."""
    cfg = config_from_dict(ckpt["config"], "checkpoint")
    if "model_spec" in ckpt:
        spec = ModelSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in ckpt["model_spec"].items()})
        policy = build_model(cfg.model, spec, cfg.algo.normalize_obs, cfg.algo.normalize_value)
    else:  # checkpoints written before model_spec: sized from the training bodies
        policy = build_policy(cfg)
    policy.load_state_dict(ckpt["model"])
    return policy.to(device).eval(), cfg


def resolve_checkpoint(model: str) -> dict[str, Any]:
    """A checkpoint from: a .pt file; zoo:NAME (a champion shipped with the package, learner.zoo); an MLflow
    model URI (models:/NAME@ALIAS, models:/NAME/VERSION, models:/<model id>, runs:/RUN_ID/PATH); or a run
    id (its last checkpoint)."""
    if Path(model).is_file():
        return load_checkpoint(model)
    if model.startswith("zoo:"):
        from learner import zoo

        return zoo.checkpoint(model[len("zoo:"):])
    from learner import tracking

    if model.startswith(("models:/", "runs:/")) or "://" in model:
        return tracking.checkpoint_from_model_uri(model)
    return tracking.latest_checkpoint(model)
