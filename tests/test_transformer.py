"""The limb-token transformer (learner.transformer) and its token observations (bodies.tokens), on real
JSONWalkers: mixed bodies in one batch, the padding mask, gradients, PPO updates, bodies of other families,
checkpoints."""

import numpy as np
import pytest
import torch

from jsonwalker import bodies
from jsonwalker.bodies.tokens import TOKEN_READINGS, BodyTokens, TokenObservations, tokens_bound
from jsonwalker.learner.checkpoint import load_checkpoint, policy_from_checkpoint, save_checkpoint
from jsonwalker.learner.config import ConfigError, load_config
from jsonwalker.learner.envs import make_env
from jsonwalker.learner.evaluate import evaluate, evaluation_pairs, policy_sizes
from jsonwalker.learner.learner import Learner, to_batch
from jsonwalker.learner.observations import obs_to_torch
from jsonwalker.learner.render import record_episode
from jsonwalker.learner.sampler import Sampler

torch.set_num_threads(1)
PRESET = "configs/table1/transformer.yaml"
SMALL = ["env.num_envs=4", "algo.fragment_length=16", "algo.epochs=2", "algo.minibatches=2", "train.threads=1",
         "train.device=cpu"]
MIXED = "bipedal,dog,paper-bipedal:train"   # 4 or 8 limb tokens, 4 or 8 motors


def small_cfg(*more: str, bodies_spec: str = MIXED):
    return load_config(PRESET, [*SMALL, f"env.bodies={bodies_spec}", *more])


def flat_obs(body, steps: int = 5, seed: int = 0, pad_obs: int | None = None, pad_action: int | None = None):
    """A real walker's flat observation after a few random steps, and the env."""
    env = make_env(load_config(PRESET).env, body, policy_sizes_for(body, pad_obs, pad_action))
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    for _ in range(steps):
        obs, *_ = env.step(env.action_space.sample())
    return obs, env


def policy_sizes_for(body, pad_obs, pad_action):
    from jsonwalker.learner.envs import EnvSizes

    return EnvSizes(pad_obs or body.obs_size, pad_action or body.action_size)


def test_tokens_of_the_canonical_walker():
    body = bodies.load_body("bipedal")
    lay = BodyTokens(body)
    assert lay.n_tokens == 4 and lay.motor_mask.tolist() == [1, 1, 1, 1]   # 4 leg parts, each with its hinge
    # the paper's bodies: passive, unreported hull segments (1 to 12) have no token; the legs do
    segmented = [b for b in bodies.load_dataset("paper-bipedal").train if b.name.startswith("bipedal-s12")][0]
    assert len(segmented.parts) == 16 and BodyTokens(segmented).n_tokens == 4
    obs, env = flat_obs(body)
    tok = lay.encode(obs)
    np.testing.assert_array_equal(tok["hull"][:5], obs[:5])                 # the Hull's readings
    np.testing.assert_array_equal(tok["hull"][5:15], obs[-10:])             # the lidar
    motors = tok["tokens"][tok["motor_tokens"].astype(int)]
    assert (motors[:, TOKEN_READINGS + 2] == 1).all()                      # every motor token: an actuated joint
    names = env.unwrapped.obs_names
    for m, h in enumerate(body.motors):                                    # its joint's angle and speed
        assert motors[m, 5] == obs[names.index(f"{h.name}.angle")]
        assert motors[m, 6] == obs[names.index(f"{h.name}.speed")]
    env.close()


def test_batched_tokens_are_the_single_encodes():
    cfg = small_cfg()
    sampler = Sampler(cfg, seed=3)
    for _ in range(3):
        sampler.sample()  # episodes end and restart with other bodies
    batch = sampler.tokens.observe(sampler.flat)
    for i, env in enumerate(sampler.envs):
        one = BodyTokens(env.unwrapped.body, sampler.sizes.action).encode(sampler.flat[i], sampler.tokens.width)
        for k, v in one.items():
            np.testing.assert_array_equal(batch[k][i], v, err_msg=k)
    sampler.close()


