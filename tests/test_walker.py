"""JSONWalker behaviour: physics parity with BipedalWalker-v3, body switching, padding, reward, rendering."""

import copy
import json
import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d.bipedal_walker import SCALE, BipedalWalker, BipedalWalkerHeuristics

from jsonwalker import bodies
from jsonwalker.bodies.heuristic import v3_indices, v3_observation
from jsonwalker.bodies.walker import FINISH_X, JSONWalker

CANONICAL = json.loads(bodies.catalog.bundled_path("bipedal").read_text())


def _episode_pair(v3: gym.Env, jw: gym.Env, seed: int, actions):
    """Step both envs with the same actions until either ends; per-step (reward, end, hull) of each."""
    o3, _ = v3.reset(seed=seed)
    oj, _ = jw.reset(seed=seed)
    out3, outj = [], []
    for t in range(100_000):
        a = actions(t, o3)
        o3, r3, te3, tr3, _ = v3.step(a)
        oj, rj, tej, trj, _ = jw.step(a)
        h3, hj = v3.unwrapped.hull, jw.unwrapped.hull
        out3.append((r3, te3, tr3, h3.position.x, h3.position.y, h3.angle, o3))
        outj.append((rj, tej, trj, hj.position.x, hj.position.y, hj.angle, oj))
        if te3 or tr3 or tej or trj:
            break
    return out3, outj


def _assert_same_world(out3, outj):
    assert len(out3) == len(outj), "episodes end on different steps"
    r3, rj = np.array([o[0] for o in out3]), np.array([o[0] for o in outj])
    np.testing.assert_allclose(rj, r3, atol=1e-6, rtol=0)
    assert [o[1:3] for o in out3] == [o[1:3] for o in outj]
    np.testing.assert_allclose([o[3:6] for o in outj], [o[3:6] for o in out3], atol=1e-6, rtol=0)


@pytest.mark.parametrize("hardcore", [False, True], ids=["normal", "hardcore"])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_parity_random_actions(hardcore, seed):
    rng = np.random.default_rng(seed)
    acts = rng.uniform(-1, 1, (1600, 4)).astype(np.float32)
    v3 = gym.make("BipedalWalker-v3", hardcore=hardcore)
    jw = gym.make("jsonwalker/JSONWalker-v0", body="bipedal", hardcore=hardcore)
    out3, outj = _episode_pair(v3, jw, seed, lambda t, o: acts[t])
    _assert_same_world(out3, outj)


@pytest.mark.parametrize("hardcore", [False, True], ids=["normal", "hardcore"])
def test_parity_heuristic_whole_course(hardcore):
    """v3 driven by Gymnasium's controller; its actions replayed into JSONWalker, no time limit."""
    controller = BipedalWalkerHeuristics()
    v3 = BipedalWalker(hardcore=hardcore)
    jw = JSONWalker(body="bipedal", hardcore=hardcore)
    out3, outj = _episode_pair(v3, jw, 0, lambda t, o: controller.step_heuristic(o))
    _assert_same_world(out3, outj)
    ret = sum(o[0] for o in out3)
    if not hardcore:
        assert out3[-1][1] and out3[-1][3] > FINISH_X, "the heuristic should walk to the finish line"
        assert 300 < ret < 330, ret
    assert len(out3) > 300


def test_canonical_observation_holds_v3_numbers():
    """Hull, joint and lidar entries equal v3's observation step by step (contacts are counted, see docs)."""
    rng = np.random.default_rng(7)
    acts = rng.uniform(-1, 1, (400, 4)).astype(np.float32)
    v3 = gym.make("BipedalWalker-v3")
    jw = gym.make("jsonwalker/JSONWalker-v0", body="bipedal")
    out3, outj = _episode_pair(v3, jw, 7, lambda t, o: acts[t])
    idx = v3_indices(jw.unwrapped.obs_names)
    no_contacts = [i for i in range(24) if i not in (8, 13)]
    for o3, oj in zip(out3, outj):
        mapped = v3_observation(oj[6], idx)
        np.testing.assert_allclose(mapped[no_contacts], o3[6][no_contacts], atol=1e-5)


def test_same_seed_same_episode_other_seed_other_terrain():
    env = gym.make("jsonwalker/JSONWalker-v0", body="bipedal", hardcore=True)
    acts = np.random.default_rng(0).uniform(-1, 1, (60, 4)).astype(np.float32)

    def run(seed):
        obs = [env.reset(seed=seed)[0]]
        terrain = list(env.unwrapped.terrain_y)
        obs += [env.step(a)[0] for a in acts]
        return np.array(obs), terrain

    (a, ta), (b, tb), (c, tc) = run(5), run(5), run(6)
    np.testing.assert_array_equal(a, b)
    assert ta == tb and ta != tc


def test_an_episode_depends_only_on_its_seed_not_on_the_episodes_before_it():
    """v3 reuses its Box2D world across resets and its third episode here comes out different on a used env
    than on a fresh one; JSONWalker's does not (seeded evaluation replays episodes on used envs)."""
    used = gym.make("jsonwalker/JSONWalker-v0", body="bipedal")
    w = np.random.default_rng(0).normal(0, 0.3, (4, used.observation_space.shape[0])).astype(np.float32)

    def run(env, seed):
        o = env.reset(seed=seed)[0]
        obs = [o]
        for _ in range(100):   # a closed loop: the smallest difference in state grows
            o = env.step(np.tanh(w @ o).astype(np.float32))[0]
            obs.append(o)
        return np.array(obs)

    for seed in (1_000_000, 1_000_001, 1_000_002, 1_000_003):
        np.testing.assert_array_equal(run(used, seed), run(gym.make("jsonwalker/JSONWalker-v0", body="bipedal"), seed))


