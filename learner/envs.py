"""From config to environments: which bodies, which padded sizes, which model spec.

    bodies = resolve_bodies("paper-bipedal:train")       # or "bipedal", "a.json", ["dog", "raptor"]
    sizes = EnvSizes.of(cfg.env, bodies)                  # padded obs/action sizes shared by all bodies
    env = make_env(cfg.env, bodies[0], sizes)             # a JSONWalker that can switch to any of them
    spec = model_spec(cfg.env, sizes)                     # what build_model needs
    grid = grid_spec(cfg.env)                             # the grid modes' GridSpec (env.grid_lidar)

The sampler, the learner and evaluation all go through these, so the policy a learner builds fits the
observations a sampler produces for the same config.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import gymnasium as gym

from jsonwalker import bodies as bodies_pkg
from jsonwalker.bodies import Body, load_body
from jsonwalker.bodies.datasets import dataset_path
from jsonwalker.bodies.grid import GridSpec
from jsonwalker.learner.config import EnvConfig

if TYPE_CHECKING:
    from jsonwalker.learner.models import ModelSpec


SPEC_SPLITS = ("train", "valid", "test", "all")


def _is_dataset(name: str) -> bool:
    try:
        dataset_path(name)
    except ValueError:
        return False
    return True


def resolve_bodies(spec: str | Sequence[str | Body]) -> list[Body]:
    """Bodies from a spec: "DATASET:SPLIT" (a dataset name or folder; SPLIT train/valid/test/all),
    a bundled name or JSON path, or a list of those (a list or comma-separated; joined in order). Raises ValueError
    when empty, or naming the split when DATASET is a dataset and SPLIT none of its splits."""
    if isinstance(spec, (list, tuple)):
        out = [b for item in spec for b in resolve_bodies(item)] if spec else []
    elif not isinstance(spec, str):  # a Body, a dict, a path; load_body refuses other types with a BodyError
        out = [load_body(spec)]
    elif "," in spec:
        out = resolve_bodies([s.strip() for s in spec.split(",") if s.strip()])
    elif ":" in spec and not spec.startswith(("/", ".")) and spec.rsplit(":", 1)[1] in SPEC_SPLITS:
        name, split = spec.rsplit(":", 1)
        ds = bodies_pkg.load_dataset(name)
        out = ds.train + ds.valid + ds.test if split == "all" else list(getattr(ds, split))
    elif ":" in spec and not Path(spec).exists() and _is_dataset(spec.rsplit(":", 1)[0]) and not _dataset_body(spec):
        raise ValueError(f"{spec}: unknown split '{spec.rsplit(':', 1)[1]}' of dataset "
                         f"'{spec.rsplit(':', 1)[0]}' (splits: {', '.join(SPEC_SPLITS)})")
    else:
        out = [load_body(spec)]
    if not out:
        raise ValueError(f"no bodies in '{spec}'")
    return out


def _dataset_body(spec: str) -> bool:
    """`DATASET:NAME` names one body of a bundled dataset (bodies.catalog.bundled_path)."""
    from jsonwalker.bodies.catalog import bundled_path

    try:
        return bundled_path(spec) is not None
    except ValueError:
        return False


@dataclass(frozen=True)
class EnvSizes:
    obs: int
    action: int

    @staticmethod
    def of(cfg: EnvConfig, bodies: Sequence[Body]) -> "EnvSizes":
        obs = max(b.obs_size for b in bodies)
        act = max(b.action_size for b in bodies)
        if cfg.pad_obs and cfg.pad_obs < obs:
            raise ValueError(f"env.pad_obs {cfg.pad_obs} is smaller than the largest body's observation ({obs})")
        if cfg.pad_action and cfg.pad_action < act:
            raise ValueError(f"env.pad_action {cfg.pad_action} is smaller than the largest body's motors ({act})")
        return EnvSizes(cfg.pad_obs or obs, cfg.pad_action or act)


PAPER_GRID = GridSpec()


def grid_spec(cfg: EnvConfig) -> GridSpec:
    """The body grid of the config's grid modes: the paper's 24 x 24 x 20, or 21 with `grid_lidar`; with
    `grid_cells` n, n x n cells of the paper's size round the Hull (the centre n x n of the paper's grid, for
    the cells a body reaches; parts beyond clamp to its edge)."""
    n = cfg.grid_cells
    if n == PAPER_GRID.width:
        return GridSpec(lidar=cfg.grid_lidar)
    return GridSpec(width=n, height=n, extent=PAPER_GRID.extent * n / PAPER_GRID.width, lidar=cfg.grid_lidar)


def policy_env_config(spec: "ModelSpec", **kw: Any) -> EnvConfig:
    """An EnvConfig (plus `kw`) whose envs a policy built for `spec` drives: padded, and its grid laid out
    (lidar channel, cells), as the policy was built."""
    return EnvConfig(grid_lidar=spec.grid_lidar, grid_cells=spec.grid_shape[1] or PAPER_GRID.width,
                     pad_obs=spec.obs_dim, pad_action=spec.action_dim, **kw)


def env_kwargs(cfg: EnvConfig, sizes: EnvSizes) -> dict[str, Any]:
    kw: dict[str, Any] = dict(hardcore=cfg.hardcore, pad_obs=sizes.obs, pad_action=sizes.action)
    if cfg.obs_mode in ("grid", "flat+grid"):  # "tokens": the envs run flat (bodies.tokens encodes them)
        kw["obs_mode"] = cfg.obs_mode
    if cfg.grid_lidar or cfg.grid_cells != PAPER_GRID.width:
        kw["grid"] = grid_spec(cfg)
    return kw


def make_env(cfg: EnvConfig, body: Body, sizes: EnvSizes, render_mode: str | None = None,
             render_grid: bool = False, flat: bool = False) -> gym.Env:
    """A JSONWalker for the config (`flat`: in obs_mode "flat" whatever the config says, for the sampler,
    which encodes the grids of all its envs itself, on their `grid_spec`)."""
    kw = env_kwargs(cfg, sizes)
    if flat:
        kw.pop("obs_mode", None)
    if render_grid:
        kw["render_grid"] = True
    return gym.make("jsonwalker/JSONWalker-v0", body=body, max_episode_steps=cfg.max_episode_steps,
                    disable_env_checker=True, render_mode=render_mode, **kw)


def model_spec(cfg: EnvConfig, sizes: EnvSizes) -> ModelSpec:
    from jsonwalker.learner.models import ModelSpec  # here, so resolving bodies does not import torch

    if cfg.obs_mode in ("flat", "tokens"):
        return ModelSpec(obs_dim=sizes.obs, action_dim=sizes.action, tokens=cfg.obs_mode == "tokens")
    from jsonwalker.learner import observations

    return observations.grid_model_spec(cfg, sizes)