def test_mixed_bodies_share_a_batch_and_ppo_minibatches():
    cfg = small_cfg()
    learner = Learner(cfg, device="cpu")
    sampler = Sampler(cfg, seed=1)
    sampler.set_weights(*reversed(learner.weights()))
    frag = sampler.sample()
    k = tokens_bound(sampler.bodies)
    assert frag.obs["tokens"].shape == (16, 4, k, 22) and frag.obs["hull"].shape == (16, 4, 18)
    assert len(set(sampler.body_ids.tolist())) > 1 or len(set(frag.body_ids.flatten().tolist())) > 1
    batch = to_batch(frag, torch.device("cpu"))
    out = learner.policy.evaluate(batch.obs, batch.state, batch.starts, batch.actions, batch.action_mask)
    assert out.mean.shape == (16, 4, sampler.sizes.action) and out.value.shape == (16, 4)
    # the sampler's log-probs are the training pass's (the on-policy ratio is 1)
    torch.testing.assert_close(out.logp, batch.logp, atol=1e-5, rtol=0)
    losses = []
    for _ in range(3):
        m = learner.update(sampler.sample())
        sampler.set_weights(*reversed(learner.weights()))
        assert all(np.isfinite(m[key]) for key in ("policy_loss", "value_loss", "entropy", "grad_norm"))
        losses.append(m["value_loss"])
    assert all(np.isfinite(losses))
    sampler.close()


def test_on_policy_update_sees_what_was_sampled():
    """Fresh data trains at ratio 1 with the statistics it was sampled with; the update's own value pass
    (values not reused) gives the sampler's values, the padded motors left out; time-limit cuts bootstrap
    from the final observation's tokens."""
    cfg = small_cfg("env.max_episode_steps=10", "algo.reuse_values=false", "algo.epochs=1", "algo.minibatches=1",
                    bodies_spec="bipedal,dog")
    learner = Learner(cfg, device="cpu")
    sampler = Sampler(cfg, seed=5)
    sampler.set_weights(*reversed(learner.weights()))
    frag = sampler.sample()
    assert (frag.action_mask.sum(-1) == 4).any() and (frag.action_mask.sum(-1) == 8).any()
    assert frag.truncated.any() and (frag.bootstrap_values[frag.truncated] != 0).all()
    before = learner.policy.obs_norm.tokens.count.clone()
    m = learner.update(frag)
    assert m["values_reused"] == 0.0
    assert m["value_mean"] == pytest.approx(float(frag.values.mean()), abs=1e-5)
    assert m["approx_kl"] == pytest.approx(0.0, abs=1e-6) and m["clip_fraction"] == 0.0
    assert learner.policy.obs_norm.tokens.count > before
    sampler.close()


