"""A smoke job on a two-node local Ray cluster (ray.cluster_utils.Cluster) whose rollout node is removed
while fragments it produced wait in its object store for the learner; a fresh node takes its place.
Prints one JSON line: the job's status, steps and ledger. Run by tests/test_run_faults.py in a subprocess
(a cluster of its own, apart from the test session's Ray)."""

import json
import sys

import ray
from ray.cluster_utils import Cluster

from jsonwalker.learner.config import load_config
from jsonwalker.service.driver import Driver

config, store, *overrides = sys.argv[1:]
cluster = Cluster(initialize_head=True, head_node_args={           # the head runs no actor
    "num_cpus": 0, "_system_config": {"max_direct_call_object_size": 1024,     # fragments live in plasma
                                      "health_check_period_ms": 1000,          # the dead node noticed in 3 s,
                                      "health_check_failure_threshold": 3}})   # not Ray's default 15
nodes = [cluster.add_node(num_cpus=1) for _ in range(2)]             # 4 actors of 0.5 CPU fill both
cluster.wait_for_nodes()
ray.init(address=cluster.address)
cfg = load_config(config, overrides + ["service.learner_cpus=0.5", "service.validation_cpus=0.5",
                                       "service.rollout_cpus=0.5", "service.rollout_workers=2"])
events = {}


def lose_node(driver, metrics):
    """Remove the node without the learner (it holds 1 or 2 rollout actors) while the buffer holds one of
    their fragments, then add a fresh node for the replacements."""
    if "removed" in events:
        return
    from ray.util.state import list_actors

    where = {a.actor_id: a.node_id for a in list_actors(filters=[("state", "=", "ALIVE")])}
    learner_node = where.get(driver.learner._actor_id.hex())
    victim = next((n for n in nodes if n.node_id != learner_node), None)
    on_victim = {w.id for w in driver.fleet.workers.values() if where.get(w.handle._actor_id.hex()) == victim.node_id}
    held = [[t.worker_id, t.seq] for t, _ in driver.fleet.buffer if t.worker_id in on_victim]
    if driver.iteration >= 2 and held:
        events["removed"] = held
        events["victim_workers"] = sorted(on_victim)
        cluster.remove_node(victim, allow_graceful=False)
        cluster.add_node(num_cpus=1)


result = Driver(cfg, progress=False, on_update=lose_node).run()
ledger = result.ledger
print("RESULT " + json.dumps({
    "status": result.status, "env_steps": result.env_steps, "removed": events.get("removed"),
    "victim_workers": events.get("victim_workers"),
    "outcomes": {f"{w}:{s}": o for (w, s), o in ledger.outcomes.items()}, "steps": ledger.steps,
    "restarts": result.restarts, "run_id": result.run_id}), flush=True)
ray.shutdown()
cluster.shutdown()
