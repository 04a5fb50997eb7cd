"""MLflow: one run per training job, metrics per iteration, checkpoints as logged PyTorch models.

    tracker = Tracker.start(cfg, resume_run_id=None)   # a new run (params = the resolved config), or resume
    tracker.log_metrics({"return_mean": ...}, step=env_steps)
    model_id = tracker.log_checkpoint(ckpt, policy)     # artifact checkpoints/step-NNNNNNNNN.pt + a LoggedModel
    ckpt = latest_checkpoint(run_id)                    # what --resume RUN_ID continues from
    register_model("models:/<model id>", "canonical-mlp", alias="champion")

Tracking URI: `MLFLOW_TRACKING_URI` when set, else `sqlite:///mlflow.db` in the working directory.
Each checkpoint is logged twice, on purpose: as a run artifact (`checkpoints/step-<env steps>.pt`, the
framework-neutral dict of learner.checkpoint, which resume reads) and as an MLflow 3 `LoggedModel`
(`mlflow.pytorch.log_model`, pickle format, `step=` env steps) carrying the same file under
`extra_files/`, so `models:/NAME@ALIAS` URIs resolve to a checkpoint. Only the learner process writes.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

from learner.checkpoint import load_checkpoint, save_checkpoint
from learner.config import Config, flatten, to_dict

CHECKPOINT_DIR = "checkpoints"
CHECKPOINT_FILE = "checkpoint.pt"


def setup() -> str:
    """Configure MLflow for this process; returns the tracking URI."""
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    import logging
    import warnings

    import mlflow

    warnings.filterwarnings("ignore", message=".*pickle.*", module="mlflow")
    logging.getLogger("mlflow.pytorch").setLevel(logging.ERROR)

    uri = os.environ.get("MLFLOW_TRACKING_URI") or "sqlite:///mlflow.db"
    mlflow.set_tracking_uri(uri)
    return uri


EXPERIMENT_KIND, MODEL_DEVELOPMENT = "mlflow.experimentKind", "custom_model_development"


def run_name(cfg: Config) -> str:
    """`tracking.run_name`, else EXPERIMENT-MODEL-sSEED (e.g. table1-mlp-s0)."""
    return cfg.tracking.run_name or f"{cfg.tracking.experiment}-{cfg.model.name}-s{cfg.train.seed}"


def describe(cfg: Config) -> str:
    """The run's description (markdown): what it trains, on which bodies, the budget, the command."""
    import sys

    argv = list(sys.argv)
    if argv and (argv[0].endswith("jsonwalker") or argv[0].endswith("cli.py")):
        argv[0] = "jsonwalker"
    a, e, sv = cfg.algo, cfg.env, cfg.service
    return (f"**{cfg.model.name}** trained with **{a.name.upper()}** on `{e.bodies}` "
            f"({'hardcore' if e.hardcore else 'normal'} terrain, obs_mode {e.obs_mode}) for "
            f"{cfg.train.total_steps:,} env steps, seed {cfg.train.seed}.\n\n"
            f"Validation: `{sv.valid_bodies}` x {sv.valid_episodes} episodes per body every "
            f"{cfg.train.checkpoint_every} updates; the champion is then tested on the training bodies (multitask) "
            f"and on `{sv.test_bodies}` (zero-shot), {sv.final_episodes} episodes per body.\n\n"
            f"Every metric's step is **env steps**.\n\nCommand: `{' '.join(argv)}`")


def git_commit() -> tuple[str, bool]:
    """(commit of the code that runs, whether its tracked files differ from it); ('', False) outside a checkout."""
    import subprocess

    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10)
        if head.returncode:
            return "", False
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "", False
    return head.stdout.strip(), bool(dirty)