def test_padding_tokens_do_not_change_a_body():
    """A small body alone and beside a bigger one (padded to its tokens and motors, the padding filled with
    garbage): the same actions and value."""
    cfg = small_cfg()
    policy = Learner(cfg, device="cpu").policy
    small, big = bodies.load_body("bipedal"), bodies.load_body("dog")
    k, m = BodyTokens(big).n_tokens, max(small.action_size, big.action_size)
    assert BodyTokens(small).n_tokens < k
    o_small, e1 = flat_obs(small)
    o_big, e2 = flat_obs(big, seed=1)
    alone = BodyTokens(small).encode(o_small)
    pair = [BodyTokens(small, m).encode(o_small, k), BodyTokens(big, m).encode(o_big, k)]
    pad = ~pair[0]["token_mask"].astype(bool)
    pair[0]["tokens"][pad] = np.random.default_rng(0).normal(size=(pad.sum(), 22)) * 10
    batched = {key: np.stack([p[key] for p in pair]) for key in pair[0]}
    for key in ("hull", "tokens"):
        assert not np.isnan(batched[key]).any()

    def run(obs, n):
        mask = torch.as_tensor(obs["motor_mask"]).bool()
        return policy.act(obs_to_torch(obs), policy.initial_state(n), torch.ones(n, dtype=torch.bool), mask,
                          deterministic=True)

    one = run({key: v[None] for key, v in alone.items()}, 1)
    two = run(batched, 2)
    a = small.action_size
    torch.testing.assert_close(two.actions[0, :a], one.actions[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(two.value[0], one.value[0], atol=1e-5, rtol=0)
    torch.testing.assert_close(two.logp[:1], one.logp, atol=1e-4, rtol=0)
    e1.close()
    e2.close()


def test_gradients_reach_every_parameter():
    cfg = small_cfg()
    learner = Learner(cfg, device="cpu")
    sampler = Sampler(cfg, seed=2)
    batch = to_batch(sampler.sample(), torch.device("cpu"))
    policy = learner.policy.train()
    out = policy.evaluate(batch.obs, batch.state, batch.starts, batch.actions, batch.action_mask)
    (out.logp.mean() + out.value_head.pow(2).mean()).backward()
    for name, p in policy.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name
    sampler.close()


@pytest.mark.parametrize("name", ["dog", "centipede", "raptor", "humanoid"])
def test_other_families_run_untrained(name):
    """A policy built for paper-bipedal bodies (4 motors) drives bodies of other families, of other sizes."""
    policy = Learner(small_cfg(bodies_spec="paper-bipedal:train"), device="cpu").policy
    body = bodies.load_body(name)
    result = evaluate(policy, [body], evaluation_pairs([body], 1, seed=5), max_episode_steps=300, num_envs=1,
                      obs_mode="tokens")
    assert np.isfinite(result.returns[0]) and result.lengths[0] >= 1
    assert policy_sizes(policy.spec, [body]).action == max(4, body.action_size)


@pytest.mark.parametrize("name", ["dog", "centipede", "raptor", "humanoid"])
def test_the_trained_zoo_champion_drives_other_families(name):
    """The Table 1 row's champion (zoo:table1-transformer, trained on paper-bipedal bodies only) evaluates on a
    body of another family, with another number of parts and motors, zero-shot."""
    from jsonwalker.learner import zoo

    policy, cfg = policy_from_checkpoint(zoo.checkpoint("table1-transformer"))
    assert cfg.model.name == "transformer"
    body = bodies.load_body(name)
    result = evaluate(policy, [body], evaluation_pairs([body], 1, seed=5), max_episode_steps=200, num_envs=1,
                      obs_mode="tokens")
    assert np.isfinite(result.returns[0]) and result.lengths[0] >= 1


def test_render_drives_another_family():
    policy = Learner(small_cfg(bodies_spec="bipedal"), device="cpu").policy
    frames, ret = record_episode(policy, "dog", seed=0, max_episode_steps=5, obs_mode="tokens")
    assert len(frames) == 6 and np.isfinite(ret)


def test_checkpoint_round_trip_gives_the_same_actions(tmp_path):
    cfg = small_cfg()
    learner = Learner(cfg, device="cpu")
    sampler = Sampler(cfg, seed=4)
    sampler.set_weights(*reversed(learner.weights()))
    learner.update(sampler.sample())
    path = save_checkpoint(learner.checkpoint(), tmp_path / "t.pt")
    policy, cfg2 = policy_from_checkpoint(load_checkpoint(path))
    assert cfg2.model.name == "transformer"
    obs = obs_to_torch(sampler.obs)
    mask = torch.as_tensor(sampler.action_mask(sampler.body_ids))
    starts = torch.ones(len(sampler.envs), dtype=torch.bool)
    before = learner.policy.act(obs, learner.policy.initial_state(4), starts, mask, deterministic=True)
    after = policy.act(obs, policy.initial_state(4), starts, mask, deterministic=True)
    assert torch.equal(before.actions, after.actions) and torch.equal(before.value, after.value)
    sampler.close()


def test_zoo_export_replays_bit_for_bit(tmp_path):
    """The zoo's path: a slim checkpoint and its check episodes, replayed (on a body it never trained on)."""
    from jsonwalker.learner import zoo

    learner = Learner(small_cfg(bodies_spec="bipedal"), device="cpu")
    record = dict(name="t", model="transformer", results={}, env_steps=0, minutes=0.0, command="test", commit="x")
    entry = zoo.export(learner.checkpoint(), record, [("bipedal", "bipedal", 0), ("dog", "dog", 1)], tmp_path, 2)
    assert "optimizer" not in zoo.checkpoint("t", tmp_path)
    assert [now for _, now in zoo.verify("t", tmp_path)] == [c["return"] for c in entry.check]


def test_config_checks():
    with pytest.raises(ConfigError, match="unknown key 'model.d_modle'"):
        load_config(PRESET, ["model.d_modle=32"])
    with pytest.raises(ConfigError, match="go together"):
        load_config(PRESET, ["env.obs_mode=flat"])
    with pytest.raises(ConfigError, match="multiple of heads"):
        load_config(PRESET, ["model.heads=3"])
    with pytest.raises(ConfigError, match="d_model"):
        load_config(PRESET, ["model.d_model=abc"])


def test_parameter_count_of_the_preset():
    policy = Learner(load_config(PRESET, ["train.device=cpu", "env.bodies=bipedal"]), device="cpu").policy
    n = sum(p.numel() for p in policy.parameters())
    assert 50_000 < n < 150_000, n
