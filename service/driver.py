"""The training driver: `jsonwalker train --config X` on Ray (joined, or embedded and sized to the machine).

    result = Driver(cfg).run()                 # or Driver(resume=RUN_ID).run()
    result.run_id, result.env_steps, result.champion, result.report

What runs where (one job):

    driver (this process)    the loop below; the only MLflow writer; the ledger of fragments
    LearnerActor x1          learner.Learner on the cluster's GPU if it has one (service.learner_actor)
    RolloutActor x W         a Sampler each: N JSONWalkers, batched inference (service.rollout)
    EvaluatorActor x V       the validation pool (service.validation)

Around it: service.job_input (the config, the run or state file to resume and the bodies, checked before
any MLflow run exists), service.cluster (join or start Ray, size the actors), service.fleet (the rollout actors, the
fragment ledger and buffer), service.selection (validation results in MLflow, the champion alias),
service.media (pictures and videos on the validation pool), service.final_evaluation, service.report (the
final table), service.progress (the live display), service.interrupts (Ctrl-C / SIGTERM).

The loop (never blocking on any one actor: one `ray.wait` over everything outstanding):

1. Each rollout worker always has `service.prefetch` `sample(version, [weights_ref])` calls queued
   (service.fleet). A finished call yields a small meta (its `FragmentTag` and finished episodes), checked
   into the `FragmentLedger` (per worker, in seq order, exactly once), and a packed fragment ref that
   goes on, unfetched, into the buffer. The worker is sent its next call at once with the newest weights,
   unless the buffer already holds a full update's worth (gating: then it waits until the next update
   is submitted), so workers keep sampling while the learner trains and fragments do not pile up. With
   `service.sample_while_learning: false` sampling and learning alternate as in `--serial` (policy lag 0),
   for a learner that needs every core of a small machine: the next update's calls go out with the update
   itself, carrying the weights ref it will return, and each worker waits inside its call until the weights
   exist. So sampling starts the moment an update ends, with no round trip through the driver (its MLflow
   logging included), and the waiting workers stay blocked in `ray.get` (an idle Ray actor wakes 100 times
   a second to check for signals, a blocked one about once: on 2 cores each wake-up preempts one of the
   learner's threads, and its parallel regions wait for it).
2. When no update is running and `fragments_per_update` fragments are buffered, they go to the
   learner as one update. A fragment whose weights version is more than `service.max_policy_lag`
   behind the learner's is dropped as stale (recorded in the ledger) - the lag bound; the others are
   corrected for their lag by the behaviour log-probs they carry. The update returns metrics to the
   driver and the new weights into the object store: that ref (version + 1) is what workers get next.
3. Every `train.checkpoint_every` iterations (and at the end) the learner's checkpoint is logged to
   MLflow (run artifact + LoggedModel, learner.tracking) and submitted to the validation pool with the
   same weights ref. Finished validations are logged against their checkpoint's LoggedModel
   (`valid/*` metrics, model_id=...) and on the run (at the checkpoint's step); the run's best checkpoint by
   validation mean return is the one the final evaluation judges, and a checkpoint that beats the holder of
   the registered model alias `service.champion_alias` on the same validation protocol takes it, whichever
   run the holder came from (service.selection). The run's new best gets a video (`videos/`, at most every `tracking.video_every_minutes`; service.media).
   While `service.max_validation_backlog` checkpoints await validation, training holds until one is done
   (no update starts; the workers fill the buffer's one update and wait): the validation actors run
   niced, so beside a learner that fills the machine they would fall behind without bound (the held
   seconds: metric `validation_hold_s`).
   Between checkpoints, every `train.resume_point_minutes` of training, the learner's state is stored as
   a resume point (no model, not validated; learner.tracking): what `--resume` and a replacement learner
   start from when it is newer than the last checkpoint, so a hard kill loses minutes, not an interval.
4. At the end: the last validations are awaited, the pool grows to the cluster's CPUs, the run's best
   checkpoint is evaluated on the train bodies (multitask) and the test bodies (zero-shot) (service.final_evaluation:
   the episodes done so far are kept in the run as it goes), and the Table-1-style report
   (service.report) is logged under `results/`, beside `checkpoints.md` (service.selection); the last line
   logged is the run's URL in the MLflow UI.

The config the run records (params, `config.yaml`, description) is `job_input.resolved_config(cfg)`: "auto" body specs
replaced by what they name (e.g. `paper-bipedal:valid`).

Fault tolerance: a dead rollout actor is replaced where it stopped (service.fleet); the validation pool
replaces its own actors and re-queues their tasks; a dead learner restarts from the last checkpoint.
Ctrl-C (or SIGTERM, as `ray job stop` sends) stops the job cleanly: the running update is awaited, a
final checkpoint is logged and the run ends as KILLED. `Driver(resume=RUN_ID)`
continues a run from its last checkpoint (weights, optimizer, normaliser, step counts), re-validates
checkpoints the killed job logged but never validated, and keeps the champion it had; a job stopped
during its final evaluation resumes it where it stopped. `Driver(resume=FILE.pt, state_file=...)`: a state
file (`train --state-file`, learner.tracking) continues in a new run that names its predecessor, so a long
run crosses machines without its MLflow store.
"""

from __future__ import annotations

import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
import ray
import torch

