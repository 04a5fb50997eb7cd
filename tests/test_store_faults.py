"""An MLflow store that breaks is reported at once, in one line naming its path and the cause (issue 36): a
garbage file, a read-only one, one locked by another writer, a half-migrated one (a schema migration that
stopped part-way, e.g. on a full disk). Real SQLite files and MLflow's real schema."""

import shutil
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from jsonwalker.learner.mlflow_store import check_sqlite_store

ROOT = Path(__file__).resolve().parents[1]


def _jsonwalker(argv, cwd, store):
    import os

    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "JSONWALKER_DEBUG")}
    env.update(MLFLOW_TRACKING_URI=f"sqlite:///{store}", MLFLOW_DISABLE_TELEMETRY="true",
               PYTHONPATH=str(ROOT))
    t0 = time.monotonic()
    run = subprocess.run([sys.executable, "-m", "jsonwalker.service.cli", *argv], capture_output=True, text=True, cwd=cwd,
                         env=env, timeout=300)
    return run, time.monotonic() - t0


def test_a_garbage_store_is_one_line_at_once(tmp_path):
    """Before: 40 s of retries (each a line on stderr), then MLflow's own message."""
    store = tmp_path / "mlflow.db"
    store.write_bytes(b"\x00garbage\xff" * 4000)
    (tmp_path / "x.yaml").write_text("train:\n  total_steps: 64\n")
    run, seconds = _jsonwalker(["train", "--serial", "--config", "x.yaml"], tmp_path, store)
    assert run.returncode == 2 and run.stderr.count("\n") == 1, run.stderr
    assert run.stderr.startswith(f"jsonwalker: error: MLflow store {store}: not an SQLite database")
    assert seconds < 60   # no retries (each is a line on stderr, above); a CLI start on a loaded machine: 5-40 s
    assert store.read_bytes() == b"\x00garbage\xff" * 4000


def test_a_half_migrated_store_says_so(tmp_path, new_store):
    """A store whose recorded schema version lags the columns a later migration adds: MLflow re-runs that
    migration into 'duplicate column name' on every job, and no message mentioned why."""
    new_store(tmp_path)
    store = tmp_path / "mlflow.db"
    with sqlite3.connect(store) as db:
        db.execute("UPDATE alembic_version SET version_num = '451aebb31d03'")   # as if stopped after it
    db.close()
    with pytest.raises(ValueError, match=rf"MLflow store {store}: half-migrated \(schema version 451aebb31d03, but "
                                         r"column \w+\.\w+ of a later migration is there already"):
        check_sqlite_store(str(store))
    (tmp_path / "x.yaml").write_text("train:\n  total_steps: 64\n")
    run, _ = _jsonwalker(["train", "--serial", "--config", "x.yaml"], tmp_path, store)
    assert run.returncode == 2 and "half-migrated" in run.stderr and run.stderr.count("\n") == 1, run.stderr


def test_a_read_only_or_locked_store_is_named_with_its_cause(tmp_path, new_store):
    new_store(tmp_path)
    store = tmp_path / "mlflow.db"
    holder = sqlite3.connect(store, isolation_level=None)
    holder.execute("BEGIN IMMEDIATE")                 # another writer holds the lock
    try:
        t0 = time.monotonic()
        with pytest.raises(ValueError, match=rf"MLflow store {store}: locked by another process for 1 s"):
            check_sqlite_store(str(store), lock_wait_s=1.0)
        assert time.monotonic() - t0 < 10
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    check_sqlite_store(str(store))                    # free again: fine
    if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", str(store)]).returncode != 0:
        pytest.skip("no chattr +i here (a read-only file even for root)")
    try:
        with pytest.raises(ValueError, match=rf"MLflow store {store}: read-only"):
            check_sqlite_store(str(store))
    finally:
        subprocess.run(["chattr", "-i", str(store)], check=True)


def test_a_torn_or_unfinished_logged_model_is_never_offered_as_a_model(mlflow_store, tiny_job, tmp_path):
    """A disk that fills during log_model leaves the LoggedModel PENDING with a torn file: it was resolved and
    scored like any model. Now a models:/ URI to a model that is not READY, or whose checkpoint.pt is not the
    file logged (its SHA-256 in the model's metadata), is one line naming the URI."""
    from mlflow.entities import LoggedModelStatus

    from jsonwalker.learner.checkpoint import resolve_checkpoint
    from jsonwalker.learner.config import load_config
    from jsonwalker.learner.serial import train_serial

    cfg = load_config(ROOT / "configs" / "smoke.yaml", tiny_job + ["train.total_steps=256"])
    result = train_serial(cfg, log=lambda m: None)
    uri = f"models:/{result.final_model_id}"
    assert resolve_checkpoint(uri)["step"] == result.env_steps          # intact: loads
    (stored,) = [p for p in (tmp_path / "mlruns").rglob("checkpoint.pt") if result.final_model_id in str(p)]
    data = bytearray(stored.read_bytes())
    data[len(data) // 2] ^= 0xFF                                          # one byte of the weights changed
    stored.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=rf"{uri}: its checkpoint\.pt is not the file logged \(SHA-256 differs"):
        resolve_checkpoint(uri)
    with sqlite3.connect(tmp_path / "mlflow.db") as db:                  # as a log cut short leaves it
        db.execute("UPDATE logged_models SET status = ? WHERE model_id = ?",
                   (LoggedModelStatus.PENDING.to_int(), result.final_model_id))
    db.close()
    with pytest.raises(ValueError, match=rf"{uri}: logged model {result.final_model_id} is PENDING, not READY"):
        resolve_checkpoint(uri)


def test_an_end_status_the_store_refused_is_recorded_when_it_answers(mlflow_store, tmp_path):
    """A store that refuses the run's end (here: files that refuse writes, as on a full disk) left the run
    RUNNING for ever. Now the status is kept beside the store and the next command on it sets it."""
    import mlflow

    from jsonwalker.learner import run_claims, tracking
    from jsonwalker.learner.config import load_config

    tracker = tracking.Tracker.start(load_config(None, ["tracking.experiment=unended"]), log=lambda m: None)
    # the database and its write-ahead log refuse writes; not the -shm index, which SQLite maps into memory
    # (a write fault on a mapped immutable page is SIGBUS, which would end the test process, not the write)
    files = [str(p) for p in tmp_path.glob("mlflow.db*") if not p.name.endswith("-shm")]
    if shutil.which("chattr") is None or subprocess.run(["chattr", "+i", *files]).returncode != 0:
        pytest.skip("no chattr +i here (files that refuse writes even for root, as a full disk does)")
    try:
        assert tracker.end("FAILED") is False                       # the store refuses every write
    finally:
        subprocess.run(["chattr", "-i", *files], check=True)
    client = mlflow.MlflowClient()
    assert client.get_run(tracker.run_id).info.status == "RUNNING"
    assert (tmp_path / ".jsonwalker-claims" / f"{tracker.run_id}.unended").read_text() == "FAILED"
    run_claims._UNENDED_DONE.clear()                                   # as in the next jsonwalker command
    assert run_claims.finish_unended(log=lambda m: None) == [tracker.run_id]
    assert client.get_run(tracker.run_id).info.status == "FAILED"
    assert not (tmp_path / ".jsonwalker-claims" / f"{tracker.run_id}.unended").exists()
