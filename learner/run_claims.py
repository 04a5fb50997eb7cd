"""Who writes a run: one live job at a time, and the end status a store refused kept until it can be set.

    claim = claim_run(run_id)          # an exclusive flock beside the store; ValueError naming the holder
    assert_not_live(run_id)            # a RUNNING run whose driver is alive (or heartbeats) is refused
    release_run(run_id)                # at the run's end
    finish_unended()                   # (from mlflow_store.setup) end the runs whose job could not

A live job heartbeats (`jsonwalker.driver`, `jsonwalker.heartbeat` tags every HEARTBEAT_S, learner.tracking)
and `--resume` refuses a run that another live driver is writing; the claim on a run is atomic (`claim_run`:
a lock file beside the store, held with flock from the resume's first read to the run's end).
"""

from __future__ import annotations

import os
import socket
import time
from pathlib import Path
from typing import Callable

from jsonwalker.learner.mlflow_store import log_stderr, setup

HEARTBEAT_S = 30.0           # a live job's heartbeat period
HEARTBEAT_STALE_S = 120.0    # a RUNNING run with an older heartbeat has no live driver


UNENDED = ".unended"   # <claims folder>/RUN_ID.unended: the end status a store refused (a full disk, a lock)


def record_unended(run_id: str, status: str) -> Path | None:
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
                (log or log_stderr)(f"MLflow: run {run_id} marked {status}, as its job could not when it ended")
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
