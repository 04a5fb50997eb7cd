"""The body grid's optional lidar channel (GridSpec(lidar=True), env.grid_lidar): 1.0 at the cell of each lidar
ray's hit point, computed independently from the env's rays; the same grids, bit for bit, from every encoder
path (the env's own grid mode, BodyGrid, GridBatch / GridObservations, make_vec, torch densify); a grid-lidar
config trains end to end."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.envs.box2d.bipedal_walker import LIDAR_RANGE

from jsonwalker import bodies  # noqa: F401  (registers jsonwalker/JSONWalker-v0)
from jsonwalker.bodies import load_body
from jsonwalker.bodies.grid import GROUP, GridSpec, cell_of
from jsonwalker.bodies.grid_layout import BodyGrid, entries_bound
from jsonwalker.bodies.grid_observations import GRID_KEYS, GridObservations
from jsonwalker.bodies.walker import JSONWalker
from jsonwalker.learner.config import ConfigError, config_from_dict, load_config, to_dict
from jsonwalker.learner.envs import EnvSizes, model_spec, resolve_bodies
from jsonwalker.learner.observations import obs_to_torch

torch.set_num_threads(1)
LIDAR = GridSpec(lidar=True)


def _bits(a):
    return np.ascontiguousarray(a).view(np.uint32)


def _expected_lidar(env) -> tuple[np.ndarray, int, int]:
    """The lidar channel as the rule says, from the env's rays alone: (channel, hits, distinct cells)."""
    spec = env.grid_spec
    channel = np.zeros((spec.height, spec.width), np.float32)
    cells = set()
    for i, ray in enumerate(env.lidar):
        assert ray.p1 == tuple(env.hull.position)  # cast from the Hull's origin
        if ray.fraction >= 1.0:
            continue
        (x1, y1), (x2, y2) = ray.p1, ray.p2
        # p2 is the hit point: on the ray, at its reported fraction of the range
        end = (x1 + math.sin(1.5 * i / 10.0) * LIDAR_RANGE, y1 - math.cos(1.5 * i / 10.0) * LIDAR_RANGE)
        assert abs(x1 + ray.fraction * (end[0] - x1) - x2) < 1e-5 and abs(y1 + ray.fraction * (end[1] - y1) - y2) < 1e-5
        row, col = cell_of(spec, x2 - x1, y2 - y1)
        channel[row, col] = 1.0
        cells.add((int(row), int(col)))
    hits = sum(ray.fraction < 1.0 for ray in env.lidar)
    return channel, hits, len(cells)


def test_spec_adds_one_named_channel_after_the_depth_groups():
    assert GridSpec().shape == (20, 24, 24) and not GridSpec().lidar
    assert LIDAR.shape == (21, 24, 24) and LIDAR.channels == 21 and LIDAR.size == 21 * 24 * 24
    assert LIDAR.lidar_channel == 2 * GROUP == 20 and LIDAR.channel_names()[20] == "lidar"
    assert LIDAR.channel_names()[:20] == GridSpec().channel_names() and len(LIDAR.channel_names()) == 21
    assert LIDAR.occupancy_channels == (9, 19) and LIDAR.motor_shape == (2, 23, 23)
    assert GridSpec.of({"lidar": True, "depths": 1}).shape == (11, 24, 24)
    assert GridSpec.of({"lidar": True}) == LIDAR != GridSpec()
    with pytest.raises(ValueError, match="lidar"):
        GridSpec(lidar="yes")
    body = load_body("dog")
    assert BodyGrid(body, LIDAR).max_entries == BodyGrid(body).max_entries + 10
    assert entries_bound([body], LIDAR) == entries_bound([body]) + 10


