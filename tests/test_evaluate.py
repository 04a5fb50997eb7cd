"""Deterministic evaluation: same model and (body, seed) pairs -> the same numbers; the summary statistics."""

import csv
import json

import pytest
import torch

from jsonwalker.learner.config import load_config
from jsonwalker.learner.envs import resolve_bodies
from jsonwalker.learner.evaluate import EvalResult, evaluate, evaluation_pairs
from jsonwalker.learner.learner import build_policy

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup():
    cfg = load_config(None, ["env.bodies=[bipedal, humanoid]", "model.hidden=[32, 32]", "model.lstm=16"])
    torch.manual_seed(0)
    policy = build_policy(cfg)
    bodies = resolve_bodies(cfg.env.bodies)
    return policy, bodies, evaluation_pairs(bodies, episodes=3, seed=100)


def test_pairs_are_fixed():
    bodies = resolve_bodies("bipedal,dog")
    assert evaluation_pairs(bodies, 2, seed=7) == [(0, 7), (0, 8), (1, 7), (1, 8)]


def test_same_model_same_pairs_same_numbers(setup):
    policy, bodies, pairs = setup
    a = evaluate(policy, bodies, pairs, max_episode_steps=60, num_envs=4)
    b = evaluate(policy, bodies, pairs, max_episode_steps=60, num_envs=4)
    assert a.returns == b.returns and a.lengths == b.lengths
    assert len(set(a.returns)) > 1  # the seeds do give different terrains / pushes
    # a pair's episode does not depend on which pairs run beside it (only float rounding of the batch shape)
    fewer = evaluate(policy, bodies, pairs[:2], max_episode_steps=60, num_envs=4)
    assert fewer.returns == pytest.approx(a.returns[:2], abs=1e-3)



@pytest.mark.parametrize("extra", [[], ["model.name=transformer", "env.obs_mode=tokens", "model.d_model=16",
                                        "model.layers=1", "model.heads=2", "model.ff=16"]])
def test_the_policy_runs_only_on_envs_still_in_an_episode(extra):
    """Once the pairs run out, finished envs leave the policy's batch: it computes each env step of each
    episode exactly once (the rows it is given add up to the episodes' lengths), the recurrent state of the
    envs still running carried through the shrinking batch, and the numbers stay deterministic."""
    cfg = load_config(None, ["env.bodies=[bipedal, humanoid]", "model.hidden=[32, 32]", "model.lstm=16", *extra])
    torch.manual_seed(0)
    policy = build_policy(cfg)
    bodies = resolve_bodies(cfg.env.bodies)
    pairs = evaluation_pairs(bodies, episodes=3, seed=100)
    rows: list[int] = []
    act = policy.act_mean

    def counting(obs, state, starts):
        rows.append(len(starts))
        return act(obs, state, starts)

    policy.act_mean = counting
    obs_mode = cfg.env.obs_mode
    r = evaluate(policy, bodies, pairs, max_episode_steps=80, num_envs=4, obs_mode=obs_mode)
    assert sum(rows) == sum(r.lengths) and max(rows) == 4 and min(rows) < 4
    again = evaluate(policy, bodies, pairs, max_episode_steps=80, num_envs=4, obs_mode=obs_mode)
    assert again.returns == r.returns and again.lengths == r.lengths

def test_summary_statistics_and_files(tmp_path):
    r = EvalResult(["a", "b"], [(0, 1), (0, 2), (1, 1), (1, 2)], [350.0, 150.0, 310.0, 305.0], [1, 2, 3, 4])
    assert r.per_body["a"] == pytest.approx({"mean": 250.0, "std": 100.0, "min": 150.0, "max": 350.0, "episodes": 2,
                                             "solved": True, "success_rate": 0.5})
    assert r.per_body["b"]["solved"] and r.per_body["b"]["success_rate"] == 1.0
    r2 = EvalResult(["a"], [(0, 1)], [200.0], [5])
    assert not r2.per_body["a"]["solved"]  # solved means a mean above 200
    assert r.solved_fraction == 1.0 and r.mean == pytest.approx(278.75)
    rows = list(csv.DictReader(r.write(tmp_path / "e.csv").open()))
    assert [row["body"] for row in rows] == ["a", "b"] and float(rows[0]["mean"]) == 250.0
    data = json.loads(r.write(tmp_path / "e.json").read_text())
    assert len(data["episodes"]) == 4 and data["episodes"][2] == {"body": "b", "seed": 1, "return": 310.0, "length": 3}


def test_a_body_that_does_not_fit_is_an_error(setup):
    policy, _, _ = setup
    with pytest.raises(ValueError, match="does not fit"):
        evaluate(policy, resolve_bodies("centipede"), [(0, 0)], max_episode_steps=5)


