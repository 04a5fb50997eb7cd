"""The batched lidar (bodies.lidar.LidarBatch): bit for bit Box2D's ray casts, over bodies, terrains, episode ends
and resets; envs it cannot hold cast their own rays beside it; a sampler's fragments are the same with it as
without it."""

from __future__ import annotations

import platform

import gymnasium as gym
import numpy as np
import pytest

from jsonwalker import bodies  # noqa: F401  (registers jsonwalker/JSONWalker-v0)
from jsonwalker.bodies.lidar import LidarBatch
from jsonwalker.bodies.walker import JSONWalker
from jsonwalker.learner.config import load_config
from jsonwalker.learner.sampler import Sampler

# Box2D's float32 arithmetic is IEEE's where its build does not fuse multiply-adds (x86-64's default);
# elsewhere a hit may differ in the last bit.
ULPS = 0 if platform.machine() in ("x86_64", "AMD64") else 4
BODIES = ["bipedal", "bipedal-s01-k0", "bipedal-s06-k3", "dog", "centipede", "raptor"]


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    if ULPS == 0:
        return np.array_equal(a.view(np.uint32), b.view(np.uint32))
    return np.array_equal(np.isnan(a), np.isnan(b)) and bool(
        np.all(np.abs(a.view(np.int32).astype(np.int64) - b.view(np.int32).astype(np.int64))[~np.isnan(a)] <= ULPS))


def _envs(n: int, **kw) -> list[gym.Env]:
    return [gym.make("jsonwalker/JSONWalker-v0", body=BODIES[i % len(BODIES)], max_episode_steps=120,
                     disable_env_checker=True, **kw) for i in range(n)]


def test_the_batch_casts_what_box2d_casts_over_bodies_terrains_and_resets():
    """Two sets of envs with the same seeds and actions, one casting its own rays, one through the batch: the
    same observations (lidar entries included), rewards and ends, and the same hit points for the grid."""
    n, rng = 12, np.random.default_rng(0)
    own, held = _envs(n), _envs(n)
    batch = LidarBatch(held)
    assert batch.held.all()
    for i in range(n):
        a, _ = own[i].reset(seed=i)
        b, _ = held[i].reset(seed=i)
        assert _same(a, b)
    hits = ends = 0
    for t in range(400):
        actions = [rng.uniform(-1, 1, e.action_space.shape).astype(np.float32) * 0.7 for e in own]
        got = batch.step(held, actions)
        for i, env in enumerate(own):
            o, r, term, trunc, _ = env.step(actions[i])
            ob, rb, termb, truncb, _ = got[i]
            assert _same(o, ob) and r == rb and (term, trunc) == (termb, truncb), (t, i)
            w, wb = env.unwrapped, held[i].unwrapped
            assert _same(w.lidar_points(), wb.lidar_points()), (t, i)
            assert _same(w._obs, wb._obs)
            hits += sum(ray.fraction < 1 for ray in w.lidar)
            if term or trunc:
                ends += 1
                env.reset(seed=1000 + t * n + i)
                held[i].reset(seed=1000 + t * n + i)
    assert hits > 0.5 * 400 * n * 10 and ends > 2 * n  # rays that hit and episodes that ended both compared


def test_envs_it_cannot_hold_cast_their_own_rays_beside_it():
    """Hardcore terrain (stumps and stairs are polygons), an env's own grid mode and a render mode stay on
    Box2D's casts; in one batch with held envs every observation is still whole, and `live` skips envs."""
    mixed = [*_envs(2), *_envs(1, hardcore=True), *_envs(1, obs_mode="grid"), *_envs(1, render_mode="rgb_array")]
    batch = LidarBatch(mixed)
    assert batch.held.tolist() == [True, True, False, False, False]
    twins = [*_envs(2), *_envs(1, hardcore=True), *_envs(1, obs_mode="grid"), *_envs(1, render_mode="rgb_array")]
    for i, (a, b) in enumerate(zip(mixed, twins)):
        a.reset(seed=50 + i)
        b.reset(seed=50 + i)
    rng = np.random.default_rng(1)
    for t in range(60):
        actions = [rng.uniform(-1, 1, e.action_space.shape).astype(np.float32) for e in mixed]
        live = [t % 3 != 0 or i != 0 for i in range(len(mixed))]
        got = batch.step(mixed, actions, live)
        assert (got[0] is None) == (t % 3 == 0)
        for i, b in enumerate(twins):
            if not live[i]:
                continue
            want = b.step(actions[i])
            if want[2] or want[3]:
                mixed[i].reset(seed=t)
                b.reset(seed=t)
            o, w = got[i][0], want[0]
            if isinstance(o, dict):
                assert all(_same(o[k], w[k]) for k in o)
            else:
                assert _same(o, w) and not np.isnan(o).any(), (t, i)
    batch.release()
    assert not any(e.unwrapped.lidar_deferred for e in mixed)