class Tracker:
    def __init__(self, run_id: str):
        self.run_id = run_id

    @classmethod
    def start(cls, cfg: Config, resume_run_id: str | None = None) -> "Tracker":
        setup()
        import mlflow

        if resume_run_id:
            run = mlflow.start_run(run_id=resume_run_id)
        else:
            experiment = mlflow.set_experiment(cfg.tracking.experiment)
            if experiment.tags.get(EXPERIMENT_KIND) != MODEL_DEVELOPMENT:  # open on its runs, not MLflow 3's GenAI page
                mlflow.MlflowClient().set_experiment_tag(experiment.experiment_id, EXPERIMENT_KIND, MODEL_DEVELOPMENT)
            tags = {"mlflow.note.content": describe(cfg)}
            commit, dirty = git_commit()
            if commit:
                tags.update({"mlflow.source.git.commit": commit, "jsonwalker.git_dirty": str(dirty).lower()})
            run = mlflow.start_run(run_name=run_name(cfg), tags=tags)
            params = list(flatten(cfg).items())
            for i in range(0, len(params), 100):  # MLflow takes at most 100 parameters per request
                mlflow.log_params({k: ("" if v is None else v) for k, v in params[i:i + 100]})
            import yaml

            mlflow.log_text(yaml.safe_dump(to_dict(cfg), sort_keys=False), "config.yaml")
        return cls(run.info.run_id)

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        import math

        import mlflow

        clean = {k: float(v) for k, v in metrics.items() if v is not None and math.isfinite(float(v))}
        mlflow.log_metrics(clean, step=int(step))

    def log_checkpoint(self, ckpt: dict[str, Any], policy: Any = None) -> str | None:
        """Log `ckpt` as a run artifact and (with `policy`) as a LoggedModel; returns the model id."""
        import mlflow

        step = int(ckpt["step"])
        with tempfile.TemporaryDirectory() as tmp:
            path = save_checkpoint(ckpt, Path(tmp) / f"step-{step:09d}.pt")
            mlflow.log_artifact(str(path), artifact_path=CHECKPOINT_DIR)
            if policy is None:
                return None
            file = save_checkpoint(ckpt, Path(tmp) / CHECKPOINT_FILE)
            info = mlflow.pytorch.log_model(
                policy, name=f"step-{step:09d}", serialization_format="pickle", step=step,
                extra_files=[str(file)], pip_requirements=["torch", "jsonwalker"],
                metadata={"env_steps": step, "iteration": int(ckpt["iteration"]), "format": ckpt["format"]},
                params={"env_steps": step})
        return info.model_id

    def set_tags(self, tags: dict[str, str]) -> None:
        import mlflow

        mlflow.set_tags(tags)

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        import mlflow

        mlflow.log_artifact(str(path), artifact_path=artifact_path)

    def end(self, status: str = "FINISHED") -> None:
        import mlflow

        mlflow.end_run(status=status)


class NotFoundError(ValueError):
    """A run, logged model, registered model, version or alias that the MLflow store does not hold."""


def _mlflow_error(what: str, exc: Exception, store: str) -> ValueError:
    """An MlflowException as one line naming `what`: NotFoundError when the store lacks it, else ValueError."""
    message = " ".join(str(getattr(exc, "message", exc)).split())
    code = getattr(exc, "error_code", "")
    if code == "RESOURCE_DOES_NOT_EXIST" or "not found" in message.lower():
        return NotFoundError(f"{what}: {message} (MLflow store {store})")
    return ValueError(f"{what}: {message}")


def latest_checkpoint(run_id: str) -> dict[str, Any]:
    """The last checkpoint (most env steps) logged by a run; NotFoundError if the store has no such run."""
    store = setup()
    import mlflow
    from mlflow.exceptions import MlflowException

    client = mlflow.MlflowClient()
    try:
        client.get_run(run_id)
        files = [f.path for f in client.list_artifacts(run_id, CHECKPOINT_DIR) if f.path.endswith(".pt")]
    except MlflowException as exc:
        if getattr(exc, "error_code", "") == "RESOURCE_DOES_NOT_EXIST":
            raise NotFoundError(f"no MLflow run with id {run_id!r} in {store}") from None
        raise _mlflow_error(f"run {run_id}", exc, store) from None
    if not files:
        raise ValueError(f"run {run_id} has no checkpoints (artifacts under '{CHECKPOINT_DIR}/')")
    with tempfile.TemporaryDirectory() as tmp:
        try:
            local = mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path=max(files), dst_path=tmp)
        except MlflowException as exc:
            raise _mlflow_error(f"run {run_id}", exc, store) from None
        return load_checkpoint(local)


def checkpoint_from_model_uri(uri: str) -> dict[str, Any]:
    """The checkpoint inside a logged model: models:/NAME@ALIAS, models:/NAME/VERSION, models:/<id>, runs:/.
    NotFoundError (a ValueError) naming the URI if the store lacks the run, model, version or alias."""
    store = setup()
    import mlflow
    from mlflow.exceptions import MlflowException

    with tempfile.TemporaryDirectory() as tmp:
        try:
            local = Path(mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=tmp))
        except MlflowException as exc:
            raise _mlflow_error(uri, exc, store) from None
        found = [local] if local.is_file() else sorted(local.rglob(CHECKPOINT_FILE)) or sorted(local.rglob("*.pt"))
        if not found:
            raise ValueError(f"{uri}: no {CHECKPOINT_FILE} in the model's files")
        return load_checkpoint(found[0])


def register_model(model_uri: str, name: str, alias: str | None = None) -> str:
    """Register a logged model under `name` (new version) and optionally point `alias` at it; the version."""
    setup()
    import mlflow

    version = mlflow.register_model(model_uri, name)
    if alias:
        mlflow.MlflowClient().set_registered_model_alias(name, alias, version.version)
    return str(version.version)
