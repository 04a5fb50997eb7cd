"""MLflow: one run per training job, metrics per iteration, checkpoints as logged PyTorch models.

    tracker = Tracker.start(cfg, resume_run_id=None)   # a new run (params = the resolved config), or resume
    tracker.log_metrics({"return_mean": ...}, step=env_steps)   # logged as Train/return_mean (METRIC_NAMES)
    model_id = tracker.log_checkpoint(ckpt, policy)     # artifact checkpoints/step-NNNNNNNNN.pt + a LoggedModel
    tracker.log_checkpoint(ckpt, resume_point=True)     # checkpoints/resume-step-NNNNNNNNN.pt only
    register_model("models:/<model id>", "canonical-mlp", alias="champion")

The store (its URI, checks, retries) is learner.mlflow_store; who may write a run, learner.run_claims; reading
checkpoints back (`--resume`, `models:/` URIs), learner.stored_checkpoints.

Failures: every write is retried with backoff; metrics are buffered while the store is unreachable (a locked
SQLite file, a tracking server's 5xx) and flushed when it answers again, so MLflow is never a reason for
training to stop. A live job heartbeats (`jsonwalker.driver`, `jsonwalker.heartbeat` tags every 30 s,
learner.run_claims). Checkpoint uploads are verified (the stored file's SHA-256 against the local one).
Each checkpoint is logged twice, on purpose: as a run artifact (`checkpoints/step-<env steps>.pt`, the
framework-neutral dict of learner.checkpoint, which resume reads) and as an MLflow 3 `LoggedModel`
(`mlflow.pytorch.log_model`, pickle format, `step=` env steps) carrying the same file under
`extra_files/`, so `models:/NAME@ALIAS` URIs resolve to a checkpoint. Only the learner process writes.
A resume point (`checkpoints/resume-step-<env steps>.pt`, `train.resume_point_minutes`) is the same file
without a LoggedModel: no model, never validated, there so that a hard kill between checkpoints loses
minutes, not the interval; each stored state (checkpoint or resume point) deletes the older resume points.

A run that outlives its store (days of training over machines that keep only the repository): with
`Tracker.state_file` set (`train --state-file FILE.pt`) every stored state is also written, atomically, to
that one file, with the run's id and lineage (`run_id`, `lineage`: the runs it continues, oldest first), so
the file is always the newest state, a few MB to commit. `train --resume FILE.pt` continues it in a new
run of whatever store is at hand: same step count, optimizer, normalisers and learning-rate schedule
(`algo.lr_schedule` runs to `train.total_steps` from the env steps, so one budget gives one schedule), the
new run tagged `jsonwalker.predecessor_run`, `jsonwalker.continued_from` and `jsonwalker.lineage`
(benchmarks/table1.py joins the parts into one row). The file also carries the lineage's best validated
checkpoint so far (`best`: its checkpoint as a model, learner.zoo.slim; score, protocol, origin; `carry_best`),
which the next part logs as a LoggedModel of its own (`carried-step-N`, `log_checkpoint(carried_from=...)`) and
validates beside its own checkpoints, so the part that reaches the budget evaluates the best of all parts.

MLflow 3's `log_model(step=N)` copies every run metric already stored at step N onto the new LoggedModel, so
the metrics of the newest step (and of a step `Tracker.hold` names) wait in the buffer until its checkpoint is
logged: a checkpoint's model carries its validation (`Valid/*`), not the learner's losses and throughput.

Metric keys: `METRIC_NAMES` (code name -> MLflow key, grouped by prefix: `Train/`, `learner/`, `service/`,
`time/`); `metric_history` and `run_metric` read a metric under its current key or the one older runs used.
"""

from __future__ import annotations

import os
import shutil
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

from jsonwalker.bodies.text import clean, shown
from jsonwalker.learner.checkpoint import save_checkpoint
from jsonwalker.learner.config import Config, body_splits, flatten, to_dict
from jsonwalker.learner.mlflow_store import log_stderr, retry, setup, sha256, short_error
from jsonwalker.learner.run_claims import HEARTBEAT_S, claim_run, record_unended, release_run
from jsonwalker.learner.stored_checkpoints import CHECKPOINT_DIR, CHECKPOINT_FILE, RESUME_POINT, is_resume_point

