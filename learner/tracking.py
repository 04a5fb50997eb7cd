"""MLflow: one run per training job, metrics per iteration, checkpoints as logged PyTorch models.

    tracker = Tracker.start(cfg, resume_run_id=None)   # a new run (params = the resolved config), or resume
    tracker.log_metrics({"return_mean": ...}, step=env_steps)   # logged as Train/return_mean (METRIC_NAMES)
    model_id = tracker.log_checkpoint(ckpt, policy)     # artifact checkpoints/step-NNNNNNNNN.pt + a LoggedModel
    tracker.log_checkpoint(ckpt, resume_point=True)     # checkpoints/resume-step-NNNNNNNNN.pt only
    ckpt = latest_checkpoint(run_id)                    # what --resume RUN_ID continues from
    ckpt, notes, predecessor = open_state_file("mlp.pt")  # what --resume FILE.pt continues, in a new run
    register_model("models:/<model id>", "canonical-mlp", alias="champion")

Tracking URI: `MLFLOW_TRACKING_URI` when set, else `sqlite:///mlflow.db` in the working directory (refused inside
`ray job submit`, whose working directory is a temporary copy). SQLite stores are switched to WAL journaling, so
`mlflow ui` reading the file never locks the job out, after `check_sqlite_store` has refused, in one line naming
the file, one that is garbage, read-only, locked for 30 s or half-migrated.

Failures: every write is retried with backoff; metrics are buffered while the store is unreachable (a locked
SQLite file, a tracking server's 5xx) and flushed when it answers again, so MLflow is never a reason for
training to stop. A live job heartbeats (`jsonwalker.driver`, `jsonwalker.heartbeat` tags every 30 s) and
`--resume` refuses a run that another live driver is writing; the claim on a run is atomic (`claim_run`: a
lock file beside the store, held with flock from the resume's first read to the run's end). Checkpoint
uploads are verified (the stored file's SHA-256 against the local one) and `resume_checkpoint` takes the
newest intact checkpoint.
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
(benchmarks/table1.py joins the parts into one row).

MLflow 3's `log_model(step=N)` copies every run metric already stored at step N onto the new LoggedModel, so
the metrics of the newest step (and of a step `Tracker.hold` names) wait in the buffer until its checkpoint is
logged: a checkpoint's model carries its validation (`Valid/*`), not the learner's losses and throughput.

Metric keys: `METRIC_NAMES` (code name -> MLflow key, grouped by prefix: `Train/`, `learner/`, `service/`,
`time/`); `metric_history` and `run_metric` read a metric under its current key or the one older runs used.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import shutil
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable

from jsonwalker.bodies.text import clean, read_regular_file, shown
from jsonwalker.learner.checkpoint import load_checkpoint, save_checkpoint
from jsonwalker.learner.config import Config, body_splits, flatten, to_dict

CHECKPOINT_DIR = "checkpoints"
CHECKPOINT_FILE = "checkpoint.pt"
RESUME_POINT = "resume-"          # prefix of a resume point's file name in CHECKPOINT_DIR
LINEAGE_TAG = "jsonwalker.lineage"  # the runs a run continues (oldest first) and itself, comma-separated
CHECKPOINT_NAME = re.compile(rf"(?:.*/)?({re.escape(RESUME_POINT)})?step-(\d+)\.pt")


def checkpoint_step(name: str) -> int | None:
    """The env steps in a checkpoint file's name (`.../step-000012288.pt`, `.../resume-step-000012288.pt`);
    None for any other name."""
    m = CHECKPOINT_NAME.fullmatch(name)
    return int(m.group(2)) if m else None


def is_resume_point(name: str) -> bool:
    m = CHECKPOINT_NAME.fullmatch(name)
    return bool(m and m.group(1))


def setup() -> str:
    """Configure MLflow for this process; returns the tracking URI."""
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    import logging
    import warnings

    import mlflow

    warnings.filterwarnings("ignore", message=".*pickle.*", module="mlflow")
    logging.getLogger("mlflow.pytorch").setLevel(logging.ERROR)
    logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)  # a locked store: our one line says it
    logging.getLogger("mlflow.system_metrics").setLevel(logging.WARNING)

    uri = os.environ.get("MLFLOW_TRACKING_URI") or "sqlite:///mlflow.db"
    if uri.startswith("sqlite:///"):
        path = uri[len("sqlite:///"):]
        if not os.path.isabs(path) and in_ray_job():
            raise ValueError(f"MLflow store {uri}: a relative SQLite path inside `ray job submit` lands in Ray's "
                             "temporary working directory and vanishes with it; pass an absolute one, e.g. "
                             "--runtime-env-json '{\"env_vars\": {\"MLFLOW_TRACKING_URI\": \"sqlite:////ABS/PATH/"
                             "mlflow.db\"}}', or a tracking server's http:// URI")
        _sqlite_wal(path)
    mlflow.set_tracking_uri(uri)
    finish_unended()
    return uri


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


def in_ray_job() -> bool:
    """Whether this process is the entrypoint of a `ray job submit` job (Ray sets its job config for it)."""
    import json

    raw = os.environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR")
    if not raw:
        return False
    try:
        return bool(json.loads(raw).get("metadata", {}).get("job_submission_id"))
    except (ValueError, AttributeError):
        return False


_WAL_DONE: set[str] = set()


STORE_LOCK_WAIT_S = 30.0     # how long a locked SQLite store is waited for at the start before it is reported


def _sqlite_wal(path: str) -> None:
    """Check a SQLite store once per file (`check_sqlite_store`), then put it in WAL mode (persistent): readers
    then never block the writer."""
    import sqlite3

    full = os.path.abspath(path)
    if full in _WAL_DONE or path.startswith(":memory:"):
        return
    check_sqlite_store(full)
    _WAL_DONE.add(full)
    if not os.path.isfile(full):
        return
    try:
        con = sqlite3.connect(full, timeout=30)
        try:
            con.execute("PRAGMA journal_mode=WAL")
        finally:
            con.close()
    except sqlite3.Error:
        pass  # check_sqlite_store found it writable a moment ago; MLflow's own error names anything newer


SQLITE_HEADER = b"SQLite format 3\x00"


def check_sqlite_store(path: str, lock_wait_s: float = STORE_LOCK_WAIT_S) -> None:
    """ValueError, one line naming the store's path and the cause, for a SQLite store MLflow could only fail
    on slowly (retries with backoff: 40 s for a garbage file) or obscurely: a missing folder, not a file, not
    an SQLite database (garbage, a truncated copy), read-only, locked by another writer for `lock_wait_s`, or
    half-migrated (a schema migration stopped part-way, e.g. on a full disk: every later job then fails with
    `duplicate column name`). A missing file is fine: MLflow creates it."""
    import sqlite3

    where = f"MLflow store {path}"
    folder = os.path.dirname(path)
    if not os.path.exists(path):
        if not os.path.isdir(folder):
            raise ValueError(f"{where}: no folder {folder} to create it in")
        return
    if not os.path.isfile(path):
        raise ValueError(f"{where}: not a file (a folder or device); MLFLOW_TRACKING_URI must name an SQLite file")
    try:
        with open(path, "rb") as f:
            head = f.read(len(SQLITE_HEADER))
    except OSError as exc:
        raise ValueError(f"{where}: cannot read it: {exc.strerror or exc}") from None
    if head and head != SQLITE_HEADER:
        raise ValueError(f"{where}: not an SQLite database (its first bytes are not SQLite's header: garbage or "
                         "another kind of file); restore it from a backup, or point MLFLOW_TRACKING_URI elsewhere")
    try:
        con = sqlite3.connect(path, timeout=lock_wait_s, isolation_level=None)
    except sqlite3.Error as exc:
        raise ValueError(f"{where}: cannot open it: {exc}") from None
    try:
        try:
            con.execute("BEGIN IMMEDIATE")   # the write lock, at once or within lock_wait_s; released below
            version = con.execute("PRAGMA user_version").fetchone()[0]
            con.execute(f"PRAGMA user_version = {int(version)}")   # a write (of the same value): read-only fails
            con.execute("ROLLBACK")
        except sqlite3.OperationalError as exc:
            text = str(exc).lower()
            if "readonly" in text or "read-only" in text:
                raise ValueError(f"{where}: read-only (the file or its folder cannot be written); a job needs to "
                                 "write its runs there") from None
            if "locked" in text or "busy" in text:
                raise ValueError(f"{where}: locked by another process for {lock_wait_s:.0f} s (a writer that "
                                 "holds it: another job, a hung tool); stop it or wait") from None
            raise ValueError(f"{where}: {exc}") from None
        except sqlite3.DatabaseError as exc:
            raise ValueError(f"{where}: not a usable SQLite database ({exc}); restore it from a backup") from None
        _check_migrations(con, where)
    finally:
        con.close()


def _check_migrations(con: Any, where: str) -> None:
    """Refuse a store whose recorded schema version lags columns that a later migration adds (the migration
    ran part-way and its version was never recorded): MLflow would re-run it into `duplicate column name`."""
    import sqlite3

    try:
        tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if "alembic_version" not in tables:
            if tables & {"experiments", "runs"}:
                raise ValueError(f"{where}: half-made (MLflow's tables without their schema version: its creation "
                                 "stopped part-way, e.g. on a full disk); delete it if it holds nothing, else "
                                 "restore it from a backup")
            return
        row = con.execute("SELECT version_num FROM alembic_version").fetchone()
    except sqlite3.DatabaseError as exc:
        raise ValueError(f"{where}: not a usable SQLite database ({exc}); restore it from a backup") from None
    if row is None:
        raise ValueError(f"{where}: half-made (no schema version recorded: its creation stopped part-way, e.g. on a "
                         "full disk); delete it if it holds nothing, else restore it from a backup")
    added = _columns_added_after(row[0])
    present = [(t, c) for t, c in added
               if t in tables and c in {r[1] for r in con.execute(f"PRAGMA table_info('{t}')")}]
    if present:
        t, c = present[0]
        raise ValueError(f"{where}: half-migrated (schema version {row[0]}, but column {t}.{c} of a later migration "
                         "is there already: a migration stopped part-way, e.g. on a full disk, and every job would "
                         "fail with 'duplicate column name'); restore it from a backup made before the upgrade")


def _added(node: Any, index: int) -> list[str]:
    """Column names of the add_column calls at or under `node` (the Column is argument `index`)."""
    import ast

    out = []
    for call in ast.walk(node):
        if (isinstance(call, ast.Call) and isinstance(call.func, ast.Attribute) and call.func.attr == "add_column"
                and len(call.args) > index):
            col = call.args[index]
            if isinstance(col, ast.Call) and col.args and isinstance(col.args[0], ast.Constant):
                out.append(col.args[0].value)
    return out


@functools.lru_cache(maxsize=8)
def _columns_added_after(version: str) -> tuple[tuple[str, str], ...]:
    """(table, column) that MLflow's migrations after `version` add with add_column, read from their source
    (MLflow's head: none; parsed once per process)."""
    import ast

    import mlflow.store.db_migrations as migrations

    folder = Path(migrations.__file__).parent / "versions"
    texts = {file: file.read_text(encoding="utf-8") for file in folder.glob("*.py")}
    downs = {m.group(1) for t in texts.values() for m in re.finditer(r"^down_revision\s*=\s*['\"](\w+)['\"]", t, re.M)}
    if version not in downs:
        return ()   # nothing follows it: MLflow's head (the usual case: no parsing)
    graph: dict[str, tuple[str | None, list[tuple[str, str]]]] = {}
    for text in texts.values():
        tree = ast.parse(text)
        rev = down = None
        cols: list[tuple[str, str]] = []
        for node in ast.walk(tree):
            if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name):
                name = node.targets[0].id
                if name in ("revision", "down_revision") and isinstance(node.value, ast.Constant):
                    rev, down = (node.value.value, down) if name == "revision" else (rev, node.value.value)
            if isinstance(node, ast.With):   # with op.batch_alter_table("runs") as batch_op: batch_op.add_column(...)
                for item in node.items:
                    call = item.context_expr
                    if (isinstance(call, ast.Call) and isinstance(call.func, ast.Attribute)
                            and call.func.attr == "batch_alter_table" and call.args
                            and isinstance(call.args[0], ast.Constant)):
                        cols += [(call.args[0].value, c) for c in _added(node, 0)]
            elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr == "add_column" and len(node.args) >= 2
                    and isinstance(node.args[0], ast.Constant)):
                cols += [(node.args[0].value, c) for c in _added(node, 1)]
        if rev:
            graph[rev] = (down, cols)
    later, seen = [], {version}
    changed = True
    while changed:  # every revision whose chain of down_revisions reaches `version`
        changed = False
        for rev, (down, cols) in graph.items():
            if rev not in seen and down in seen:
                seen.add(rev)
                later += cols
                changed = True
    return tuple(later)


