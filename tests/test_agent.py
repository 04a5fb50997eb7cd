"""jsonwalker.load_policy: a trained policy in a loop of one's own runs the episodes the evaluator runs."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import jsonwalker
from jsonwalker.learner.evaluate import evaluate


def _own_loop(agent, body: str, seed: int, steps: int) -> float:
    env = agent.make_env(body, max_episode_steps=steps)
    obs, _ = env.reset(seed=seed)
    agent.reset(env)
    ret, done = 0.0, False
    while not done:
        action = agent.act(obs)
        assert action.shape == env.action_space.shape and np.all(np.abs(action) <= 1.0)
        obs, reward, terminated, truncated, _ = env.step(action)
        ret += float(reward)
        done = terminated or truncated
    env.close()
    return ret


@pytest.mark.parametrize("model, body", [("zoo:table1-mlp", "bipedal-s11-k1"), ("zoo:table1-convlstm", "bipedal-s01-k0")])
def test_a_loop_of_ones_own_returns_what_the_evaluator_returns(model, body):
    torch.set_num_threads(1)
    agent = jsonwalker.load_policy(model)
    ours = _own_loop(agent, body, seed=7, steps=300)
    found = agent.body(body)
    theirs = evaluate(agent.policy, [found], [(0, 7)], max_episode_steps=300, num_envs=1, obs_mode=agent.obs_mode)
    assert ours == pytest.approx(theirs.returns[0], abs=1e-3)
    assert _own_loop(agent, body, seed=7, steps=300) == ours  # reset clears the memory: the same episode again


def test_the_agent_refuses_what_it_cannot_drive():
    agent = jsonwalker.load_policy("zoo:table1-mlp")
    with pytest.raises(RuntimeError, match="agent.reset"):
        agent.act(np.zeros(agent.policy.spec.obs_dim, np.float32))
    with pytest.raises(ValueError, match="does not fit"):
        agent.make_env("dog")            # more motors than the bipedal rows were built for
    with pytest.raises(ValueError, match="names 30 bodies"):
        agent.make_env("paper-bipedal:test")


def test_the_gymnasium_id_and_the_old_one():
    env = gym.make("jsonwalker/JSONWalker-v0", body="bipedal")
    assert env.reset(seed=0)[0].shape == env.observation_space.shape
    env.close()
    with pytest.raises(gym.error.Error, match="jsonwalker/JSONWalker-v0"):
        gym.make("JSONWalker-v0", body="bipedal")
