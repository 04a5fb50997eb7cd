"""Body sampling: uniform as before, or prioritised toward the bodies with low returns (learner.body_sampling)."""

import numpy as np
import pytest
import torch

from jsonwalker.learner.body_sampling import BodyChooser
from jsonwalker.learner.config import load_config
from jsonwalker.learner.sampler import Sampler

torch.set_num_threads(1)


def test_uniform_draws_the_stream_earlier_versions_drew():
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    chooser = BodyChooser(5, a)
    chooser.record(2, -100.0)                      # returns do not move a uniform draw
    assert [chooser.draw() for _ in range(50)] == [int(b.integers(5)) for _ in range(50)]


def test_prioritized_favours_low_returns_and_keeps_a_floor():
    chooser = BodyChooser(4, np.random.default_rng(0), "prioritized", mix=0.5, beta=0.3)
    assert np.allclose(chooser.probabilities().sum(), 1.0)
    for body, ret in ((0, 300.0), (1, 250.0), (2, -100.0)):   # body 3 never seen: ranks first
        chooser.record(body, ret)
    p = chooser.probabilities()
    assert p[3] > p[2] > p[1] > p[0] >= (1 - 0.5) / 4 - 1e-12
    chooser.record(3, 310.0)
    p = chooser.probabilities()
    assert p.argmax() == 2 and p.argmin() == 3
    draws = np.bincount([chooser.draw() for _ in range(4000)], minlength=4) / 4000
    assert draws == pytest.approx(p, abs=0.03)
    chooser.record(2, 400.0)                      # a moving average: one good episode moves it part way
    assert chooser.score[2] == pytest.approx(0.8 * -100 + 0.2 * 400)


def test_a_prioritized_sampler_is_seeded_and_learns_which_bodies_fall(tmp_path):
    over = ["env.bodies=[bipedal, bipedal-s02-k0]", "env.num_envs=4", "algo.fragment_length=64",
            "env.max_episode_steps=64", "model.hidden=[16]", "model.lstm=0", "env.body_sampling=prioritized"]
    cfg = load_config(None, over)
    runs = []
    for _ in range(2):
        torch.manual_seed(0)                       # the same weights and action noise
        sampler = Sampler(cfg, seed=3)
        frags = [sampler.sample() for _ in range(3)]
        runs.append((np.concatenate([f.body_ids for f in frags]), sampler.chooser.score.copy()))
        sampler.close()
    assert np.array_equal(runs[0][0], runs[1][0]) and np.array_equal(runs[0][1], runs[1][1])
    assert not np.isnan(runs[0][1]).any()          # both bodies' returns recorded
    with pytest.raises(ValueError, match="env.body_sampling must be uniform or prioritized"):
        load_config(None, ["env.body_sampling=hardest"])