def test_reward_uses_the_hull_angle_whatever_the_key_order():
    """The original loader took the angle of the first listed body; here a leg comes first."""
    entries = {k: v for k, v in CANONICAL.items() if v["DataType"] == "Fixture"}
    order = ["BackThigh", "Hull"] + [k for k in CANONICAL if k not in entries and k not in ("BackThigh", "Hull")]
    entries.update({k: CANONICAL[k] for k in order})
    env = JSONWalker(body=entries)
    env.reset(seed=3)
    assert env.body.parts[0].name == "BackThigh" and env.hull.angle != env.parts[0].angle
    rng = np.random.default_rng(3)
    prev = 130 * env.hull.position.x / SCALE - 5 * abs(env.hull.angle)
    for _ in range(100):
        a = rng.uniform(-1, 1, 4).astype(np.float32)
        _, r, term, _, _ = env.step(a)
        if term:
            break
        shaping = 130 * env.hull.position.x / SCALE - 5 * abs(env.hull.angle)
        cost = sum(0.00035 * 80 * min(abs(float(x)), 1) for x in a)
        assert r == pytest.approx(shaping - prev - cost, abs=1e-9)
        prev = shaping


def test_switch_body_at_reset_with_padding():
    env = gym.make("jsonwalker/JSONWalker-v0", body="bipedal", pad_obs=200, pad_action=24)
    assert env.observation_space.shape == (200,) and env.action_space.shape == (24,)
    for name in ["bipedal", "humanoid", "dog", "bipedal"]:
        if name not in bodies.list_bodies():
            continue
        obs, info = env.reset(seed=0, options={"body": name})
        body = env.unwrapped.body
        assert info["body"] == name and obs.shape == (200,)
        assert not obs[body.obs_size:].any()
        assert env.observation_space.contains(obs)
        obs, *_ = env.step(env.action_space.sample())
        assert not obs[body.obs_size:].any()


def test_padded_actions_beyond_the_motors_are_ignored():
    a = np.random.default_rng(1).uniform(-1, 1, (50, 4)).astype(np.float32)
    padded = np.concatenate([a, np.ones((50, 4), np.float32)], axis=1)
    runs = []
    for acts, pad in ((a, None), (padded, 8)):
        env = JSONWalker(body="bipedal", pad_action=pad)
        env.reset(seed=2)
        runs.append([env.step(x)[:2] for x in acts])
    for (o1, r1), (o2, r2) in zip(*runs):
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2


def test_switching_to_a_body_of_another_size_without_padding_is_a_clear_error():
    env = gym.make("jsonwalker/JSONWalker-v0", body="bipedal")
    other = copy.deepcopy(CANONICAL)
    other["Hull"]["ReportState"] = False
    with pytest.raises(ValueError, match="pad_obs"):
        env.reset(options={"body": other})
    env.reset(seed=0)  # the env still works with its old body


def test_max_episode_steps_is_configurable():
    env = gym.make("jsonwalker/JSONWalker-v0", body="bipedal", max_episode_steps=30)
    env.reset(seed=0)
    for t in range(30):
        _, _, term, trunc, _ = env.step(np.zeros(4, np.float32))
        assert not term
    assert trunc and t == 29
    assert gym.make("jsonwalker/JSONWalker-v0").spec.max_episode_steps == 1600


def test_rgb_frames_show_the_body_in_its_file_colours():
    colored = copy.deepcopy(CANONICAL)
    colored["Hull"]["Color1"] = [1.0, 0.0, 0.0]
    env = gym.make("jsonwalker/JSONWalker-v0", body=colored, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8
    red = np.all(frame == (255, 0, 0), axis=-1)
    assert red.sum() > 500, "the hull should be painted in its Color1"
    rows, cols = np.nonzero(red)
    assert 200 < rows.mean() < 260 and 80 < cols.mean() < 160  # where the hull stands at reset


def test_env_pickles_through_ezpickle():
    env = JSONWalker(body="bipedal", hardcore=True)
    clone = pickle.loads(pickle.dumps(env))
    np.testing.assert_array_equal(env.reset(seed=4)[0], clone.reset(seed=4)[0])
    assert clone.hardcore


def test_check_env_canonical():
    from gymnasium.utils.env_checker import check_env

    check_env(gym.make("jsonwalker/JSONWalker-v0", body="bipedal").unwrapped, skip_render_check=True)


def test_too_short_an_action_is_a_clear_error():
    env = gym.make("jsonwalker/JSONWalker-v0", body="bipedal")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="4 motors"):
        env.step(np.zeros(3, np.float32))


def test_diverged_physics_ends_the_episode_instead_of_aborting():
    env = JSONWalker(body="bipedal")
    env.reset(seed=0)
    env.hull.linearVelocity = (float("nan"), float("nan"))
    obs, reward, terminated, truncated, info = env.step(np.zeros(4, np.float32))
    assert terminated and reward == -100 and info["physics_diverged"]
    assert np.all(obs == 0)
    env.reset(seed=0)  # and the env is usable again
    assert np.all(np.isfinite(env.step(np.zeros(4, np.float32))[0]))