LINEAGE_TAG = "jsonwalker.lineage"  # the runs a run continues (oldest first) and itself, comma-separated


def _system_metrics() -> bool:
    """MLflow's system metrics (CPU, memory, disk, network; GPU with pynvml) every SYSTEM_METRICS_INTERVAL_S, in
    MLflow's own thread, when psutil is there."""
    try:
        import psutil  # noqa: F401
    except ImportError:
        return False
    import mlflow

    mlflow.set_system_metrics_sampling_interval(SYSTEM_METRICS_INTERVAL_S)
    return True


EXPERIMENT_KIND, MODEL_DEVELOPMENT = "mlflow.experimentKind", "custom_model_development"

# The run's metric keys, few and named for what a dashboard shows (step: env steps). Per-body numbers go to
# CSV artifacts (`training/`, `validation/`), one-off totals to tags (`jsonwalker.ledger.*`), so the run page
# shows these charts and not one per body. MLflow 3.18's charts page puts a key's prefix (before "/") in a
# section of its own and orders the sections by ASCII (capitals first, unprefixed keys last, no way to set it
# from a client): so the story's two sections are capitalised, `Train/` (training episodes) then `Valid/`
# (selection.VALID_METRICS), and `final/`, `learner/`, `service/`, `time/` come after. METRIC_NAMES maps the
# names the code uses (learner metrics, the driver's) to the MLflow keys; Tracker.log_metrics renames, and
# `metric_history` reads either (LEGACY_NAMES: what runs logged before). Plus final/* (6) and MLflow's
# system/* metrics: under 40 keys in all.
METRIC_NAMES = {
    # last 100 episodes; within a section MLflow orders the charts by name too: the return first
    "return_mean": "Train/return_mean", "episode_length_mean": "Train/steps_per_episode",
    "episodes": "Train/episodes",                                                              # serial
    "policy_loss": "learner/policy_loss", "value_loss": "learner/value_loss", "entropy": "learner/entropy",
    "approx_kl": "learner/approx_kl", "clip_fraction": "learner/clip_fraction", "grad_norm": "learner/grad_norm",
    "explained_variance": "learner/explained_variance",
    "lr": "learner/lr_x1e4",            # x 10^4: MLflow's axis shows a constant 3e-4 as "0"
    "values_reused": "learner/values_reused",                                   # 1: lag 0, no value pass
    "env_steps_per_s": "time/env_steps_per_s", "sampled_steps_per_s": "time/sampled_steps_per_s",
    "sample_steps_per_s": "time/sample_steps_per_s", "learner_samples_per_s": "time/learner_samples_per_s",
    "rollout_busy_share": "time/rollout_busy_share", "learner_cpu_wait_threads": "time/learner_cpu_wait_threads",
    "validation_hold_s": "time/validation_hold_s",                              # training held for validation
    "policy_lag_mean": "service/policy_lag_mean", "policy_lag_max": "service/policy_lag_max",
    "rollout_restarts": "service/rollout_restarts", "validation_restarts": "service/validation_restarts",
    "rollout_stalled": "service/rollout_stalled",                               # quiet past stall_warn_s
    "learner_restarts": "service/learner_restarts", "validation_dropped": "service/validation_dropped",
    "fragments_stale": "service/fragments_stale",
}
METRIC_SCALE = {"lr": 1e4}
RUN_METRICS = tuple(k for k in METRIC_NAMES if k not in ("episodes", "sample_steps_per_s"))   # the driver's
# the keys runs logged before these names (read by metric_history; committed results name them)
LEGACY_NAMES = {**{new: (old,) for old, new in METRIC_NAMES.items() if old not in ("lr", "learner_cpu_wait_threads")},
                "learner/lr_x1e4": (), "time/learner_cpu_wait_threads": (),   # not the same numbers as before
                "Valid/return_mean": ("valid/return_mean",), "Valid/solved_fraction": ("valid/solved_fraction",),
                "Valid/success_rate": ("valid/success_rate",)}


