"""Security (issue 10, section 5): the embedded Ray listens on loopback only, and deploy/ keeps the dashboard,
MLflow and the images private.

The socket tests read /proc: the TCP sockets in LISTEN state (/proc/net/tcp, /proc/net/tcp6) that belong,
by socket inode (/proc/PID/fd), to the processes of the Ray we start here: the descendants of the process
that started it (GCS, raylet, dashboard and runtime-env agents, workers) and that process itself (the
driver's core worker). Other Ray instances on the machine are other process trees and never looked at."""

import ipaddress
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"

needs_proc = pytest.mark.skipif(not Path("/proc/net/tcp").exists() or not Path("/proc/self/fd").exists(),
                                reason="needs Linux /proc (net/tcp, PID/fd)")


# --- listening sockets of a process tree, from /proc -----------------------------------------------------

def _listening() -> dict[int, tuple[str, int]]:
    """{socket inode: (local address, port)} of every TCP socket in LISTEN state (st 0A)."""
    out = {}
    for family, path in ((socket.AF_INET, "/proc/net/tcp"), (socket.AF_INET6, "/proc/net/tcp6")):
        try:
            lines = Path(path).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) < 10 or f[3] != "0A":
                continue
            host, port = f[1].split(":")
            raw = bytes.fromhex(host)   # 32-bit words in host byte order (little-endian here)
            raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4)) if sys.byteorder == "little" else raw
            out[int(f[9])] = (socket.inet_ntop(family, raw), int(port, 16))
    return out


def _start_time(pid: int) -> int | None:
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    except (OSError, IndexError, ValueError):
        return None