@pytest.mark.parametrize("hardcore", [True, False], ids=["hardcore", "normal"])
def test_lidar_channel_marks_the_rays_hits_and_leaves_the_rest_alone(hardcore):
    """Every step of random-action bipedal episodes: the lidar channel is 1 exactly at the cells of the rays'
    hit points and 0 elsewhere, the other 20 channels are the lidar-off grid bit for bit, and the BodyGrid
    encode paths give the env's grid."""
    on = JSONWalker(body="bipedal", hardcore=hardcore, obs_mode="grid", grid={"lidar": True})
    off = JSONWalker(body="bipedal", hardcore=hardcore, obs_mode="grid")
    assert on.observation_space["body_grid"].shape == (21, 24, 24)
    rng = np.random.default_rng(7)
    seed, hits, misses, shared, steps = 11, 0, 0, 0, 0
    a, _ = on.reset(seed=seed)
    b, _ = off.reset(seed=seed)
    for t in range(300):
        grid = a["body_grid"]
        assert on.observation_space.contains(a)
        channel, k, distinct = _expected_lidar(on)
        np.testing.assert_array_equal(_bits(grid[20]), _bits(channel))
        np.testing.assert_array_equal(_bits(grid[:20]), _bits(b["body_grid"]))
        for key in ("motor_cells", "motor_mask", "lidar"):
            np.testing.assert_array_equal(a[key], b[key])
        assert int((a["lidar"] < 1.0).sum()) == k  # the flat lidar's hits are the channel's
        points = on.lidar_points()
        assert np.isnan(points[:, 0]).sum() == 10 - k
        layout = on.grid_layout
        rotations = np.array(layout.read_rotations(on.grid_parts))
        for own in (layout.encode(layout.pose_of(rotations), on._obs, points)[0],
                    layout.encode_rotations(np.append(rotations, 1.0), on._obs, points)[0]):
            np.testing.assert_array_equal(_bits(own), _bits(grid))
        assert not layout.encode(layout.pose_of(rotations), on._obs)[0][20].any()  # no hits given: empty
        hits, misses, shared, steps = hits + k, misses + 10 - k, shared + (distinct < k), steps + 1
        action = rng.uniform(-1, 1, 4).astype(np.float32)
        a, _, term, trunc, _ = on.step(action)
        b, _, term_b, trunc_b, _ = off.step(action)
        assert (term, trunc) == (term_b, trunc_b)
        if term or trunc:
            seed += 1
            a, _ = on.reset(seed=seed)
            b, _ = off.reset(seed=seed)
    assert steps == 300 and hits > 1000 and misses > 0 and shared > 0  # hits, misses and shared cells all seen


def _walkers(names, n_obs, n_act, **kw):
    return [JSONWalker(body=name, hardcore=True, pad_obs=n_obs, pad_action=n_act, grid={"lidar": True}, **kw)
            for name in names]


@pytest.mark.parametrize("mode", ["grid", "flat+grid"])
def test_batched_grids_are_the_env_grid_mode_with_lidar(mode):
    """GridObservations over flat envs (bipedal and dog, then switched) equal twin envs in the grid mode, bit
    for bit, in the compact form densified by numpy and by torch."""
    body_list = [load_body(n) for n in ("bipedal", "dog")]
    n_obs, n_act = max(b.obs_size for b in body_list), max(b.action_size for b in body_list)
    flat_envs = _walkers(["bipedal", "dog"], n_obs, n_act)
    twins = _walkers(["bipedal", "dog"], n_obs, n_act, obs_mode=mode)
    grid_obs = GridObservations(flat_envs, mode, entries_bound(body_list, LIDAR))
    assert grid_obs.grid_shape == (21, 24, 24)
    rng = np.random.default_rng(3)
    flat = np.stack([e.reset(seed=i)[0] for i, e in enumerate(flat_envs)])
    own = [e.reset(seed=i)[0] for i, e in enumerate(twins)]
    lit = switched = 0
    for t in range(110):
        if t == 55:  # both envs switch body
            for i, (e, twin) in enumerate(zip(flat_envs, twins)):
                other = body_list[1 - i]
                flat[i] = e.reset(seed=50 + i, options={"body": other})[0]
                own[i] = twin.reset(seed=50 + i, options={"body": other})[0]
                switched += 1
        compact = grid_obs.observe(flat)
        assert compact["body_grid.values"].shape[1] == grid_obs.batch.width
        dense = grid_obs.dense(compact)
        torch_grid = obs_to_torch({k: compact[k] for k in GRID_KEYS}, grid_shape=grid_obs.grid_shape)["body_grid"]
        for i in range(2):
            assert set(dense) == set(own[i])
            for k, v in own[i].items():
                np.testing.assert_array_equal(np.asarray(dense[k][i]).view(np.uint8), v.view(np.uint8), err_msg=k)
            np.testing.assert_array_equal(_bits(torch_grid[i].numpy()), _bits(own[i]["body_grid"]))
            lit += int(own[i]["body_grid"][20].sum() > 0)
        actions = rng.uniform(-1, 1, (2, n_act)).astype(np.float32)
        for i, (e, twin) in enumerate(zip(flat_envs, twins)):
            o, _, term, trunc, _ = e.step(actions[i])
            own[i], _, term_b, trunc_b, _ = twin.step(actions[i])
            assert (term, trunc) == (term_b, trunc_b)
            if term or trunc:
                o = e.reset(seed=100 + t)[0]
                own[i] = twin.reset(seed=100 + t)[0]
            flat[i] = o
    assert switched == 2 and lit > 150


