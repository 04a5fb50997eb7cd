"""The model zoo: trained champions shipped inside the package, usable with no MLflow store and no body files.

    jsonwalker zoo list                                                  # each champion and its numbers
    jsonwalker evaluate --model zoo:table1-mlp --bodies paper-bipedal:test --episodes 100
    ckpt = jsonwalker.learner.zoo.checkpoint("table1-mlp")                         # a checkpoint dict (learner.checkpoint)

A zoo entry is a checkpoint file `learner/data/zoo/NAME.pt` (weights, config, model sizes and the training
bodies' definitions; no optimizer state, so a few MB at most) and its record in `index.json`: what it
reached (the Table 1 numbers: multitask and zero-shot solved fractions over 100 episodes per body), the
budget, and the command and commit that made it. Each record also holds `check`: a few deterministic
episodes ((bodies spec, body, terrain seed) -> return, evaluated with `check_envs` envs and one torch thread when the
entry was exported), which `verify` replays bit for bit, so a fresh install proves it runs the same policy.
`export` writes an entry (benchmarks/table1.py calls it for each Table 1 row); `rerecord` replays an entry's
check episodes with the code as it is now and stores their returns, for a change that computes the same
function with float sums in another order (the episodes then part ways after some hundred steps).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ZOO_DIR = Path(__file__).resolve().parent / "data" / "zoo"
INDEX = "index.json"
CHECKPOINT_KEYS = ("format", "config", "model_spec", "bodies", "model", "normalizer", "step", "iteration", "version")


@dataclass
class ZooEntry:
    name: str
    file: str
    model: str                          # model family row name (mlp, flatmlp, convlstm, canonical-mlp)
    results: dict[str, Any]             # multitask / zero_shot solved fractions, their intervals, returns
    env_steps: int
    minutes: float
    command: str
    commit: str
    source: str = ""                   # where it came from (MLflow run id and champion model id)
    check: list[dict[str, Any]] = field(default_factory=list)  # [{"bodies", "body", "seed", "return"}]
    check_envs: int = 4


def _index(zoo_dir: Path = ZOO_DIR) -> dict[str, dict[str, Any]]:
    path = zoo_dir / INDEX
    return json.loads(path.read_text()) if path.is_file() else {}


def _write_index(index: dict[str, dict[str, Any]], zoo_dir: Path) -> None:
    (zoo_dir / INDEX).write_text(json.dumps(dict(sorted(index.items())), indent=2) + "\n")


def entries(zoo_dir: Path = ZOO_DIR) -> list[ZooEntry]:
    return [ZooEntry(**rec) for rec in _index(zoo_dir).values()]


def entry(name: str, zoo_dir: Path = ZOO_DIR) -> ZooEntry:
    index = _index(zoo_dir)
    if name not in index:
        known = ", ".join(sorted(index)) or "none yet"
        raise ValueError(f"zoo:{name}: no such zoo model (the zoo holds: {known}; see `jsonwalker zoo list`)")
    return ZooEntry(**index[name])


def checkpoint(name: str, zoo_dir: Path = ZOO_DIR) -> dict[str, Any]:
    from jsonwalker.learner.checkpoint import load_checkpoint

    return load_checkpoint(zoo_dir / entry(name, zoo_dir).file)


def slim(ckpt: dict[str, Any]) -> dict[str, Any]:
    """What a shipped champion needs: no optimizer or RNG state; model sizes and bodies filled in if the
    checkpoint predates them (from its config's bodies)."""
    out = {k: ckpt[k] for k in CHECKPOINT_KEYS if k in ckpt}
    if "model_spec" not in out or "bodies" not in out:
        from jsonwalker.bodies.body import unique_names
        from jsonwalker.learner.config import config_from_dict
        from jsonwalker.learner.envs import EnvSizes, model_spec, resolve_bodies
        from jsonwalker.learner.learner import model_spec_dict

        cfg = config_from_dict(ckpt["config"], "checkpoint")
        bodies = resolve_bodies(cfg.env.bodies)
        out.setdefault("model_spec", model_spec_dict(model_spec(cfg.env, EnvSizes.of(cfg.env, bodies))))
        out.setdefault("bodies", dict(zip(unique_names(bodies), (b.to_dict() for b in bodies))))
    return out


def check_episodes(ckpt: dict[str, Any], pairs: list[tuple[str, str, int]], envs: int = 4,
                   max_episode_steps: int = 1600) -> list[float]:
    """Deterministic returns of (bodies spec, body name, terrain seed) episodes, with one torch thread
    (e.g. ("paper-bipedal:test", "bipedal-s05-k0", 2000000))."""
    import torch

    from jsonwalker.learner.checkpoint import policy_from_checkpoint
    from jsonwalker.learner.envs import resolve_bodies
    from jsonwalker.learner.evaluate import evaluate

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        policy, cfg = policy_from_checkpoint(ckpt)
        keys = list(dict.fromkeys((spec, name) for spec, name, _ in pairs))
        bodies = []
        for spec, name in keys:
            found = [b for b in resolve_bodies(spec) if b.name == name]
            if not found:
                raise ValueError(f"zoo check: no body '{name}' in '{spec}'")
            bodies.append(found[0])
        index = [(keys.index((spec, name)), int(s)) for spec, name, s in pairs]
        result = evaluate(policy, bodies, index, max_episode_steps, cfg.env.hardcore, num_envs=envs,
                          obs_mode=cfg.env.obs_mode)
        return [float(r) for r in result.returns]
    finally:
        torch.set_num_threads(threads)


def export(ckpt: dict[str, Any], record: dict[str, Any], check: list[tuple[str, str, int]],
           zoo_dir: Path = ZOO_DIR, check_envs: int = 4) -> ZooEntry:
    """Write NAME.pt and its index record (`record`: ZooEntry's fields but file and check)."""
    from jsonwalker.learner.checkpoint import save_checkpoint

    zoo_dir.mkdir(parents=True, exist_ok=True)
    name = record["name"]
    small = slim(ckpt)
    save_checkpoint(small, zoo_dir / f"{name}.pt")
    returns = check_episodes(small, check, check_envs)
    item = ZooEntry(**record, file=f"{name}.pt", check_envs=check_envs,
                    check=[{"bodies": spec, "body": b, "seed": int(s), "return": r}
                           for (spec, b, s), r in zip(check, returns)])
    index = _index(zoo_dir)
    index[name] = item.__dict__
    _write_index(index, zoo_dir)
    return item


def verify(name: str, zoo_dir: Path = ZOO_DIR) -> list[tuple[dict[str, Any], float]]:
    """Replay the entry's check episodes: [(recorded, return now)]."""
    item = entry(name, zoo_dir)
    now = check_episodes(checkpoint(name, zoo_dir), [(c["bodies"], c["body"], c["seed"]) for c in item.check],
                         item.check_envs)
    return list(zip(item.check, now))


def rerecord(name: str, zoo_dir: Path = ZOO_DIR) -> list[tuple[float, float]]:
    """Store the check episodes' returns as the code computes them now: [(recorded before, now)]."""
    index = _index(zoo_dir)
    pairs = verify(name, zoo_dir)
    for check, (_, now) in zip(index[name]["check"], pairs):
        check["return"] = now
    _write_index(index, zoo_dir)
    return [(recorded["return"], now) for recorded, now in pairs]
