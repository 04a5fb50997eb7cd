"""Checkpoints read back from MLflow: what `--resume` continues and what a `models:/` URI holds.

    ckpt, notes = open_for_resume(run_id)               # --resume RUN_ID: claimed, the newest intact checkpoint
    ckpt, notes, predecessor = open_state_file("mlp.pt")  # --resume FILE.pt: continued in a new run
    ckpt = latest_checkpoint(run_id)
    ckpt = checkpoint_from_model_uri("models:/table1-mlp@champion")

A run's checkpoints are artifacts `checkpoints/step-<env steps>.pt` (each also a LoggedModel, learner.tracking)
and resume points `checkpoints/resume-step-<env steps>.pt`; `resume_checkpoint` takes the newest intact one,
and a model's file is checked against the SHA-256 its metadata records. Errors name the run, URI or file:
NotFoundError (a ValueError) where the store lacks it.
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path
from typing import Any

from jsonwalker.bodies.text import read_regular_file
from jsonwalker.learner.checkpoint import CHECKPOINT_KEYS_NEEDED, load_checkpoint
from jsonwalker.learner.mlflow_store import setup, sha256
from jsonwalker.learner.run_claims import assert_not_live, claim_run


CHECKPOINT_DIR = "checkpoints"
CHECKPOINT_FILE = "checkpoint.pt"
RESUME_POINT = "resume-"          # prefix of a resume point's file name in CHECKPOINT_DIR
CHECKPOINT_NAME = re.compile(rf"(?:.*/)?({re.escape(RESUME_POINT)})?step-(\d+)\.pt")


def checkpoint_step(name: str) -> int | None:
    """The env steps in a checkpoint file's name (`.../step-000012288.pt`, `.../resume-step-000012288.pt`);
    None for any other name."""
    m = CHECKPOINT_NAME.fullmatch(name)
    return int(m.group(2)) if m else None


def is_resume_point(name: str) -> bool:
    m = CHECKPOINT_NAME.fullmatch(name)
    return bool(m and m.group(1))


class NotFoundError(ValueError):
    """A run, logged model, registered model, version or alias that the MLflow store does not hold."""


def _mlflow_error(what: str, exc: Exception, store: str) -> ValueError:
    """An MlflowException as one line naming `what`: NotFoundError when the store lacks it, else ValueError."""
    message = " ".join(str(getattr(exc, "message", exc)).split())
    code = getattr(exc, "error_code", "")
    if code == "RESOURCE_DOES_NOT_EXIST" or "not found" in message.lower():
        return NotFoundError(f"{what}: {message} (MLflow store {store})")
    return ValueError(f"{what}: {message}")


def open_for_resume(run_id: str) -> tuple[dict[str, Any], list[str]]:
    """What `--resume RUN_ID` continues from: the run's newest intact checkpoint, and lines saying which one and
    which newer ones were skipped. ValueError if another job holds the run's claim (claim_run; the claim is
    this process's from here to Tracker.end) or a live job is writing it (assert_not_live)."""
    setup()
    claim = claim_run(run_id)
    try:
        assert_not_live(run_id)
        ckpt, source, skipped = resume_checkpoint(run_id)
    except BaseException:
        claim.release()
        raise
    return ckpt, [f"skipped checkpoint {s}: not intact" for s in skipped] + [f"resuming from {source}"]


def open_state_file(path: str | Path) -> tuple[dict[str, Any], list[str], dict[str, Any]]:
    """What `--resume FILE.pt` continues from: (checkpoint, lines to log, the predecessor for Tracker.start).
    ValueError naming the file if it holds no training state (a zoo model or a LoggedModel's file has no
    optimizer state: it can be evaluated, not continued)."""
    ckpt = load_checkpoint(path)
    if not ckpt.get("optimizer"):
        raise ValueError(f"{path}: a model without its training state (no optimizer state): --resume FILE needs "
                         "a file written by `train --state-file` or a run's checkpoints/step-*.pt")
    best = ckpt.get("best")
    if best is not None:   # written by Tracker.carry_best: a hand-made or damaged one is refused here, not mid-run
        fields = ("checkpoint", "step", "score", "protocol", "run_id")
        whole = isinstance(best, dict) and all(k in best for k in fields) and isinstance(best["checkpoint"], dict)
        if not whole or not all(k in best["checkpoint"] for k in CHECKPOINT_KEYS_NEEDED):
            raise ValueError(f"{path}: its 'best' (the best checkpoint of the earlier parts) is incomplete: needs "
                             f"{', '.join(fields)}, its checkpoint {', '.join(CHECKPOINT_KEYS_NEEDED)}")
    run = str(ckpt.get("run_id") or "")
    lineage = [str(r) for r in ckpt.get("lineage") or ([run] if run else [])]
    predecessor = {"run": run, "lineage": lineage, "file": str(path), "step": int(ckpt["step"]),
                   "best": ckpt.get("best")}   # the lineage's best validated checkpoint so far (learner.tracking)
    return ckpt, [f"continuing {'run ' + run if run else 'a run'} from {path} at {int(ckpt['step'])} env steps, "
                  "in a new run"], predecessor


def is_state_file(source: str) -> bool:
    """`--resume SOURCE` names a file (continued in a new run), not a run id (reopened)."""
    return Path(source).is_file()


