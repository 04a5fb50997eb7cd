"""`ray start --head` + `ray job submit` of the smoke job, against a cluster this test starts and stops.

The head runs as `ray start --head --block` in its own process group with its own ports and temp dir; it is
stopped by SIGTERM to that process (which shuts its node down), then anything left whose command line
names the temp dir is killed by pid. Never `ray stop`: it would stop every Ray instance on the machine."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

import mlflow
import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _free_ports(n):
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def _ours(temp: Path) -> list[int]:
    """Pids of processes whose command line names our temp dir (the head's processes)."""
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if str(temp) in (p / "cmdline").read_bytes().decode(errors="replace"):
                    pids.append(int(p.name))
            except OSError:
                pass
    return pids


@pytest.fixture
def ray_head(tmp_path):
    temp = Path(tempfile.mkdtemp(prefix="rj", dir="/tmp"))  # short: Ray's socket paths must fit 107 bytes
    gcs, dashboard, agent = _free_ports(3)
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    env.update(PATH=f"{BIN}{os.pathsep}{env.get('PATH', '')}", RAY_USAGE_STATS_ENABLED="0",
               MLFLOW_DISABLE_TELEMETRY="true")
    log = open(tmp_path / "head.log", "w")
    head = subprocess.Popen([str(BIN / "ray"), "start", "--head", f"--port={gcs}", f"--dashboard-port={dashboard}",
                             f"--dashboard-agent-listen-port={agent}", f"--temp-dir={temp}", "--num-cpus=2",
                             "--include-dashboard=true", "--block"],
                            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    address = f"http://127.0.0.1:{dashboard}"
    try:
        end = time.monotonic() + 120
        while True:
            try:
                urllib.request.urlopen(f"{address}/api/version", timeout=2).read()
                break
            except urllib.error.HTTPError:  # answering (Ray's token auth may refuse anonymous requests)
                break
            except OSError:
                if head.poll() is not None or time.monotonic() > end:
                    raise AssertionError("the Ray head did not start:\n" + (tmp_path / "head.log").read_text())
                time.sleep(1)
        yield address, env
    finally:
        head.send_signal(signal.SIGTERM)          # `ray start --block` shuts its node down on SIGTERM
        try:
            head.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)
        time.sleep(1)
        for pid in _ours(temp):
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        log.close()
        shutil.rmtree(temp, ignore_errors=True)


def test_ray_job_submit_runs_the_smoke_job(ray_head, tmp_path, new_store):
    address, env = ray_head
    uri = new_store(tmp_path)
    runtime_env = {"env_vars": {"MLFLOW_TRACKING_URI": uri}}
    out = subprocess.run([str(BIN / "ray"), "job", "submit", "--address", address, "--working-dir", str(ROOT),
                          "--runtime-env-json", json.dumps(runtime_env), "--",
                          "jsonwalker", "train", "--config", "configs/smoke.yaml",
                          "--set", "service.valid_episodes=1", "service.final_episodes=1",   # the path, not the numbers
                          "env.max_episode_steps=100", "train.total_steps=4096", "train.checkpoint_every=2",
                          "tracking.video_steps=30"],
                         env=env, cwd=tmp_path, capture_output=True, text=True, timeout=480)
    log = out.stdout + out.stderr
    assert out.returncode == 0, log[-6000:]
    assert "succeeded" in log and "Connected to Ray cluster" in log   # it joined the cluster, no embedded Ray
    assert "| model | multitask | zero-shot |" in log

    mlflow.set_tracking_uri(uri)
    client = mlflow.MlflowClient()
    (run,) = client.search_runs([client.get_experiment_by_name("smoke").experiment_id])
    assert run.info.status == "FINISHED" and run.data.params["env.bodies"] == "paper-bipedal:train"
    assert len(client.list_artifacts(run.info.run_id, "checkpoints")) >= 2
    assert "Valid/return_mean" in run.data.metrics and "final/zero-shot/solved_fraction" in run.data.metrics
    champion = client.get_model_version_by_alias("smoke", "champion")
    assert champion.source.removeprefix("models:/") == run.data.tags["jsonwalker.champion_model_id"]
    results = {f.path for f in client.list_artifacts(run.info.run_id, "results")}
    assert {"results/results.md", "results/results.csv", "results/per_body.png"} <= results
