"""Ray for a training job: join the cluster or start one, and size the job's actors to it.

    started = connect_ray()                        # RAY_ADDRESS / `ray job submit`: join; else embedded
    plan = plan_resources(cfg, ray.cluster_resources())
    plan.rollout_workers, plan.rollout_cpus, plan.learner_gpus, ...

Embedded Ray gets every CPU of the machine (`ray.init(num_cpus=os.cpu_count())`, no dashboard). The
plan reserves `service.*_cpus` per actor and one GPU for the learner when the cluster has one
(`service.learner_gpu: auto`); `service.rollout_workers: 0` fills the CPUs left. Reservations that do
not fit the cluster are scaled down together (Ray accepts fractional CPUs), so a job never waits forever
for CPUs it cannot get; the actors' torch threads stay at max(1, int(reservation)).

Embedded Ray listens on 127.0.0.1 only (`loopback_ray_init`: GCS, raylet, core workers, the agents, the
metrics port). Ray 2.61 checks a token on its control plane by default (~/.ray/auth_token), but whoever
gets past that runs code as the job, so nothing is reachable from the network at all. Ray binds to
loopback only when the node IP is loopback, and `ray.init(_node_ip_address="127.0.0.1")` alone is turned
back into the machine's address, except in Ray's single-machine mode (`RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`,
its default on macOS and Windows); drivers joining such a Ray by its address need that variable too
(tests/conftest.py sets it).

Signals: embedded Ray's servers (GCS, raylet and through it every worker) run in a session of their own
(`servers_in_own_session`), so a signal to the job's process group (`timeout`, `kill -TERM -PGID`, a
supervisor stopping its child's group) reaches only the driver, which writes its final checkpoint and then
stops Ray itself. Without it they got the SIGTERM too and the job died with no final checkpoint. Ray's
fate-sharing stays: they are killed when the driver dies (Linux PR_SET_PDEATHSIG). A stop that signals
every process of a control group (systemd's default KillMode, Slurm at a time limit) still reaches them
all: give such jobs `--max-minutes` inside the limit, or systemd `KillMode=mixed`.

Priorities: Ray runs its workers 15 nice levels below the driver (`RAY_worker_niceness`); embedded Ray
sets it to 0, so the learner and rollout actors run at the job's priority and the validation actors,
`service.validation_nice` levels below, only take the CPU training leaves. (On 2 cores, validation at
the same priority as training cut the learner to 40% of its speed.) On a cluster, start each node with
`RAY_worker_niceness=0 ray start ...` for the same.

Quiet: every wake-up of one of Ray's threads on a machine the learner fills preempts one of its threads,
and its parallel regions then wait for that one (`learner_cpu_wait_threads`). An embedded Ray on 2 cores with
3 idle actors wakes its threads ~1,900 times a second; with it up, a 2-thread ConvLSTM learner's threads
wait for a CPU 4-6% of the time against 0.5-1% with no Ray (benchmarks/learner_actor_speed.py). Embedded Ray
therefore runs without its metrics collection and event stats (nothing reads them here: no dashboard, no
Prometheus), and the alternating service's rollout actors wait blocked in `ray.get` rather than idle
(service.driver). Each variable is only a default: set it to override. Measured and left out: longer
periods for the raylet's and GCS's timers (`RAY_raylet_report_resources_period_milliseconds`, `..._check_gc_...`,
`RAY_object_manager_timer_freq_ms`, `RAY_kill_idle_workers_interval_ms`, `RAY_local_fs_monitor_interval_ms`,
`RAY_memory_monitor_refresh_ms` at 1 s, task and Ray events off) took the raylet from 175 to 107 wake-ups a
second and left the learner's wait share where it was (3.3% vs 3.7%, within noise); an idle actor's main
thread checks for signals every 10 ms (hard-coded in Ray's task loop), which costs the learner ~0.5 points of
wait share per idle actor; Ray's helper processes (GCS, dashboard, agents, log monitor) reniced to 19 left
the wait share at 4.2%. OpenMP's passive wait policy halves the update; a 10x GOMP_SPINCOUNT changes nothing
(the update already holds both cores, 1.98-1.99 CPUs).
"""

from __future__ import annotations

import contextlib
import math
import os
from dataclasses import dataclass
from typing import Iterator

import ray

from jsonwalker.learner.config import Config

ENV_DEFAULTS = {"RAY_USAGE_STATS_ENABLED": "0", "MLFLOW_DISABLE_TELEMETRY": "true"}
EMBEDDED_ENV = {
    "RAY_worker_niceness": "0",              # workers at the job's priority (Ray's default +15): see Priorities
    "RAY_enable_metrics_collection": "0",    # no dashboard, no Prometheus here: see Quiet
    "RAY_event_stats": "0",
}
LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"   # "0": single-machine Ray, node IP = loopback (Ray 2.61)


