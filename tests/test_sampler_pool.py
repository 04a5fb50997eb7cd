"""The serial mode's multi-process sampler (learner.sampler_pool): W workers' envs side by side in one fragment,
the same seed giving the same fragments, worker errors raised in the parent, and a serial run on it."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest
import torch

from jsonwalker.learner.config import ConfigError, load_config
from jsonwalker.learner.learner import Learner
from jsonwalker.learner.sampler_pool import SamplerPool, shares

OVERRIDES = ["env.num_envs=3", "algo.fragment_length=16", "model.lstm=0", "env.bodies=[bipedal, dog]",
             "algo.epochs=1", "algo.minibatches=1"]


def test_shares_split_the_envs_evenly():
    assert shares(32, 2) == [16, 16] and shares(3, 2) == [2, 1] and shares(5, 5) == [1] * 5


def test_a_pool_samples_all_envs_at_once_and_repeats_with_its_seed():
    cfg = load_config(None, OVERRIDES)
    learner = Learner(cfg)
    frags = []
    for _ in range(2):
        pool = SamplerPool(cfg, seed=4, workers=2)
        try:
            pool.set_weights(*reversed(learner.weights()))
            frags.append([pool.sample(), pool.sample()])
        finally:
            pool.close()
        assert not pool.procs
    (a1, a2), (b1, b2) = frags
    assert a1.actions.shape == (16, 3, 8) and a1.env_steps == 48 and a1.obs["flat"].shape[1] == 3
    for x, y in ((a1, b1), (a2, b2)):
        np.testing.assert_array_equal(x.actions, y.actions)
        np.testing.assert_array_equal(x.obs["flat"], y.obs["flat"])
        np.testing.assert_array_equal(x.body_ids, y.body_ids)
    assert not np.array_equal(a1.obs["flat"][:, 0], a1.obs["flat"][:, 2])  # the workers' envs differ
    assert np.isfinite(learner.update(a1)["approx_kl"])


def test_a_worker_error_is_raised_with_its_traceback():
    cfg = load_config(None, OVERRIDES)
    pool = SamplerPool(cfg, seed=0, workers=2)
    try:
        with pytest.raises(RuntimeError, match="sampler worker 0 failed(.|\n)*state_dict"):
            pool.set_weights({"no_such_weight": torch.zeros(1)}, 1)  # its load_state_dict refuses it
    finally:
        pool.close()


def test_sampler_workers_is_checked_and_a_serial_run_uses_them():
    with pytest.raises(ConfigError, match="sampler_workers"):
        load_config(None, [*OVERRIDES, "train.sampler_workers=4"])  # more workers than envs
    from jsonwalker.learner.serial import train_serial

    cfg = load_config(None, [*OVERRIDES, "train.sampler_workers=2", "train.total_steps=96",
                             "train.checkpoint_every=0", "eval.every=0"])
    result = train_serial(cfg, track=False, log=lambda line: None)
    assert result.status == "FINISHED" and result.env_steps == 96 and result.iterations == 2


def test_a_worker_that_dies_is_named_with_its_signal():
    cfg = load_config(None, OVERRIDES)
    pool = SamplerPool(cfg, seed=0, workers=2)
    try:
        os.kill(pool.procs[1].pid, signal.SIGKILL)
        with pytest.raises(RuntimeError, match=rf"sampler worker 1 \(pid {pool.procs[1].pid}\) died \(killed by "
                                               r"signal SIGKILL\)"):
            pool.sample()
    finally:
        pool.close()


def test_sampling_while_learning_trains_each_later_fragment_at_lag_one_and_repeats_with_its_seed(mlflow_store):
    """`train.sample_while_learning`: the workers sample fragment k+1 during update k, with the weights before
    it; the run reaches its budget, the same seed gives the same run, and it needs more than one worker."""
    import mlflow

    from jsonwalker.learner.serial import train_serial

    with pytest.raises(ConfigError, match="train.sample_while_learning needs train.sampler_workers > 1"):
        load_config(None, [*OVERRIDES, "train.sample_while_learning=true"])
    cfg = load_config(None, [*OVERRIDES, "train.sampler_workers=2", "train.sample_while_learning=true",
                             "train.total_steps=192", "train.checkpoint_every=0", "eval.every=0"])
    client = mlflow.MlflowClient()
    runs = [train_serial(cfg, log=lambda line: None) for _ in range(2)]
    for result in runs:
        assert result.status == "FINISHED" and result.env_steps == 192 and result.iterations == 4
        lag = [m.value for m in sorted(client.get_metric_history(result.run_id, "service/policy_lag_max"),
                                       key=lambda m: m.step)]
        assert lag == [0.0, 1.0, 1.0, 1.0]
    kls = [[m.value for m in client.get_metric_history(r.run_id, "learner/approx_kl")] for r in runs]
    assert kls[0] == kls[1] and len(kls[0]) == 4
