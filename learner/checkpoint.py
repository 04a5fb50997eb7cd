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
    episodes    {"returns", "lengths"} of the last (up to 100) training episodes, the window `return_mean`
                averages: a resumed run starts from it, so its curve goes on instead of dipping to the short
                episodes that end first after a restart (optional)

    ckpt = load_checkpoint("model.pt")                 # or resolve_checkpoint("models:/NAME@champion"),
                                                       # resolve_checkpoint("zoo:table1-mlp") (learner.zoo)
    policy, cfg = policy_from_checkpoint(ckpt)         # ready for evaluation or rendering
    bodies = bodies_for("paper-bipedal:test", ckpt)    # None: the bodies it trained on, carried inside it

A model that cannot be found or read is a ValueError naming it ("no such file, run or model: X",
"X: not a jsonwalker checkpoint"). torch is imported when a checkpoint is read or written, so a bad
`--model` is reported without that import.
"""

from __future__ import annotations

import os
import re
import stat
from pathlib import Path
from typing import TYPE_CHECKING, Any

from jsonwalker.bodies.text import clean, shown
from jsonwalker.learner.config import Config, config_from_dict

if TYPE_CHECKING:
    import torch

    from jsonwalker.learner.models import Policy

CHECKPOINT_KEYS_NEEDED = ("config", "model")
TORCH_FILE_STARTS = (b"PK\x03\x04", b"\x80")  # torch.save's zip archive, or its legacy pickle format


def save_checkpoint(ckpt: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write atomically: a complete file at `path` or none (a temporary file, flushed to disk, then renamed)."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as f:
        torch.save(ckpt, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | os.PathLike[str], map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """The checkpoint dict in a file; ValueError naming the file if it is missing, unreadable or not a checkpoint."""
    if isinstance(path, (str, os.PathLike)):
        if Path(path).is_dir():
            raise ValueError(f"{path}: a folder, not a checkpoint file (give the .pt file)")
        if not Path(path).exists():
            raise ValueError(f"{path}: no such checkpoint file")
        if not stat.S_ISREG(os.stat(path).st_mode):   # a FIFO would block the open below, a device never end
            raise ValueError(f"{path}: not a regular file (a FIFO, device or socket): a checkpoint is a .pt file")
        try:
            with open(path, "rb") as f:
                head = f.read(4)
        except OSError as exc:
            raise ValueError(f"{path}: cannot read: {exc.strerror or exc}") from None
        if not head.startswith(TORCH_FILE_STARTS):
            raise ValueError(f"{path}: not a jsonwalker checkpoint (" + ("an empty file" if not head else
                             "not a file torch.save wrote") + ")")
    import warnings

    import torch

    from jsonwalker.learner.learner import CHECKPOINT_FORMAT

    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols of files it then refuses
            warnings.simplefilter("ignore")
            ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except Exception:  # garbage raises UnpicklingError, RuntimeError, EOFError, KeyError, ... depending on its bytes
        raise ValueError(f"{path}: not a jsonwalker checkpoint (torch.load cannot read it as tensors and plain "
                         "data)") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: not a jsonwalker checkpoint (it has no format {CHECKPOINT_FORMAT!r})")
    missing = [k for k in CHECKPOINT_KEYS_NEEDED if k not in ckpt]
    if missing:
        raise ValueError(f"{path}: not a complete jsonwalker checkpoint (no {', '.join(map(repr, missing))})")
    return ckpt


def with_episodes(ckpt: dict[str, Any], returns: Any, lengths: Any) -> dict[str, Any]:
    """`ckpt` carrying the training episodes' window (the `episodes` entry)."""
    return {**ckpt, "episodes": {"returns": [float(r) for r in returns], "lengths": [int(n) for n in lengths]}}


def episodes_of(ckpt: dict[str, Any] | None) -> tuple[list[float], list[int]]:
    """The training episodes' window a checkpoint carries (returns, lengths); empty lists if none."""
    ep = (ckpt or {}).get("episodes") or {}
    return list(ep.get("returns", [])), list(ep.get("lengths", []))


def check_finite_weights(state: Any, what: str = "checkpoint") -> None:
    """ValueError naming the first tensor of a state dict holding NaN or infinite values (a diverged or
    damaged model: scoring it would report garbage as a policy's numbers)."""
    import torch

    if not isinstance(state, dict):
        raise ValueError(f"{what}: 'model' is not a state dict of tensors")
    for name, tensor in state.items():
        if isinstance(tensor, torch.Tensor) and tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise ValueError(f"{what}: weights {name!r} hold NaN or infinite values (a diverged or damaged model)")


