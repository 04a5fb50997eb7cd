"""A run that outlives its MLflow store: `train --state-file`, then `train --resume FILE.pt` in another store."""

from pathlib import Path

import mlflow
import pytest
import torch

from jsonwalker.learner.checkpoint import load_checkpoint
from jsonwalker.learner.mlflow_store import setup
from jsonwalker.learner.stored_checkpoints import latest_checkpoint
from jsonwalker.learner.tracking import LINEAGE_TAG, metric_history
from jsonwalker.service.cli import main

torch.set_num_threads(1)
CONFIGS = Path(__file__).resolve().parents[1] / "configs"
TINY = ["env.num_envs=2", "algo.fragment_length=16", "model.hidden=[16]", "model.lstm=8", "algo.epochs=1",
        "env.max_episode_steps=20", "train.checkpoint_every=2", "tracking.experiment=tiny", "tracking.register_as=tiny"]


def _use_store(monkeypatch, new_store, folder: Path) -> str:
    folder.mkdir(parents=True, exist_ok=True)
    uri = new_store(folder)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    mlflow.set_tracking_uri(uri)
    return uri


def test_a_state_file_continues_the_run_in_a_new_store(tmp_path, monkeypatch, new_store):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    state = tmp_path / "repo" / "state.pt"
    _use_store(monkeypatch, new_store, tmp_path / "machine1")
    assert main(["train", "--serial", "--config", str(CONFIGS / "canonical-mlp.yaml"), "--state-file", str(state),
                 "--set", *TINY, "train.total_steps=64"]) == 0
    first = load_checkpoint(state)
    run1 = first["run_id"]
    assert (first["step"], first["iteration"], first["lineage"]) == (64, 2, [run1])
    stored = latest_checkpoint(run1)              # the file is the run's newest state, bit for bit
    for key, value in stored["model"].items():
        assert torch.equal(first["model"][key], value), key

    _use_store(monkeypatch, new_store, tmp_path / "machine2")     # a fresh machine: only the file came along
    with pytest.raises(Exception):
        mlflow.MlflowClient().get_run(run1)
    assert main(["train", "--serial", "--resume", str(state), "--state-file", str(state),
                 "--set", "train.total_steps=96"]) == 0
    second = load_checkpoint(state)
    run2 = second["run_id"]
    assert run2 != run1 and second["lineage"] == [run1, run2]
    assert (second["step"], second["iteration"], second["version"]) == (96, 3, 3)
    per_update = int(first["optimizer"]["state"][0]["step"]) // 2
    assert int(second["optimizer"]["state"][0]["step"]) == 3 * per_update      # Adam went on, not restarted
    assert second["config"]["model"]["lstm"] == 8                              # the state's own config
    setup()
    client = mlflow.MlflowClient()
    run = client.get_run(run2)
    assert run.data.tags["jsonwalker.predecessor_run"] == run1
    assert run.data.tags[LINEAGE_TAG] == f"{run1},{run2}"
    assert run.data.tags["jsonwalker.continued_from"] == "state.pt at 64 env steps"
    assert run1 in run.data.tags["mlflow.note.content"]
    assert [m.step for m in metric_history(client, run2, "policy_loss")] == [96]   # the new run's part only
    assert first["episodes"]["returns"] == second["episodes"]["returns"][:len(first["episodes"]["returns"])]


def test_a_model_without_training_state_is_refused_as_a_state_file(tmp_path, monkeypatch, new_store, capsys):
    monkeypatch.chdir(tmp_path)
    _use_store(monkeypatch, new_store, tmp_path / "store")
    from jsonwalker.learner import zoo

    path = zoo.ZOO_DIR / "table1-mlp.pt"
    assert main(["train", "--serial", "--resume", str(path)]) == 2
    err = capsys.readouterr().err
    assert "table1-mlp.pt: a model without its training state (no optimizer state)" in err
    assert mlflow.search_runs(search_all_experiments=True).empty       # refused before any run was created


def test_a_state_file_with_a_damaged_best_is_refused_before_any_run(tmp_path, monkeypatch, new_store, capsys):
    """A state file's `best` (the earlier parts' best checkpoint) without its score: one line naming the file
    and what `best` needs, exit 2, no run created, the file untouched."""
    monkeypatch.chdir(tmp_path)
    _use_store(monkeypatch, new_store, tmp_path / "store")
    assert main(["train", "--serial", "--config", str(CONFIGS / "canonical-mlp.yaml"), "--state-file", "s.pt",
                 "--set", *TINY, "train.total_steps=64"]) == 0
    state = load_checkpoint(tmp_path / "s.pt")
    state["best"] = {"checkpoint": {"config": state["config"], "model": state["model"]}, "step": 64,
                     "protocol": "x", "run_id": state["run_id"]}                      # no score
    torch.save(state, tmp_path / "damaged.pt")
    before = (tmp_path / "damaged.pt").read_bytes()
    _use_store(monkeypatch, new_store, tmp_path / "store2")
    capsys.readouterr()
    assert main(["train", "--serial", "--resume", "damaged.pt", "--set", "train.total_steps=96"]) == 2
    err = capsys.readouterr().err
    assert ("damaged.pt: its 'best' (the best checkpoint of the earlier parts) is incomplete: needs checkpoint, "
            "step, score, protocol, run_id") in err
    assert mlflow.search_runs(search_all_experiments=True).empty
    assert (tmp_path / "damaged.pt").read_bytes() == before