def metric_key(name: str) -> str:
    """The MLflow key a metric is logged under (METRIC_NAMES), `name` itself for any other."""
    return METRIC_NAMES.get(name, name)


def metric_names(key: str) -> tuple[str, ...]:
    """Every key a metric was logged under, newest first: `return_mean` and `Train/return_mean` both give
    (`Train/return_mean`, `return_mean`)."""
    new = metric_key(key)
    for k, olds in LEGACY_NAMES.items():
        if key == k or key in olds:
            new = k
    return (new,) + tuple(o for o in LEGACY_NAMES.get(new, ()) if o != new)


def metric_history(client: Any, run_id: str, key: str) -> list[Any]:
    """A run's history of one metric under its current key, else under the key older runs used (metric_names)."""
    for name in metric_names(key):
        history = client.get_metric_history(run_id, name)
        if history:
            return history
    return []


def run_metric(metrics: dict[str, float], key: str) -> float | None:
    """A metric's latest value from `run.data.metrics` under its current or an older key; None if absent."""
    return next((metrics[n] for n in metric_names(key) if n in metrics), None)


SYSTEM_METRICS_INTERVAL_S = 10.0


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
    train, valid, test = body_splits(cfg)
    multitask = train if sv.multitask_bodies == "auto" else sv.multitask_bodies
    tested = f" and on {bodies_text(test)} (zero-shot)" if test else " (no test bodies: no zero-shot table)"
    return (f"**{cfg.model.name}** trained with **{a.name.upper()}** on {bodies_text(train)} "
            f"({'hardcore' if e.hardcore else 'normal'} terrain, obs_mode {e.obs_mode}) for "
            f"{cfg.train.total_steps:,} env steps, seed {cfg.train.seed}.\n\n"
            f"Validation: {bodies_text(valid)} x {sv.valid_episodes} episodes per body every "
            f"{cfg.train.checkpoint_every} updates; the run's best checkpoint is then tested on "
            f"{bodies_text(multitask)} (multitask){tested}, {sv.final_episodes} episodes per body.\n\n"
            f"Every metric's step is **env steps**.\n\nCommand: `{' '.join(argv)}`")


def experiment_description(cfg: Config) -> str:
    """The experiment's description (markdown): what its runs are and where to look."""
    name = cfg.tracking.register_as or cfg.tracking.experiment
    return (f"jsonwalker training jobs (`tracking.experiment: {cfg.tracking.experiment}`): one run per `jsonwalker "
            "train` job; its description says what it trains, on which bodies, for how long, with which command. "
            "Metric step = **env steps**; the charts open on `Train/` (training return), then `Valid/` (validation "
            "return, solved fraction). Checkpoints are the Models tab (`step-N`, validation scores, `champion`: "
            f"holds the alias now); the best checkpoint of every run validated alike is `models:/{name}@"
            f"{cfg.service.champion_alias}` (Model registry), what `jsonwalker evaluate --model` takes.")


