"""Checkpoints: plain-content files (weights_only), identical outputs after loading, exact resume."""

import torch

from jsonwalker.learner.checkpoint import load_checkpoint, policy_from_checkpoint, save_checkpoint
from jsonwalker.learner.config import load_config
from jsonwalker.learner.learner import Learner
from jsonwalker.learner.sampler import Sampler

torch.set_num_threads(1)


def cfg(*extra):
    return load_config(None, ["env.num_envs=3", "algo.fragment_length=16", "model.hidden=[32, 32]", "model.lstm=16",
                              "algo.epochs=2", "algo.minibatches=3", "env.max_episode_steps=30", *extra])


def fragments(c, k):
    s = Sampler(c, seed=5)
    return [s.sample() for _ in range(k)]


def test_save_load_gives_identical_outputs(tmp_path):
    c = cfg()
    learner = Learner(c)
    f1, f2 = fragments(c, 2)
    learner.update(f1)
    path = save_checkpoint(learner.checkpoint(), tmp_path / "ckpt.pt")
    raw = torch.load(path, weights_only=True)  # framework-neutral content only
    assert set(raw) >= {"format", "config", "model", "normalizer", "optimizer", "step", "iteration", "version"}
    assert raw["step"] == f1.env_steps and raw["normalizer"]["obs"]["count"].min() > f1.env_steps - 1
    policy, c2 = policy_from_checkpoint(load_checkpoint(path))
    assert c2 == c
    obs = {"flat": torch.as_tensor(f2.obs["flat"]), "flat_size": torch.as_tensor(f2.obs["flat_size"])}
    state = {k: torch.as_tensor(v) for k, v in f2.state.items()}
    starts = torch.as_tensor(f2.starts)
    with torch.no_grad():
        a = learner.policy.core(obs, state, starts)
        b = policy.core(obs, state, starts)
    for x, y in zip(a[:3], b[:3]):
        assert torch.equal(x, y)


def test_resume_continues_exactly(tmp_path):
    """Two updates in one go == one update, checkpoint, restore into a new learner, the second update."""
    c = cfg()
    f1, f2 = fragments(c, 2)
    straight = Learner(c)
    straight.update(f1)
    m_straight = straight.update(f2)

    first = Learner(c)
    first.update(f1)
    save_checkpoint(first.checkpoint(), tmp_path / "c.pt")
    torch.manual_seed(1234)  # whatever happened to the global RNG in between
    resumed = Learner.from_checkpoint(load_checkpoint(tmp_path / "c.pt"))
    assert (resumed.env_steps, resumed.iteration, resumed.version) == (f1.env_steps, 1, 1)
    assert resumed.optimizer.state_dict()["state"][0]["step"] == first.optimizer.state_dict()["state"][0]["step"]
    m_resumed = resumed.update(f2)
    assert m_resumed["policy_loss"] == m_straight["policy_loss"]
    for (k, x), (_, y) in zip(straight.policy.state_dict().items(), resumed.policy.state_dict().items()):
        assert torch.equal(x, y), k
    assert resumed.env_steps == straight.env_steps and resumed.version == straight.version == 2