def test_a_part_stops_with_its_state_and_validations_and_no_final_evaluation(ray_session, mlflow_store, tiny_job,
                                                                            tmp_path):
    """`train --part --stop-at N --state-file S` (or --max-minutes: the same stop): training stops at the first
    update at or past N env steps, its learning rate on train.total_steps's schedule; the run keeps its last
    checkpoint (validated) and its state, with its best validated checkpoint, is tagged as a part and runs no
    final evaluation; the part that reaches the budget does, on the best checkpoint of both parts."""
    from jsonwalker.learner.config import load_config
    from jsonwalker.learner.stored_checkpoints import checkpoint_from_model_uri, checkpoint_step
    from jsonwalker.service.driver import Driver
    from jsonwalker.service.selection import logged_models, model_metrics

    cfg = load_config(CONFIGS / "smoke.yaml", tiny_job + ["tracking.video_every_minutes=0", "algo.lr_schedule=linear",
                                                          "service.final_episodes=1"])
    state = tmp_path / "state.pt"
    lrs = []
    result = Driver(cfg, progress=False, state_file=str(state), part=True, stop_at=600,
                    on_update=lambda d, m: lrs.append(m["lr"])).run()
    assert result.status == "FINISHED" and 600 <= result.env_steps < 600 + 256 < cfg.train.total_steps
    assert result.report == {} and len(lrs) == result.iterations
    assert lrs[-1] == pytest.approx(cfg.algo.lr * (1 - (result.env_steps - 256) / cfg.train.total_steps), rel=0.05)
    client = mlflow.MlflowClient()
    run = client.get_run(result.run_id)
    assert run.data.tags["jsonwalker.part"] == f"{result.env_steps} of {cfg.train.total_steps} env steps"
    assert not any(k.startswith("final/") for k in run.data.metrics)
    assert not client.list_artifacts(result.run_id, "results")
    models = logged_models(result.run_id)
    assert models and all("Valid/return_mean" in model_metrics(m) for m in models)   # its validations done
    saved = load_checkpoint(state)
    assert saved["step"] == result.env_steps
    best, champion = saved["best"], result.champion        # the part's best validated checkpoint rides along
    assert (best["step"], best["run_id"]) == (champion["step"], result.run_id)
    assert best["score"] == pytest.approx(champion["score"]) and "optimizer" not in best["checkpoint"]
    logged = checkpoint_from_model_uri(f"models:/{champion['model_id']}")["model"]
    assert all(torch.equal(best["checkpoint"]["model"][k], v) for k, v in logged.items())

    rest = Driver(load_config(None, [], base=saved["config"]), resume=str(state), progress=False, part=True,
                  state_file=str(state)).run()                     # no limit: the part that ends the budget
    assert rest.status == "FINISHED" and rest.env_steps >= cfg.train.total_steps
    assert {f.path for f in client.list_artifacts(rest.run_id, "results")} >= {"results/results.md"}
    # the first part's best is a model of the second run, validated again (same protocol, the same score), and
    # the final evaluation judged the best of both parts' checkpoints
    models = logged_models(rest.run_id)
    (carried,) = [m for m in models if (m.tags or {}).get("carried_from") == result.run_id]
    assert carried.name == f"carried-step-{champion['step']:09d}"
    assert model_metrics(carried)["Valid/return_mean"] == pytest.approx(champion["score"], abs=1e-4)
    scores = {m.model_id: model_metrics(m)["Valid/return_mean"] for m in models}
    assert rest.champion["model_id"] == max(scores, key=scores.get)
    assert client.get_run(rest.run_id).data.tags["jsonwalker.best_model_id"] == rest.champion["model_id"]
    assert load_checkpoint(state)["best"]["score"] == pytest.approx(max(scores.values()))
    own = [f.path for f in client.list_artifacts(rest.run_id, "checkpoints")]   # --resume RUN takes its own states
    assert own and all(checkpoint_step(f) > result.env_steps for f in own)
    tags = client.get_run(rest.run_id).data.tags
    assert "jsonwalker.part" not in tags and rest.run_id != result.run_id
    assert tags["jsonwalker.predecessor_run"] == result.run_id
    assert tags[LINEAGE_TAG] == f"{result.run_id},{rest.run_id}"


@pytest.mark.parametrize("flags, message", [(["--serial", "--max-minutes", "5"], "--serial runs no final evaluation"),
                                            ([], "needs --max-minutes or --stop-at")])
def test_part_is_refused_where_it_means_nothing(flags, message, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--part", "--config", str(CONFIGS / "smoke.yaml"), *flags]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("value", ["1.5", "0", "-3", "many"])
def test_stop_at_takes_a_whole_number_of_env_steps(value, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["train", "--config", str(CONFIGS / "smoke.yaml"), "--stop-at", value])
    assert exit_.value.code == 2 and "--stop-at" in capsys.readouterr().err
