"""The batched encoder (bodies.grid_batch) and the sampler's grid observations (learner.grid_obs) give the
same grids, bit for bit, as each environment's own single encode."""

from __future__ import annotations

import numpy as np
import pytest

from jsonwalker.bodies import load_body
from jsonwalker.bodies.grid import GridSpec
from jsonwalker.bodies.grid_layout import BodyGrid, entries_bound
from jsonwalker.bodies.grid_batch import GridBatch
from jsonwalker.bodies.grid_sparse import densify, to_sparse
from jsonwalker.bodies.walker import JSONWalker
from jsonwalker.learner.config import load_config
from jsonwalker.learner.observations import obs_to_torch
from jsonwalker.learner.sampler import Sampler

MIX = ["bipedal", "humanoid", "centipede", "dog", "raptor", "humanoid-feet"]


def _bits(a):
    return np.ascontiguousarray(a).view(np.uint32)


def _envs(names, **kw):
    bodies = [load_body(n) for n in names]
    pad_obs, pad_act = max(b.obs_size for b in bodies), max(b.action_size for b in bodies)
    envs = [JSONWalker(body=b, pad_obs=pad_obs, pad_action=pad_act, **kw) for b in bodies]
    return bodies, envs, pad_obs, pad_act


def test_batch_matches_single_encodes_across_bodies_and_body_changes():
    bodies, envs, pad_obs, pad_act = _envs(MIX)
    batch = GridBatch(GridSpec(), len(envs), pad_obs, entries_bound(bodies), pad_act)
    for i, e in enumerate(envs):
        e.reset(seed=i)
        batch.set(i, e.grid_layout)
    rng = np.random.default_rng(0)
    shared = swaps = 0
    for t in range(150):
        for i, e in enumerate(envs):
            _, _, term, trunc, _ = e.step(rng.uniform(-1, 1, pad_act).astype(np.float32))
            if term or trunc or (t % 40 == 39 and i == 0):  # and a body change mid-run
                e.reset(seed=t, options={"body": bodies[(i + t) % len(bodies)]})
                batch.set(i, e.grid_layout)
                swaps += 1
        for i, e in enumerate(envs):
            r = e.grid_rotations()
            batch.rotations[i, : len(r)] = r
        sparse, motors = batch.encode(np.stack([e._obs for e in envs]))
        assert sparse.index.shape == (len(envs), batch.width) and sparse.index.dtype == np.int16
        dense = densify(sparse)
        for i, e in enumerate(envs):
            grid, cells = e.encode_grid()  # the env's own grid observation
            np.testing.assert_array_equal(_bits(dense[i]), _bits(grid))
            np.testing.assert_array_equal(motors[i], cells)
            shared += len(np.unique(sparse.index[i, : sparse.count[i]])) < sparse.count[i]
            torch_dense = obs_to_torch(
                {"body_grid.index": sparse.index[i:i + 1], "body_grid.values": sparse.values[i:i + 1],
                 "body_grid.count": sparse.count[i:i + 1]}, grid_shape=grid.shape)["body_grid"][0].numpy()
            np.testing.assert_array_equal(_bits(torch_dense), _bits(grid))
    assert swaps >= 3 and shared > 0  # slots changed body, and cells with several writers occurred


