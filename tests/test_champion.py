"""The registered model's `@champion` across runs, in a real MLflow store: two runs register into one model
name (seeds 0 and 1, as two smoke jobs would), each with real checkpoints (learner checkpoints logged as
LoggedModels by learner.tracking) and validation results given their scores; the selection code
(service.selection) moves the alias. A third run validated on another protocol competes under a name of its
own. The alias must go only to a version that beats the holder, and every tag and description must agree
with it afterwards."""

from pathlib import Path

import mlflow
import pytest

from jsonwalker.learner.config import load_config
from jsonwalker.learner.envs import resolve_bodies
from jsonwalker.learner.evaluate import EvalResult, evaluation_pairs
from jsonwalker.learner.learner import Learner
from jsonwalker.learner.tracking import Tracker
from jsonwalker.service.job_input import split_specs
from jsonwalker.service.selection import (CHAMPION_TAGS, VALID_METRICS, ModelSelection, logged_models, model_metrics,
                               validation_protocol)

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "smoke.yaml"
NAME = "smoke"


def _job(cfg, scores: list[float]) -> tuple[str, list[dict], ModelSelection]:
    """One run: a checkpoint per score (real learner state, logged as a LoggedModel), each validated with
    every episode returning that score. Returns the run id, the checkpoints and the selection."""
    _, valid, _ = split_specs(cfg)
    bodies = resolve_bodies(valid)
    protocol = validation_protocol(valid, bodies, cfg.service.valid_episodes, cfg.eval.seed,
                                   cfg.env.max_episode_steps, cfg.env.hardcore)
    tracker = Tracker.start(cfg, log=lambda m: None)
    selection = ModelSelection(tracker, cfg.tracking.register_as or cfg.tracking.experiment, "champion", protocol)
    learner = Learner(cfg, device="cpu")
    checkpoints = []
    for i, score in enumerate(scores):
        ckpt = learner.checkpoint()
        ckpt["step"], ckpt["iteration"] = step, _ = 1000 * (i + 1), i + 1
        # as the driver does: the update's metrics at the checkpoint's step, held for the model (Tracker.hold)
        tracker.log_metrics({"return_mean": score - 1, "policy_loss": 0.5, "lr": 3e-4}, step=step)
        tracker.hold(step)
        model_id = tracker.log_checkpoint(ckpt, learner.policy)
        pairs = evaluation_pairs(bodies, cfg.service.valid_episodes, cfg.eval.seed)
        result = EvalResult([b.name for b in bodies], pairs, [score] * len(pairs), [100] * len(pairs))
        record = {"model_id": model_id, "step": ckpt["step"], "version": i}
        selection.record(record, result)
        checkpoints.append(record)
    tracker.end()
    return tracker.run_id, checkpoints, selection


def _holder(name: str):
    """The version behind NAME@champion, with `model_id` its LoggedModel (MLflow 3.18 leaves the field empty
    for a version registered from a models:/ URI; its source names the model)."""
    v = mlflow.MlflowClient().get_model_version_by_alias(name, "champion")
    v.mid = v.model_id or v.source.removeprefix("models:/")
    return v


def _consistent(client, experiment_ids: list[str]) -> None:
    """Every run's jsonwalker.champion_* tags name the alias holder of their registered model; every logged
    model says champion=yes only while it holds the alias."""
    holders = {}
    for run in client.search_runs(experiment_ids):
        tags = run.data.tags
        if "jsonwalker.champion_model_id" in tags:
            name = tags["jsonwalker.champion_registered_model"]
            v = _holder(name)
            assert v.mid == tags["jsonwalker.champion_model_id"], run.info.run_name
            assert str(v.version) == tags["jsonwalker.champion_version"] and v.run_id == run.info.run_id
            holders[name] = run.info.run_id
        for m in logged_models(run.info.run_id):
            name = tags["jsonwalker.registered_model"]
            yes = m.tags.get("champion") == "yes"
            assert yes == (_holder(name).mid == m.model_id), (run.info.run_name, m.name)
    return holders


