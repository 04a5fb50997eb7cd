"""The cluster steps of docs/service.md through deploy/local-cluster.sh: `up` on a fresh HOME (Ray's auth
token generated, free ports), `ray job submit` of the smoke job, `down`, beside another Ray (the session's)
that `down` must leave running. Never `ray stop`: it would stop every Ray instance on the machine."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest

from jsonwalker.service.cluster import EMBEDDED_ENV, LOOPBACK_ENV

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SCRIPT = ROOT / "deploy" / "local-cluster.sh"


def _naming(text: str) -> list[int]:
    """Pids of the processes whose command line names text."""
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if text in (p / "cmdline").read_bytes().decode(errors="replace"):
                    pids.append(int(p.name))
            except OSError:
                pass
    return pids


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"


def _state(path: Path) -> dict[str, str]:
    """The NAME=VALUE lines of the env file `up` writes (its `export ` prefixes dropped)."""
    pairs = (line.removeprefix("export ").split("=", 1) for line in path.read_text().splitlines()
             if "=" in line and not line.startswith("#"))
    return {k: v for k, v in pairs}


def _script(command: str, env: dict[str, str], cwd: Path, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run([str(SCRIPT), command], env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def cluster(tmp_path, new_store):
    """`deploy/local-cluster.sh up` in tmp_path/cluster with a fresh HOME; yields (script env, state dir).
    Teardown: `down` again (a no-op after the test's own), then anything left naming the temp dir, by pid."""
    state, home = tmp_path / "cluster", tmp_path / "home"
    state.mkdir()
    home.mkdir()
    new_store(state)      # the server's store, its schema made already (a new store's migrations take a minute)
    drop = {"RAY_ADDRESS", "RAY_API_SERVER_ADDRESS", "MLFLOW_TRACKING_URI", LOOPBACK_ENV, *EMBEDDED_ENV}
    env = {k: v for k, v in os.environ.items() if k not in drop}   # a user's shell, not the tests' Ray settings
    env.update(HOME=str(home), JSONWALKER_CLUSTER_DIR=str(state), VENV=str(BIN.parent),
               RAY_START_ARGS="--num-cpus=2", RAY_USAGE_STATS_ENABLED="0", MLFLOW_DISABLE_TELEMETRY="true")
    up = _script("up", env, tmp_path, timeout=600)
    temp = _state(state / "env").get("JW_RAY_TEMP") if (state / "env").exists() else None
    try:
        assert up.returncode == 0, up.stdout + up.stderr
        yield env, state
    finally:
        _script("down", env, tmp_path, timeout=180)
        for pid in _naming(temp) if temp else []:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


def _listening_on(port: int) -> set[str]:
    """The local addresses (hex, as /proc/net/tcp{,6} write them) with a socket listening on port."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, hexport = local.rsplit(":", 1)
            if state == "0A" and int(hexport, 16) == port:      # 0A: LISTEN
                found.add(address)
    return found


def _argv(pid: int) -> list[str]:
    return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split("\0")


def _session_servers(gcs_address: str) -> list[int]:
    """The raylet and the GCS server of the session's Ray (the one at gcs_address)."""
    (raylet,) = [p for p in _naming(f"--gcs-address={gcs_address}") if _argv(p)[0].endswith("/raylet")]
    session = re.search(r"--session-name=(session_\S+)", " ".join(_argv(raylet))).group(1)
    gcs = [p for p in _naming(f"--session-name={session}") if _argv(p)[0].endswith("/gcs_server")]
    return [raylet, *gcs]


def test_cluster_up_submit_down_leaves_another_ray_running(ray_session, cluster, tmp_path):
    import ray

    env, state = cluster
    assert (Path(env["HOME"]) / ".ray" / "auth_token").is_file()      # `up` made the token Ray 2.61 wants
    other = _session_servers(ray_session)
    assert len(other) == 2, f"the session Ray's GCS and raylet: {other}"
    ours = _state(state / "env")
    for name in ("DASHBOARD_PORT", "MLFLOW_PORT"):        # the job API and the store: loopback only (Security)
        assert _listening_on(int(ours[name])) == {"0100007F"}, name
    job_env = {**env, "RAY_API_SERVER_ADDRESS": ours["RAY_API_SERVER_ADDRESS"]}
    runtime_env = {"env_vars": {"MLFLOW_TRACKING_URI": ours["MLFLOW_TRACKING_URI"]}}
    out = subprocess.run([str(BIN / "ray"), "job", "submit", "--working-dir", str(ROOT),
                          "--runtime-env-json", json.dumps(runtime_env), "--",
                          "jsonwalker", "train", "--config", "configs/smoke.yaml",
                          "--set", "service.valid_episodes=1", "service.final_episodes=1",   # the path, not the numbers
                          "service.multitask_bodies=[paper-bipedal:bipedal-s01-k0, paper-bipedal:bipedal-s04-k3]",
                          "service.valid_bodies=[paper-bipedal:bipedal-s03-k0]",
                          "service.test_bodies=[paper-bipedal:bipedal-s05-k0]",
                          "env.max_episode_steps=100", "train.total_steps=4096", "train.checkpoint_every=2",
                          "tracking.video_steps=30"],
                         env=job_env, cwd=tmp_path, capture_output=True, text=True, timeout=480)
    log = out.stdout + out.stderr
    assert out.returncode == 0, log[-6000:]
    assert "succeeded" in log and "Connected to Ray cluster" in log   # it joined the cluster, no embedded Ray
    assert "| model | multitask | zero-shot |" in log

    client = mlflow.MlflowClient(tracking_uri=ours["MLFLOW_TRACKING_URI"])     # through the script's server
    (run,) = client.search_runs([client.get_experiment_by_name("smoke").experiment_id])
    assert run.info.status == "FINISHED" and run.data.params["env.bodies"] == "paper-bipedal:train"
    assert len(client.list_artifacts(run.info.run_id, "checkpoints")) >= 2
    assert "Valid/return_mean" in run.data.metrics and "final/zero-shot/solved_fraction" in run.data.metrics
    champion = client.get_model_version_by_alias("smoke", "champion")
    assert champion.source.removeprefix("models:/") == run.data.tags["jsonwalker.champion_model_id"]
    results = {f.path for f in client.list_artifacts(run.info.run_id, "results")}
    assert {"results/results.md", "results/results.csv", "results/per_body.png"} <= results

    down = _script("down", env, tmp_path, timeout=180)
    assert down.returncode == 0, down.stdout + down.stderr
    time.sleep(1)
    assert not _naming(ours["JW_RAY_TEMP"]), "processes of the stopped head are left"
    assert not _alive(int(ours["JW_HEAD_PID"])) and not _alive(int(ours["JW_MLFLOW_PID"]))
    assert all(_alive(pid) for pid in other), "down stopped the other Ray"
    assert ray.get(ray.remote(lambda: 7).remote(), timeout=120) == 7
    assert not (state / "env").exists() and (state / "mlflow.db").is_file()    # the runs stay


def test_cluster_up_refuses_a_taken_port(tmp_path):
    """A second Ray on the dashboard agent's port makes every `ray job submit` fail ("No available agent to
    submit job"): `up` names the port instead, before it starts anything or makes a token."""
    import socket

    held = socket.socket()
    held.bind(("127.0.0.1", 0))
    held.listen()
    port = held.getsockname()[1]
    env = {**os.environ, "HOME": str(tmp_path / "home"), "JSONWALKER_CLUSTER_DIR": str(tmp_path / "cluster"),
           "VENV": str(BIN.parent), "AGENT_PORT": str(port)}
    try:
        up = _script("up", env, tmp_path, timeout=600)
    finally:
        held.close()
        _script("down", env, tmp_path, timeout=180)     # had it started anything
    assert up.returncode == 1
    assert f"AGENT_PORT={port} is taken" in up.stderr
    assert not (tmp_path / "cluster" / "env").exists() and not (tmp_path / "home" / ".ray").exists()


def test_the_working_dir_package_is_the_code_not_the_results(tmp_path):
    """`ray job submit --working-dir .` zips the checkout with Ray's packaging, its default excludes, .gitignore
    and .rayignore applied: the code, configs and bundled bodies go; the committed results and docs (26 and 2 MB
    of the 36 it was) and, on a Ray older than its default excludes, the git history do not."""
    import zipfile

    from ray._private import ray_constants
    from ray._private.runtime_env.packaging import create_package

    package = tmp_path / "working_dir.zip"
    create_package(str(ROOT), package, include_gitignore=True,
                   excludes=ray_constants.get_runtime_env_default_excludes())
    names = zipfile.ZipFile(package).namelist()
    tops = {n.split("/")[0] for n in names}
    assert {"configs", "bodies", "learner", "service", "pyproject.toml"} <= tops
    assert {"configs/smoke.yaml", "bodies/data/bipedal.json", "learner/data/zoo/index.json"} <= set(names)
    assert not tops & {".git", "results", "docs", ".venv", "site"}, tops & {".git", "results", "docs", ".venv", "site"}
    assert package.stat().st_size < 20e6, f"{package.stat().st_size / 1e6:.1f} MB"
