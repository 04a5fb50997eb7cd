"""The sampler: seeded body/terrain stream, fragments' layout, recurrent state at fragment starts."""

import numpy as np
import torch

from jsonwalker.learner.config import load_config
from jsonwalker.learner.fragments import concat
from jsonwalker.learner.learner import Learner
from jsonwalker.learner.sampler import Sampler

torch.set_num_threads(1)


def cfg():
    return load_config(None, ["env.bodies=[bipedal, humanoid, dog]", "env.num_envs=3", "algo.fragment_length=24",
                              "model.hidden=[16]", "model.lstm=8", "env.max_episode_steps=10"])


def test_same_seed_and_weights_same_fragments_and_a_body_per_episode():
    c = cfg()
    _, weights = Learner(c).weights()
    runs = []
    for _ in range(2):
        torch.manual_seed(0)  # the action noise
        s = Sampler(c, seed=11)
        s.set_weights(weights, 3)
        runs.append([s.sample(), s.sample()])
    for a, b in zip(*runs):
        for k, x in a.arrays().items():
            assert np.array_equal(x, b.arrays()[k]), k
    f1, f2 = runs[0]
    assert (f1.versions == 3).all() and f1.body_names == ("bipedal", "humanoid", "dog")
    # a new body may be drawn at every episode start, and only there
    ids = np.concatenate([f1.body_ids, f2.body_ids])
    starts = np.concatenate([f1.starts, f2.starts])
    assert len(np.unique(ids)) > 1
    assert ((ids[1:] == ids[:-1]) | starts[1:]).all()
    # padding: the action mask follows the body
    motors = np.array([b.action_size for b in s.bodies])
    assert (f1.action_mask.sum(-1) == motors[f1.body_ids]).all()
    # episodes of 10 steps end by the time limit: bootstrapped, and summarised
    assert f1.truncated.sum() == len(f1.episodes["return"]) and (f1.episodes["length"] == 10).all()
    # the state stored at a fragment's start is the sampler's state after the previous fragment
    assert set(f2.state) == {"h", "c"} and np.abs(f2.state["h"]).sum() > 0
    both = concat([f1, f2])
    assert both.shape == (24, 6) and len(both.episodes["return"]) == len(f1.episodes["return"]) + len(f2.episodes["return"])