def _tree(root: int) -> list[int]:
    """`root` and all its descendants, from the parent pids in /proc/*/stat."""
    children: dict[int, list[int]] = {}
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                ppid = int((p / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(p.name))
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo.extend(children.get(pid, []))
    return out


def _name(pid: int) -> str:
    """A short name: 'gcs_server', 'raylet', 'ray::DashboardAgent', 'ray::IDLE', 'python' ..."""
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    first = argv[0].decode(errors="replace")
    return first.strip() if first.startswith("ray::") else os.path.basename(first.split()[0] if first else "?")


def _sockets_of(root: int) -> list[tuple[int, str, str, int]]:
    """(pid, name, address, port) of each listening TCP socket held by `root` or a descendant."""
    listening, found = _listening(), set()
    for pid in _tree(root):
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            m = re.fullmatch(r"socket:\[(\d+)\]", target)
            if m and int(m.group(1)) in listening:
                found.add((pid, _name(pid), *listening[int(m.group(1))]))
    return sorted(found)


def _loopback(address: str) -> bool:
    ip = ipaddress.ip_address(address)
    mapped = getattr(ip, "ipv4_mapped", None)          # ::ffff:127.0.0.1, a v6 socket bound to v4 loopback
    return ip.is_loopback or bool(mapped and mapped.is_loopback)


def _wait_for_sockets(root: int, want: set[str], timeout: float = 20.0) -> list[tuple[int, str, str, int]]:
    """The tree's listening sockets once every process kind in `want` listens (or at the timeout)."""
    end = time.monotonic() + timeout
    while True:
        socks = _sockets_of(root)
        seen = {name for _, name, _, _ in socks}
        if want <= seen or time.monotonic() > end:
            return socks
        time.sleep(0.5)


def _show(socks) -> str:
    return "\n".join(f"  pid {pid:>7} {name:<22} {addr}:{port}" for pid, name, addr, port in socks)


RAY_PARTS = {"gcs_server", "raylet", "ray::DashboardAgent", "ray::RuntimeEnvAgent"}

JOB = """
import os, sys
os.environ.pop("RAY_ADDRESS", None)
from jsonwalker.service.cluster import connect_ray
import ray
assert connect_ray()
@ray.remote
class A:
    def pid(self):
        return os.getpid()
a = A.remote()
ray.get(a.pid.remote())
print("READY", ray.get_runtime_context().gcs_address, flush=True)
sys.stdin.readline()
ray.shutdown()
"""


@needs_proc
def test_embedded_ray_is_its_own_and_listens_on_loopback_only(tmp_path):
    """A job's embedded Ray (service.cluster.connect_ray, no RAY_ADDRESS), started beside a record of another
    cluster, is one of its own that listens on loopback only (one job, as starting Ray takes seconds):

    - its own (`address="local"`): a record of another cluster on the machine (Ray's `ray_current_cluster`
      file, written by every `ray start`; here a stale one naming a dead port) is not joined. Before, ray.init
      found it and refused the job's num_cpus ("When connecting to an existing cluster, num_cpus and num_gpus
      must not be provided"). The record lives in a temp dir of this test's own (RAY_TMPDIR), so no other Ray
      on the machine sees it.
    - loopback only: every TCP socket its processes listen on is bound to 127.0.0.1 / ::1, none to
      0.0.0.0 / :: or the machine's address."""
    import shutil
    import tempfile

    temp = Path(tempfile.mkdtemp(prefix="rs", dir="/tmp"))  # short: Ray's socket paths must fit 107 bytes
    (temp / "ray").mkdir()
    (temp / "ray" / "ray_current_cluster").write_text("127.0.0.1:1\n")
    proc, line = _start_job(tmp_path, RAY_TMPDIR=str(temp))
    try:
        assert line.split()[1] != "127.0.0.1:1"
        socks = _wait_for_sockets(proc.pid, RAY_PARTS)
        print(f"GCS {line.split()[1]}; listening sockets of the job's Ray:\n{_show(socks)}")
        names = {name for _, name, _, _ in socks}
        assert {"gcs_server", "raylet"} <= names, f"GCS and raylet not found listening:\n{_show(socks)}"
        assert any(pid == proc.pid for pid, *_ in socks), "the driver's core worker is not listening"
        public = [s for s in socks if not _loopback(s[2])]
        assert not public, f"listening beyond loopback:\n{_show(public)}"
        assert _loopback(line.split()[1].rsplit(":", 1)[0].strip("[]"))       # the GCS address jobs are told
    finally:
        _stop_job(proc)
        shutil.rmtree(temp, ignore_errors=True)


def _start_job(tmp_path: Path, **env_extra: str) -> tuple[subprocess.Popen, str]:
    """Start the JOB program (an embedded Ray, no RAY_ADDRESS); the process and its READY line (asserted)."""
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")}
    env.update(RAY_USAGE_STATS_ENABLED="0", PYTHONUNBUFFERED="1", **env_extra)
    with open(tmp_path / "job.log", "w") as log:
        proc = subprocess.Popen([sys.executable, "-c", JOB], cwd=ROOT, env=env, stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, stderr=log, text=True)
    ready, _, _ = select.select([proc.stdout], [], [], 120)
    line = proc.stdout.readline() if ready else ""
    if not line.startswith("READY"):
        _stop_job(proc)
    assert line.startswith("READY"), f"the job did not start Ray:\n{(tmp_path / 'job.log').read_text()[-4000:]}"
    return proc, line


def _stop_job(proc: subprocess.Popen) -> None:
    """End the JOB program (a line on its stdin) and kill what it started that ray.shutdown() left behind."""
    started = {pid: _start_time(pid) for pid in _tree(proc.pid)}
    try:
        proc.communicate("\n", timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    for pid, start in started.items():    # what this test started and ray.shutdown() left behind
        if pid != proc.pid and start is not None and _start_time(pid) == start:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass


@needs_proc
def test_the_tests_ray_listens_on_loopback_only(ray_session):
    """The session's Ray (tests/conftest.py ray_session), started in this process, listens on loopback only."""
    socks = _wait_for_sockets(os.getpid(), RAY_PARTS)
    print(f"GCS {ray_session}; listening sockets of this test process's Ray:\n{_show(socks)}")
    assert {"gcs_server", "raylet"} <= {name for _, name, _, _ in socks}, _show(socks)
    public = [s for s in socks if not _loopback(s[2])]
    assert not public, f"listening beyond loopback:\n{_show(public)}"


def test_a_driver_joins_the_loopback_ray_by_its_address(ray_session):
    """A second driver (what test_service_faults starts: RAY_ADDRESS=<the session's GCS>) still joins it."""
    code = ("from service.cluster import connect_ray; import ray; connect_ray(); "
            "print('NODES', len(ray.nodes()), ray.get(ray.put(7)))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=dict(os.environ, RAY_ADDRESS=ray_session),
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "NODES 1 7" in out.stdout, (out.stdout + out.stderr)[-4000:]


@pytest.mark.skipif(os.environ.get("RAY_AUTH_MODE", "").lower() == "disabled", reason="RAY_AUTH_MODE=disabled")
def test_a_driver_with_the_wrong_token_is_refused(ray_session):
    """Ray 2.61 authenticates its control plane with a token by default (~/.ray/auth_token for a local
    Ray); a driver that brings another token cannot join, even from this machine."""
    code = "import ray; ray.init(); print('JOINED')"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, RAY_ADDRESS=ray_session, RAY_AUTH_TOKEN="0" * 64))
    assert out.returncode != 0 and "JOINED" not in out.stdout, out.stdout[-2000:]
    assert "AuthenticationError" in out.stderr or "InvalidAuthToken" in out.stderr, out.stderr[-3000:]


# --- deploy/ ---------------------------------------------------------------------------------------------

REGISTRY = "${REGISTRY}/"
ALL_INTERFACES = ("0.0.0.0", "::", "[::]")


def _docs(name: str) -> list[dict]:
    return [d for d in yaml.safe_load_all((DEPLOY / name).read_text()) if d is not None]


def _walk(node, path=()):
    """(path, value) of every scalar in a YAML document."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _walk(v, path + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _walk(v, path + (i,))
    else:
        yield path, node


def _images(doc) -> list[tuple[tuple, str]]:
    return [(p, v) for p, v in _walk(doc)
            if p and p[-1] in ("image", "head_image", "worker_image") and isinstance(v, str)]


def test_every_deploy_yaml_parses():
    files = sorted(DEPLOY.glob("*.yaml"))
    assert {f.name for f in files} >= {"ray-cluster.yaml", "rayjob.yaml", "mlflow.yaml"}
    for f in files:
        assert _docs(f.name), f"{f.name}: no documents"


def test_ray_up_config_passes_rays_cluster_schema():
    from ray.autoscaler._private.util import prepare_config, validate_config

    (cfg,) = _docs("ray-cluster.yaml")
    validate_config(prepare_config(cfg))            # what `ray up` checks before it starts anything


def test_ray_up_config_keeps_dashboard_and_mlflow_on_loopback():
    (cfg,) = _docs("ray-cluster.yaml")
    text = (DEPLOY / "ray-cluster.yaml").read_text().replace("\\\n", " ")   # commented commands, joined
    head = " ".join(str(c) for c in cfg["head_start_ray_commands"]).replace("--dashboard-host ", "--dashboard-host=")
    assert "--dashboard-host=127.0.0.1" in head
    for host in ALL_INTERFACES:                     # in the commands and in the commented how-to alike
        assert not re.search(rf"--dashboard-host[ =]{re.escape(host)}(\s|$)", text), host
        assert not re.search(rf"mlflow (server|ui)[^\n]*--host[ =]{re.escape(host)}(\s|$)", text), host
    assert re.search(r"mlflow server[^\n]*--host[ =]127\.0\.0\.1", text), "MLflow on the head binds 127.0.0.1"
    assert "ray dashboard" in text and "ssh -L" in text    # how to reach them instead


def test_ray_up_config_gives_the_gpu_flag_and_cuda_image_only_to_the_gpu_node():
    (cfg,) = _docs("ray-cluster.yaml")
    docker = cfg["docker"]
    shared = [str(o) for key in ("run_options", "head_run_options", "worker_run_options") for o in docker.get(key, [])]
    assert not any("--gpus" in o or "nvidia" in o for o in shared), "GPU flags in options every node gets"
    assert not str(docker.get("image", "")).endswith("-gpu")
    types = cfg["available_node_types"]
    gpu_types = {n for n, t in types.items() if t.get("resources", {}).get("GPU", 0) > 0}
    assert gpu_types, "a GPU node type for the learner"
    for name, t in types.items():
        opts = [str(o) for o in t.get("docker", {}).get("worker_run_options", [])]
        image = t.get("docker", {}).get("worker_image", docker.get("worker_image", docker["image"]))
        if name in gpu_types:
            assert "--gpus all" in opts and image.endswith("-gpu"), name
        else:
            assert not any("--gpus" in o for o in opts) and not image.endswith("-gpu"), name


def test_images_carry_the_registry_prefix():
    found = []
    for f in ("ray-cluster.yaml", "rayjob.yaml", "mlflow.yaml"):
        for doc in _docs(f):
            found += [(f, p, v) for p, v in _images(doc)]
    assert len(found) >= 6
    bad = [(f, p, v) for f, p, v in found if not v.startswith(REGISTRY + "jsonwalker:")]
    assert not bad, bad
    dockerfile = (DEPLOY / "Dockerfile").read_text()
    assert "-t ${REGISTRY}/jsonwalker:0.1.0 " in dockerfile and "-t ${REGISTRY}/jsonwalker:0.1.0-gpu " in dockerfile
    assert re.search(r"^ARG BASE=docker\.io/rayproject/ray:", dockerfile, re.M), "the base image names its registry"


def test_rayjob_gives_the_gpu_group_the_cuda_image_and_cpu_groups_not():
    (job,) = [d for d in _docs("rayjob.yaml") if d["kind"] == "RayJob"]
    spec = job["spec"]["rayClusterSpec"]
    head = spec["headGroupSpec"]["template"]["spec"]["containers"][0]
    assert not head["image"].endswith("-gpu") and "nvidia.com/gpu" not in str(head.get("resources"))
    for group in spec["workerGroupSpecs"]:
        c = group["template"]["spec"]["containers"][0]
        gpu = "nvidia.com/gpu" in str(c.get("resources"))
        assert c["image"].endswith("-gpu") == gpu, group["groupName"]


def _labels_match(selector: dict, labels: dict) -> bool:
    return all(labels.get(k) == v for k, v in selector.get("matchLabels", {}).items())


def test_network_policies_limit_the_ray_head_and_mlflow_to_the_jobs_pods():
    rayjob, mlflow_docs = _docs("rayjob.yaml"), _docs("mlflow.yaml")
    policies = [d for d in rayjob + mlflow_docs if d["kind"] == "NetworkPolicy"]
    assert policies, "no NetworkPolicy"
    for p in policies:
        assert p["apiVersion"] == "networking.k8s.io/v1" and "Ingress" in p["spec"]["policyTypes"]
        for rule in p["spec"]["ingress"]:
            assert rule.get("from"), f"{p['metadata']['name']}: an ingress rule open to every source"
            for peer in rule["from"]:
                assert "ipBlock" not in peer, f"{p['metadata']['name']}: ipBlock peer"
                assert peer.get("podSelector", {}).get("matchLabels"), f"{p['metadata']['name']}: peer selects all pods"

    (job,) = [d for d in rayjob if d["kind"] == "RayJob"]
    spec = job["spec"]
    head_labels = spec["rayClusterSpec"]["headGroupSpec"]["template"]["metadata"]["labels"]
    worker_labels = [g["template"]["metadata"]["labels"] for g in spec["rayClusterSpec"]["workerGroupSpecs"]]
    submitter_labels = spec["submitterPodTemplate"]["metadata"]["labels"]

    def policy_for(labels):
        return [p for p in policies if _labels_match(p["spec"]["podSelector"], labels)]

    def admitted(p, labels, port):
        return any(any(_labels_match(peer.get("podSelector", {}), labels) for peer in rule["from"])
                   and (not rule.get("ports") or any(x["port"] == port for x in rule["ports"]))
                   for rule in p["spec"]["ingress"])

    (ray_policy,) = policy_for(head_labels)
    assert all(policy_for(w) == [ray_policy] for w in worker_labels)
    for port in (6379, 8265, 10001):                 # GCS, dashboard (job submission), Ray client
        assert admitted(ray_policy, worker_labels[0], port)
        assert not admitted(ray_policy, {"app": "something-else"}, port)
    assert admitted(ray_policy, submitter_labels, 8265) and not admitted(ray_policy, submitter_labels, 6379)

    (mlflow_dep,) = [d for d in mlflow_docs if d["kind"] == "Deployment"]
    (mlflow_policy,) = policy_for(mlflow_dep["spec"]["template"]["metadata"]["labels"])
    assert admitted(mlflow_policy, head_labels, 5000)         # the driver runs on the head
    assert not admitted(mlflow_policy, {"app": "something-else"}, 5000)


def test_mlflow_deployment_recreates_and_can_write_its_volume():
    (dep,) = [d for d in _docs("mlflow.yaml") if d["kind"] == "Deployment"]
    assert dep["spec"]["replicas"] == 1 and dep["spec"]["strategy"] == {"type": "Recreate"}
    pod = dep["spec"]["template"]["spec"]
    sc = pod["securityContext"]
    assert sc["fsGroup"] == 100 and sc["runAsUser"] == 1000 and sc["runAsNonRoot"] is True  # rayproject: ray 1000:100
    c = pod["containers"][0]
    assert c["securityContext"]["allowPrivilegeEscalation"] is False
    assert "/data" in {m["mountPath"] for m in c["volumeMounts"]}
