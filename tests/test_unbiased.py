"""What could bias a result: each test here failed before its fix (issue 13, section 1).

On-policy data must be trained on exactly as it was sampled (ratio 1, the same values), the time-limit
bootstrap must be in the value's own units, every sequence must reach a minibatch, the final evaluations
must not replay the validation terrains, and padding must stay zero.
"""

import numpy as np
import pytest
import torch

from jsonwalker.learner.config import ConfigError, load_config
from jsonwalker.learner.learner import Learner, to_batch
from jsonwalker.learner.models import ModelSpec, build_model
from jsonwalker.learner.config import ModelConfig
from jsonwalker.learner.ppo import gae, minibatch_indices, ppo_update
from jsonwalker.learner.sampler import Sampler

torch.set_num_threads(1)


def on_policy(*overrides, seed=3):
    """A learner and one fragment its current weights sampled."""
    cfg = load_config(None, ["env.num_envs=4", "algo.fragment_length=32", "model.hidden=[32, 32]", "model.lstm=16",
                             "model.channels=[4, 4]", "env.max_episode_steps=20", *overrides])
    learner = Learner(cfg)
    sampler = Sampler(cfg, seed=seed)
    sampler.set_weights(*reversed(learner.weights()))
    return cfg, learner, sampler.sample()


def test_grid_value_pass_masks_padded_motors():
    """The values GAE starts from equal the behaviour values: bipedal (4 motors) padded to dog's 8."""
    cfg, learner, frag = on_policy("env.obs_mode=grid", "model.name=cnn", "env.bodies=[bipedal, dog]",
                                   "algo.epochs=1", "algo.minibatches=1")
    assert (frag.action_mask.sum(-1) == 4).any() and (frag.action_mask.sum(-1) == 8).any()
    batch = to_batch(frag, learner.device, learner.policy.spec.grid_shape)
    m = ppo_update(learner.policy, learner.optimizer, batch, cfg.algo, learner.generator)
    assert m["value_mean"] == pytest.approx(float(frag.values.mean()), abs=1e-5)


@pytest.mark.parametrize("model", ["mlp", "cnn"])
def test_on_policy_ratio_is_one_with_normalisation(model):
    """The loss of freshly sampled data uses the statistics it was sampled with, normalisers on."""
    grid = ["env.obs_mode=grid", "model.name=cnn"] if model == "cnn" else []
    cfg, learner, frag = on_policy(*grid, "algo.epochs=1", "algo.minibatches=1")
    assert cfg.algo.normalize_obs and learner.policy.obs_norm.enabled
    before = learner.policy.obs_norm.count.clone()
    m = learner.update(frag)
    assert m["approx_kl"] == pytest.approx(0.0, abs=1e-6) and m["clip_fraction"] == 0.0
    assert (learner.policy.obs_norm.count > before).all()  # the statistics moved, after the loss


def test_time_limit_bootstrap_is_not_scaled_twice():
    """Rewards are scaled; the bootstrap value V(final obs) is already in the scaled units."""
    cfg, learner, frag = on_policy("model.lstm=0", "algo.reward_scale=0.25", "algo.epochs=1", "algo.minibatches=1")
    assert frag.truncated.any() and np.abs(frag.bootstrap_values).max() > 0
    batch = to_batch(frag, learner.device)
    with torch.no_grad():
        next_value = learner.policy.act(batch.next_obs, {}, batch.terminated[-1] | batch.truncated[-1]).value
    adv, _ = gae(batch.rewards * 0.25, torch.as_tensor(frag.values), next_value, batch.bootstrap_values,
                 batch.terminated, batch.truncated, cfg.algo.gamma, cfg.algo.gae_lambda)
    m = ppo_update(learner.policy, learner.optimizer, batch, cfg.algo, learner.generator)
    assert m["advantage_mean"] == pytest.approx(float(adv.mean()), abs=1e-5)


@pytest.mark.parametrize("envs, minibatches, sizes", [(10, 4, [3, 3, 2, 2]), (9, 4, [3, 2, 2, 2]), (3, 4, [1, 1, 1])])
def test_minibatches_cover_every_sequence(envs, minibatches, sizes):
    """Recurrent models split whole env sequences: every sequence lands in exactly one minibatch per epoch."""
    cfg, learner, frag = on_policy(f"env.num_envs={envs}", "algo.epochs=2", f"algo.minibatches={minibatches}",
                                   "algo.fragment_length=8", "algo.reuse_values=false")   # with its value pass
    seen = []
    evaluate = learner.policy.evaluate
    learner.policy.evaluate = lambda obs, *a, **k: (seen.append(obs["flat"].shape[1]), evaluate(obs, *a, **k))[1]
    learner.update(frag)
    assert seen[0] == envs                         # the value pass over the whole fragment
    assert sorted(seen[1:], reverse=True) == sorted(sizes * 2, reverse=True)
    for m in range(1, 12):
        for k in range(1, 6):
            parts = minibatch_indices(m, k, torch.Generator().manual_seed(m))
            assert sorted(torch.cat(parts).tolist()) == list(range(m)) and len(parts) == min(m, k)
            assert max(map(len, parts)) - min(map(len, parts)) <= 1


def test_final_evaluations_have_their_own_terrains():
    cfg = load_config(None)
    valid = set(range(cfg.eval.seed, cfg.eval.seed + cfg.service.valid_episodes))
    final = set(range(cfg.eval.final_seed, cfg.eval.final_seed + cfg.service.final_episodes))
    assert not valid & final
    with pytest.raises(ConfigError, match="eval.final_seed .* overlap the validation seeds"):
        load_config(None, ["eval.final_seed=1000050"])


def test_padding_stays_zero_after_normalisation():
    """bipedal (43 entries) and dog (71) in one list: bipedal's padding is 0 for the model, and its statistics
    come only from the bodies that have the entry."""
    cfg, learner, frag = on_policy("env.bodies=[bipedal, dog]", "env.num_envs=6", "algo.fragment_length=64",
                                   seed=5)
    size = frag.obs["flat_size"]
    assert set(np.unique(size)) == {43, 71}
    learner.update(frag)
    norm = learner.policy.obs_norm
    flat = torch.as_tensor(frag.obs["flat"])
    out = norm(flat, torch.as_tensor(size))
    short = torch.as_tensor(size == 43)
    assert torch.equal(out[short][:, 43:], torch.zeros_like(out[short][:, 43:]))
    assert out[~short][:, 43:].abs().sum() > 0
    dog = frag.obs["flat"][size == 71].astype(np.float64)
    assert np.allclose(norm.mean[43:].numpy(), dog[:, 43:].mean(0), atol=1e-4)
    assert np.allclose(norm.var[43:].numpy(), dog[:, 43:].var(0), atol=1e-3, rtol=1e-3)
    # and in the model: the padding of bipedal's observation does not reach the first layer
    spec = ModelSpec(obs_dim=71, action_dim=8)
    model = build_model(ModelConfig(name="mlp", hidden=[8], lstm=0), spec)
    model.obs_norm.load_state_dict(norm.state_dict())
    x = model.features({"flat": flat[short][:5], "flat_size": torch.full((5,), 43, dtype=torch.int16)})
    assert torch.equal(x[:, 43:], torch.zeros(5, 28))
