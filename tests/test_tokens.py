"""Limb-token observations (bodies.tokens, JSONWalker obs_mode "tokens"): the env's own, the batched ones and
the vector env's agree bit for bit; the tokens do not depend on the body file's key order; sizes are checked."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from jsonwalker import bodies
from jsonwalker.bodies.loader import parse_body
from jsonwalker.bodies.tokens import BodyTokens, TokenObservations


@pytest.mark.parametrize("name", ["bipedal", "dog", "centipede"])
def test_env_checker_passes_in_token_mode(name):
    env = gym.make("jsonwalker/JSONWalker-v0", body=name, obs_mode="tokens", disable_env_checker=True)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_own_batched_and_vector_tokens_agree():
    kw = dict(body="bipedal", pad_obs=74, pad_action=8, max_episode_steps=40, disable_env_checker=True)
    own = [gym.make("jsonwalker/JSONWalker-v0", obs_mode="tokens", max_tokens=8, **kw) for _ in range(2)]
    flat = [gym.make("jsonwalker/JSONWalker-v0", **kw) for _ in range(2)]
    vec = gym.make_vec("jsonwalker/JSONWalker-v0", num_envs=2, obs_mode="tokens", max_tokens=8, **kw)
    batch = TokenObservations([e.unwrapped for e in flat], 8)
    seeds, opts = [3, 4], [{"body": "dog"}, {"body": "bipedal"}]
    o_own = [e.reset(seed=s, options=o)[0] for e, s, o in zip(own, seeds, opts)]
    o_flat = np.stack([e.reset(seed=s, options=o)[0] for e, s, o in zip(flat, seeds, opts)])
    for i, o in enumerate(opts):
        vec.unwrapped.envs[i].unwrapped._set_body(bodies.load_body(o["body"]))
    o_vec, _ = vec.reset(seed=seeds)
    rng = np.random.default_rng(0)
    for _ in range(30):
        got = batch.observe(o_flat)
        for k in o_own[0]:
            want = np.stack([o[k] for o in o_own])
            np.testing.assert_array_equal(got[k], want, err_msg=k)
            np.testing.assert_array_equal(o_vec[k], want, err_msg=k)
        a = rng.uniform(-1, 1, (2, 8)).astype(np.float32)
        o_own = [e.step(x)[0] for e, x in zip(own, a)]
        o_flat = np.stack([e.step(x)[0] for e, x in zip(flat, a)])
        o_vec = vec.step(a)[0]
    assert got["token_mask"].sum(1).tolist() == [8, 4]
    for e in own + flat:
        e.close()
    vec.close()


def test_a_bigger_body_needs_max_tokens():
    env = gym.make("jsonwalker/JSONWalker-v0", body="bipedal", pad_obs=74, pad_action=8, obs_mode="tokens",
                   disable_env_checker=True)
    with pytest.raises(ValueError, match="max_tokens"):
        env.reset(seed=0, options={"body": "dog"})
    obs, _ = env.reset(seed=0)                                     # the env keeps its body
    assert env.unwrapped.body.name == "bipedal" and obs["tokens"].shape == (4, 22)
    env.close()


def test_tokens_do_not_depend_on_key_order():
    body = bodies.load_body("dog")
    entries = body.to_dict()
    reordered = parse_body(dict(reversed(list(entries.items()))), "reversed dog", name="dog")
    names_a = gym.make("jsonwalker/JSONWalker-v0", body=body).unwrapped.obs_names
    names_b = gym.make("jsonwalker/JSONWalker-v0", body=reordered).unwrapped.obs_names
    flat_a = np.random.default_rng(1).normal(size=len(names_a)).astype(np.float32)
    flat_b = flat_a[[names_a.index(n) for n in names_b]]
    a, b = BodyTokens(body).encode(flat_a), BodyTokens(reordered).encode(flat_b)
    for k in ("hull", "tokens", "token_mask"):
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    motor_b = {m.name: i for i, m in enumerate(reordered.motors)}
    order = [motor_b[m.name] for m in body.motors]
    np.testing.assert_array_equal(a["motor_tokens"], b["motor_tokens"][order])