def test_a_held_env_stepped_alone_leaves_its_lidar_to_the_batch_and_a_reset_is_whole():
    """A held env's own step writes no rays (the entries say no hit until the batch casts); its reset's
    observation is whole, as the one episode-start step casts its own."""
    env, twin = JSONWalker(body="bipedal"), JSONWalker(body="bipedal")
    LidarBatch([env])
    o, _ = env.reset(seed=3)
    w, _ = twin.reset(seed=3)
    assert _same(o, w) and (w[-10:] < 1).any()
    o = env.step(np.zeros(4, np.float32))[0]
    assert env.lidar_origin is not None and (o[-10:] == 1).all()
    assert (twin.step(np.zeros(4, np.float32))[0][-10:] < 1).any()


@pytest.mark.parametrize("extra", [[], ["env.obs_mode=grid", "env.grid_lidar=true", "model.name=cnn",
                                        "model.channels=[4, 4]"]])
def test_a_sampler_makes_the_same_fragments_with_the_batch_as_without(extra):
    """Sampler fragments (flat, or grids with the lidar channel from the batch's hit points) equal those of a
    sampler whose envs cast their own rays, bit for bit."""
    cfg = load_config(None, ["env.bodies=[bipedal, bipedal-s06-k3, dog]", "env.num_envs=4", "model.hidden=[16]",
                             "model.lstm=0", "algo.fragment_length=96", "env.max_episode_steps=70", *extra])
    import torch

    torch.manual_seed(0)
    a = Sampler(cfg, seed=5)
    torch.manual_seed(0)
    b = Sampler(cfg, seed=5)
    b.lidar.release()
    for k in range(2):
        torch.manual_seed(k)  # the same action noise for both
        fa = a.sample()
        torch.manual_seed(k)
        fb = b.sample()
        assert len(fa.episodes["return"]) > 0
        for key in fa.obs:
            assert np.array_equal(np.asarray(fa.obs[key]), np.asarray(fb.obs[key])), key
        assert np.array_equal(fa.rewards, fb.rewards) and np.array_equal(fa.actions, fb.actions)


def test_an_evaluation_gives_the_same_returns_with_the_batch_as_without(monkeypatch):
    """`evaluate` (its envs held by a batch) against the same evaluation with every env casting its own rays."""
    import torch

    from jsonwalker.learner import evaluate as ev
    from jsonwalker.learner.envs import resolve_bodies
    from jsonwalker.learner.learner import build_policy

    class OwnRays(LidarBatch):
        def __init__(self, envs):
            super().__init__(envs)
            self.release()

    cfg = load_config(None, ["env.bodies=[bipedal, bipedal-s04-k3]", "model.hidden=[32, 32]", "model.lstm=16"])
    torch.manual_seed(0)
    policy = build_policy(cfg)
    walkers = resolve_bodies(cfg.env.bodies)
    pairs = ev.evaluation_pairs(walkers, episodes=3, seed=40)
    batched = ev.evaluate(policy, walkers, pairs, max_episode_steps=150, num_envs=4)
    monkeypatch.setattr(ev, "LidarBatch", OwnRays)
    own = ev.evaluate(policy, walkers, pairs, max_episode_steps=150, num_envs=4)
    assert batched.returns == own.returns and batched.lengths == own.lengths
    assert sum(batched.lengths) > 3 * len(pairs)
