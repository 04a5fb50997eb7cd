"""GAE and the PPO/A2C losses against hand-computed values; the update on real fragments; configs."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from pathlib import Path

from jsonwalker.learner.config import ConfigError, load_config
from jsonwalker.learner.fragments import concat
from jsonwalker.learner.learner import Learner
from jsonwalker.learner.models import masked_normal
from jsonwalker.learner.ppo import gae, policy_loss, value_loss
from jsonwalker.learner.sampler import Sampler

torch.set_num_threads(1)
CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def t(*rows):
    return torch.tensor(rows, dtype=torch.float32).T  # columns are envs: T x N


def test_gae_by_hand():
    g, lam = 0.9, 0.8
    r = t([1.0, 2.0, 3.0])
    v = t([0.5, 0.4, 0.3])
    nv = torch.tensor([0.2])
    no = torch.zeros(3, 1, dtype=torch.bool)
    adv, ret = gae(r, v, nv, torch.zeros(3, 1), no, no, g, lam)
    d2 = 3 + g * 0.2 - 0.3
    d1 = 2 + g * 0.3 - 0.4
    d0 = 1 + g * 0.4 - 0.5
    a2 = d2
    a1 = d1 + g * lam * a2
    a0 = d0 + g * lam * a1
    assert torch.allclose(adv[:, 0], torch.tensor([a0, a1, a2]))
    assert torch.allclose(ret, adv + v)

    # terminated at t=1: no bootstrap there, and the recursion restarts
    term = torch.tensor([[False], [True], [False]])
    adv, _ = gae(r, v, nv, torch.zeros(3, 1), term, no, g, lam)
    d1 = 2 - 0.4
    assert torch.allclose(adv[:, 0], torch.tensor([d0 + g * lam * d1, d1, d2]))

    # truncated at t=1: bootstrap from V(final obs) = 7, recursion restarts
    trunc = term
    boot = t([0.0, 7.0, 0.0])
    adv, _ = gae(r, v, nv, boot, no, trunc, g, lam)
    d1 = 2 + g * 7 - 0.4
    assert torch.allclose(adv[:, 0], torch.tensor([d0 + g * lam * d1, d1, d2]))


def test_gae_a2c_settings_are_discounted_returns_minus_values():
    """tau = 1: advantages are n-step discounted returns (bootstrapped at the end) minus the values."""
    g = 0.99
    r = torch.rand(20, 2)
    v = torch.rand(20, 2)
    nv = torch.rand(2)
    no = torch.zeros(20, 2, dtype=torch.bool)
    _, ret = gae(r, v, nv, torch.zeros(20, 2), no, no, g, 1.0)
    expect = nv.clone()
    for i in reversed(range(20)):
        expect = r[i] + g * expect
        assert torch.allclose(ret[i], expect, atol=1e-5)


def test_policy_loss_by_hand():
    ratio = torch.tensor([0.5, 1.5, 1.0, 1.1])
    adv = torch.tensor([1.0, -1.0, 2.0, 3.0])
    # PPO, clip 0.2: max(-A r, -A clip(r)) per sample
    terms = [max(-1 * 0.5, -1 * 0.8), max(1.5, 1.2), max(-2.0, -2.0), max(-3.3, -3.3)]
    assert math.isclose(policy_loss(ratio, adv, 0.2).item(), sum(terms) / 4, rel_tol=1e-6)
    # A2C: -mean(A r)
    assert math.isclose(policy_loss(ratio, adv, None).item(), -(0.5 - 1.5 + 2.0 + 3.3) / 4, rel_tol=1e-6)


def test_value_loss_by_hand():
    value, target, old = torch.tensor([1.0, 0.0]), torch.tensor([2.0, 1.0]), torch.tensor([0.5, 0.5])
    assert math.isclose(value_loss(value, target, old).item(), (1 + 1) / 2)
    # clipped at 0.2 around old: 0.7 and 0.3 -> errors 1.3^2 and 0.7^2; max with unclipped 1 and 1
    assert math.isclose(value_loss(value, target, old, 0.2).item(), (1.3 ** 2 + 1.0) / 2, rel_tol=1e-6)


def test_masked_normal_matches_torch():
    mean, log_std = torch.randn(3, 5), torch.randn(5) * 0.3
    a = torch.randn(3, 5)
    mask = torch.tensor([[1, 1, 1, 0, 0]] * 3, dtype=torch.bool)
    logp, ent = masked_normal(mean, log_std, a, mask)
    d = torch.distributions.Normal(mean[:, :3], log_std[:3].exp())
    assert torch.allclose(logp, d.log_prob(a[:, :3]).sum(-1), atol=1e-5)
    assert torch.allclose(ent, d.entropy().sum(-1), atol=1e-5)


def tiny(*extra):
    return load_config(None, ["env.num_envs=4", "algo.fragment_length=32", "model.hidden=[32, 32]",
                              "model.lstm=16", "env.max_episode_steps=20", *extra])


def test_update_on_real_fragments_uses_behaviour_logprobs():
    cfg = tiny("algo.epochs=1", "algo.minibatches=1", "algo.normalize_obs=false")  # (its update moves the policy)
    learner = Learner(cfg)
    sampler = Sampler(cfg, seed=3)
    sampler.set_weights(*reversed(learner.weights()))
    frag = sampler.sample()
    frag.validate()
    assert frag.episodes["return"].size > 0 and frag.truncated.any()  # 20-step limit inside 32-step fragments
    assert frag.bootstrap_values[frag.truncated].std() > 0 and not frag.bootstrap_values[~frag.truncated].any()
    # on-policy: the first (only) minibatch sees ratio 1 exactly, so KL and clipping are zero
    m = learner.update(frag)
    assert m["approx_kl"] == pytest.approx(0.0, abs=1e-6) and m["clip_fraction"] == 0.0
    assert learner.version == 1 and learner.env_steps == frag.env_steps and m["policy_lag_mean"] == 0
    # a fragment of the previous version: ratio != 1, the lag is measured
    frag2 = sampler.sample()
    m2 = learner.update(frag2)
    assert m2["approx_kl"] > 0 and m2["policy_lag_mean"] == 1
    assert all(math.isfinite(v) for v in m2.values())


def test_a2c_preset_and_bptt_chunks():
    cfg = load_config(CONFIGS / "paper-mlp.yaml", ["env.bodies=[bipedal, humanoid]", "env.num_envs=2",
                                                "model.hidden=[16]", "model.lstm=8"])
    assert (cfg.algo.name, cfg.algo.fragment_length, cfg.algo.gamma, cfg.algo.gae_lambda) == ("a2c", 20, 0.99, 1.0)
    assert cfg.algo.amsgrad and cfg.algo.adam_eps == 1e-3 and cfg.algo.ent_coef == 0.01 and cfg.algo.vf_coef == 0.5
    learner = Learner(cfg)
    assert learner.optimizer.param_groups[0]["amsgrad"] and learner.optimizer.param_groups[0]["eps"] == 1e-3
    s = Sampler(cfg, seed=0)
    frags = [s.sample(), s.sample()]
    both = concat(frags)
    assert both.shape == (20, 4) and both.nbytes == sum(f.nbytes for f in frags)
    m = learner.update(both)
    assert m["epochs"] == 1 and math.isfinite(m["policy_loss"])
    cfg = tiny("algo.bptt_length=8", "algo.minibatches=4", "algo.epochs=2")
    learner = Learner(cfg)
    s = Sampler(cfg)
    assert math.isfinite(learner.update(s.sample())["value_loss"])


REUSE_CASES = {
    "feed-forward": ["model.lstm=0"],
    "lstm-whole-fragments": [],
    "lstm-bptt-chunks": ["algo.bptt_length=8", "algo.minibatches=2"],
    "convlstm-bptt-chunks": ["model.name=convlstm", "model.channels=[4, 4]", "env.obs_mode=grid", "env.grid_cells=12",
                             "env.bodies=[bipedal, centipede]", "algo.bptt_length=8", "algo.minibatches=2"],
}


@pytest.mark.parametrize("case", REUSE_CASES)
def test_a_lag_zero_update_takes_the_samplers_values_and_equals_the_recomputed_update(case):
    """`algo.reuse_values`: on fragments of the learner's own version the update skips its value pass and
    takes the sampler's values, value after the fragment and BPTT chunk states: the weights and losses after
    it are those of the update that recomputes them (within float rounding: other batch shapes). A fragment
    of an older version, or one that does not carry them, is recomputed."""
    cfg = tiny("algo.epochs=2", *REUSE_CASES[case])
    reused, recomputed = Learner(cfg), Learner(cfg)                 # the same seed: the same weights
    samplers = [Sampler(cfg, seed=s) for s in (3, 4)]
    for s in samplers:
        s.set_weights(*reversed(reused.weights()))
    frag = concat([s.sample() for s in samplers])
    chunks = 32 // cfg.algo.bptt_length - 1 if cfg.algo.bptt_length else 0
    assert frag.next_value.shape == (8,) and all(len(v) == chunks for v in frag.chunk_states.values())
    assert bool(frag.chunk_states) == (chunks > 0)
    bare = dataclasses.replace(frag, next_value=None, chunk_states={})
    m_reused, m_recomputed = reused.update(frag), recomputed.update(bare)
    assert (m_reused["values_reused"], m_recomputed["values_reused"]) == (1.0, 0.0)
    for k in ("policy_loss", "value_loss", "explained_variance", "value_mean", "advantage_mean"):
        assert m_reused[k] == pytest.approx(m_recomputed[k], rel=1e-3, abs=1e-5), k
    for a, b in zip(reused.policy.state_dict().values(), recomputed.policy.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-5)
    assert reused.update(concat([s.sample() for s in samplers]))["values_reused"] == 0.0   # lag 1: recomputed


def test_observation_normaliser_statistics():
    cfg = tiny()
    learner = Learner(cfg)
    frag = Sampler(cfg).sample()
    learner.update(frag)
    x = frag.obs["flat"].reshape(-1, frag.obs["flat"].shape[-1]).astype(np.float64)
    norm = learner.policy.obs_norm
    assert np.allclose(norm.mean.numpy(), x.mean(0), atol=1e-4)
    assert np.allclose(norm.var.numpy(), x.var(0), atol=1e-3, rtol=1e-3)


def test_config_errors(tmp_path):
    bad = tmp_path / "x.yaml"
    bad.write_text("algo:\n  lr_rate: 0.1\n")
    with pytest.raises(ConfigError, match=r"x.yaml: unknown key 'algo.lr_rate'"):
        load_config(bad)
    bad.write_text("algo:\n  epochs: many\n")
    with pytest.raises(ConfigError, match=r"'algo.epochs': expected int"):
        load_config(bad)
    bad.write_text("model:\n  hidden: [1, x]\n")
    with pytest.raises(ConfigError, match=r"model.hidden'\[1\]"):
        load_config(bad)
    with pytest.raises(ConfigError, match="unknown key 'nope'"):
        load_config(None, ["nope.x=1"])
    assert load_config(None, ["algo.lr=1e-4"]).algo.lr == 1e-4


@pytest.mark.parametrize("preset", ["canonical-mlp", "paper-mlp", "paper-flatmlp", "paper-convlstm",
                                    "paper-convlstm-cpu", "canonical-only-mlp"])
def test_presets_load(preset):
    cfg = load_config(CONFIGS / f"{preset}.yaml")
    assert cfg.model.name in ("mlp", "flatmlp", "convlstm")


def test_grid_fragments_travel_compact_and_train():
    from jsonwalker.learner.observations import compact, obs_to_torch

    cfg = load_config(None, ["model.name=cnn", "model.channels=[8, 8]", "env.obs_mode=grid", "env.num_envs=2",
                             "env.bodies=[bipedal, centipede]", "algo.fragment_length=8", "algo.epochs=1"])
    sampler = Sampler(cfg, seed=1)
    frag = sampler.sample()
    frag.validate()
    assert "body_grid" not in frag.obs and frag.obs["body_grid.index"].dtype == np.int16
    dense_bytes = 8 * 2 * 20 * 24 * 24 * 4
    assert frag.obs["body_grid.values"].nbytes + frag.obs["body_grid.index"].nbytes < dense_bytes / 10
    now = obs_to_torch(sampler.obs, grid_shape=sampler.grid_shape)["body_grid"].numpy()
    assert now.shape == (2, 20, 24, 24) and (now[:, 9] > 0).any()  # occupancy channel of depth group 0
    dense = np.stack([now, now])
    back = obs_to_torch(compact({"body_grid": dense}, sampler.grid_width), grid_shape=dense.shape[-3:])
    assert torch.equal(back["body_grid"], torch.as_tensor(dense))
    m = Learner(cfg).update(frag)
    assert all(math.isfinite(m[k]) for k in ("policy_loss", "value_loss", "entropy"))


def test_flatmlp_update_equals_the_dense_models():
    """FlatMLP's learner path (the batch reduced to the occupied cells, the sparse first layer) trains to the
    weights the dense product gives, also when the step after the fragment shows a bigger body."""
    import copy

    from jsonwalker.learner.models import FlatMLPPolicy, MLPPolicy

    over = ["model.name=flatmlp", "model.hidden=[32, 32]", "model.lstm=16", "env.obs_mode=flat+grid",
            "env.num_envs=2", "env.pad_obs=155", "env.pad_action=20", "algo.fragment_length=8", "algo.epochs=2",
            "algo.minibatches=2"]
    frag = Sampler(load_config(None, over + ["env.bodies=[bipedal]"]), seed=1).sample()
    frag.next_obs = Sampler(load_config(None, over + ["env.bodies=[centipede]"]), seed=1).sample().next_obs
    cfg = load_config(None, over + ["env.bodies=[bipedal, centipede]"])
    sparse = Learner(cfg)
    dense = copy.deepcopy(sparse)
    p = dense.policy
    p.model_inputs = lambda obs: obs
    p.features = lambda obs: torch.cat([p.obs_norm(obs["flat"], obs["flat_size"]),
                                        obs["body_grid"][..., list(p.spec.occupancy_channels), :, :].flatten(-3)], -1)
    p.embed = lambda obs: MLPPolicy.embed(p, obs)
    assert isinstance(sparse.policy, FlatMLPPolicy)
    sparse.update(frag)
    dense.update(frag)
    after, ref = sparse.policy.state_dict(), dense.policy.state_dict()
    assert any(not torch.equal(ref[k], Learner(cfg).policy.state_dict()[k]) for k in ref)
    for k in ref:
        torch.testing.assert_close(after[k], ref[k], rtol=1e-4, atol=1e-5)


def test_table1_rows_share_one_recipe():
    """The four Table 1 rows: the same algorithm, budget, validation and final protocol; the paper splits.

    The ConvLSTM's update is sized for a grid model on 2 cores (fewer epochs, more minibatches, truncated
    backprop), its step size and entropy bonus tuned for it (results/table1/studies/convlstm-entropy-capped-long and
    convlstm-12M-step-size),
    and its rewards unclipped (studies/convlstm-reward-clip: the other rows' clipping never took off for it);
    the epochs per update are each row's own (the MLP 5, studies/mlp-5-epochs and its second seed; the FlatMLP 10
    until its study, the Canonical MLP 10: studies/canonical-mlp-5-epochs fell behind); everything else of the
    algorithm, and the samples per update, are the MLP's."""
    from dataclasses import asdict

    from jsonwalker.service.job_input import split_specs

    rows = {r: load_config(CONFIGS / "table1" / f"{r}.yaml") for r in ("mlp", "flatmlp", "convlstm", "canonical-mlp")}
    mlp = rows["mlp"]
    tuned = ("minibatches", "bptt_length", "lr", "ent_coef", "reward_clip")
    for name, cfg in rows.items():
        algo, ref = asdict(cfg.algo), asdict(mlp.algo)
        algo.pop("epochs"), ref.pop("epochs")
        if name == "convlstm":
            for k in tuned:
                algo.pop(k), ref.pop(k)
        assert algo == ref, name
        assert cfg.service.rollout_workers * cfg.env.num_envs * cfg.algo.fragment_length == 8192, name
        assert cfg.train.total_steps == mlp.train.total_steps and cfg.env.num_envs == mlp.env.num_envs, name
        assert (cfg.service.valid_episodes, cfg.service.final_episodes) == (mlp.service.valid_episodes, 100), name
        train, valid, test = split_specs(cfg)
        multitask = train if cfg.service.multitask_bodies == "auto" else cfg.service.multitask_bodies
        assert (multitask, valid, test) == ("paper-bipedal:train", "paper-bipedal:valid", "paper-bipedal:test"), name
    assert rows["canonical-mlp"].env.bodies == "bipedal"
    assert [rows[r].model.name for r in rows] == ["mlp", "flatmlp", "convlstm", "mlp"]
    assert rows["convlstm"].env.obs_mode == "grid" and rows["flatmlp"].env.obs_mode == "flat+grid"
    assert rows["convlstm"].env.grid_cells == 12 and rows["flatmlp"].env.grid_cells == 24
    c = rows["convlstm"].algo
    assert (c.epochs, c.minibatches, c.bptt_length) == (4, 8, 16) and mlp.algo.epochs == 5
    assert rows["flatmlp"].algo.epochs == rows["canonical-mlp"].algo.epochs == 10
    assert (c.lr, c.ent_coef, rows["convlstm"].model.log_std_max) == (1.0e-3, 0.01, -0.5)
    assert (mlp.algo.lr, mlp.algo.ent_coef) == (3.0e-4, 0.0)
    assert (c.reward_clip, mlp.algo.reward_clip) == (0.0, 1.0)