def test_grid_mode_evaluation_is_the_envs_own_grid_mode():
    """evaluate() encodes the grids of its envs in one batch; one env in obs_mode="grid", stepped by hand
    with the same policy, gives the same returns bit for bit."""
    import numpy as np

    from jsonwalker.bodies.walker import JSONWalker
    from jsonwalker.learner.observations import obs_to_torch

    cfg = load_config(None, ["env.bodies=[bipedal, dog]", "env.obs_mode=grid", "model.name=cnn",
                             "model.channels=[4, 4]"])
    torch.manual_seed(1)
    policy = build_policy(cfg).eval()
    bodies = resolve_bodies(cfg.env.bodies)
    pairs = evaluation_pairs(bodies, episodes=1, seed=300)
    got = evaluate(policy, bodies, pairs, max_episode_steps=40, num_envs=1, obs_mode="grid")
    spec = policy.spec
    for (b, seed), ret in zip(pairs, got.returns):
        env = JSONWalker(body=bodies[b], obs_mode="grid", pad_obs=spec.obs_dim, pad_action=spec.action_dim)
        obs, _ = env.reset(seed=seed)
        state, total, start = policy.initial_state(1, "cpu"), 0.0, True
        for _ in range(40):
            obs_t = obs_to_torch({k: np.asarray(v)[None] for k, v in obs.items()})
            mask = torch.as_tensor(np.arange(spec.action_dim)[None] < bodies[b].action_size)
            step = policy.act(obs_t, state, torch.tensor([start]), mask, deterministic=True)
            state, start = step.state, False
            obs, r, term, _, _ = env.step(np.clip(step.actions.numpy()[0], -1, 1))
            total += float(r)
            if term:
                break
        assert total == ret


def test_video_frames_say_body_checkpoint_and_return(setup):
    """Each frame of a labelled episode carries the body, the checkpoint and the return so far in a band
    across its top (service.validation's videos pass the step name); the rest of the frame is the scene."""
    from jsonwalker.learner.render import record_episode

    policy, bodies, _ = setup
    steps: list[int] = []
    plain, ret = record_episode(policy, bodies[0], max_episode_steps=3, progress=steps.append)
    assert steps == [1, 1, 1]   # render's progress bar: one tick per step
    labelled, ret2 = record_episode(policy, bodies[0], max_episode_steps=3, label="step-000012288")
    assert ret2 == ret and len(labelled) == len(plain) == 4
    for a, b in zip(plain, labelled):
        assert a.shape == b.shape and (a[20:] == b[20:]).all()   # the scene untouched below the band
        assert (b[:15] != a[:15]).any() and (b[:15] == 0).mean() > 0.8   # a black band with (white) text

    # the text is the running return: frames before and after a step differ in the band when it changes
    assert any((x[:15] != y[:15]).any() for x, y in zip(labelled, labelled[1:]))


def test_bodies_that_share_a_name_keep_a_row_each(tmp_path):
    """Two folders' walker.json are two bodies: each keeps its row (the table, the CSV, the checkpoint's bodies),
    keyed by its path. Before, the second replaced the first while the episode counts still held both."""
    from jsonwalker.bodies.datasets import dataset_path
    from jsonwalker.learner.checkpoint import checkpoint_bodies
    from jsonwalker.learner.learner import Learner
    from jsonwalker.service.report import body_rows

    d = dataset_path("paper-bipedal")
    for folder, src in (("a", "train/bipedal-s01-k0.json"), ("b", "train/bipedal-s04-k3.json")):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "walker.json").write_bytes((d / src).read_bytes())
    spec = f"{tmp_path / 'a/walker.json'},{tmp_path / 'b/walker.json'}"
    cfg = load_config(None, [f"env.bodies={spec}", "model.hidden=[16]", "model.lstm=0", "env.num_envs=2"])
    bodies = resolve_bodies(spec)
    assert [b.name for b in bodies] == ["walker", "walker"]
    result = evaluate(build_policy(cfg, bodies), bodies, evaluation_pairs(bodies, 1), max_episode_steps=20)
    keys = [str(tmp_path / "a/walker.json"), str(tmp_path / "b/walker.json")]
    assert list(result.per_body) == keys
    rows = list(csv.DictReader(result.write(tmp_path / "e.csv").open()))
    assert [row["body"] for row in rows] == keys
    assert [r["body"] for r in body_rows({"test": result})] == keys
    carried = checkpoint_bodies(Learner(cfg).checkpoint())
    assert len(carried) == 2 and carried[0].to_dict() != carried[1].to_dict()
    with pytest.raises(ValueError, match="two bodies share the key 'walker'"):
        EvalResult(["walker", "walker"], [(0, 1), (1, 1)], [1.0, 2.0], [1, 1])


def test_progress_counts_env_steps_so_an_eta_moves_mid_episode(setup):
    """evaluate() reports progress every batch step, not only when an episode ends (with its envs side by side
    they end together, and a bar over episodes stood still until then): an episode that ends early counts its
    remaining steps, so the total is pairs x step limit."""
    policy, bodies, pairs = setup
    calls: list[int] = []
    result = evaluate(policy, bodies, pairs, max_episode_steps=60, num_envs=len(pairs), progress=calls.append)
    assert sum(calls) == len(pairs) * 60
    first_end = min(result.lengths)
    assert len(calls) == max(result.lengths) and all(k > 0 for k in calls)
    assert sum(calls[: first_end - 1]) == (first_end - 1) * len(pairs)   # every env's step counted as it went
