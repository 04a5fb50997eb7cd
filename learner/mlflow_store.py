"""The MLflow store a job writes to: where it is, whether it can be written, and writes that ride out a bad
moment.

    uri = setup()                       # MLFLOW_TRACKING_URI, else sqlite:///mlflow.db here; checked, WAL on
    retry(lambda: client.log_batch(...), "logging metrics")   # backoff on transient errors, the last raised

Tracking URI: `MLFLOW_TRACKING_URI` when set, else `sqlite:///mlflow.db` in the working directory (refused inside
`ray job submit`, whose working directory is a temporary copy). SQLite stores are switched to WAL journaling, so
`mlflow ui` reading the file never locks the job out, after `check_sqlite_store` has refused, in one line naming
the file, one that is garbage, read-only, locked for 30 s or half-migrated. `setup` also ends the runs whose
own job could not set their end status (learner.run_claims.finish_unended).
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import sys
import time
from pathlib import Path
from typing import Any, Callable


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
    from jsonwalker.learner.run_claims import finish_unended

    finish_unended()
    return uri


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
            (log or log_stderr)(f"MLflow: {what} failed ({short_error(exc)}); retrying in {wait:.0f} s")
            time.sleep(wait)
            wait = min(2 * wait, 30.0)


def short_error(exc: BaseException) -> str:
    text = " ".join(str(getattr(exc, "message", exc)).split())
    return f"{type(exc).__name__}: {text[:200]}"


def log_stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