def test_make_vec_with_lidar_matches_a_sync_vector_env():
    kw = dict(num_envs=2, body="bipedal", obs_mode="grid", grid={"lidar": True}, hardcore=True, pad_obs=71,
              pad_action=8, max_episode_steps=40)
    fast = gym.make_vec("jsonwalker/JSONWalker-v0", **kw)
    slow = gym.make_vec("jsonwalker/JSONWalker-v0", vectorization_mode="sync", **kw)
    assert fast.single_observation_space == slow.single_observation_space
    assert fast.single_observation_space["body_grid"].shape == (21, 24, 24)
    a, _ = fast.reset(seed=1)
    b, _ = slow.reset(seed=1)
    rng = np.random.default_rng(0)
    lit = 0
    for t in range(90):
        if t == 45:
            a, _ = fast.reset(seed=2, options={"body": "dog"})
            b, _ = slow.reset(seed=2, options={"body": "dog"})
        for k in a:
            np.testing.assert_array_equal(np.asarray(a[k]).view(np.uint8), np.asarray(b[k]).view(np.uint8), err_msg=k)
        lit += int(a["body_grid"][:, 20].any())
        act = rng.uniform(-1, 1, (2, 8)).astype(np.float32)
        a, *_ = fast.step(act)
        b, *_ = slow.step(act)
    assert lit > 60
    fast.close()
    slow.close()


def _cfg(*extra):
    return load_config(None, ["model.name=cnn", "model.channels=[4, 4]", "env.obs_mode=grid", "env.grid_lidar=true",
                              "env.hardcore=true", "env.bodies=[bipedal, dog]", "env.num_envs=2",
                              "algo.fragment_length=8", "algo.epochs=1", "algo.minibatches=1",
                              "env.max_episode_steps=20", *extra])


def test_config_threads_the_lidar_channel_to_the_model_spec():
    cfg = _cfg()
    sizes = EnvSizes.of(cfg.env, resolve_bodies(cfg.env.bodies))
    spec = model_spec(cfg.env, sizes)
    assert spec.grid_shape == (21, 24, 24) and spec.grid_lidar and spec.motor_shape == (2, 23, 23)
    plain = model_spec(_cfg("env.grid_lidar=false").env, sizes)
    assert plain.grid_shape == (20, 24, 24) and not plain.grid_lidar
    assert config_from_dict(to_dict(cfg)).env.grid_lidar
    with pytest.raises(ConfigError, match="grid_lidar"):
        load_config(None, ["env.grid_lidar=true"])  # obs_mode flat: no grid to put it in


def test_a_grid_lidar_config_trains_evaluates_and_checkpoints():
    from jsonwalker.learner.checkpoint import policy_from_checkpoint
    from jsonwalker.learner.evaluate import evaluate, evaluation_pairs
    from jsonwalker.learner.learner import Learner, build_policy
    from jsonwalker.learner.render import record_episode
    from jsonwalker.learner.sampler import Sampler

    cfg = _cfg()
    learner = Learner(cfg, device="cpu")
    assert learner.policy.spec.grid_shape == (21, 24, 24)
    conv = next(m for m in learner.policy.modules() if isinstance(m, torch.nn.Conv2d))
    assert conv.in_channels == 21
    sampler = Sampler(cfg, seed=0)
    assert sampler.grid_shape == (21, 24, 24) and sampler.grid_width == entries_bound(sampler.bodies, LIDAR)
    version, weights = learner.weights()
    sampler.set_weights(weights, version)
    frag = sampler.sample()
    dense = obs_to_torch(frag.obs, grid_shape=sampler.grid_shape)["body_grid"]
    assert dense.shape == (8, 2, 21, 24, 24) and dense[:, :, 20].sum() > 0
    for i in range(2):  # the sampler's batched grids are the env's own
        own = sampler.grids.observe_one(i)["body_grid"]
        now = obs_to_torch(sampler.obs, grid_shape=sampler.grid_shape)["body_grid"][i].numpy()
        np.testing.assert_array_equal(_bits(now), _bits(own))
    metrics = learner.update([frag])
    assert learner.version == 1 and math.isfinite(metrics["approx_kl"])

    rebuilt = build_policy(config_from_dict(to_dict(cfg)))
    assert rebuilt.spec == learner.policy.spec
    policy, ckpt_cfg = policy_from_checkpoint(learner.checkpoint())
    assert ckpt_cfg.env.grid_lidar and policy.spec.grid_shape == (21, 24, 24) and policy.spec.grid_lidar
    result = evaluate(policy, sampler.bodies, evaluation_pairs(sampler.bodies, 1), max_episode_steps=5,
                      hardcore=True, num_envs=2, obs_mode="grid")
    assert len(result.returns) == 2 and all(1 <= n <= 5 for n in result.lengths)
    frames, _ = record_episode(policy, "dog", max_episode_steps=3, hardcore=True, obs_mode="grid")
    assert len(frames) == 4
    sampler.close()