def bodies_text(spec: str | list[str]) -> str:
    """A body spec as resolved, for people: `paper-bipedal:valid` (30 bodies), or the bodies' names."""
    from jsonwalker.learner.envs import resolve_bodies

    try:
        names = [b.name for b in resolve_bodies(spec)]
    except Exception:  # a spec the job itself will refuse, with its own message
        return f"`{spec}`"
    if isinstance(spec, str):
        return f"`{spec}` ({len(names)} {'body' if len(names) == 1 else 'bodies'})"
    shown = ", ".join(f"`{n}`" for n in names[:6]) + (", ..." if len(names) > 6 else "")
    return f"{len(names)} {'body' if len(names) == 1 else 'bodies'} ({shown})"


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
    """The job's MLflow run: buffered, retried writes and a heartbeat thread (see the module docstring)."""

    def __init__(self, run_id: str, experiment_id: str, log: Callable[[str], None] | None = None):
        self.run_id, self.experiment_id = run_id, experiment_id
        self.log = log or log_stderr
        self._pending: list[tuple[int, int, dict[str, float]]] = []     # (step, ms, metrics) not yet stored
        self._held: set[int] = set()                                     # steps of checkpoints to come (hold)
        self._retry_at = 0.0
        self._backoff = 1.0
        self._outage: str | None = None
        self._can_delete = True
        self.lineage: list[str] = [run_id]      # the runs this one continues (--resume FILE.pt), then itself
        self.state_file: Path | None = None     # every stored state also written here (train --state-file)
        self.carry: dict[str, Any] = {}          # written into every state file beside the state (`best`)
        self._state: dict[str, Any] | None = None   # the state last written to state_file
        self._stop = threading.Event()
        self._beat = threading.Thread(target=self._heartbeat, name="mlflow-heartbeat", daemon=True)
        self._beat.start()

    @classmethod
    def start(cls, cfg: Config, resume_run_id: str | None = None,
              log: Callable[[str], None] | None = None, predecessor: dict[str, Any] | None = None,
              state_file: str | Path | None = None) -> "Tracker":
        """A new run, or `resume_run_id` reopened; `predecessor` (open_state_file's): the new run continues
        that state's run and says so in its tags; `state_file`: see the module docstring."""
        setup()
        import mlflow

        driver = {"jsonwalker.driver": f"{socket.gethostname()}:{os.getpid()}",
                  "jsonwalker.heartbeat": f"{time.time():.0f}"}
        system = _system_metrics()
        if resume_run_id:
            claim_run(resume_run_id)   # held already when open_for_resume came first
            run = retry(lambda: mlflow.start_run(run_id=resume_run_id, log_system_metrics=system), "reopening the run",
                        log=log)
            retry(lambda: mlflow.set_tags(driver), "tagging the run", log=log)
        else:
            experiment = retry(lambda: mlflow.set_experiment(cfg.tracking.experiment), "opening the experiment",
                               log=log)
            if experiment.tags.get(EXPERIMENT_KIND) != MODEL_DEVELOPMENT:  # open on its runs, not MLflow 3's GenAI page
                mlflow.MlflowClient().set_experiment_tag(experiment.experiment_id, EXPERIMENT_KIND, MODEL_DEVELOPMENT)
            if not experiment.tags.get("mlflow.note.content"):  # the experiment's page says what it holds
                mlflow.MlflowClient().set_experiment_tag(experiment.experiment_id, "mlflow.note.content",
                                                         experiment_description(cfg))
            tags = {"mlflow.note.content": describe(cfg), **driver}
            if predecessor:
                tags.update({"jsonwalker.predecessor_run": predecessor["run"] or "unknown",
                             "jsonwalker.continued_from": f"{Path(predecessor['file']).name} at "
                                                          f"{predecessor['step']} env steps"})
                tags["mlflow.note.content"] += (f"\n\nContinues run {predecessor['run'] or '(unknown)'} from "
                                                f"{predecessor['file']} at {predecessor['step']:,} env steps.")
            commit, dirty = git_commit()
            if commit:
                tags.update({"mlflow.source.git.commit": commit, "jsonwalker.git_dirty": str(dirty).lower()})
            run = retry(lambda: mlflow.start_run(run_name=run_name(cfg), tags=tags, log_system_metrics=system),
                        "starting the run", log=log)
            params = list(flatten(cfg).items())
            for i in range(0, len(params), 100):  # MLflow takes at most 100 parameters per request
                chunk = {k: ("" if v is None else v) for k, v in params[i:i + 100]}
                retry(lambda: mlflow.log_params(chunk), "logging the config", log=log)
            import yaml

            retry(lambda: mlflow.log_text(yaml.safe_dump(to_dict(cfg), sort_keys=False), "config.yaml"),
                  "logging config.yaml", log=log)
        if not resume_run_id:
            claim_run(run.info.run_id)   # a new run's id is new: a --resume of it while this job runs is refused
        tracker = cls(run.info.run_id, run.info.experiment_id, log)
        if resume_run_id:
            lineage = run.data.tags.get(LINEAGE_TAG, "")
            tracker.lineage = lineage.split(",") if lineage else [tracker.run_id]
        else:
            tracker.lineage = [*(predecessor or {}).get("lineage", []), tracker.run_id]
            retry(lambda: mlflow.set_tag(LINEAGE_TAG, ",".join(tracker.lineage)), "tagging the run", log=log)
        tracker.state_file = Path(state_file) if state_file else None
        if (predecessor or {}).get("best"):
            tracker.carry["best"] = predecessor["best"]
        return tracker

    def _heartbeat(self) -> None:
        import mlflow

        client = mlflow.MlflowClient()
        while not self._stop.wait(HEARTBEAT_S):
            try:
                client.set_tag(self.run_id, "jsonwalker.heartbeat", f"{time.time():.0f}")
            except Exception:
                pass  # a missed beat only matters to a --resume that finds the run live and stale

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        """Queue and (unless the store is in backoff) send; never raises on MLflow errors."""
        import math

        clean = {metric_key(k): float(v) * METRIC_SCALE.get(k, 1.0) for k, v in metrics.items()
                 if v is not None and math.isfinite(float(v))}
        if clean:
            self._pending.append((int(step), int(time.time() * 1000), clean))
        if time.monotonic() >= self._retry_at:
            self.flush(hold=True)

    def hold(self, step: int) -> None:
        """Keep the metrics logged at `step` back until the checkpoint at `step` is logged (log_checkpoint):
        MLflow 3's log_model(step=) copies every run metric already stored at that step onto the new
        LoggedModel, so a checkpoint would carry the learner's losses and throughput beside its validation."""
        self._held.add(int(step))

    def flush(self, hold: bool = False) -> bool:
        """Send the buffered metrics; False (and a backoff before the next try) if the store refused them.
        `hold`: rows at the newest step and at held steps (`hold`) stay buffered, for a checkpoint that may
        come at that step."""
        if not self._pending:
            return True
        import mlflow
        from mlflow.entities import Metric

        if hold:
            barrier = min(self._held | {max(step for step, _, _ in self._pending)})
            send = [row for row in self._pending if row[0] < barrier]
        else:
            send = list(self._pending)
        if not send:
            return True
        metrics = [Metric(k, v, ms, step) for step, ms, m in send for k, v in m.items()]
        try:
            client = mlflow.MlflowClient()
            for i in range(0, len(metrics), 1000):  # log_batch's limit
                client.log_batch(self.run_id, metrics=metrics[i:i + 1000])
        except Exception as exc:
            if self._outage is None:
                self.log(f"MLflow: storing metrics failed ({short_error(exc)}); buffering them and retrying, training "
                         "goes on")
            self._outage = short_error(exc)
            self._retry_at = time.monotonic() + self._backoff
            self._backoff = min(2 * self._backoff, 60.0)
            return False
        if self._outage is not None:
            self.log(f"MLflow: back; stored {len(send)} buffered metric rows")
        sent = {id(row) for row in send}
        self._pending = [row for row in self._pending if id(row) not in sent]
        self._outage, self._backoff, self._retry_at = None, 1.0, 0.0
        return True

    def log_checkpoint(self, ckpt: dict[str, Any], policy: Any = None, resume_point: bool = False,
                       carried_from: str | None = None) -> str | None:
        """Log `ckpt` as a run artifact, verified (the stored file's SHA-256 against the local one), and (with
        `policy`) as a LoggedModel; returns the model id. Retried with backoff. `resume_point`: the file only,
        named `resume-step-...`. Once stored, the run's older resume points are deleted. Then, stored or not,
        the metrics held at its step (`hold`) go out. `carried_from` (a run id): an earlier part's best
        checkpoint (the state file's `best`), logged as the LoggedModel `carried-step-N` only: no run artifact
        (nothing `--resume` would take for the run's newest state) and no state file write."""
        try:
            return self._log_checkpoint(ckpt, policy, resume_point, carried_from)
        finally:
            self._held.discard(int(ckpt["step"]))
            if time.monotonic() >= self._retry_at:
                self.flush(hold=True)

    def _log_checkpoint(self, ckpt: dict[str, Any], policy: Any, resume_point: bool,
                        carried_from: str | None) -> str | None:
        import mlflow

        step = int(ckpt["step"])
        name = f"{RESUME_POINT if resume_point else ''}step-{step:09d}.pt"
        with tempfile.TemporaryDirectory() as tmp:
            path = save_checkpoint(ckpt, Path(tmp) / name)
            digest = sha256(path)

            def upload() -> None:
                mlflow.log_artifact(str(path), artifact_path=CHECKPOINT_DIR)
                with tempfile.TemporaryDirectory() as back:
                    stored = mlflow.artifacts.download_artifacts(
                        run_id=self.run_id, artifact_path=f"{CHECKPOINT_DIR}/{path.name}", dst_path=back)
                    if sha256(stored) != digest:
                        raise OSError(f"the stored {CHECKPOINT_DIR}/{path.name} differs from the file written")

            if carried_from is None:
                retry(upload, f"uploading checkpoint {name}", log=self.log)
                self._drop_resume_points(keep=f"{CHECKPOINT_DIR}/{name}")
                self._write_state({**ckpt, "run_id": self.run_id, "lineage": list(self.lineage)})
            if policy is None or resume_point:
                return None
            file = Path(shutil.copyfile(path, Path(tmp) / CHECKPOINT_FILE))
            model = f"{'carried-' if carried_from else ''}step-{step:09d}"
            carried = {"carried_from": carried_from} if carried_from else {}
            info = retry(lambda: mlflow.pytorch.log_model(
                policy, name=model, serialization_format="pickle", step=step,
                extra_files=[str(file)], pip_requirements=["torch", "jsonwalker"],
                metadata={"env_steps": step, "iteration": int(ckpt["iteration"]), "format": ckpt["format"],
                          "sha256": digest, **carried},
                params={"env_steps": step}, tags=carried), f"logging model {model}", log=self.log)
        return info.model_id

    def _write_state(self, state: dict[str, Any] | None = None) -> None:
        """The state file (if any): `state` (or the last one written), with `carry` beside it."""
        if self.state_file is None:
            return
        self._state = state if state is not None else self._state
        if self._state is not None:
            save_checkpoint({**self._state, **self.carry}, self.state_file)

    def carry_best(self, best: dict[str, Any]) -> None:
        """A new best validated checkpoint of the lineage: into every state file from now on, the current one
        rewritten at once (a part stopped before its next checkpoint still hands it on)."""
        self.carry["best"] = best
        self._write_state()

    def _drop_resume_points(self, keep: str) -> None:
        """Delete the run's resume points other than `keep` (a newer state is stored). A store that cannot
        delete artifacts keeps them (said once): resume still takes the newest."""
        if not self._can_delete:
            return
        import mlflow
        from mlflow.store.artifact.artifact_repository_registry import get_artifact_repository

        try:
            client = mlflow.MlflowClient()
            old = [f.path for f in client.list_artifacts(self.run_id, CHECKPOINT_DIR)
                   if is_resume_point(f.path) and f.path != keep]
            if old:
                repo = get_artifact_repository(client.get_run(self.run_id).info.artifact_uri)
                for path in old:
                    repo.delete_artifacts(path)
        except NotImplementedError:
            self._can_delete = False
            self.log("MLflow: this artifact store cannot delete files; older resume points are kept")
        except Exception as exc:  # next time, then; never a reason to stop training
            self.log(f"MLflow: older resume points not deleted: {short_error(exc)}")

    def set_tags(self, tags: dict[str, str]) -> None:
        import mlflow

        retry(lambda: mlflow.set_tags(tags), "setting tags", log=self.log)

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        import mlflow

        retry(lambda: mlflow.log_artifact(str(path), artifact_path=artifact_path), f"uploading {Path(path).name}",
              log=self.log)

    def end(self, status: str = "FINISHED") -> bool:
        """Flush the metrics (retrying for up to about a minute), set the run's final status; never raises. Metrics
        the store never took are written to `jsonwalker-unlogged-RUN_ID.json` in the working directory."""
        import mlflow

        self._stop.set()
        for wait in (0, 1, 2, 4, 8, 15, 30):
            time.sleep(wait)
            if self.flush():
                break
        ok = not self._pending
        if self._pending:
            import json

            out = Path(f"jsonwalker-unlogged-{self.run_id}.json").resolve()
            out.write_text(json.dumps([{"step": s, "timestamp_ms": ms, "metrics": m} for s, ms, m in self._pending]))
            self.log(f"MLflow: {len(self._pending)} metric rows could not be stored ({self._outage}); kept in {out}")
        try:  # the client call, not mlflow.end_run: that pops the active run on its first try, and a retry of it
            # then "succeeds" as a no-op with the run left RUNNING
            retry(lambda: mlflow.MlflowClient().set_terminated(self.run_id, status), f"ending the run as {status}",
                  attempts=3, log=self.log)
        except Exception as exc:
            where = record_unended(self.run_id, status)
            self.log(f"MLflow: could not mark run {self.run_id} {status}: {short_error(exc)}; "
                     + (f"recorded in {where}: the next jsonwalker command on this store sets it"
                        if where else "it stays RUNNING until --resume ends it"))
            ok = False
        finally:
            try:   # off the fluent stack (and MLflow's system metrics thread stopped)
                active = mlflow.active_run()
                if active is not None and active.info.run_id == self.run_id:
                    mlflow.end_run(status=status)
            except Exception:
                pass
        release_run(self.run_id)
        return ok


