"""benchmarks/distill_probe.py with the shipped canonical teacher, real Box2D and a small ConvLSTM student."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from jsonwalker.bodies import load_body
from jsonwalker.learner.checkpoint import policy_from_checkpoint, resolve_checkpoint
from jsonwalker.learner.config import load_config
from jsonwalker.learner.learner import build_policy

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("distill_probe", ROOT / "benchmarks" / "distill_probe.py")
probe = importlib.util.module_from_spec(_spec)
sys.modules["distill_probe"] = probe   # its dataclass looks its module up there
_spec.loader.exec_module(probe)

SMALL = ["env.bodies=bipedal", "env.num_envs=2", "algo.fragment_length=32", "algo.bptt_length=16",
         "model.channels=[4, 4]"]


def student_and_teacher():
    cfg = load_config(ROOT / "configs" / "table1" / "convlstm.yaml", SMALL)
    torch.manual_seed(0)
    teacher, _ = policy_from_checkpoint(resolve_checkpoint("zoo:table1-canonical-mlp"))
    return cfg, build_policy(cfg).eval(), teacher


def test_labels_are_the_teachers_clipped_actions_and_the_teacher_acts_in_round_zero():
    cfg, student, teacher = student_and_teacher()
    body = load_body("bipedal")
    walkers = probe.Walkers(student, [body], 2, seed=0)
    frag, _, _ = probe.collect(walkers, teacher, student, 32, False, teacher.initial_state(2),
                               student.initial_state(2))
    assert frag.target.shape == (32, 2, 4) and frag.mask.all() and frag.starts[0].all()
    assert np.abs(frag.target).max() <= 1.0 and np.abs(frag.target).max() > 0.5
    # the teacher drove: replaying its labels from the same resets reproduces the labels' observations
    replay = probe.Walkers(student, [body], 2, seed=0)
    grids0 = replay.grids.observe(replay.flat)
    np.testing.assert_array_equal(grids0["body_grid.values"], frag.obs["body_grid.values"][0])
    for t in range(5):
        replay.step(frag.target[t])
    np.testing.assert_array_equal(replay.grids.observe(replay.flat)["body_grid.values"],
                                  frag.obs["body_grid.values"][5])


def test_training_lowers_the_imitation_loss():
    cfg, student, teacher = student_and_teacher()
    walkers = probe.Walkers(student, [load_body("bipedal")], 4, seed=1)
    t_state, s_state = teacher.initial_state(4), student.initial_state(4)
    pool = []
    for _ in range(2):
        frag, t_state, s_state = probe.collect(walkers, teacher, student, 32, False, t_state, s_state)
        student.update_normalizers(probe.obs_to_torch(frag.obs, "cpu", walkers.grids.grid_shape))
        pool.append(frag)
    opt = torch.optim.Adam(student.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    first = probe.train(student, opt, pool, 1, 16, 4, rng, walkers.grids.grid_shape)
    later = probe.train(student, opt, pool, 15, 16, 4, rng, walkers.grids.grid_shape)
    assert later < 0.7 * first


def test_the_probe_writes_its_rounds(tmp_path):
    probe.main(["--teacher", "zoo:table1-canonical-mlp", "--config", "configs/table1/convlstm.yaml",
                "--set", *SMALL, "--rounds", "2", "--fragments", "1", "--envs", "2", "--epochs", "1",
                "--episodes", "1", "--max-episode-steps", "300", "--ppo-steps", "64", "--threads", "1",
                "--out", str(tmp_path)])
    record = json.loads((tmp_path / "distill.json").read_text())
    assert [r["samples"] for r in record["rounds"]] == [64, 128]
    assert [r["acting"] for r in record["rounds"]] == ["teacher", "student"]
    assert record["teacher_eval"]["return_mean"] > 50         # the shipped champion walks: about 0.3 a step
    assert record["student"]["parameters"] == sum(p.numel() for p in student_and_teacher()[1].parameters())
    assert (tmp_path / "distill.png").stat().st_size > 1000
    assert [c["env_steps"] for c in record["ppo"]] == [64]        # one PPO update of 2 envs x 32 steps
    assert "eval_return_mean" in record["ppo"][-1]
    distilled = torch.load(tmp_path / "student.pt", weights_only=True)
    tuned = torch.load(tmp_path / "student-ppo.pt", weights_only=True)
    assert distilled["step"] == 0 and tuned["step"] == 64
    policy, _ = policy_from_checkpoint(tuned)                      # what `jsonwalker evaluate --model` loads
    assert not all(torch.equal(a, distilled["model"][k]) for k, a in policy.state_dict().items())


def test_a_grid_teacher_is_refused(tmp_path):
    with pytest.raises(SystemExit, match="flat model"):
        probe.main(["--teacher", "zoo:table1-convlstm", "--config", "configs/table1/convlstm.yaml",
                    "--set", *SMALL, "--out", str(tmp_path)])
