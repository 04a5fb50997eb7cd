"""Every failure a user can cause on the command line is one stderr line, a non-zero exit, no traceback.

The cases are data, `tests/data/cli_failures.yaml` (its header says what a case holds). Each runs as a user
would run it: `python -m jsonwalker.service.cli ...` in a subprocess, in an empty temporary folder, with the MLflow
store a fresh sqlite file: for the cases that query it, a copy of the session's migrated template
(conftest's `new_store`, so no case pays for creating the tables) holding one registered model, `walker`
(no versions, no aliases).
"""

from __future__ import annotations

import base64
import os
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
CASES: list[dict[str, Any]] = yaml.safe_load((Path(__file__).parent / "data" / "cli_failures.yaml").read_text())
FIELDS = {"id", "argv", "files", "expect", "status", "no_cuda", "mlflow"}

def jsonwalker(argv: list[str], cwd: Path, store: Path, **env: str) -> subprocess.CompletedProcess:
    """Run the CLI as a user would, in `cwd`, with `store` as the MLflow tracking database."""
    full = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "JSONWALKER_DEBUG")}
    full.update(PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
                MLFLOW_TRACKING_URI=f"sqlite:///{store}", MLFLOW_DISABLE_TELEMETRY="true",
                PYGAME_HIDE_SUPPORT_PROMPT="1", SDL_VIDEODRIVER="dummy", **env)
    return subprocess.run([sys.executable, "-m", "jsonwalker.service.cli", *argv], capture_output=True, text=True, cwd=cwd,
                          env=full, timeout=300)


def prepare(case: dict[str, Any], tmp_path: Path, new_store: Callable[[Path], str]) -> tuple[Path, Path]:
    """The case's folder with its files, and its own MLflow store (made, with `walker`, if it needs one)."""
    work = tmp_path / "work"
    work.mkdir()
    for name, content in (case.get("files") or {}).items():
        path = work / name
        if name.endswith("/"):
            path.mkdir(parents=True, exist_ok=True)
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, dict):
            path.write_bytes(base64.b64decode(content["base64"]))
        else:
            path.write_bytes(str(content).encode("utf-8"))
    store = tmp_path / "mlflow.db"
    if case.get("mlflow"):
        import mlflow

        mlflow.MlflowClient(tracking_uri=new_store(tmp_path)).create_registered_model("walker")
    return work, store


def test_corpus_is_well_formed():
    ids = [c.get("id") for c in CASES]
    assert len(ids) == len(set(ids)) and all(ids), "every case needs a unique id"
    assert len(CASES) >= 25
    for case in CASES:
        assert set(case) <= FIELDS and {"id", "argv", "expect"} <= set(case), case["id"]
        assert isinstance(case["argv"], list) and all(isinstance(a, str) for a in case["argv"]), case["id"]


@pytest.mark.parametrize("case", CASES, ids=[c["id"] for c in CASES])
def test_failure_is_one_clear_line(case, tmp_path, new_store):
    work, store = prepare(case, tmp_path, new_store)
    res = jsonwalker(case["argv"], work, store, **({"CUDA_VISIBLE_DEVICES": ""} if case.get("no_cuda") else {}))
    lines = res.stderr.splitlines()
    assert res.returncode == case.get("status", 2), f"exit {res.returncode}; stderr:\n{res.stderr}"
    assert len(lines) == 1 and lines[0].strip(), f"expected one stderr line, got:\n{res.stderr}"
    line = lines[0]
    assert line.startswith("jsonwalker: error: "), line
    assert "Traceback" not in res.stderr and "Traceback" not in res.stdout
    expected = case["expect"] if isinstance(case["expect"], list) else [case["expect"]]
    for text in expected:
        assert text in line, f"{text!r} not in {line!r}"


CASE_BY_ID = {c["id"]: c for c in CASES}


@pytest.mark.parametrize("how", ["flag", "env"])
def test_debug_shows_the_traceback(how, tmp_path, new_store):
    case = CASE_BY_ID["config-duplicate-key"]
    work, store = prepare(case, tmp_path, new_store)
    if how == "flag":
        res = jsonwalker(["--debug", *case["argv"]], work, store)
    else:
        res = jsonwalker(case["argv"], work, store, JSONWALKER_DEBUG="1")
    assert res.returncode != 0
    assert "Traceback (most recent call last)" in res.stderr
    assert "ConfigError" in res.stderr and "duplicate key 'algo.lr'" in res.stderr