def test_per_body_standardized_by_hand():
    from jsonwalker.learner.ppo import per_body_standardized

    adv = torch.tensor([[1.0, 2.0, 7.0], [3.0, 10.0, -4.0]])
    ids = torch.tensor([[0, 0, 2], [0, 1, 1]], dtype=torch.int32)
    out = per_body_standardized(adv, ids)
    for body in (0, 1):
        a = adv[ids == body]
        assert torch.allclose(out[ids == body], (a - a.mean()) / a.std(), atol=1e-6)
    assert out[ids == 2].item() == 0.0                      # one entry: nothing to scale


@pytest.mark.parametrize("bodies, same", [("bipedal", True), ("bipedal,bipedal-s06-k3", False)])
def test_per_body_advantages_are_the_minibatchs_for_one_body_and_differ_for_two(bodies, same):
    """One epoch of one minibatch: with one body, standardising per body is standardising the minibatch (the
    same update); with two, each body's advantages get their own scale (another update)."""
    cfg = tiny("algo.epochs=1", "algo.minibatches=1", f"env.bodies={bodies}", "env.num_envs=4")
    per_body = dataclasses.replace(cfg, algo=dataclasses.replace(cfg.algo, per_body_advantages=True))
    a, b = Learner(cfg), Learner(per_body)
    b.restore(a.checkpoint())
    sampler = Sampler(cfg, seed=5)
    sampler.set_weights(*reversed(a.weights()))
    frag = sampler.sample()
    assert len(set(frag.body_ids.ravel().tolist())) == len(bodies.split(","))
    a.update(frag)
    b.update(frag)
    wa, wb = a.policy.state_dict(), b.policy.state_dict()
    close = all(torch.allclose(wa[k], wb[k], atol=1e-6) for k in wa)
    assert close == same
