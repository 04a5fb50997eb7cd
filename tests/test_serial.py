"""A tiny serial training job end to end: real envs, a real MLflow SQLite store, checkpoints, resume, CLI."""

import json
import sys

import mlflow
import pytest
import torch
from pathlib import Path

from jsonwalker.learner.config import load_config
from jsonwalker.learner.serial import train_serial
from jsonwalker.learner.mlflow_store import setup
from jsonwalker.learner.stored_checkpoints import latest_checkpoint
from jsonwalker.learner.tracking import metric_key
from jsonwalker.service.cli import main

torch.set_num_threads(1)
CONFIGS = Path(__file__).resolve().parents[1] / "configs"
OVERRIDES = ["env.num_envs=2", "algo.fragment_length=16", "model.hidden=[16]", "model.lstm=8", "algo.epochs=1",
             "env.max_episode_steps=20", "train.checkpoint_every=1", "eval.every=2", "eval.episodes=1",
             "tracking.experiment=tiny", "tracking.register_as=tiny"]


@pytest.fixture()
def store(tmp_path, monkeypatch, new_store):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", new_store(tmp_path))
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    return tmp_path


def test_serial_run_checkpoints_resume_and_cli(store, capsys):
    cfg = load_config(str(CONFIGS / "canonical-mlp.yaml"), OVERRIDES + ["train.total_steps=64"])
    result = train_serial(cfg, log=lambda s: None)
    assert (result.env_steps, result.iterations) == (64, 2)
    setup()
    client = mlflow.MlflowClient()
    run = client.get_run(result.run_id)
    assert run.data.params["algo.lr"] == "0.0003" and run.data.params["model.lstm"] == "8"
    for key in ("return_mean", "env_steps_per_s", "learner_samples_per_s", "policy_loss", "value_loss", "entropy",
                "approx_kl", "clip_fraction", "grad_norm", "episode_length_mean", "eval/return_mean"):
        assert metric_key(key) in run.data.metrics, key
    assert [m.step for m in client.get_metric_history(result.run_id, "learner/policy_loss")] == [32, 64]
    assert [m.value for m in client.get_metric_history(result.run_id, "learner/values_reused")] == [1.0, 1.0]  # lag 0
    wall, spent = run.data.metrics["eval/wall_seconds"], run.data.metrics["eval/eval_seconds"]
    assert 0 < spent < wall < result.seconds
    sys.path.insert(0, str(CONFIGS.parent / "benchmarks"))
    from learning_canonical import time_to_solve

    mean = run.data.metrics["eval/return_mean"]
    assert time_to_solve(result.run_id, target=mean - 1).startswith("64 env steps, ")  # the eval at update 2
    assert time_to_solve(result.run_id, target=mean + 1).startswith("not reached")
    models = mlflow.search_logged_models(experiment_ids=[run.info.experiment_id], output_format="list")
    assert sorted(int(m.params["env_steps"]) for m in models) == [32, 64]  # one LoggedModel per checkpoint
    assert {m.source_run_id for m in models} == {result.run_id}
    ckpt = latest_checkpoint(result.run_id)
    assert (ckpt["step"], ckpt["iteration"], ckpt["version"]) == (64, 2, 2)

    # --resume: same run, continues at the same step count with the optimizer state
    cfg2 = load_config(str(CONFIGS / "canonical-mlp.yaml"), OVERRIDES + ["train.total_steps=96"])
    resumed = train_serial(cfg2, resume=result.run_id, log=lambda s: None)
    assert resumed.run_id == result.run_id and (resumed.env_steps, resumed.iterations) == (96, 3)
    assert [m.step for m in client.get_metric_history(result.run_id, "learner/policy_loss")] == [32, 64, 96]
    after = latest_checkpoint(result.run_id)
    steps_per_update = int(ckpt["optimizer"]["state"][0]["step"]) // 2
    assert after["step"] == 96 and int(after["optimizer"]["state"][0]["step"]) == 3 * steps_per_update
    carried = ckpt["episodes"]["returns"]                  # the training-return window went on from it
    assert carried and after["episodes"]["returns"][:len(carried)] == carried
    # `train --resume RUN_ID` alone (what a stopped job prints): the run's own config, --set on top
    assert main(["train", "--serial", "--resume", result.run_id, "--set", "train.total_steps=128"]) == 0
    last = latest_checkpoint(result.run_id)
    assert last["step"] == 128 and last["config"]["model"]["lstm"] == 8 and last["config"]["env"]["num_envs"] == 2
    assert main(["train", "--serial"]) == 2
    assert "train needs --config PRESET (or --resume RUN_ID" in capsys.readouterr().err

    # the registered model's alias resolves for evaluate and render
    assert main(["evaluate", "--model", "models:/tiny@latest-serial", "--bodies", "bipedal", "--episodes", "2",
                 "--steps", "20", "--envs", "2", "--out", str(store / "eval.json")]) == 0
    data = json.loads((store / "eval.json").read_text())
    assert data["per_body"]["bipedal"]["episodes"] == 2 and len(data["episodes"]) == 2
    assert "bipedal" in capsys.readouterr().out
    assert main(["render", "--model", result.run_id, "--body", "bipedal", "--steps", "5",
                 "--out", str(store / "e.gif")]) == 0
    assert (store / "e.gif").stat().st_size > 0