def _transient(exc: BaseException) -> bool:
    """An MLflow failure worth retrying: anything but a request the store refused on its merits."""
    code = getattr(exc, "error_code", "")
    text = str(exc).lower()
    if any(s in text for s in ("out-of-date database schema", "duplicate column name", "file is not a database",
                               "readonly database", "no such table")):
        return False   # the store itself is broken or old: waiting does not mend it
    return code not in ("INVALID_PARAMETER_VALUE", "RESOURCE_DOES_NOT_EXIST", "RESOURCE_ALREADY_EXISTS",
                        "BAD_REQUEST", "PERMISSION_DENIED", "UNAUTHENTICATED")


def retry(fn: Callable[[], Any], what: str, attempts: int = 6, wait: float = 1.0,
          log: Callable[[str], None] | None = None) -> Any:
    """fn(), retried with exponential backoff (1, 2, 4, ... s) on transient errors; the last error is raised."""
    for attempt in range(attempts):
        try:
            return fn()
        except Exception as exc:
            if attempt == attempts - 1 or not _transient(exc):
                raise
            (log or _stderr)(f"MLflow: {what} failed ({_short(exc)}); retrying in {wait:.0f} s")
            time.sleep(wait)
            wait = min(2 * wait, 30.0)


def _short(exc: BaseException) -> str:
    text = " ".join(str(getattr(exc, "message", exc)).split())
    return f"{type(exc).__name__}: {text[:200]}"


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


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


