"""A smaller body grid (env.grid_cells): n x n cells of the paper's size round the Hull. For a body that stays
inside it, the grid is the paper grid's centre n x n, bit for bit, and the motor cells shift with it; a config
with it trains, checkpoints, evaluates and renders at that size; bad values are errors that name the key."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from jsonwalker.bodies.walker import JSONWalker
from jsonwalker.learner.config import ConfigError, config_from_dict, load_config, to_dict
from jsonwalker.learner.envs import EnvSizes, grid_spec, model_spec, resolve_bodies

torch.set_num_threads(1)


def _bits(a):
    return np.ascontiguousarray(a).view(np.uint32)


@pytest.mark.parametrize("body", ["bipedal", "paper-bipedal:test"])
def test_a_small_grid_is_the_centre_of_the_paper_grid(body):
    small_spec = grid_spec(load_config(None, ["env.obs_mode=grid", "env.grid_cells=12"]).env)
    assert small_spec.shape == (20, 12, 12) and small_spec.motor_shape == (2, 11, 11)
    assert small_spec.cell == grid_spec(load_config(None, ["env.obs_mode=grid"]).env).cell
    chosen = resolve_bodies(body)[-1]  # the test split's last: 11 hull segments, the widest
    full, small = JSONWalker(body=chosen, obs_mode="grid"), JSONWalker(body=chosen, obs_mode="grid", grid=small_spec)
    rng = np.random.default_rng(0)
    a, _ = full.reset(seed=3)
    b, _ = small.reset(seed=3)
    compared = 0
    for _ in range(150):
        g = a["body_grid"]
        outside = g.copy()
        outside[:, 6:18, 6:18] = 0
        if not outside.any():  # the body within the centre 12 x 12 (it is, unless it fell over badly)
            np.testing.assert_array_equal(_bits(b["body_grid"]), _bits(g[:, 6:18, 6:18]))
            m = a["motor_mask"] > 0
            np.testing.assert_array_equal(b["motor_cells"][m], a["motor_cells"][m] - np.array([0, 6, 6]))
            compared += 1
        action = rng.uniform(-1, 1, full.action_space.shape).astype(np.float32)
        a, _, term, trunc, _ = full.step(action)
        b, _, term_b, trunc_b, _ = small.step(action)
        assert (term, trunc) == (term_b, trunc_b)
        if term or trunc:
            break
    assert compared >= 20


def test_bad_grid_cells_are_errors_naming_the_key():
    with pytest.raises(ConfigError, match="grid_cells"):
        load_config(None, ["env.grid_cells=12"])  # obs_mode flat: no grid
    with pytest.raises(ConfigError, match="grid_cells"):
        load_config(None, ["env.obs_mode=grid", "env.grid_cells=2"])
    with pytest.raises(ConfigError, match="grid_cells"):
        load_config(None, ["env.obs_mode=grid", "env.grid_cells=true"])


def test_a_small_grid_config_trains_checkpoints_evaluates_and_renders():
    from jsonwalker.learner.checkpoint import policy_from_checkpoint
    from jsonwalker.learner.evaluate import evaluate, evaluation_pairs
    from jsonwalker.learner.learner import Learner
    from jsonwalker.learner.observations import obs_to_torch
    from jsonwalker.learner.render import record_episode
    from jsonwalker.learner.sampler import Sampler

    cfg = load_config(None, ["model.name=convlstm", "model.channels=[4, 4]", "env.obs_mode=grid",
                             "env.grid_cells=12", "env.bodies=paper-bipedal:train", "env.num_envs=2",
                             "algo.fragment_length=8", "algo.epochs=1", "algo.minibatches=1",
                             "env.max_episode_steps=20"])
    sizes = EnvSizes.of(cfg.env, resolve_bodies(cfg.env.bodies))
    assert model_spec(cfg.env, sizes).grid_shape == (20, 12, 12)
    learner = Learner(cfg, device="cpu")
    assert learner.policy.spec.motor_shape == (2, 11, 11)
    sampler = Sampler(cfg, seed=0)
    sampler.set_weights(*reversed(learner.weights()))
    frag = sampler.sample()
    dense = obs_to_torch(frag.obs, grid_shape=sampler.grid_shape)["body_grid"]
    assert dense.shape == (8, 2, 20, 12, 12) and dense.abs().sum() > 0
    assert math.isfinite(learner.update([frag])["approx_kl"])

    policy, ckpt_cfg = policy_from_checkpoint(learner.checkpoint())
    assert config_from_dict(to_dict(ckpt_cfg)).env.grid_cells == 12 and policy.spec.grid_shape == (20, 12, 12)
    result = evaluate(policy, sampler.bodies[:2], evaluation_pairs(sampler.bodies[:2], 1), max_episode_steps=5,
                      num_envs=2, obs_mode="grid")
    assert len(result.returns) == 2 and all(1 <= n <= 5 for n in result.lengths)
    frames, _ = record_episode(policy, sampler.bodies[0], max_episode_steps=3, obs_mode="grid", grid_overlay=True)
    assert len(frames) == 4
    sampler.close()