def resume_checkpoint(run_id: str) -> tuple[dict[str, Any], str, list[str]]:
    """The newest intact checkpoint a run logged: (checkpoint, its artifact path, the newer ones skipped as
    unreadable, each with why). NotFoundError if the store has no such run; ValueError if none is intact."""
    store = setup()
    import mlflow
    from mlflow.exceptions import MlflowException

    client = mlflow.MlflowClient()
    try:
        client.get_run(run_id)
        files = [f.path for f in client.list_artifacts(run_id, CHECKPOINT_DIR) if checkpoint_step(f.path) is not None]
    except MlflowException as exc:
        if getattr(exc, "error_code", "") == "RESOURCE_DOES_NOT_EXIST":
            raise NotFoundError(f"no MLflow run with id {run_id!r} in {store}") from None
        raise _mlflow_error(f"run {run_id}", exc, store) from None
    if not files:
        raise ValueError(f"run {run_id} has no checkpoints (artifacts under '{CHECKPOINT_DIR}/')")
    skipped = []
    # newest first; at equal steps a checkpoint before a resume point
    for name in sorted(files, key=lambda f: (checkpoint_step(f), not is_resume_point(f)), reverse=True):
        with tempfile.TemporaryDirectory() as tmp:
            try:
                local = mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path=name, dst_path=tmp)
                return load_checkpoint(local), name, skipped
            except MlflowException as exc:
                raise _mlflow_error(f"run {run_id}", exc, store) from None
            except ValueError as exc:
                skipped.append(f"{name} ({str(exc).rpartition(': ')[2] or exc})")
    raise ValueError(f"run {run_id}: none of its {len(files)} checkpoints is intact: {'; '.join(skipped)}")


def latest_checkpoint(run_id: str) -> dict[str, Any]:
    """The newest intact checkpoint (most env steps) logged by a run; NotFoundError if the store has no such run."""
    return resume_checkpoint(run_id)[0]


def _logged_model_id(uri: str) -> str | None:
    """The LoggedModel id a models:/ URI names (directly, or through a registered version or alias)."""
    import mlflow

    rest = uri[len("models:/"):] if uri.startswith("models:/") else None
    if not rest:
        return None
    client = mlflow.MlflowClient()
    if rest.startswith("m-") and "/" not in rest and "@" not in rest:
        return rest
    name, sep, alias = rest.partition("@")
    if sep:
        return getattr(client.get_model_version_by_alias(name, alias), "model_id", None)
    name, _, version = rest.partition("/")
    return getattr(client.get_model_version(name, version), "model_id", None) if version.isdigit() else None


def check_logged_model(uri: str) -> None:
    """ValueError unless the LoggedModel behind a models:/ URI finished logging (status READY: a log that a full
    disk or a kill cut short stays PENDING, its files torn)."""
    import mlflow
    from mlflow.entities import LoggedModelStatus

    model_id = _logged_model_id(uri)
    if model_id is None:
        return
    model = mlflow.MlflowClient().get_logged_model(model_id)
    status = getattr(model.status, "value", model.status)
    if model.status != LoggedModelStatus.READY:
        raise ValueError(f"{uri}: logged model {model_id} is {status}, not READY: its logging never finished "
                         "(a full disk, a kill), so its files may be torn; use another checkpoint of its run")


def checkpoint_from_model_uri(uri: str) -> dict[str, Any]:
    """The checkpoint inside a logged model: models:/NAME@ALIAS, models:/NAME/VERSION, models:/<id>, runs:/.
    NotFoundError (a ValueError) naming the URI if the store lacks the run, model, version or alias; ValueError
    for a model whose logging never finished (check_logged_model) or whose checkpoint file is not the one
    logged (the SHA-256 its metadata records)."""
    store = setup()
    import mlflow
    from mlflow.exceptions import MlflowException

    try:
        check_logged_model(uri)
    except MlflowException as exc:
        raise _mlflow_error(uri, exc, store) from None
    with tempfile.TemporaryDirectory() as tmp:
        try:
            local = Path(mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=tmp))
        except MlflowException as exc:
            raise _mlflow_error(uri, exc, store) from None
        found = [local] if local.is_file() else sorted(local.rglob(CHECKPOINT_FILE)) or sorted(local.rglob("*.pt"))
        if not found:
            raise ValueError(f"{uri}: no {CHECKPOINT_FILE} in the model's files")
        if len(found) > 1:  # a folder of checkpoints: taking the first would be a silent guess
            raise ValueError(f"{uri}: {len(found)} checkpoint files under it ({found[0].name}, ...); name one, "
                             "e.g. runs:/RUN_ID/checkpoints/step-N.pt")
        recorded = _recorded_sha256(local)
        if recorded and sha256(found[0]) != recorded:
            raise ValueError(f"{uri}: its {found[0].name} is not the file logged (SHA-256 differs from the model's "
                             "metadata: a torn or altered upload); use another checkpoint of its run")
        return load_checkpoint(found[0])


def _recorded_sha256(local: Path) -> str | None:
    """The checkpoint SHA-256 a LoggedModel's MLmodel metadata records (Tracker.log_checkpoint), if any."""
    mlmodel = local / "MLmodel" if local.is_dir() else None
    if mlmodel is None or not mlmodel.is_file():
        return None
    import yaml

    try:
        meta = (yaml.safe_load(read_regular_file(mlmodel, 1 << 20, "MLmodel file")) or {}).get("metadata") or {}
    except (OSError, yaml.YAMLError, AttributeError):
        return None
    value = meta.get("sha256") if isinstance(meta, dict) else None
    return value if isinstance(value, str) else None