def test_champion_across_runs(mlflow_store, tiny_job):
    client = mlflow.MlflowClient()
    cfg0 = load_config(CONFIG, tiny_job + ["train.seed=0"])
    cfg1 = load_config(CONFIG, tiny_job + ["train.seed=1"])

    # run A: 10, then 50 (takes the alias from its own first checkpoint), then 20 (does not)
    run_a, (a1, a2, a3), sel_a = _job(cfg0, [10.0, 50.0, 20.0])
    assert [c["champion"] for c in (a1, a2, a3)] == [True, True, False]
    assert _holder(NAME).mid == a2["model_id"] and str(_holder(NAME).version) == "2"

    # run B, same name and protocol: its first checkpoint (30) must be compared with A's holder (50) and lose
    run_b, (b1, b2), sel_b = _job(cfg1, [30.0, 60.0])
    assert sel_b.name == NAME and not sel_b.note
    assert b1["champion"] is False and b2["champion"] is True
    holder = _holder(NAME)
    assert holder.mid == b2["model_id"] and str(holder.version) == "3" and holder.tags["run_id"] == run_b
    assert len(client.search_model_versions(f"name = '{NAME}'")) == 3  # 30 never became a version
    assert sel_b.champion["model_id"] == b2["model_id"]   # the run's best, what its final evaluation judges

    # every version's description says what it beat at the time, and stays true
    versions = {str(v.version): v for v in client.search_model_versions(f"name = '{NAME}'")}
    assert "first version to hold `champion`" in versions["1"].description
    assert "from version 1 (step 1,000 of run " + run_a in versions["2"].description
    assert "from version 2 (step 2,000 of run " + run_a in versions["3"].description
    assert all("every earlier" not in v.description for v in versions.values())
    # each version carries the validation protocol it was scored on
    assert {v.tags["protocol"] for v in versions.values()} == {sel_a.protocol["protocol"]}
    assert versions["3"].tags["protocol.episodes"] == str(cfg1.service.valid_episodes)
    assert versions["2"].tags["champion_until"].endswith(f"replaced by version 3 (step 2,000 of run {run_b})")

    # logged models: champion now, and the history apart
    models = {m.model_id: m for m in logged_models(run_a) + logged_models(run_b)}
    assert [models[c["model_id"]].tags["champion"] for c in (a1, a2, a3, b1, b2)] == ["no", "no", "no", "no", "yes"]
    assert "champion_since" in models[a1["model_id"]].tags and "champion_until" in models[a1["model_id"]].tags
    assert "champion_since" not in models[b1["model_id"]].tags
    note = models[b1["model_id"]].tags["mlflow.note.content"]
    assert f"did not beat the holder of `{NAME}@champion`, version 2 (step 2,000 of run {run_a}, mean return 50.0)" in note

    # a checkpoint's model carries the numbers that compare checkpoints, not the learner's logged at its step
    assert all(set(model_metrics(m)) == set(VALID_METRICS) for m in models.values())
    history = client.get_metric_history(run_b, "Train/return_mean")
    assert [(m.step, m.value) for m in history] == [(1000, 29.0), (2000, 59.0)]
    assert client.get_metric_history(run_b, "learner/lr_x1e4")[0].value == pytest.approx(3.0)
    # the run's checkpoints.md: step names, scores, what each took and which holds the alias now
    table = mlflow.artifacts.load_text(f"runs:/{run_b}/checkpoints.md")
    assert "| step-000001000 | 1,000 | 30.0 | 0% | no | no |" in table
    assert "| step-000002000 | 2,000 | 60.0 | 0% | version 3 | **yes** |" in table

    # run tags: only the holder's run names a champion; the other keeps its history and its own best
    tags_a = client.get_run(run_a).data.tags
    assert not any(k in tags_a for k in CHAMPION_TAGS)
    assert "held @champion until" in tags_a["jsonwalker.champion_history"]
    assert tags_a["jsonwalker.best_model_id"] == a2["model_id"]
    assert client.get_run(run_b).data.tags["jsonwalker.champion_model_id"] == b2["model_id"]
    experiments = [client.get_run(run_a).info.experiment_id]
    assert _consistent(client, experiments) == {NAME: run_b}

    # run C validates on another protocol (3 episodes per body): it cannot compete for smoke@champion
    cfg2 = load_config(CONFIG, tiny_job + ["train.seed=2", "service.valid_episodes=3"])
    run_c, (c1,), sel_c = _job(cfg2, [5.0])
    assert sel_c.name == f"{NAME}-p{sel_c.protocol['protocol'][:8]}" and sel_c.protocol != sel_a.protocol
    note = client.get_run(run_c).data.tags["jsonwalker.registered_model_note"]
    assert "x 2 episodes" in note and "x 3 episodes" in note and "do not compare" in note
    assert _holder(NAME).mid == b2["model_id"]           # untouched by a worse score on other terms
    assert _holder(sel_c.name).mid == c1["model_id"]
    assert _consistent(client, experiments) == {NAME: run_b, sel_c.name: run_c}


def test_protocol_names_what_decides_a_score(tiny_job):
    cfg = load_config(CONFIG, tiny_job)
    _, valid, _ = split_specs(cfg)
    bodies = resolve_bodies(valid)
    base = validation_protocol(valid, bodies, 2, 1_000_000, 100, False)
    assert validation_protocol([str(b) for b in valid], bodies, 2, 1_000_000, 100, False) == base  # same files
    for changed in (validation_protocol(valid, bodies[:1], 2, 1_000_000, 100, False),
                    validation_protocol(valid, bodies, 3, 1_000_000, 100, False),
                    validation_protocol(valid, bodies, 2, 0, 100, False),
                    validation_protocol(valid, bodies, 2, 1_000_000, 1600, False),
                    validation_protocol(valid, bodies, 2, 1_000_000, 100, True)):
        assert changed["protocol"] != base["protocol"]
    assert base["protocol.bodies"] == "2 bodies: bipedal-s03-k0, bipedal-s07-k1"


def test_two_smoke_jobs_share_one_champion(ray_session, mlflow_store, tiny_job):
    """Two real (smallest) training jobs, seeds 0 and 1, register into one model (about 90 s on 2 shared cores,
    Ray start-up and the final evaluations most of it): `smoke@champion` ends on
    the best validated checkpoint of both, and every run tag and model tag agrees with it."""
    from jsonwalker.service.driver import Driver

    client = mlflow.MlflowClient()
    quick = ["train.total_steps=768", "tracking.video_every_minutes=0", "service.final_episodes=1"]   # 2 checkpoints
    results = [Driver(load_config(CONFIG, tiny_job + quick + [f"train.seed={seed}"]), progress=False).run()
               for seed in (0, 1)]
    assert [r.status for r in results] == ["FINISHED", "FINISHED"]
    scores = {m.model_id: model_metrics(m)["Valid/return_mean"] for r in results for m in logged_models(r.run_id)}
    holder = _holder(NAME)
    assert scores[holder.mid] == max(scores.values())
    assert float(holder.tags["valid_return_mean"]) == pytest.approx(max(scores.values()))
    experiment = client.get_run(results[0].run_id).info.experiment_id
    assert _consistent(client, [experiment]) == {NAME: holder.tags["run_id"]}
    # a version registered from the second run beat the holder it found (or none came from it)
    for v in client.search_model_versions(f"name = '{NAME}'"):
        assert "with a higher score on the same protocol" in v.description