from jsonwalker.learner import run_claims, stored_checkpoints, tracking
from jsonwalker.learner.checkpoint import episodes_of, with_episodes
from jsonwalker.learner.config import Config, to_dict
from jsonwalker.learner.evaluate import EvalResult
from jsonwalker.learner.zoo import slim
from jsonwalker.service.cluster import connect_ray, plan_resources
from jsonwalker.service.final_evaluation import FinalEvaluation
from jsonwalker.service.fleet import MAX_FAILURES, RolloutFleet
from jsonwalker.service.interrupts import raise_if_signalled, signals_deferred, stop_on_signals
from jsonwalker.service.learner_actor import LearnerActor
from jsonwalker.service.media import JobMedia
from jsonwalker.service.progress import Progress
from jsonwalker.service.report import write_report
from jsonwalker.service.rollout import FragmentLedger
from jsonwalker.service.job_input import check_job
from jsonwalker.service.selection import ModelSelection, prepare_experiment
from jsonwalker.service.validation import Finished, ValidationPool


# -- the driver ------------------------------------------------------------------------------------------


@dataclass
class JobResult:
    run_id: str
    status: str                      # FINISHED | KILLED
    env_steps: int
    iterations: int
    seconds: float
    checkpoints: list[dict[str, Any]]
    champion: dict[str, Any] | None
    report: dict[str, str]
    ledger: FragmentLedger
    restarts: dict[str, int]
    media: list[dict[str, Any]] = field(default_factory=list)   # videos and pictures logged: path, seconds
    url: str = ""                    # the run in the MLflow UI