HEARTBEAT_S = 30.0           # a live job's heartbeat period
HEARTBEAT_STALE_S = 120.0    # a RUNNING run with an older heartbeat has no live driver


class Tracker:
    """The job's MLflow run: buffered, retried writes and a heartbeat thread (see the module docstring)."""

    def __init__(self, run_id: str, experiment_id: str, log: Callable[[str], None] | None = None):
        self.run_id, self.experiment_id = run_id, experiment_id
        self.log = log or _stderr
        self._pending: list[tuple[int, int, dict[str, float]]] = []     # (step, ms, metrics) not yet stored
        self._held: set[int] = set()                                     # steps of checkpoints to come (hold)
        self._retry_at = 0.0
        self._backoff = 1.0
        self._outage: str | None = None
        self._can_delete = True
        self.lineage: list[str] = [run_id]      # the runs this one continues (--resume FILE.pt), then itself
        self.state_file: Path | None = None     # every stored state also written here (train --state-file)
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
                self.log(f"MLflow: storing metrics failed ({_short(exc)}); buffering them and retrying, training "
                         "goes on")
            self._outage = _short(exc)
            self._retry_at = time.monotonic() + self._backoff
            self._backoff = min(2 * self._backoff, 60.0)
            return False
        if self._outage is not None:
            self.log(f"MLflow: back; stored {len(send)} buffered metric rows")
        sent = {id(row) for row in send}
        self._pending = [row for row in self._pending if id(row) not in sent]
        self._outage, self._backoff, self._retry_at = None, 1.0, 0.0
        return True

    def log_checkpoint(self, ckpt: dict[str, Any], policy: Any = None, resume_point: bool = False) -> str | None:
        """Log `ckpt` as a run artifact, verified (the stored file's SHA-256 against the local one), and (with
        `policy`) as a LoggedModel; returns the model id. Retried with backoff. `resume_point`: the file only,
        named `resume-step-...`. Once stored, the run's older resume points are deleted. Then, stored or not,
        the metrics held at its step (`hold`) go out."""
        try:
            return self._log_checkpoint(ckpt, policy, resume_point)
        finally:
            self._held.discard(int(ckpt["step"]))
            if time.monotonic() >= self._retry_at:
                self.flush(hold=True)

    def _log_checkpoint(self, ckpt: dict[str, Any], policy: Any, resume_point: bool) -> str | None:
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

            retry(upload, f"uploading checkpoint {name}", log=self.log)
            self._drop_resume_points(keep=f"{CHECKPOINT_DIR}/{name}")
            if self.state_file is not None:
                save_checkpoint({**ckpt, "run_id": self.run_id, "lineage": list(self.lineage)}, self.state_file)
            if policy is None or resume_point:
                return None
            file = Path(shutil.copyfile(path, Path(tmp) / CHECKPOINT_FILE))
            info = retry(lambda: mlflow.pytorch.log_model(
                policy, name=f"step-{step:09d}", serialization_format="pickle", step=step,
                extra_files=[str(file)], pip_requirements=["torch", "jsonwalker"],
                metadata={"env_steps": step, "iteration": int(ckpt["iteration"]), "format": ckpt["format"],
                          "sha256": digest},
                params={"env_steps": step}), f"logging model step-{step:09d}", log=self.log)
        return info.model_id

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
            self.log(f"MLflow: older resume points not deleted: {_short(exc)}")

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
            where = _record_unended(self.run_id, status)
            self.log(f"MLflow: could not mark run {self.run_id} {status}: {_short(exc)}; "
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


UNENDED = ".unended"   # <claims folder>/RUN_ID.unended: the end status a store refused (a full disk, a lock)


def _record_unended(run_id: str, status: str) -> Path | None:
    """Keep the end status the store refused beside it, for `finish_unended`; None if that cannot be written."""
    try:
        folder = claims_folder(run_id)
        if folder is None:
            return None
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{run_id}{UNENDED}"
        path.write_text(status)
        return path
    except Exception:
        return None


_UNENDED_DONE: set[str] = set()


def finish_unended(log: Callable[[str], None] | None = None) -> list[str]:
    """Set the end status of this store's runs whose own job could not (`Tracker.end` recorded it beside the
    store): each still RUNNING with no live job holding its claim. Once per process and store, from `setup`;
    never raises. The runs it ended."""
    import mlflow

    uri = mlflow.get_tracking_uri()
    if uri in _UNENDED_DONE or not uri.startswith("sqlite:///"):
        return []
    _UNENDED_DONE.add(uri)
    folder = Path(os.path.abspath(uri[len("sqlite:///"):].split("?")[0])).parent / ".jsonwalker-claims"
    ended = []
    for path in sorted(folder.glob(f"*{UNENDED}")) if folder.is_dir() else []:
        run_id = path.name[:-len(UNENDED)]
        try:
            status = path.read_text().strip()
            client = mlflow.MlflowClient()
            if client.get_run(run_id).info.status == "RUNNING":
                held = run_id in _CLAIMS
                try:
                    claim = claim_run(run_id)
                except ValueError:
                    continue   # a live job writes it (a resume): it ends the run itself
                try:
                    client.set_terminated(run_id, status)
                finally:
                    if not held:
                        claim.release()
                ended.append(run_id)
                (log or _stderr)(f"MLflow: run {run_id} marked {status}, as its job could not when it ended")
            path.unlink()
        except Exception:
            continue   # the store still refuses: next time
    return ended


def assert_not_live(run_id: str) -> None:
    """Refuse to reopen a run that a live driver is writing: RUNNING and, when its driver ran on this host,
    that process is alive; on another host, its heartbeat is fresh (under HEARTBEAT_STALE_S)."""
    setup()
    import mlflow
    from mlflow.exceptions import MlflowException

    try:
        run = mlflow.MlflowClient().get_run(run_id)
    except MlflowException:
        return  # resume_checkpoint names a missing run
    if run.info.status != "RUNNING":
        return
    tags = run.data.tags
    age = time.time() - float(tags.get("jsonwalker.heartbeat", 0) or 0)
    driver = tags.get("jsonwalker.driver", "")
    host, _, pid = driver.rpartition(":")
    if host == socket.gethostname() and pid.isdigit():
        live = int(pid) != os.getpid() and _alive(int(pid)) and age < 3600
    else:
        live = bool(driver) and age < HEARTBEAT_STALE_S
    if live:
        raise ValueError(f"run {run_id} is being written by a live job ({driver}, heartbeat {age:.0f} s ago): "
                         "stop it first (Ctrl-C, `kill PID` or `ray job stop`), then resume")


class RunClaim:
    """This process's exclusive claim on one run: an open lock file held with `flock` (see `claim_run`)."""

    def __init__(self, run_id: str, path: Path | None, fd: int | None):
        self.run_id, self.path, self._fd = run_id, path, fd

    def release(self) -> None:
        _CLAIMS.pop(self.run_id, None)
        if self._fd is not None:
            os.close(self._fd)   # closing drops the flock; the file stays (unlinking it would race a claimer)
            self._fd = None


_CLAIMS: dict[str, RunClaim] = {}


def claims_folder(run_id: str) -> Path | None:
    """Where the lock files of a store's runs live: beside a SQLite store's file, or in a local artifact root;
    None for a tracking server whose artifacts this host cannot see as files."""
    import mlflow

    uri = mlflow.get_tracking_uri()
    if uri.startswith("sqlite:///"):
        return Path(os.path.abspath(uri[len("sqlite:///"):].split("?")[0])).parent / ".jsonwalker-claims"
    try:
        artifacts = mlflow.MlflowClient().get_run(run_id).info.artifact_uri
    except Exception:
        return None
    if artifacts.startswith("file://"):
        artifacts = artifacts[len("file://"):]
    if "://" in artifacts or ":" in artifacts.split("/")[0]:
        return None
    return Path(artifacts).parent.parent / ".jsonwalker-claims"   # .../EXPERIMENT/RUN/artifacts -> the root


def claim_run(run_id: str) -> RunClaim:
    """Claim `run_id` for this process (idempotent); ValueError naming the holder if another process has it.

    The claim is an exclusive, non-blocking `flock` on `<claims folder>/RUN_ID.lock`, which records the
    holder's host:pid. The kernel takes the lock atomically (of two `--resume RUN` started at once exactly
    one wins) and drops it when the holder exits however it ends (SIGKILL included), so a claim is never
    stale on its host. Across hosts that share a SQLite store or artifact root on a network file system, the
    lock is as good as that file system's (NFSv4 and Linux's NFSv3 client with lockd make flock a lock on
    the server; a file system without locking makes it per host). A tracking server whose artifacts are not
    files here gives no folder to lock in: there only the heartbeat check of `assert_not_live` applies,
    which is not atomic (two resumes started within seconds of each other can both pass it).
    """
    import fcntl

    held = _CLAIMS.get(run_id)
    if held is not None:
        return held
    folder = claims_folder(run_id)
    if folder is None:
        claim = RunClaim(run_id, None, None)
        _CLAIMS[run_id] = claim
        return claim
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{run_id}.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "another process (starting)"
        os.close(fd)
        raise ValueError(f"run {run_id} is being written by a live job ({holder}; claim {path}): stop it first "
                         "(Ctrl-C, `kill PID` or `ray job stop`), then resume") from None
    except BaseException:
        os.close(fd)
        raise
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{socket.gethostname()}:{os.getpid()} since {time.strftime('%Y-%m-%d %H:%M:%S')}\n".encode(), 0)
    claim = RunClaim(run_id, path, fd)
    _CLAIMS[run_id] = claim
    return claim


def release_run(run_id: str) -> None:
    """Give up this process's claim on `run_id`, if it holds one."""
    claim = _CLAIMS.get(run_id)
    if claim is not None:
        claim.release()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def ui_url(experiment_id: str, run_id: str) -> str:
    """Where the run opens in the MLflow UI, in its model-training mode (MLflow 3.18 starts in GenAI mode):
    on the tracking server for an http(s) store, else on `mlflow ui`'s default address."""
    import mlflow

    uri = mlflow.get_tracking_uri()
    base = uri.rstrip("/") if uri.startswith(("http://", "https://")) else "http://127.0.0.1:5000"
    return f"{base}/#/experiments/{experiment_id}/runs/{run_id}?workflowType=machine_learning"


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
    run = str(ckpt.get("run_id") or "")
    lineage = [str(r) for r in ckpt.get("lineage") or ([run] if run else [])]
    predecessor = {"run": run, "lineage": lineage, "file": str(path), "step": int(ckpt["step"])}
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