def loopback_ray_init(**kwargs):
    """`ray.init(**kwargs)` of a new local Ray whose every server listens on 127.0.0.1 only.

    Ray resolves a node IP of 127.0.0.1 to the machine's outward address unless its single-machine switch
    (`ray._private.ray_constants.ENABLE_RAY_CLUSTER`, read from RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER when ray is
    imported) is off. This sets the variable (inherited by GCS, raylet, agents and workers, and by drivers
    started from this process that join it) and the switch in this already-imported process."""
    from ray._private import ray_constants

    os.environ[LOOPBACK_ENV] = "0"
    ray_constants.ENABLE_RAY_CLUSTER = False
    return ray.init(_node_ip_address="127.0.0.1", **kwargs)


@contextlib.contextmanager
def servers_in_own_session() -> Iterator[None]:
    """Inside the block, every process Ray starts itself (`ray._private.services.ConsolePopen`, what Ray
    uses for GCS, raylet, log monitor and agents) begins a new session (`setsid`), out of the driver's
    process group; the raylet's workers inherit it. POSIX only; a no-op elsewhere (on Windows Ray already
    gives them a process group of their own)."""
    from ray._private import services

    original = services.ConsolePopen
    if os.name != "posix":
        yield
        return

    class InOwnSession(original):
        def __init__(self, *args, **kwargs):
            kwargs["start_new_session"] = True
            super().__init__(*args, **kwargs)

    services.ConsolePopen = InOwnSession
    try:
        yield
    finally:
        services.ConsolePopen = original


def connect_ray() -> bool:
    """Join the cluster of RAY_ADDRESS (set inside `ray job submit`), or start an embedded Ray sized to
    the machine, always a new one of its own (never a `ray start` head or a record of one found on the
    machine); nothing if Ray is already up in this process. True if this call started Ray."""
    for k, v in ENV_DEFAULTS.items():
        os.environ.setdefault(k, v)
    if ray.is_initialized():
        return False
    if os.environ.get("RAY_ADDRESS"):
        ray.init(log_to_driver=True)
    else:
        for k, v in EMBEDDED_ENV.items():
            os.environ.setdefault(k, v)
        with servers_in_own_session():  # a signal to the job's process group reaches the driver only
            # address="local": a Ray of its own, always. Without it ray.init joins any Ray it finds on the
            # machine (a `ray start` head, another job's, a stale record of one) and then refuses num_cpus.
            loopback_ray_init(address="local", num_cpus=os.cpu_count(), include_dashboard=False)   # 127.0.0.1 only
    return True


@dataclass
class Plan:
    """How many actors, with what reservations, on this cluster."""

    rollout_workers: int
    rollout_cpus: float
    learner_cpus: float
    learner_gpus: float
    validation_workers: int
    validation_cpus: float
    cluster_cpus: float
    scaled: float = 1.0            # reservations were multiplied by this to fit the cluster

    @property
    def cpus(self) -> float:
        return self.learner_cpus + self.rollout_workers * self.rollout_cpus + self.validation_workers * self.validation_cpus


def plan_resources(cfg: Config, resources: dict[str, float]) -> Plan:
    """Actor counts and CPU/GPU reservations from `cfg.service` and the cluster's resources. Reservations
    that do not fit are scaled down together (fractional CPUs), so the job never waits for CPUs it can't get."""
    sv = cfg.service
    cpus, gpus = float(resources.get("CPU", 1.0)), float(resources.get("GPU", 0.0))
    learner_gpus = 1.0 if sv.learner_gpu == "auto" and cfg.train.device != "cpu" and gpus >= 1 else 0.0
    val = sv.validation_workers * sv.validation_cpus
    workers = sv.rollout_workers
    if workers == 0:
        room = cpus - sv.learner_cpus - val
        workers = max(1, int(room // sv.rollout_cpus) if sv.rollout_cpus > 0 else 1)
    plan = Plan(workers, sv.rollout_cpus, sv.learner_cpus, learner_gpus, sv.validation_workers, sv.validation_cpus, cpus)
    if plan.cpus > cpus + 1e-9:
        f = cpus / plan.cpus
        plan.rollout_cpus, plan.learner_cpus, plan.validation_cpus = (
            math.floor(x * f * 100) / 100 for x in (plan.rollout_cpus, plan.learner_cpus, plan.validation_cpus))
        plan.scaled = f
    return plan