class Driver:
    """One training job on Ray. Hooks: `on_update(driver, metrics)` after every learner update,
    `on_evaluation(driver, episodes_done, episodes_total)` while the final evaluation runs."""

    def __init__(self, cfg: Config | None = None, resume: str | None = None, progress: bool = True,
                 on_update: Callable[["Driver", dict[str, float]], None] | None = None,
                 log: Callable[[str], None] | None = None, max_seconds: float = 0.0,
                 on_evaluation: Callable[["Driver", int, int], None] | None = None,
                 state_file: str | None = None, part: bool = False, stop_at: int = 0):
        if cfg is None and resume is None:
            raise ValueError("Driver needs a config or a run id to resume")
        self.cfg, self.resume, self.max_seconds = cfg, resume, max_seconds
        # `resume`: a run id reopens that run; a state file (learner.stored_checkpoints) continues it in a new run
        self.reopen = None if resume and stored_checkpoints.is_state_file(resume) else resume
        self.predecessor: dict[str, Any] | None = None
        self.state_file, self.part, self.stop_at = state_file, part, stop_at
        self.show_progress, self.on_update, self.on_evaluation, self._log = progress, on_update, on_evaluation, log
        self.training_done = False
        self.t0 = time.perf_counter()

    # -- logging ------------------------------------------------------------------------------------------

    def log(self, message: str) -> None:
        message = f"[{time.perf_counter() - self.t0:6.1f}s] {message}"
        if self._log is not None:
            self._log(message)
        else:
            self.progress.log(message)

    # -- setup --------------------------------------------------------------------------------------------

    def _prepare(self) -> tuple[dict[str, Any] | None, list[str]]:
        """Everything that can fail on the user's input, before any MLflow run is created or reopened
        (service.job_input): the checkpoint to resume and its notes. A refused resume releases the run's
        claim (run_claims.claim_run)."""
        try:
            job = check_job(self.cfg, self.resume)
        except BaseException:
            if self.resume:   # refused: the run's claim goes back with it
                run_claims.release_run(self.resume)
            raise
        self.cfg, self.predecessor, self.policy = job.cfg, job.predecessor, job.policy
        self.train_spec, self.valid_spec, self.test_spec = job.train_spec, job.valid_spec, job.test_spec
        self.bodies, self.body_names, self.valid_protocol = job.bodies, job.body_names, job.valid_protocol
        return job.checkpoint, job.notes

    def _setup(self) -> None:
        ckpt, notes = self._prepare()
        cfg = self.cfg
        torch.set_num_threads(1)
        prepare_experiment(cfg.tracking.experiment)
        self.tracker = tracking.Tracker.start(cfg, resume_run_id=self.reopen, log=self.log,
                                              predecessor=self.predecessor, state_file=self.state_file)
        self.run_id = self.tracker.run_id
        self.progress = Progress(cfg.train.total_steps, enabled=self.show_progress)

        self.plan = plan_resources(cfg, ray.cluster_resources())
        p, sv = self.plan, cfg.service
        self.fpu = sv.fragments_per_update or p.rollout_workers
        self.config_dict = to_dict(cfg)

        # all actors start together (each imports torch and builds its envs: seconds)
        self.learner = self._start_learner(ckpt)
        self.restore_point = ckpt                        # what a replacement learner starts from
        self.learner_restarts = self.validation_dropped = self.logged_validation_restarts = self.stalled = 0
        self.hold_since: float | None = None
        self.hold_s = 0.0
        self.version, self.env_steps, self.iteration = (
            (int(ckpt["version"]), int(ckpt["step"]), int(ckpt["iteration"])) if ckpt else (0, 0, 0))
        self.start_iteration = self.iteration
        self.fleet = RolloutFleet(self.config_dict, p, sv.prefetch, self.start_iteration, self.log)
        self.fleet.weights_ready(self.version)
        self.pool = ValidationPool(cfg, size=p.validation_workers, cpus=p.validation_cpus, chunk=sv.eval_chunk)
        self.weights_ref = self.learner.weights.remote()
        info = ray.get(self.learner.info.remote())
        if (info["version"], info["env_steps"]) != (self.version, self.env_steps):
            raise RuntimeError(f"the learner restored version {info['version']} at {info['env_steps']} env steps, "
                               f"the checkpoint says {self.version} at {self.env_steps}")
        self.update: tuple | None = None
        self.pending_ckpts: list[tuple[Any, int, Any, bool]] = []    # (ref, version, weights, resume point?)
        self.last_state_version, self.last_state_at = self.version, time.monotonic()
        self.checkpoints: list[dict[str, Any]] = []
        self.selection = ModelSelection(self.tracker, cfg.tracking.register_as or cfg.tracking.experiment,
                                        sv.champion_alias, self.valid_protocol)
        self.last_ckpt_version = self.version if self.reopen else -1
        returns, lengths = episodes_of(ckpt)          # a resumed run's curve goes on from its window
        self.recent: deque = deque(returns, maxlen=100)
        self.recent_lengths: deque = deque(lengths, maxlen=100)
        self.curve: list[tuple[int, float | None]] = []         # (env steps, training return) per update
        self.per_body: dict[str, deque] = {}
        self.window = {"t": time.perf_counter(), "trained": self.env_steps, "sampled": 0, "busy_s": 0.0}
        self.busy_since, self.busy_s = time.perf_counter(), 0.0   # rollout_busy_share: since the job started
        self.final: dict[str, EvalResult] = {}
        self.media = JobMedia(self.pool, self.tracker, cfg.tracking, self.valid_spec, cfg.eval.seed, self.log)
        if isinstance(self.train_spec, str) and ":" in self.train_spec:
            self.media.sheet(*self.train_spec.rsplit(":", 1))
        self.tracker.set_tags({"jsonwalker.mode": "service", "jsonwalker.rollout_workers": str(p.rollout_workers),
                               "jsonwalker.learner_device": info["device"]})
        if self.reopen:  # champion so far; checkpoints the killed job never validated are validated now
            from jsonwalker.learner.stored_checkpoints import checkpoint_from_model_uri

            self.checkpoints, todo = self.selection.restore(self.run_id)
            if not any(c["step"] == self.env_steps for c in self.checkpoints):   # resumed from a resume point
                self.last_ckpt_version = -1
            self.progress.update(env_steps=self.env_steps, champion=self.selection.line())
            for checkpoint in todo:
                stored = checkpoint_from_model_uri(f"models:/{checkpoint['model_id']}")
                if self.state_file:
                    checkpoint["state"] = slim(stored)
                self._validate(checkpoint, ray.put(stored["model"]))
            if self.state_file and self.champion:   # the state file goes on carrying the run's best
                self.champion["state"] = slim(checkpoint_from_model_uri(f"models:/{self.champion['model_id']}"))
                self._carry(self.champion)
        elif self.predecessor:
            self._take_carried()
        scaled = f" (reservations scaled x{p.scaled:.2f} to fit)" if p.scaled < 1 else ""
        self.log(f"MLflow run {self.run_id} ({self.tracker_uri()}); Ray: {p.cluster_cpus:g} CPUs; "
                 f"{p.rollout_workers} rollout x {cfg.env.num_envs} envs, learner on {info['device']}, "
                 f"{p.validation_workers} validation actor(s){scaled}")
        self.log(f"MLflow UI: {self.url()}")
        if self.resume:
            self.log(f"resumed at {self.env_steps} env steps, iteration {self.iteration}"
                     + ("" if self.reopen else f" (from {self.resume}, in a new run)"))
        for note in notes:
            self.log(note)

    def url(self) -> str:
        """The run in the MLflow UI (learner.tracking.ui_url), with how to start the UI for a local store."""
        store = self.tracker_uri()
        how = "" if store.startswith(("http://", "https://")) else f" (after `mlflow ui --backend-store-uri {store}`)"
        return f"{tracking.ui_url(self.tracker.experiment_id, self.run_id)}{how}"

    @staticmethod
    def tracker_uri() -> str:
        import mlflow

        return mlflow.get_tracking_uri()

    def _start_learner(self, ckpt: dict[str, Any] | None, version: int | None = None) -> Any:
        p = self.plan
        return LearnerActor.options(num_cpus=p.learner_cpus, num_gpus=p.learner_gpus).remote(
            self.config_dict, self.body_names, ckpt, self.cfg.train.threads or max(1, int(p.learner_cpus)), version)

    def _restart_learner(self, exc: Exception, lost: list[tuple[Any, Any]]) -> None:
        """The learner actor died: a new one from the last stored checkpoint or resume point (or the job's
        start), with a weights version above every earlier one, so fragments in flight count their lag against it."""
        self.learner_restarts += 1
        if self.learner_restarts > MAX_FAILURES:
            raise RuntimeError(f"the learner actor died {self.learner_restarts} times ({exc}); resume the run from "
                               f"its last checkpoint with --resume {self.run_id}") from exc
        try:
            ray.kill(self.learner)
        except Exception:
            pass
        for tag, _ in lost:
            self.fleet.ledger.outcome(tag, "lost")
        died_at, version = self.env_steps, self.version + 1
        self.update, self.pending_ckpts = None, []
        self.learner = self._start_learner(self.restore_point, version)
        info = ray.get(self.learner.info.remote())
        self.version, self.env_steps, self.iteration = info["version"], info["env_steps"], info["iteration"]
        self.last_ckpt_version = self.last_state_version = self.version
        self.weights_ref = self.learner.weights.remote()
        self.fleet.weights_ready(self.version)
        start = "its last checkpoint or resume point" if self.restore_point is not None else "the job's initial state"
        self.log(f"the learner actor died ({type(exc).__name__}) at {died_at} env steps; a new one continues from "
                 f"{start} at {self.env_steps} env steps ({len(lost)} fragment(s) of the update in flight lost)")
        self.tracker.log_metrics({"learner_restarts": self.learner_restarts}, step=self.env_steps)

    # -- the loop -----------------------------------------------------------------------------------------

    def _feed_workers(self) -> None:
        ahead = self.cfg.service.sample_while_learning
        if self.update is not None and not ahead:
            return  # the learner has the machine to itself; the workers sample with its next weights
        self.fleet.feed(self.version, self.weights_ref, gate=self.fpu, ahead=ahead)

    def _collect_fragments(self) -> None:
        for meta in self.fleet.collect():
            self._accept(meta)
        sv = self.cfg.service
        stalled = self.fleet.check_stalls(sv.stall_warn_s, sv.stall_replace_s)
        if stalled != self.stalled:
            self.stalled = stalled
            self.tracker.log_metrics({"rollout_stalled": stalled, "rollout_restarts": self.fleet.restarts},
                                     step=self.env_steps)

    def _accept(self, meta: dict[str, Any]) -> None:
        """A fragment in the buffer: its steps into the throughput window, its finished episodes into the returns."""
        tag = meta["tag"]
        self.window["sampled"] += tag.env_steps
        self.window["busy_s"] += tag.sample_seconds
        self.busy_s += tag.sample_seconds
        ep = meta["episodes"]
        for b, r, n in zip(ep["body_id"], ep["return"], ep["length"]):
            self.recent.append(float(r))
            self.recent_lengths.append(int(n))
            self.per_body.setdefault(self.body_names[b], deque(maxlen=100)).append(float(r))

    def _maybe_update(self) -> None:
        if self.update is not None or len(self.fleet.buffer) < self.fpu:
            return
        batch = self.fleet.take(self.fpu)
        fresh = []
        for tag, ref in batch:
            if self.version - tag.version > self.cfg.service.max_policy_lag:
                self.fleet.ledger.outcome(tag, "stale")
            else:
                fresh.append((tag, ref))
        if fresh:
            metrics_ref, weights_ref = self.learner.update.remote(*[r for _, r in fresh])
            self.update = (metrics_ref, weights_ref, fresh)
            last = self.env_steps + sum(tag.env_steps for tag, _ in fresh) >= self._target
            if not self.cfg.service.sample_while_learning and not last:
                self.fleet.feed(self.version + 1, weights_ref, gate=self.fpu, ahead=False)

    def _collect_update(self, timeout: float = 0.0) -> bool:
        if self.update is None or not ray.wait([self.update[0]], timeout=timeout)[0]:
            return False
        metrics_ref, weights_ref, fresh = self.update
        try:  # a stop while waiting here leaves the update in flight, for the final checkpoint to collect
            metrics = ray.get(metrics_ref)
        except ray.exceptions.RayActorError as exc:
            self.update = None
            self._restart_learner(exc, fresh)
            return True
        except (ray.exceptions.ObjectLostError, ray.exceptions.RayTaskError) as exc:
            if not _lost_object(exc):
                raise
            self.update = None
            self._drop_lost(fresh, exc)
            return True
        with signals_deferred():  # the learner moved on: so do the step count, the version and the ledger, at once
            self.update = None
            for tag, _ in fresh:
                self.fleet.ledger.outcome(tag, "trained")
            self.weights_ref = weights_ref
            self.fleet.weights_ready(self.version)
            self.version, self.env_steps, self.iteration = int(metrics["version"]), \
                int(metrics["env_steps_total"]), int(metrics["iteration"])
        metrics = self._log_iteration(metrics)
        if self.on_update is not None:
            self.on_update(self, metrics)
        every, minutes = self.cfg.train.checkpoint_every, self.cfg.train.resume_point_minutes
        if every and self.iteration % every == 0:
            self._request_checkpoint()
        elif minutes and time.monotonic() - self.last_state_at >= 60 * minutes:
            self._request_checkpoint(resume_point=True)
        return True

    def _drop_lost(self, fresh: list[tuple[Any, Any]], exc: Exception) -> None:
        """A node died with fragments of this update in its object store: those are recorded lost, the update's
        other fragments go back to the front of the buffer, and training goes on."""
        survivors, lost = [], []
        for tag, ref in fresh:
            try:
                ray.get(ref, timeout=60)
                survivors.append((tag, ref))
            except (ray.exceptions.ObjectLostError, ray.exceptions.GetTimeoutError):
                lost.append(tag)
        for tag in lost:
            self.fleet.ledger.outcome(tag, "lost")
        self.fleet.put_back(survivors)
        self.log(f"{len(lost)} fragment(s) lost with their node ({type(exc).__name__}); the update's other "
                 f"{len(survivors)} go back to the buffer, training goes on")

    def _log_iteration(self, metrics: dict[str, float]) -> dict[str, float]:
        """The learner's metrics plus the driver's (throughput, actor shares, bytes, returns); logged.
        `rollout_busy_share` is the rollout workers' seconds inside sample() over their wall-clock seconds since
        the job (or its resume) started: at most 1, as each worker samples one call at a time. Per update it was
        not: the fragments collected in one update's window were partly sampled before it (1.56 was seen)."""
        now = time.perf_counter()
        w = self.window
        dt = max(now - w["t"], 1e-9)
        n = max(1, len(self.fleet.workers))
        m = dict(metrics)
        m.update(env_steps_per_s=(self.env_steps - w["trained"]) / dt, sampled_steps_per_s=w["sampled"] / dt,
                 rollout_busy_share=self.busy_s / (n * max(now - self.busy_since, 1e-9)), rollout_restarts=self.fleet.restarts,
                 validation_restarts=self.pool.restarts, fragments_stale=self.fleet.ledger.count("stale"))
        if self.recent:
            m["return_mean"] = float(np.mean(self.recent))
            m["episode_length_mean"] = float(np.mean(self.recent_lengths))
        self.window = {"t": now, "trained": self.env_steps, "sampled": 0, "busy_s": 0.0}
        self.curve.append((self.env_steps, m.get("return_mean")))
        if self.iteration % max(1, self.cfg.train.log_every) == 0:
            self.tracker.log_metrics({k: v for k, v in m.items() if k in tracking.RUN_METRICS}, step=self.env_steps)
        self.progress.update(env_steps=self.env_steps, steps_per_s=m["env_steps_per_s"],
                             sampled_per_s=m["sampled_steps_per_s"], learner_sps=m.get("learner_samples_per_s"),
                             return_mean=m.get("return_mean"), lag_mean=m.get("policy_lag_mean"),
                             lag_max=m.get("policy_lag_max"), iteration=self.iteration,
                             fragments=self.fleet.ledger.count("trained"), stale=self.fleet.ledger.count("stale"),
                             workers=len(self.fleet.workers), validators=len(self.pool.actors),
                             restarts=self.fleet.restarts + self.pool.restarts)
        return m

    # -- checkpoints and validation -------------------------------------------------------------------------

    def _request_checkpoint(self, resume_point: bool = False) -> None:
        """A checkpoint (a model, validated) of the current weights; or a resume point (the state only)."""
        if self.version == (self.last_state_version if resume_point else self.last_ckpt_version):
            return
        if not resume_point:
            self.last_ckpt_version = self.version
            self.tracker.hold(self.env_steps)   # this step's metrics wait for the model (Tracker.hold)
        self.last_state_version, self.last_state_at = self.version, time.monotonic()
        self.pending_ckpts.append((self.learner.checkpoint.remote(), self.version, self.weights_ref, resume_point))

    def _collect_checkpoints(self, block: bool = False) -> None:
        while self.pending_ckpts:
            ref, version, weights_ref, resume_point = self.pending_ckpts[0]
            if not block and not ray.wait([ref], timeout=0)[0]:
                return
            try:
                ckpt = ray.get(ref)
            except ray.exceptions.RayActorError as exc:  # the update in flight, if any, died with the learner too
                self._restart_learner(exc, self.update[2] if self.update is not None else [])
                return
            what = "resume point" if resume_point else "checkpoint"
            if not resume_point:
                self.policy.load_state_dict(ckpt["model"])
            try:
                model_id = self.tracker.log_checkpoint(with_episodes(ckpt, self.recent, self.recent_lengths),
                                                       self.policy, resume_point=resume_point)
            except Exception as exc:  # MLflow down past the retries: the next checkpoint tries again
                self.pending_ckpts.pop(0)
                self.log(f"{what} at {int(ckpt['step'])} env steps not logged: {type(exc).__name__}: {exc}")
                self.last_state_version = -1
                if not resume_point:
                    self.last_ckpt_version = -1
                return
            self.pending_ckpts.pop(0)  # only now: an interrupt during the upload leaves it queued for the final one
            self.restore_point = ckpt
            if resume_point:
                self.log(f"resume point at {int(ckpt['step'])} env steps (iteration {ckpt['iteration']})")
                continue
            self._log_training_table(int(ckpt["step"]))
            record = {"model_id": model_id, "step": int(ckpt["step"]), "version": version}
            if self.state_file:   # handed on as the lineage's best if it validates best (_carry)
                record["state"] = slim(ckpt)
            self.checkpoints.append(record)
            self.log(f"checkpoint at {record['step']} env steps (iteration {ckpt['iteration']}): model {model_id}")
            self._validate(record, weights_ref)

    def _log_training_table(self, step: int) -> None:
        """`training/step-N.csv`: each training body's episodes and mean return (its last 100 episodes)."""
        import csv

        with tempfile.TemporaryDirectory() as tmp:
            path = f"{tmp}/step-{step:09d}.csv"
            with open(path, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(["body", "episodes", "return_mean"])
                for name in self.body_names:
                    r = self.per_body.get(name)
                    w.writerow([name, len(r) if r else 0, f"{np.mean(r):.2f}" if r else ""])
            self.tracker.log_artifact(path, "training")

    def _validate(self, record: dict[str, Any], weights_ref: Any) -> None:
        record["weights"] = weights_ref
        self.pool.submit(f"valid/{record['model_id']}", weights_ref, self.valid_spec, self.cfg.service.valid_episodes,
                         self.cfg.eval.seed, meta=record, version=record["model_id"])

    def _collect_validation(self, finished: list[Finished] | None = None) -> None:
        for done in (self.pool.poll() if finished is None else finished):
            if done.error is not None:
                self._record_dropped(done)
                continue
            self._record_validation(done.meta, done.result)

        if self.pool.restarts != self.logged_validation_restarts:
            self.logged_validation_restarts = self.pool.restarts
            self.log(f"validation actor replaced ({self.pool.restarts} so far)")
            self.tracker.log_metrics({"validation_restarts": self.pool.restarts}, step=self.env_steps)

    def _record_dropped(self, done: Finished) -> None:
        """A validation or final evaluation given up (its task killed MAX_ATTEMPTS actors): recorded, job goes on."""
        self.validation_dropped += 1
        step = done.meta.get("step", self.env_steps)
        self.log(f"{done.key} dropped: {done.error}")
        self.tracker.log_metrics({"validation_dropped": self.validation_dropped}, step=self.env_steps)
        with tempfile.TemporaryDirectory() as tmp:
            path = f"{tmp}/dropped-{done.key.replace('/', '-')}.txt"
            with open(path, "w") as f:
                f.write(f"{done.key} (checkpoint at {step} env steps) was not evaluated: {done.error}\n")
            self.tracker.log_artifact(path, "validation")
        done.meta.pop("weights", None)

    @property
    def champion(self) -> dict[str, Any] | None:
        return self.selection.champion

    def _record_validation(self, checkpoint: dict[str, Any], result: EvalResult) -> None:
        previous = self.champion
        best = self.selection.record(checkpoint, result)
        if best:
            self.media.champion_video(checkpoint)
            self._carry(checkpoint)
        if best and previous is not None:
            previous.pop("weights", None)  # only the champion's weights stay, for the final evaluation
            previous.pop("state", None)
        elif not best:
            checkpoint.pop("weights", None)
            checkpoint.pop("state", None)
        score = f"return {checkpoint['score']:.1f}, solved {100 * checkpoint['solved_fraction']:.0f}%"
        held = (f"  (takes {self.selection.name}@{self.selection.alias}, version {checkpoint['registered_version']})"
                if checkpoint.get("champion") else "")
        self.log(f"validation of step {checkpoint['step']} on {len(result.per_body)} bodies x "
                 f"{self.cfg.service.valid_episodes} episodes: mean {score}{'  (best of the run)' if best else ''}"
                 f"{held}")
        self.progress.update(valid=f"step {checkpoint['step']}: {score}", champion=self.selection.line())

    def _carry(self, checkpoint: dict[str, Any]) -> None:
        """The run's new best goes into its state file (`best`, learner.tracking), for the parts after it."""
        if self.state_file and "state" in checkpoint:
            self.tracker.carry_best({"checkpoint": checkpoint["state"], "step": checkpoint["step"],
                                     "score": checkpoint["score"], "solved_fraction": checkpoint["solved_fraction"],
                                     "protocol": self.valid_protocol["protocol"],
                                     "run_id": checkpoint.get("carried_from") or self.run_id})

    def _take_carried(self) -> None:
        """A state file's continuation: the lineage's best so far (its `best`) is logged in this run and
        validated beside the run's own checkpoints, so the final evaluation judges the best of every part. One
        validated on another protocol is not comparable: left out, said why."""
        best = (self.predecessor or {}).get("best")
        if not best:
            return
        if best["protocol"] != self.valid_protocol["protocol"]:
            self.log(f"the best checkpoint of the earlier parts (step {best['step']}, run {best['run_id']}) was "
                     f"validated on protocol {best['protocol']}, this run on {self.valid_protocol['protocol']}: "
                     "not carried over; this run's final evaluation judges its own checkpoints only")
            self.tracker.carry.pop("best", None)
            return
        ckpt = best["checkpoint"]
        self.policy.load_state_dict(ckpt["model"])
        model_id = self.tracker.log_checkpoint(ckpt, self.policy, carried_from=best["run_id"])
        record = {"model_id": model_id, "step": int(ckpt["step"]), "version": int(ckpt["version"]),
                  "carried_from": best["run_id"], "state": ckpt}
        self.checkpoints.append(record)
        self.log(f"the earlier parts' best checkpoint (step {record['step']} of run {best['run_id']}, validation "
                 f"return {best['score']:.1f}) is model {model_id} of this run, validated again beside its own")
        self._validate(record, ray.put(ckpt["model"]))

    # -- the job ------------------------------------------------------------------------------------------

    def _step(self, timeout: float = 0.2) -> None:
        refs = self.fleet.refs()
        refs += [self.update[0]] if self.update else []
        refs += [r for r, *_ in self.pending_ckpts] + self.pool.refs()
        if refs:
            ray.wait(refs, num_returns=1, timeout=timeout)
        self._collect_fragments()
        self._collect_update()
        self._collect_checkpoints()
        self._collect_validation()
        self.media.collect()
        if self.env_steps < self._target:
            if not self._held():
                self._maybe_update()
            self._feed_workers()  # held: the workers sample one update's worth (the buffer's gate) and wait

    @property
    def _target(self) -> int:
        """Where training stops: the budget, or `stop_at` before it (no update starts past it)."""
        total = self.cfg.train.total_steps
        return min(total, self.stop_at) if self.stop_at else total

    def _held(self) -> bool:
        """Whether training waits for validation: `service.max_validation_backlog` checkpoints pending."""
        limit = self.cfg.service.max_validation_backlog
        held = limit > 0 and self.pool.pending >= limit
        if held and self.hold_since is None:
            self.hold_since = time.monotonic()
            self.log(f"training holds at {self.env_steps} env steps: {self.pool.pending} checkpoints await "
                     f"validation (service.max_validation_backlog {limit})")
        elif not held:
            self._end_hold("training resumes")
        return held

    def _end_hold(self, what: str) -> None:
        """A hold is over (validation caught up, or training stops while held): its seconds are counted."""
        if self.hold_since is None:
            return
        seconds = time.monotonic() - self.hold_since
        self.hold_s += seconds
        self.hold_since = None
        self.log(f"{what} after {seconds:.0f} s held for validation")
        self.tracker.log_metrics({"validation_hold_s": self.hold_s}, step=self.env_steps)

    def _end_training(self, what: str) -> None:
        """The last update in, the last checkpoint (and the state file) written, every validation done."""
        self._end_hold(f"training {what}")
        while self.update is not None:
            self._collect_update(timeout=1.0)
        self.fleet.stop()
        self._request_checkpoint()
        self._collect_checkpoints(block=True)
        ray.kill(self.learner)  # its CPUs (and GPU) go to the evaluations; the weights stay in the object store
        self.training_done = True
        self.pool.resize(max(self.pool.size, int(self.plan.cluster_cpus // max(self.pool.cpus, 1.0))))
        self.log(f"training {what} at {self.env_steps} env steps; waiting for {self.pool.pending} validation(s)")
        self._collect_validation(self.pool.wait_all())

    def _end_part(self) -> None:
        """`part`: stopped by the wall-clock limit or `stop_at` before the budget: the state and the validations, no final
        evaluation (the part that reaches train.total_steps evaluates its champion); tagged jsonwalker.part."""
        self._end_training("stops (a part)")
        total = self.cfg.train.total_steps
        self.tracker.set_tags({"jsonwalker.part": f"{self.env_steps} of {total} env steps"})
        how = (f"--resume {self.state_file} --state-file {self.state_file}" if self.state_file
               else f"--resume {self.run_id}")
        self.log(f"part done at {self.env_steps} of {total} env steps, no final evaluation; continue with: "
                 f"jsonwalker train {how}")

    def _finish(self) -> dict[str, str]:
        """Training is done: last checkpoint, all validations, champion's final evaluation, the report."""
        self._end_training("done")
        if self.champion is None:
            self.log("no validated checkpoint: no champion, no final evaluation")
            return {}
        weights = self.champion.get("weights")
        if weights is None:  # a champion of the run's earlier (resumed) part
            from jsonwalker.learner.stored_checkpoints import checkpoint_from_model_uri

            weights = ray.put(checkpoint_from_model_uri(f"models:/{self.champion['model_id']}")["model"])
        episodes, seed = self.cfg.service.final_episodes, self.cfg.eval.final_seed
        multitask = self.cfg.service.multitask_bodies
        multitask = self.train_spec if multitask == "auto" else multitask
        specs = {"multitask": multitask, **({"zero-shot": self.test_spec} if self.test_spec else {})}
        self.log(f"final evaluation of the champion (step {self.champion['step']}): {len(self.pool.body_names(multitask))} train bodies"
                 f"{' + test bodies' if self.test_spec else ''} x {episodes} episodes")
        on_progress = None if self.on_evaluation is None else lambda done, total: self.on_evaluation(self, done, total)
        final = FinalEvaluation(self.pool, self.tracker, self.run_id, self.champion["model_id"], episodes, seed,
                                self.log, on_progress=on_progress)
        self.final = final.run(specs, weights)
        self._collect_validation(final.others)
        self.media.collect(timeout=600.0)   # a video in flight may show an earlier champion: then one more
        self.media.champion_video({**self.champion, "weights": weights}, final=True)
        self.media.collect(timeout=600.0)
        return self._report()

    def _report(self) -> dict[str, str]:
        import mlflow

        results = {k: self.final[k] for k in ("multitask", "zero-shot") if k in self.final}
        final = {}
        for split, r in results.items():
            s = r.summary()
            final.update({f"final/{split}/solved_fraction": s["eval/solved_fraction"],
                          f"final/{split}/return_mean": s["eval/return_mean"],
                          f"final/{split}/success_rate": s["eval/success_rate"]})
        if self.champion.get("model_id"):
            mlflow.log_metrics(final, step=self.env_steps, model_id=self.champion["model_id"])
        else:
            self.tracker.log_metrics(final, step=self.env_steps)
        with tempfile.TemporaryDirectory() as tmp:
            c = self.champion
            checkpoint = (f"`step-{c['step']:09d}` (models:/{c['model_id']}), the checkpoint at {c['step']:,} env "
                          f"steps, validation return {c['score']:.1f}: the best of the run's "
                          f"{len(self.checkpoints)} checkpoints")
            valid = sorted((k["step"], k["score"]) for k in self.checkpoints if k.get("score") is not None)
            paths = write_report(tmp, self.cfg.tracking.run_name or self.cfg.model.name, results, checkpoint,
                                 curves={"training": self.curve, "validation": valid})
            for p in paths.values():
                self.tracker.log_artifact(p, "results")
            table = paths["results.md"].read_text()
        self.log(table.split("\n## Per body")[0].strip())
        return {name: f"results/{name}" for name in paths}

    def _log_ledger(self) -> None:
        """The fragment ledger's totals as `ledger.json` and `jsonwalker.ledger.*` tags (one value each, so no
        single-dot charts), with the compact transport's bytes per transition."""
        import json

        summary = {k: int(v) for k, v in self.fleet.ledger.summary().items()}
        summary["bytes_per_transition"] = round(self.fleet.sampled_bytes / max(1, self.fleet.sampled_steps), 1)
        with tempfile.TemporaryDirectory() as tmp:
            path = f"{tmp}/ledger.json"
            with open(path, "w") as f:
                json.dump(summary, f, indent=1)
            self.tracker.log_artifact(path)
        self.tracker.set_tags({f"jsonwalker.ledger.{k}": str(v) for k, v in summary.items()})

    def _interrupted(self) -> None:
        if self.training_done:  # the last checkpoint is written; the final evaluation kept what it had
            self.log(f"stopped after training, at {self.env_steps} env steps; continue the evaluations with: "
                     f"jsonwalker train --resume {self.run_id}")
            return
        self.log("interrupted: stopping rollouts, writing a final checkpoint (Ctrl-C again to abort)")
        self._end_hold("training stops")
        if self.update is not None:
            self._collect_update(timeout=120.0)
        self.fleet.stop()
        self._request_checkpoint()
        self._collect_checkpoints(block=True)
        self.log(f"stopped at {self.env_steps} env steps; continue with: jsonwalker train --resume {self.run_id}")

    def run(self) -> JobResult:
        start = self.t0 = time.perf_counter()
        started = connect_ray()
        self.progress = Progress(1, enabled=False)
        status, report = "FAILED", {}
        try:
            with stop_on_signals():
                self._setup()
                with self.progress:
                    try:
                        self._feed_workers()
                        while self.env_steps < self.cfg.train.total_steps:
                            raise_if_signalled()
                            if self.max_seconds and time.perf_counter() - self.t0 > self.max_seconds:
                                self.log(f"stopping training: wall-clock limit of {self.max_seconds:.0f} s reached")
                                break
                            if self.env_steps >= self._target:   # stop_at, before the budget
                                self.log(f"stopping training: {self.env_steps} env steps reached (--stop-at "
                                         f"{self.stop_at}; the schedule's budget {self.cfg.train.total_steps})")
                                break
                            self._step()
                        if self.part and self.env_steps < self.cfg.train.total_steps:
                            self._end_part()
                        else:
                            report = self._finish()
                        self.fleet.ledger.check()
                        status = "FINISHED"
                    except KeyboardInterrupt:
                        self._interrupted()
                        status = "KILLED"
                self._log_ledger()
        except KeyboardInterrupt:
            status = "KILLED"  # during setup (or a second Ctrl-C): no final checkpoint
            raise
        finally:
            for what, close in (("ending the MLflow run", lambda: self.tracker.end(status) if hasattr(self, "tracker")
                                 else None), ("stopping the actors", self._shutdown),
                                ("stopping Ray", ray.shutdown if started else lambda: None),
                                ("releasing the run", lambda: run_claims.release_run(self.resume) if self.resume
                                 else None)):
                try:  # each step runs, and none hides the error that got us here
                    close()
                except Exception as exc:
                    self.log(f"{what} failed: {type(exc).__name__}: {exc}")
            if hasattr(self, "tracker"):  # the job's last lines say where to look
                self.log(f"MLflow run {self.run_id} ({status}): {self.url()}")
        return JobResult(self.run_id, status, self.env_steps, self.iteration, time.perf_counter() - start,
                         [{k: v for k, v in c.items() if k != "weights"} for c in self.checkpoints],
                         None if self.champion is None else {k: v for k, v in self.champion.items() if k != "weights"},
                         report, self.fleet.ledger, {"rollout": self.fleet.restarts, "validation": self.pool.restarts},
                         list(self.media.logged), self.url() if hasattr(self, "tracker") else "")

    def _shutdown(self) -> None:
        if hasattr(self, "fleet"):
            self.fleet.kill()
        if hasattr(self, "pool"):
            self.pool.shutdown()
        if hasattr(self, "learner"):
            try:
                ray.kill(self.learner)
            except Exception:
                pass


def _lost_object(exc: Exception) -> bool:
    """Whether a failed update failed because one of its fragments' objects was lost (a node died)."""
    lost = ray.exceptions.ObjectLostError
    return isinstance(exc, lost) or isinstance(getattr(exc, "cause", None), lost)


def train(cfg: Config | None = None, resume: str | None = None, progress: bool = True, **kw: Any) -> JobResult:
    """Run one training job on Ray (see the module docstring)."""
    return Driver(cfg, resume=resume, progress=progress, **kw).run()