def ui_url(experiment_id: str, run_id: str) -> str:
    """Where the run opens in the MLflow UI, in its model-training mode (MLflow 3.18 starts in GenAI mode):
    on the tracking server for an http(s) store, else on `mlflow ui`'s default address."""
    import mlflow

    uri = mlflow.get_tracking_uri()
    base = uri.rstrip("/") if uri.startswith(("http://", "https://")) else "http://127.0.0.1:5000"
    return f"{base}/#/experiments/{experiment_id}/runs/{run_id}?workflowType=machine_learning"


def check_registry_names(cfg: Config, serial: bool = False) -> None:
    """Refuse (ValueError naming the key) a name MLflow would refuse only when the job first registers a model,
    after hours of training: the registered model's name (`tracking.register_as`, else the experiment's; no
    '/' or ':'), the champion alias (letters, digits, '_' and '-'; not the reserved `latest` or `v<N>`). The
    rules are MLflow's own validators, so they follow the installed version."""
    from mlflow.exceptions import MlflowException
    from mlflow.utils import validation as v

    t = cfg.tracking
    checks: list[tuple[str, str, Callable[[str], None]]] = [
        ("tracking.experiment", t.experiment, v._validate_experiment_name)]
    if t.register_as or not serial:
        key = "tracking.register_as" if t.register_as else "tracking.experiment (the registered model's name)"
        checks.append((key, t.register_as or t.experiment, v._validate_model_name))
    if not serial:
        alias = cfg.service.champion_alias
        checks.append(("service.champion_alias", alias,
                       lambda a: (v._validate_alias_name(a), v._validate_alias_name_reserved(a))))
    for key, value, check in checks:
        try:
            check(value)
        except MlflowException as exc:
            message = " ".join(str(getattr(exc, "message", exc)).split())
            raise ValueError(f"{key} {shown(value)}: MLflow refuses it: {clean(message, 200)}") from None


def register_model(model_uri: str, name: str, alias: str | None = None) -> str:
    """Register a logged model under `name` (new version) and optionally point `alias` at it; the version."""
    setup()
    import mlflow

    version = retry(lambda: mlflow.register_model(model_uri, name), f"registering {name}")
    if alias:
        retry(lambda: mlflow.MlflowClient().set_registered_model_alias(name, alias, version.version),
              f"moving alias {alias}")
    return str(version.version)