def policy_from_checkpoint(ckpt: dict[str, Any], device: str | torch.device = "cpu",
                           what: str = "checkpoint") -> tuple[Policy, Config]:
    """The trained policy (eval mode) and its config. ValueError naming `what` and the key at fault when the
    config, the model sizes or the weights are not what a jsonwalker checkpoint holds (edited, damaged)."""
    import dataclasses

    from jsonwalker.learner.learner import build_policy
    from jsonwalker.learner.models import ModelSpec, build_model

    cfg = config_from_dict(ckpt["config"], f"{what}: config")
    check_finite_weights(ckpt["model"], what)
    if "model_spec" in ckpt:
        raw = ckpt["model_spec"]
        fields = {f.name: f for f in dataclasses.fields(ModelSpec)}
        if not isinstance(raw, dict):
            raise ValueError(f"{what}: model_spec is not a mapping")
        unknown = sorted(set(raw) - set(fields))
        if unknown:
            raise ValueError(f"{what}: model_spec has an unknown key {shown(unknown[0])}")
        for key in ("obs_dim", "action_dim"):
            v = raw.get(key)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 1_000_000:
                raise ValueError(f"{what}: model_spec.{key} must be a positive integer, not {shown(v)}")
        try:
            spec = ModelSpec(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})
            policy = build_model(cfg.model, spec, cfg.algo.normalize_obs, cfg.algo.normalize_value)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"{what}: model_spec {shown(raw, 200)} does not build a model: "
                             f"{clean(str(exc).splitlines()[0] if str(exc) else type(exc).__name__, 200)}") from None
    else:  # checkpoints written before model_spec: sized from the training bodies
        policy = build_policy(cfg)
    try:
        policy.load_state_dict(ckpt["model"])
    except (RuntimeError, TypeError, KeyError) as exc:
        first = str(exc).replace("\n", " ").replace("\t", " ")
        raise ValueError(f"{what}: its weights do not fit its config and model_spec (was one edited?): "
                         f"{clean(first, 240)}") from None
    return policy.to(device).eval(), cfg


def checkpoint_bodies(ckpt: dict[str, Any]) -> list[Any]:
    """The bodies a checkpoint was trained on, rebuilt from the definitions it carries."""
    from jsonwalker.bodies.loader import parse_body

    return [parse_body(d, f"checkpoint body '{n}'", name=n) for n, d in (ckpt.get("bodies") or {}).items()]


def bodies_for(spec: str | None, ckpt: dict[str, Any]) -> list[Any]:
    """The bodies of `spec` (learner.envs.resolve_bodies); None: those the checkpoint trained on. A name or file
    that is not on disk but names a body the checkpoint carries (by name or file stem) comes from the checkpoint,
    so a model evaluates and renders after its training body files are gone."""
    from jsonwalker.learner.envs import resolve_bodies

    carried = {b.name: b for b in checkpoint_bodies(ckpt)}
    if spec is None:
        if not carried:
            raise ValueError("the checkpoint carries no body definitions (it predates them): name the bodies")
        return list(carried.values())
    try:
        return resolve_bodies(spec)
    except ValueError:
        items = [s.strip() for s in spec.split(",") if s.strip()]
        found = [carried.get(s) or carried.get(Path(s).stem) for s in items]
        if items and all(found):
            return found
        raise


def _looks_like_path(model: str) -> bool:
    """A name no run id or model URI has: a folder separator, a leading dot or a file suffix."""
    return "/" in model or os.sep in model or model.startswith(".") or Path(model).suffix.lower() in (
        ".pt", ".pth", ".ckpt", ".bin", ".pkl")


def resolve_checkpoint(model: str) -> dict[str, Any]:
    """A checkpoint from: a .pt file; zoo:NAME (a champion shipped with the package, learner.zoo); an MLflow
    model URI (models:/NAME@ALIAS, models:/NAME/VERSION, models:/<model id>, runs:/RUN_ID/PATH); or a run
    id (its last checkpoint). ValueError naming `model` when it is none of these."""
    if not model.strip():
        raise ValueError("no model given (a .pt file, an MLflow run id, models:/NAME@ALIAS or zoo:NAME)")
    if Path(model).exists():
        return load_checkpoint(model)
    if model.startswith("zoo:"):
        from jsonwalker.learner import zoo

        return zoo.checkpoint(model[len("zoo:"):])
    from jsonwalker.learner import stored_checkpoints

    if model.startswith(("models:/", "runs:/")):
        return stored_checkpoints.checkpoint_from_model_uri(model)
    scheme = re.match(r"[A-Za-z][A-Za-z0-9+.-]*:", model)   # no such file: http://, file:///folder, s3:, ...
    if scheme:
        raise ValueError(f"{clean(model)}: unsupported model URI scheme {shown(scheme.group(0))} (a model is a "
                         ".pt file, an MLflow run id, models:/NAME@ALIAS, models:/<model id>, runs:/RUN_ID/PATH "
                         "or zoo:NAME)")
    if _looks_like_path(model):
        raise ValueError(f"no such file, run or model: {model} (no such file; a model is a .pt file, an MLflow "
                         "run id, models:/NAME@ALIAS or zoo:NAME)")
    try:
        return stored_checkpoints.latest_checkpoint(model)
    except stored_checkpoints.NotFoundError as exc:
        raise ValueError(f"no such file, run or model: {model} (no such file, and {exc})") from None
