"""The validation pool on the session's local Ray: a job submitted with pairs already evaluated (what an
interrupted final evaluation kept) queues only the others."""

from pathlib import Path

import pytest

from jsonwalker.learner.config import load_config
from jsonwalker.service.validation import ValidationPool

ROOT = Path(__file__).resolve().parents[1]


def test_a_job_with_every_pair_done_finishes_without_a_task_and_partial_ones_queue_the_rest(ray_session, tiny_job):
    import ray

    from jsonwalker.learner.learner import build_policy

    cfg = load_config(ROOT / "configs" / "smoke.yaml", tiny_job + ["service.eval_chunk=1"])
    pool = ValidationPool(cfg, size=1, cpus=0.5, chunk=1)
    try:
        weights = ray.put(build_policy(cfg).state_dict())
        spec = cfg.service.test_bodies                     # one body, 2 episodes: pairs 0 and 1
        pool.submit("all", weights, spec, 2, 7, done={0: (1.5, 10), 1: (2.5, 20)})
        assert not pool.queue and not pool.running and pool.pending == 1
        [done] = pool.poll()
        assert done.key == "all" and done.result.returns == [1.5, 2.5] and done.result.lengths == [10, 20]
        assert pool.pending == 0

        pool.submit("half", weights, spec, 2, 7, done={1: (2.5, 20)})
        assert pool.completed("half") == {1: (2.5, 20)}
        [task] = list(pool.running.values())
        assert task[1].index == [0]                        # only the pair not kept is evaluated
        [done] = pool.wait_all(timeout=120)
        assert done.result.returns[1] == 2.5 and done.result.returns[0] != 2.5 and done.result.lengths[0] > 0
        with pytest.raises(ValueError, match="pair 5 .* out of range"):
            pool.submit("bad", weights, spec, 2, 7, done={5: (0.0, 1)})
    finally:
        pool.shutdown()
