"""gymnasium.make_vec gives JSONWalker's vector env: grid observations encoded for all envs at once, the same
as a SyncVectorEnv of envs in that obs_mode."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import SyncVectorEnv

from jsonwalker import bodies  # noqa: F401  (registers jsonwalker/JSONWalker-v0)
from jsonwalker.bodies.vector import GridVectorEnv

ID = "jsonwalker/JSONWalker-v0"


def _same(a, b):
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]).view(np.uint8), np.asarray(b[k]).view(np.uint8), err_msg=k)


@pytest.mark.parametrize("mode", ["grid", "flat+grid"])
def test_make_vec_grid_modes_match_a_sync_vector_env_bit_for_bit(mode):
    kw = dict(num_envs=3, body="bipedal", obs_mode=mode, pad_obs=71, pad_action=8, max_episode_steps=60)
    fast = gym.make_vec(ID, **kw)
    slow = gym.make_vec(ID, vectorization_mode="sync", **kw)
    assert isinstance(fast, GridVectorEnv) and isinstance(slow, SyncVectorEnv)
    assert fast.single_observation_space == slow.single_observation_space
    assert fast.observation_space == slow.observation_space
    a, _ = fast.reset(seed=4)
    b, _ = slow.reset(seed=4)
    _same(a, b)
    rng = np.random.default_rng(0)
    ends = 0
    for t in range(150):
        if t == 70:  # every env switches body (bigger: the batch widens)
            a, _ = fast.reset(seed=9, options={"body": "dog"})
            b, _ = slow.reset(seed=9, options={"body": "dog"})
            _same(a, b)
        act = rng.uniform(-1, 1, (3, 8)).astype(np.float32)
        a, ra, ta, ua, _ = fast.step(act)
        b, rb, tb, ub, _ = slow.step(act)
        _same(a, b)
        assert fast.observation_space.contains(a)
        np.testing.assert_array_equal(ra, rb)
        assert (ta == tb).all() and (ua == ub).all()
        ends += int((ta | ua).sum())
    assert ends > 0  # autoreset was exercised
    fast.close()
    slow.close()


def test_flat_mode_is_a_plain_sync_vector_env_and_bad_modes_are_refused():
    env = gym.make_vec(ID, num_envs=2, body="bipedal")
    assert isinstance(env, SyncVectorEnv) and env.observation_space.shape == (2, bodies.load_body("bipedal").obs_size)
    env.close()
    with pytest.raises(ValueError, match="obs_mode must be one of"):
        gym.make_vec(ID, num_envs=2, obs_mode="gird")
