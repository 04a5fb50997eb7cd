"""Training configuration: typed dataclasses, loaded from YAML with strict checking.

    cfg = load_config("configs/canonical-mlp.yaml", overrides=["algo.lr=1e-4"])
    cfg.algo.gamma, cfg.model.name, cfg.env.bodies

Every hyper-parameter has a name and a default here. A key the dataclasses do not know is an error that
names the file and the dotted key ("configs/x.yaml: unknown key 'algo.lr_rate'"); a value of the wrong type
is an error too, and so is a key given twice in one YAML mapping, invalid YAML (named by file, line and
column), a file that is not UTF-8, an out-of-range value and an override that does not fit the schema.
`flatten(cfg)` gives the resolved config as dotted parameters (what MLflow records), and
`config_from_dict(to_dict(cfg))` round-trips (checkpoints carry the config as a plain dict).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

from jsonwalker.bodies.text import FileReadError, read_regular_file, shown


@dataclass
class EnvConfig:
    """What is walked, and how it is observed."""

    bodies: Union[str, list[str]] = "bipedal"  # bundled names / files, or "DATASET:SPLIT" (e.g. paper-bipedal:train)
    hardcore: bool = False
    max_episode_steps: int = 1600
    num_envs: int = 16                 # envs stepped together by one sampler (batched inference)
    obs_mode: str = "flat"             # "flat", "grid" / "flat+grid" for the grid models, "tokens" (transformer)
    grid_lidar: bool = False           # grid modes: the body grid's lidar channel (21 channels; bodies.grid)
    grid_cells: int = 24               # grid modes: cells per side, each 0.453 m as the paper's (12: the centre
                                       # 5.4 m, where every paper-bipedal body moves; a quarter of the compute)
    pad_obs: int = 0                   # 0: the largest body's size (flat observation)
    pad_action: int = 0                # 0: the largest body's number of motors
    seed: int = 0                      # seeds the body/terrain stream of the sampler
    body_sampling: str = "uniform"     # uniform | prioritized (toward bodies with low returns: learner.body_sampling)
    body_priority_mix: float = 0.5     # prioritized: the share of episodes drawn by priority (the rest uniform)
    body_priority_beta: float = 0.3    # prioritized: rank temperature (smaller: more on the lowest-ranked bodies)


@dataclass
class ModelConfig:
    """One dataclass for all families; each family reads the fields named in its docstring (learner.models)."""

    name: str = "mlp"                  # mlp | flatmlp | cnn | resnet | convlstm | transformer
    hidden: list[int] = field(default_factory=lambda: [256, 256, 128, 128])  # mlp, flatmlp
    lstm: int = 128                    # mlp, flatmlp, transformer: LSTM cell size after the MLP / the attention
                                       # blocks (0: feed-forward)
    channels: list[int] = field(default_factory=lambda: [32, 64, 128, 128])  # cnn, resnet, convlstm
    first_kernel: int = 4              # grid models: first convolution's kernel (24 -> 23 with padding 1)
    kernel: int = 3                    # grid models: the other kernels
    init_log_std: float = 0.0
    state_dependent_std: bool = False  # mlp/flatmlp: predict log std (else one learned log std per action entry)
    std_grid: bool = True              # grid models: the log std is an output grid (the paper's; state-dependent);
                                       # false: one learned log std per motor cell (state-independent, as the MLP)
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    gate_init: str = "torch"           # convlstm: torch (PyTorch's conv default) | orthogonal (each gate's weights
                                       # orthogonal, gain 2; forget-gate bias 1): see learner.convnets
    d_model: int = 64                  # transformer: token width (learner.transformer)
    layers: int = 2                    # transformer: self-attention blocks
    heads: int = 2                     # transformer: attention heads (d_model a multiple of it)
    ff: int = 128                      # transformer: feed-forward width of each block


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
    per_body_advantages: bool = False  # with normalize_advantages: each body's own mean and std over the update's
                                       # batch instead of each minibatch's (learner.ppo; a lever of Table 1)
    normalize_obs: bool = True         # running mean/std of observations (in the checkpoint)
    normalize_value: bool = True       # value head predicts returns scaled by their running std
    reward_scale: float = 1.0
    reward_clip: float = 0.0           # 0: none; the paper's A2C clipped rewards to [-1, 1]
    target_kl: float = 0.0             # 0: no early stop of the epochs
    reuse_values: bool = True          # lag 0: the update takes the values (and BPTT chunk states) the sampler
                                       # computed with the same weights instead of a second pass (learner.ppo)


@dataclass
class EvalConfig:
    bodies: Union[str, list[str]] = ""  # "" -> env.bodies
    episodes: int = 10                 # episodes per body (the (body, seed) pairs are fixed)
    every: int = 0                     # iterations between evaluations during training (0: only at the end)
    seed: int = 1_000_000              # validation episodes: terrain seeds seed, seed + 1, ... per body
    final_seed: int = 2_000_000        # final (multitask / zero-shot) episodes: a range of their own
    num_envs: int = 64                 # envs an evaluation steps together, one policy forward for all (64
                                       # against 16: 1.25x, docs/performance.md)


@dataclass
class TrainConfig:
    total_steps: int = 1_000_000       # env steps
    checkpoint_every: int = 50         # iterations
    resume_point_minutes: float = 10.0  # the learner's state stored this often between checkpoints (0: never)
    log_every: int = 1
    device: str = "auto"               # auto (cuda when present) | cpu | cuda
    threads: int = 0                   # torch threads (0: leave torch's default)
    sampler_workers: int = 1           # serial mode: processes stepping the envs at once (learner.sampler_pool)
    sample_while_learning: bool = False  # serial mode, sampler_workers > 1: the workers sample the next fragment
                                       # (with the weights of the last update, policy lag 1) during the update
    seed: int = 0                      # torch seed


@dataclass
class TrackingConfig:
    experiment: str = "jsonwalker"
    run_name: str = ""
    register_as: str = ""              # registered model name of the checkpoints ("": the experiment's name)
    video_every_minutes: float = 10.0  # a video of a new champion at most this often, and one at the end (0: none)
    video_bodies: int = 2              # validation bodies in the video (the first also with the grid overlay)
    video_steps: int = 300             # env steps per body in the video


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
    sample_while_learning: bool = True  # the rollout workers sample the next update (with the weights they have)
                                        # while the learner trains; false: they wait for its new weights, as
                                        # --serial alternates the two (a grid learner on 2 cores needs both)
    validation_workers: int = 1
    validation_cpus: float = 1.0
    validation_nice: int = 10          # validation actors' niceness above the job's: on a small machine they
                                       # take the CPU training leaves (at 0 they slowed training 2.5x on 2 cores)
    max_validation_backlog: int = 2    # checkpoints awaiting validation before training holds until one is done
                                       # (a grid learner on 2 cores left the niced validation ~4% of a core:
                                       # checkpoints went unvalidated for an hour); 0: never hold
    valid_bodies: Union[str, list[str]] = "auto"  # auto: DATASET:valid if env.bodies is DATASET:train, else env.bodies
    valid_episodes: int = 100          # per body, the same (body, seed) pairs for every checkpoint
    test_bodies: Union[str, list[str]] = "auto"   # auto: DATASET:test if env.bodies is DATASET:train, else none ("")
    final_episodes: int = 100          # the champion's episodes per train and test body at the end
    multitask_bodies: Union[str, list[str]] = "auto"  # the final multitask table's bodies; auto: env.bodies
    eval_chunk: int = 0                # episodes per validation task; 0: one body's episodes
    stall_warn_s: float = 60.0         # a rollout worker that delivers nothing this long (with its weights there)
                                       # is warned about and counted in the rollout_stalled metric
    stall_replace_s: float = 300.0     # ... and this long: killed and replaced as a dead one would be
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
        raise ConfigError(f"{where}: expected {_name(tp)}, got {shown(value)}")
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {shown(value)}")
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
    raise ConfigError(f"{where}: expected {_name(tp)}, got {shown(value)}")


def _name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp).replace("typing.", ""))


def _build(cls: type, data: Any, source: str, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: '{prefix or 'config'}' must be a mapping, got {shown(data)}")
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


_STRICT_LOADER: type | None = None


def _strict_loader() -> type:
    """A yaml.SafeLoader that refuses a key given twice in one mapping (plain PyYAML silently keeps the last)."""
    global _STRICT_LOADER
    if _STRICT_LOADER is None:
        import yaml

        class StrictLoader(yaml.SafeLoader):
            def construct_document(self, node: yaml.Node) -> Any:
                _refuse_alias_bombs(node)
                _refuse_duplicate_keys(node, "", set())
                return super().construct_document(node)

        _STRICT_LOADER = StrictLoader
    return _STRICT_LOADER


MAX_EPISODES = 10_000       # per body, in any evaluation: more is a typo that would run for days
MAX_STEPS = 100_000         # an episode's step limit (the paper's is 1,600)
MAX_ENVS = 1024             # envs stepped together by one sampler
MAX_CONFIG_BYTES = 1 << 20    # a preset is a few KB; a FIFO or device is refused unread
MAX_YAML_VALUES = 100_000   # scalars, lists and mappings in a document, each alias counted as what it expands to


def _refuse_alias_bombs(root: Any) -> None:
    """Refuse a document whose aliases expand beyond MAX_YAML_VALUES values, or refer to themselves.

    A 1.7 KB "billion laughs" (each anchor a list of ten aliases of the one before) is a few hundred nodes
    but billions of values once expanded: anything that walks the config (a check, an error message, the
    MLflow params) then runs for minutes and takes gigabytes. The expanded size is counted per node, once.
    """
    import yaml

    size: dict[int, int] = {}
    busy: set[int] = set()
    stack: list[tuple[Any, bool]] = [(root, False)]
    while stack:  # post-order, without recursion: deep nesting is no RecursionError here
        node, done = stack.pop()
        key = id(node)
        if done:
            busy.discard(key)
            children = (node.value if isinstance(node, yaml.SequenceNode) else
                        [n for pair in node.value for n in pair] if isinstance(node, yaml.MappingNode) else [])
            size[key] = 1 + sum(size[id(c)] for c in children)
            if size[key] > MAX_YAML_VALUES and size[key] > len(size):   # more than its distinct nodes: aliases
                raise yaml.constructor.ConstructorError(
                    None, None, f"the document expands to more than {MAX_YAML_VALUES:,} values (YAML aliases "
                                "repeating others: an alias bomb?); write the values out", node.start_mark)
            continue
        if key in size:
            continue
        if key in busy:
            raise yaml.constructor.ConstructorError(None, None, "a YAML alias refers to a node that contains it",
                                                    node.start_mark)
        busy.add(key)
        stack.append((node, True))
        if isinstance(node, yaml.SequenceNode):
            stack.extend((c, False) for c in node.value if id(c) not in size)
        elif isinstance(node, yaml.MappingNode):
            stack.extend((c, False) for pair in node.value for c in pair if id(c) not in size)


def _refuse_duplicate_keys(node: Any, prefix: str, seen_nodes: set[int]) -> None:
    import yaml

    if id(node) in seen_nodes:  # an alias of a node already checked (or a recursive structure)
        return
    seen_nodes.add(id(node))
    if isinstance(node, yaml.MappingNode):
        first: dict[tuple[str, str], int] = {}
        for key, value in node.value:
            name = key.value if isinstance(key, yaml.ScalarNode) else "?"
            if isinstance(key, yaml.ScalarNode) and key.tag != "tag:yaml.org,2002:merge":
                if (key.tag, key.value) in first:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key '{prefix}{name}' (first given on line "
                                    f"{first[key.tag, key.value] + 1}; each key may appear once)", key.start_mark)
                first[key.tag, key.value] = key.start_mark.line
            _refuse_duplicate_keys(value, f"{prefix}{name}.", seen_nodes)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _refuse_duplicate_keys(item, f"{prefix.rstrip('.')}[{i}].", seen_nodes)


def _yaml_error(where: str, exc: Exception, lines: bool = True) -> ConfigError:
    """One line naming `where`, the line and column (`lines`), and what is wrong."""
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None)
    if mark is None or not problem:
        return ConfigError(f"{where}: invalid YAML: {' '.join(str(exc).split())}")
    if not problem.startswith("duplicate key"):
        problem = f"invalid YAML: {problem}"
        context, context_mark = getattr(exc, "context", None), getattr(exc, "context_mark", None)
        if context:
            started = f" started on line {context_mark.line + 1}" if context_mark and lines else ""
            problem += f" ({context}{started})"
    if not lines:
        return ConfigError(f"{where}: {problem}")
    return ConfigError(f"{where}, line {mark.line + 1}, column {mark.column + 1}: {problem}")


def _parse_yaml(text: str, where: str, lines: bool = True) -> Any:
    import yaml

    try:
        return yaml.load(text, Loader=_strict_loader())
    except yaml.YAMLError as exc:
        raise _yaml_error(where, exc, lines) from None


def _parse_override(text: str) -> tuple[list[str], Any]:
    """KEY=VALUE as (dotted key split, the value read as YAML); ConfigError naming the override if malformed."""
    if "=" not in text:
        raise ConfigError(f"override '{text}': use KEY=VALUE, e.g. algo.lr=1e-4")
    key, value = text.split("=", 1)
    keys = key.strip().split(".")
    if not all(k.strip() for k in keys):
        raise ConfigError(f"override '{text}': the key must be a dotted name such as algo.lr")
    keys = [k.strip() for k in keys]
    if not value.strip():
        raise ConfigError(f"override '{text}': no value for {'.'.join(keys)} (write {'.'.join(keys)}=VALUE; "
                          f"{'.'.join(keys)}=\"\" for an empty string)")
    return keys, _parse_yaml(value, f"override '{text}'", lines=False)


def _apply_override(data: dict[str, Any], keys: list[str], value: Any, text: str, source: str) -> None:
    """Set data[k1][k2]... = value, checking each key against the Config schema on the way down."""
    cls: Any = Config
    node = data
    for i, key in enumerate(keys):
        dotted = ".".join(keys[:i + 1])
        if key not in {f.name for f in dataclasses.fields(cls)}:
            raise ConfigError(f"override '{text}': unknown key '{dotted}'")
        if i == len(keys) - 1:
            node[key] = value
            return
        tp = typing.get_type_hints(cls)[key]
        if not dataclasses.is_dataclass(tp):
            raise ConfigError(f"override '{text}': '{dotted}' is a setting ({_name(tp)}), not a section, so it has "
                              f"no key '{keys[i + 1]}'")
        child = node.get(key)
        if child is None:
            child = node[key] = {}
        elif not isinstance(child, dict):
            raise ConfigError(f"{source}: '{dotted}' must be a mapping, got {shown(child)}")
        node, cls = child, tp


def load_config(path: str | Path | None = None, overrides: list[str] = (), base: dict[str, Any] | None = None,
                base_source: str = "saved config") -> Config:
    """Read a YAML preset (None: the defaults, or `base`, a saved config's dict such as a checkpoint's), apply
    KEY=VALUE overrides, check everything.

    Every fault is a ConfigError (a ValueError) naming the file (with line and column for YAML errors) or
    the override."""
    data: dict[str, Any] = {}
    source = "defaults"
    if base is not None and path is None:
        data, source = copy.deepcopy(base), base_source
    if path is not None:
        source = str(path)
        try:
            raw = read_regular_file(path, MAX_CONFIG_BYTES, "config file")
        except FileReadError as exc:
            raise ConfigError(f"{source}: {'no such config file' if str(exc) == 'no such file' else exc}") from None
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{source}: not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}); "
                              "save the file as UTF-8") from None
        data = _parse_yaml(text, source)
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: the file must hold a mapping of sections")
    for text in overrides:
        keys, value = _parse_override(text)
        _apply_override(data, keys, value, text, source)
    return config_from_dict(data, source)


def validate(cfg: Config, source: str = "config") -> None:
    def need(ok: bool, msg: str) -> None:
        if not ok:
            raise ConfigError(f"{source}: {msg}")

    need(cfg.model.name in ("mlp", "flatmlp", "cnn", "resnet", "convlstm", "transformer"),
         f"unknown model.name '{cfg.model.name}'")
    m = cfg.model
    for key, sizes in (("model.hidden", m.hidden), ("model.channels", m.channels)):
        bad = next((n for n in sizes if n < 1), None)
        need(bad is None and len(sizes) <= 64 and all(n <= 65536 for n in sizes),
             f"{key} must be a list of at most 64 layer sizes from 1 to 65,536, not {shown(sizes)}")
    need(0 <= m.lstm <= 65536, f"model.lstm must be from 0 (feed-forward) to 65,536, not {m.lstm}")
    need(1 <= m.first_kernel <= 24 and 1 <= m.kernel <= 24,
         f"model.first_kernel and model.kernel must be from 1 to 24, not {m.first_kernel} and {m.kernel}")
    need(cfg.algo.name in ("ppo", "a2c"), f"unknown algo.name '{cfg.algo.name}' (ppo or a2c)")
    need(cfg.env.obs_mode in ("flat", "grid", "flat+grid", "tokens"), f"unknown env.obs_mode '{cfg.env.obs_mode}'")
    need((cfg.model.name == "transformer") == (cfg.env.obs_mode == "tokens"),
         "model.name transformer and env.obs_mode tokens go together (the transformer reads limb tokens, no other "
         "model does)")
    m = cfg.model
    need(min(m.d_model, m.layers, m.heads, m.ff) >= 1 and m.d_model % m.heads == 0,
         f"model.d_model, layers, heads and ff must be >= 1 and d_model a multiple of heads, not {m.d_model}, "
         f"{m.layers}, {m.heads}, {m.ff}")
    grid_mode = cfg.env.obs_mode in ("grid", "flat+grid")
    need(not cfg.env.grid_lidar or grid_mode, "env.grid_lidar needs a grid env.obs_mode")
    need(isinstance(cfg.env.grid_cells, int) and not isinstance(cfg.env.grid_cells, bool) and cfg.env.grid_cells >= 4,
         f"env.grid_cells must be an integer >= 4, not {cfg.env.grid_cells!r}")
    need(isinstance(cfg.train.sampler_workers, int) and 1 <= cfg.train.sampler_workers <= cfg.env.num_envs,
         f"train.sampler_workers must be an integer from 1 to env.num_envs ({cfg.env.num_envs}), "
         f"not {cfg.train.sampler_workers!r}")
    need(not cfg.train.sample_while_learning or cfg.train.sampler_workers > 1,
         "train.sample_while_learning needs train.sampler_workers > 1 (with one, the envs step in the learner's "
         "process, which cannot sample while it learns)")
    need(cfg.env.grid_cells == 24 or grid_mode, "env.grid_cells needs a grid env.obs_mode")
    need(cfg.env.body_sampling in ("uniform", "prioritized"),
         f"env.body_sampling must be uniform or prioritized, not {str(cfg.env.body_sampling)[:40]!r}")
    need(isinstance(cfg.env.body_priority_mix, (int, float)) and 0 <= cfg.env.body_priority_mix <= 1,
         "env.body_priority_mix must be a number in [0, 1]")
    need(isinstance(cfg.env.body_priority_beta, (int, float)) and cfg.env.body_priority_beta > 0,
         "env.body_priority_beta must be a number > 0")
    need(cfg.algo.lr_schedule in ("constant", "linear"), f"unknown algo.lr_schedule '{cfg.algo.lr_schedule}'")
    need(cfg.model.gate_init in ("torch", "orthogonal"),
         f"unknown model.gate_init '{cfg.model.gate_init}' (torch or orthogonal)")
    need(cfg.train.device in ("auto", "cpu", "cuda"), f"unknown train.device '{cfg.train.device}'")
    need(cfg.train.total_steps > 0, f"train.total_steps must be > 0, not {cfg.train.total_steps}")
    need(math.isfinite(cfg.algo.lr) and cfg.algo.lr > 0, f"algo.lr must be a finite number > 0, not {cfg.algo.lr}")
    need(math.isfinite(cfg.train.resume_point_minutes) and cfg.train.resume_point_minutes >= 0,
         f"train.resume_point_minutes must be >= 0 (0: no resume points), not {cfg.train.resume_point_minutes}")
    need(0 < cfg.env.max_episode_steps <= MAX_STEPS,
         f"env.max_episode_steps must be > 0 and at most {MAX_STEPS:,}, not {cfg.env.max_episode_steps:,}")
    need(cfg.env.num_envs <= MAX_ENVS, f"env.num_envs must be at most {MAX_ENVS:,}, not {cfg.env.num_envs:,}")
    need(isinstance(cfg.eval.num_envs, int) and 1 <= cfg.eval.num_envs <= MAX_ENVS,
         f"eval.num_envs must be an integer from 1 to {MAX_ENVS:,}, not {cfg.eval.num_envs!r}")
    for key, n in (("eval.episodes", cfg.eval.episodes), ("service.valid_episodes", cfg.service.valid_episodes),
                   ("service.final_episodes", cfg.service.final_episodes)):
        need(n <= MAX_EPISODES, f"{key} must be at most {MAX_EPISODES:,} episodes per body, not {n:,}")
    need(cfg.train.checkpoint_every >= 0,
         f"train.checkpoint_every must be >= 0 (0: only at the end), not {cfg.train.checkpoint_every}")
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
    need(0 <= sv.validation_nice <= 19, f"service.validation_nice must be in 0..19, got {sv.validation_nice}")
    need(math.isfinite(sv.stall_warn_s) and math.isfinite(sv.stall_replace_s)
         and 0 < sv.stall_warn_s <= sv.stall_replace_s,
         f"service.stall_warn_s and service.stall_replace_s must be > 0 with stall_warn_s <= stall_replace_s, not "
         f"{sv.stall_warn_s} and {sv.stall_replace_s}")
    need(sv.max_validation_backlog >= 0, f"service.max_validation_backlog must be >= 0 (0: never hold), "
                                          f"got {sv.max_validation_backlog}")
    t = cfg.tracking
    need(math.isfinite(t.video_every_minutes) and t.video_every_minutes >= 0,
         f"tracking.video_every_minutes must be >= 0 (0: no videos), not {t.video_every_minutes}")
    need(t.video_bodies >= 1 and t.video_steps >= 1,
         f"tracking.video_bodies and tracking.video_steps must be >= 1, not {t.video_bodies} and {t.video_steps}")
    ev = cfg.eval
    valid_n = max(ev.episodes, sv.valid_episodes)
    need(ev.final_seed >= ev.seed + valid_n or ev.final_seed + sv.final_episodes <= ev.seed,
         f"eval.final_seed {ev.final_seed}: the final episodes' seeds [{ev.final_seed}, "
         f"{ev.final_seed + sv.final_episodes}) overlap the validation seeds [{ev.seed}, {ev.seed + valid_n})")


def body_splits(cfg: Config) -> tuple[Any, Any, Any]:
    """(train, valid, test) body specs: `service.valid_bodies` / `test_bodies`, where "auto" means the
    dataset's valid/test splits when env.bodies is "DATASET:train", else env.bodies / no test bodies ("")."""
    train = cfg.env.bodies
    dataset = train.rsplit(":", 1)[0] if isinstance(train, str) and train.endswith(":train") else None
    valid, test = cfg.service.valid_bodies, cfg.service.test_bodies
    if valid == "auto":
        valid = f"{dataset}:valid" if dataset else train
    if test == "auto":
        test = f"{dataset}:test" if dataset else ""
    return train, valid, test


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