def test_lone_negative_zero_and_means_agree_with_the_single_encode():
    """Colliding writers are averaged alike in both encoders, and -0.0 readings are stored as +0.0 by both
    (so they are no entries of the compact form)."""
    body = load_body("humanoid")
    layout = BodyGrid(body)
    batch = GridBatch(layout.spec, 2, body.obs_size, layout.max_entries, layout.max_motors)
    batch.set(0, layout)
    batch.set(1, layout)
    rng = np.random.default_rng(1)
    angles = np.array([body.parts[i].angle for i in layout.angle_parts])
    rotations = np.stack([np.cos(angles), np.sin(angles)], 1).ravel()
    features = rng.normal(size=(2, body.obs_size)).astype(np.float32)
    features[0, :layout.n_features] = -0.0
    batch.rotations[:, : len(rotations)] = rotations
    dense = densify(batch.encode(features)[0])
    for i in range(2):
        grid = layout.encode_rotations(np.append(rotations, 1.0), features[i])[0]
        np.testing.assert_array_equal(_bits(layout.encode(layout.pose_of(rotations), features[i])[0]), _bits(grid))
        np.testing.assert_array_equal(_bits(dense[i]), _bits(grid))
    assert not (_bits(dense) == 0x80000000).any()
    canonical = to_sparse(dense)
    occupied = np.count_nonzero(dense[0][list(layout.spec.occupancy_channels)])
    assert canonical.count[0] == occupied < canonical.count[1] <= layout.max_entries  # grid 0: occupancy only


def test_bad_slots_are_refused_with_the_body_named():
    small, big = load_body("bipedal"), load_body("centipede")
    batch = GridBatch(GridSpec(), 2, big.obs_size, BodyGrid(small).max_entries, 4)
    with pytest.raises(ValueError, match="centipede.*grid entries"):
        batch.set(0, BodyGrid(big))
    with pytest.raises(ValueError, match="laid out on"):
        batch.set(0, BodyGrid(small, {"width": 16}))
    batch.set(0, BodyGrid(small))
    with pytest.raises(RuntimeError, match=r"slots \[1\] have no body"):
        batch.encode(np.zeros((2, big.obs_size), np.float32))
    batch.set(1, BodyGrid(small))
    with pytest.raises(ValueError, match="shape"):
        batch.encode(np.zeros((2, 3), np.float32))


@pytest.mark.parametrize("mode", ["grid", "flat+grid"])
def test_sampler_grid_observations_are_the_env_grid_mode(mode):
    """The sampler's envs run flat and their grids are batch-encoded: what a model sees is what the env's
    own obs_mode would have given (same keys, dtypes, and grids bit for bit)."""
    cfg = load_config(None, [f"env.obs_mode={mode}", "env.num_envs=3", "env.bodies=[bipedal, humanoid, dog]",
                             "model.name=" + ("flatmlp" if mode == "flat+grid" else "cnn"), "algo.fragment_length=4"])
    sampler = Sampler(cfg, seed=2)
    for _ in range(3):
        sampler.sample()
        walkers = [e.unwrapped for e in sampler.envs]
        assert all(w.obs_mode == "flat" for w in walkers)
        dense = obs_to_torch(sampler.obs, grid_shape=sampler.grid_shape)
        for i, w in enumerate(walkers):
            own = sampler.grids.observe_one(i)
            space = JSONWalker(body=w.body, obs_mode=mode, pad_obs=w.observation_space.shape[0],
                               pad_action=w.action_space.shape[0]).observation_space
            assert set(own) == set(space.spaces)
            assert space.contains({k: dense[k][i].numpy() for k in own})
            for k, v in own.items():
                np.testing.assert_array_equal(dense[k][i].numpy().view(np.uint8), v.view(np.uint8), err_msg=k)


def test_a_new_episode_is_picked_up_by_observe():
    """GridObservations notices each env's new episode itself (new Box2D parts, here a new body too)."""
    from jsonwalker.bodies.grid_observations import GridObservations

    bodies, envs, pad_obs, _ = _envs(["bipedal", "dog"])
    grid_obs = GridObservations(envs, "grid", entries_bound(bodies))
    for i, e in enumerate(envs):
        e.reset(seed=i)
    grid_obs.observe(np.stack([e._obs for e in envs]))
    envs[0].reset(seed=5, options={"body": bodies[1]})
    flat = np.stack([e._obs for e in envs])
    got = obs_to_torch(grid_obs.observe(flat), grid_shape=grid_obs.grid_shape)["body_grid"].numpy()
    for i, e in enumerate(envs):
        np.testing.assert_array_equal(_bits(got[i]), _bits(e.encode_grid()[0]))
