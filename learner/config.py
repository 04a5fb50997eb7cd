"""Training configuration: typed dataclasses, loaded from YAML with strict checking.

    cfg = load_config("configs/canonical-mlp.yaml", overrides=["algo.lr=1e-4"])
    cfg.algo.gamma, cfg.model.name, cfg.env.bodies

Every hyper-parameter has a name and a default here. A key the dataclasses do not know is an error that
names the file and the dotted key ("configs/x.yaml: unknown key 'algo.lr_rate'"); a value of the wrong type
is an error too. `flatten(cfg)` gives the resolved config as dotted parameters (what MLflow records), and
`config_from_dict(to_dict(cfg))` round-trips (checkpoints carry the config as a plain dict).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union


@dataclass
class EnvConfig:
    """What is walked, and how it is observed."""

    bodies: Union[str, list[str]] = "bipedal"  # bundled names / files, or "DATASET:SPLIT" (e.g. paper-bipedal:train)
    hardcore: bool = False
    max_episode_steps: int = 1600
    num_envs: int = 16                 # envs stepped together by one sampler (batched inference)
    obs_mode: str = "flat"             # "flat", or "grid" / "flat+grid" for the grid models
    grid_lidar: bool = False           # grid modes: the body grid's lidar channel (21 channels; bodies.grid)
    pad_obs: int = 0                   # 0: the largest body's size (flat observation)
    pad_action: int = 0                # 0: the largest body's number of motors
    seed: int = 0                      # seeds the body/terrain stream of the sampler


@dataclass
class ModelConfig:
    """One dataclass for all families; each family reads the fields named in its docstring (learner.models)."""

    name: str = "mlp"                  # mlp | flatmlp | cnn | resnet | convlstm
    hidden: list[int] = field(default_factory=lambda: [256, 256, 128, 128])  # mlp, flatmlp
    lstm: int = 128                    # mlp, flatmlp: LSTM cell size after the MLP (0: feed-forward)
    channels: list[int] = field(default_factory=lambda: [32, 64, 128, 128])  # cnn, resnet, convlstm
    first_kernel: int = 4              # grid models: first convolution's kernel (24 -> 23 with padding 1)
    kernel: int = 3                    # grid models: the other kernels
    init_log_std: float = 0.0
    state_dependent_std: bool = False  # mlp/flatmlp: predict log std (grid models always have a std grid)
    log_std_min: float = -5.0
    log_std_max: float = 2.0


@dataclass
class AlgoConfig:
    """PPO with GAE (default) or A2C (name: a2c: one epoch, one minibatch, no clipping)."""

    name: str = "ppo"                  # ppo | a2c
    fragment_length: int = 128         # T: steps per env per fragment (the rollout length)
    gamma: float = 0.99
    gae_lambda: float = 0.95           # the paper's "tau"
    lr: float = 3e-4
    lr_schedule: str = "constant"      # constant | linear (to 0 at train.total_steps)
    adam_eps: float = 1e-5
    amsgrad: bool = False
    epochs: int = 10
    minibatches: int = 4               # per epoch; recurrent models split by env (whole sequences)
    bptt_length: int = 0               # recurrent: 0 = whole fragments; else chunks with recomputed start states
    clip: float = 0.2                  # PPO ratio clip (ignored by a2c)
    clip_value: float = 0.0            # 0: no value clipping
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    normalize_advantages: bool = True
    normalize_obs: bool = True         # running mean/std of observations (in the checkpoint)
    normalize_value: bool = True       # value head predicts returns scaled by their running std
    reward_scale: float = 1.0
    reward_clip: float = 0.0           # 0: none; the paper's A2C clipped rewards to [-1, 1]
    target_kl: float = 0.0             # 0: no early stop of the epochs


@dataclass
class EvalConfig:
    bodies: Union[str, list[str]] = ""  # "" -> env.bodies
    episodes: int = 10                 # episodes per body (the (body, seed) pairs are fixed)
    every: int = 0                     # iterations between evaluations during training (0: only at the end)
    seed: int = 1_000_000              # validation episodes: terrain seeds seed, seed + 1, ... per body
    final_seed: int = 2_000_000        # final (multitask / zero-shot) episodes: a range of their own


@dataclass
class TrainConfig:
    total_steps: int = 1_000_000       # env steps
    checkpoint_every: int = 50         # iterations
    log_every: int = 1
    device: str = "auto"               # auto (cuda when present) | cpu | cuda
    threads: int = 0                   # torch threads (0: leave torch's default)
    seed: int = 0                      # torch seed


@dataclass
class TrackingConfig:
    experiment: str = "jsonwalker"
    run_name: str = ""
    register_as: str = ""              # registered model name for the final checkpoint ("" = none)


@dataclass
class ServiceConfig:
    """The distributed service (service.driver): rollout actors, the policy-lag bound, the validation pool."""

    rollout_workers: int = 0           # 0: as many as the cluster's CPUs hold beside the learner and validation
    rollout_cpus: float = 1.0          # CPUs reserved per rollout actor (its torch threads: at least 1)
    learner_cpus: float = 1.0          # CPUs reserved for the learner actor (which also takes a GPU if any)
    learner_gpu: str = "auto"          # auto (a GPU when the cluster has one) | never
    fragments_per_update: int = 0      # fragments joined into one learner update; 0: one per rollout worker
    prefetch: int = 1                  # sample calls queued per rollout worker
    max_policy_lag: int = 2            # fragments sampled more than this many versions ago are dropped
    validation_workers: int = 1
    validation_cpus: float = 1.0
    valid_bodies: Union[str, list[str]] = "auto"  # auto: DATASET:valid if env.bodies is DATASET:train, else env.bodies
    valid_episodes: int = 100          # per body, the same (body, seed) pairs for every checkpoint
    test_bodies: Union[str, list[str]] = "auto"   # auto: DATASET:test if env.bodies is DATASET:train, else none ("")
    final_episodes: int = 100          # the champion's episodes per train and test body at the end
    multitask_bodies: Union[str, list[str]] = "auto"  # the final multitask table's bodies; auto: env.bodies
    eval_chunk: int = 0                # episodes per validation task; 0: one body's episodes
    champion_alias: str = "champion"   # registered model (tracking.register_as or the experiment) alias


@dataclass
class Config:
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    service: ServiceConfig = field(default_factory=ServiceConfig)


class ConfigError(ValueError):
    pass


def _check(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        for option in typing.get_args(tp):
            try:
                return _check(value, option, where)
            except ConfigError:
                pass
        raise ConfigError(f"{where}: expected {_name(tp)}, got {value!r}")
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        (item,) = typing.get_args(tp)
        return [_check(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if tp is float and isinstance(value, str):  # YAML reads "1e-3" as a string
        try:
            return float(value)
        except ValueError:
            pass
    if tp in (int, str, bool) and isinstance(value, tp) and not (tp is int and isinstance(value, bool)):
        return value
    raise ConfigError(f"{where}: expected {_name(tp)}, got {value!r}")


def _name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp).replace("typing.", ""))


def _build(cls: type, data: Any, source: str, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: '{prefix or 'config'}' must be a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            raise ConfigError(f"{source}: unknown key '{prefix}{key}'")
    kwargs = {}
    for key, value in data.items():
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            kwargs[key] = _build(tp, value, source, f"{prefix}{key}.")
        else:
            kwargs[key] = _check(value, tp, f"{source}: '{prefix}{key}'")
    return cls(**kwargs)


def config_from_dict(data: dict[str, Any], source: str = "config") -> Config:
    cfg = _build(Config, data, source, "")
    validate(cfg, source)
    return cfg


def _parse_override(text: str) -> tuple[list[str], Any]:
    import yaml

    if "=" not in text:
        raise ConfigError(f"override '{text}': use KEY=VALUE, e.g. algo.lr=1e-4")
    key, value = text.split("=", 1)
    return key.strip().split("."), yaml.safe_load(value)


def load_config(path: str | Path | None = None, overrides: list[str] = ()) -> Config:
    """Read a YAML preset (None: the defaults), apply KEY=VALUE overrides, check everything."""
    import yaml

    data: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        source = str(path)
        text = Path(path).read_text()
        data = yaml.safe_load(text) or {}
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: the file must hold a mapping of sections")
    for text in overrides:
        keys, value = _parse_override(text)
        node = data
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return config_from_dict(data, source)


def validate(cfg: Config, source: str = "config") -> None:
    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise ConfigError(f"{source}: {msg}")

    need(cfg.model.name in ("mlp", "flatmlp", "cnn", "resnet", "convlstm"), f"unknown model.name '{cfg.model.name}'")
    need(cfg.algo.name in ("ppo", "a2c"), f"unknown algo.name '{cfg.algo.name}' (ppo or a2c)")
    need(cfg.env.obs_mode in ("flat", "grid", "flat+grid"), f"unknown env.obs_mode '{cfg.env.obs_mode}'")
    need(not cfg.env.grid_lidar or cfg.env.obs_mode != "flat", "env.grid_lidar needs a grid env.obs_mode")
    need(cfg.algo.lr_schedule in ("constant", "linear"), f"unknown algo.lr_schedule '{cfg.algo.lr_schedule}'")
    need(cfg.train.device in ("auto", "cpu", "cuda"), f"unknown train.device '{cfg.train.device}'")
    need(cfg.env.num_envs >= 1 and cfg.algo.fragment_length >= 1, "env.num_envs and algo.fragment_length must be >= 1")
    need(cfg.algo.epochs >= 1 and cfg.algo.minibatches >= 1, "algo.epochs and algo.minibatches must be >= 1")
    need(0 < cfg.algo.gamma <= 1 and 0 <= cfg.algo.gae_lambda <= 1, "algo.gamma in (0, 1], algo.gae_lambda in [0, 1]")
    sv = cfg.service
    need(sv.learner_gpu in ("auto", "never"), f"unknown service.learner_gpu '{sv.learner_gpu}' (auto or never)")
    need(min(sv.rollout_workers, sv.fragments_per_update, sv.max_policy_lag, sv.eval_chunk) >= 0
         and sv.prefetch >= 1 and sv.validation_workers >= 1 and min(sv.valid_episodes, sv.final_episodes) >= 1,
         "service: worker counts, episodes and prefetch must be >= 1 (rollout_workers, fragments_per_update, "
         "max_policy_lag, eval_chunk >= 0)")
    need(min(sv.rollout_cpus, sv.learner_cpus, sv.validation_cpus) >= 0, "service.*_cpus must be >= 0")
    ev = cfg.eval
    valid_n = max(ev.episodes, sv.valid_episodes)
    need(ev.final_seed >= ev.seed + valid_n or ev.final_seed + sv.final_episodes <= ev.seed,
         f"eval.final_seed {ev.final_seed}: the final episodes' seeds [{ev.final_seed}, "
         f"{ev.final_seed + sv.final_episodes}) overlap the validation seeds [{ev.seed}, {ev.seed + valid_n})")


def to_dict(cfg: Config) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def flatten(cfg: Config) -> dict[str, Any]:
    """The resolved config as {"algo.lr": 0.0003, ...} (lists as their text)."""
    out: dict[str, Any] = {}

    def walk(node: dict[str, Any], prefix: str) -> None:
        for k, v in node.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            else:
                out[f"{prefix}{k}"] = str(v) if isinstance(v, list) else v

    walk(to_dict(cfg), "")
    return out
