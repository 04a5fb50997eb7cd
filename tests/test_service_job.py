"""The distributed job end to end on the session's local Ray: rollouts, learning, checkpoints, validation,
the champion alias and the final results table, all in a real MLflow store."""

import csv
import json
from pathlib import Path

import mlflow
import pytest

from jsonwalker.learner.config import load_config
from jsonwalker.service.cluster import plan_resources
from jsonwalker.service.driver import Driver
from jsonwalker.service.job_input import resolved_config, split_specs
from jsonwalker.service.selection import VALID_METRICS, logged_models, model_metrics

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "smoke.yaml"


def test_smoke_job_end_to_end(ray_session, mlflow_store, tiny_job, tmp_path, monkeypatch):
    import jsonwalker.learner.tracking as tracking

    # MLflow logs system metrics after a whole sampling interval only: the tiny job on free cores can end
    # inside the default 10 s
    monkeypatch.setattr(tracking, "SYSTEM_METRICS_INTERVAL_S", 1.0)
    cfg = load_config(CONFIG, tiny_job)
    lags, reused = [], []
    driver = Driver(cfg, progress=False,
                    on_update=lambda d, m: (lags.append(m["policy_lag_max"]), reused.append(m["values_reused"])))
    result = driver.run()
    client = mlflow.MlflowClient()

    # the run: finished, config as params, training metrics per iteration
    assert result.status == "FINISHED" and result.env_steps >= cfg.train.total_steps
    run = client.get_run(result.run_id)
    assert run.info.status == "FINISHED"
    assert run.data.params["service.rollout_workers"] == "2" and run.data.params["algo.fragment_length"] == "32"
    # readable in the UI: named, described, the commit, the resolved config; the experiment opens on its runs
    assert run.info.run_name == "smoke-mlp-s0"
    note = run.data.tags["mlflow.note.content"]
    assert "1,536 env steps" in note and "bipedal-s01-k0" in note and "step is **env steps**" in note
    assert len(run.data.tags["mlflow.source.git.commit"]) == 40
    import yaml

    from jsonwalker.learner.config import config_from_dict

    config = yaml.safe_load(mlflow.artifacts.load_text(f"runs:/{result.run_id}/config.yaml"))
    assert config_from_dict(config) == resolved_config(cfg)      # "auto" bodies named as resolved
    assert config["service"]["multitask_bodies"] == cfg.env.bodies and run.data.params["service.multitask_bodies"] != "auto"
    assert "2 bodies (`bipedal-s03-k0`, `bipedal-s07-k1`) x 2 episodes" in note   # validation, named
    assert client.get_experiment(run.info.experiment_id).tags["mlflow.note.content"].startswith("jsonwalker training")
    assert client.get_experiment(run.info.experiment_id).tags["mlflow.experimentKind"] == "custom_model_development"
    for key in ("time/env_steps_per_s", "time/sampled_steps_per_s", "time/learner_samples_per_s",
                "service/policy_lag_mean", "service/policy_lag_max", "time/rollout_busy_share", "learner/policy_loss",
                "Train/return_mean", "Train/steps_per_episode", "learner/lr_x1e4"):
        assert client.get_metric_history(result.run_id, key), key
    # a share is a share: in 0..1 (per update it was not: fragments sampled before the window counted in it)
    assert all(0 <= m.value <= 1 for m in client.get_metric_history(result.run_id, "time/rollout_busy_share"))
    # a readable few metric keys: no key per body; system metrics from MLflow's monitor
    keys = set(run.data.metrics)
    # the charts page's sections (MLflow orders them by ASCII): the training curve, then validation, then the rest
    sections = sorted({k.split("/")[0] for k in keys if "/" in k and not k.startswith("system/")})
    assert sections[:3] == ["Train", "Valid", "final"], sections
    assert sorted(k for k in keys if k.startswith("Train/"))[0] == "Train/return_mean"   # the section's first chart
    assert len(keys) <= 40, sorted(keys)
    assert not any(k.startswith(("return/", "Valid/return/", "ledger/")) for k in keys), sorted(keys)
    assert any(k.startswith("system/cpu") for k in keys) and any(k.startswith("system/system_memory") for k in keys)
    assert int(run.data.tags["jsonwalker.ledger.env_steps_trained"]) == result.env_steps
    trained = mlflow.artifacts.download_artifacts(run_id=result.run_id, artifact_path="training", dst_path=str(tmp_path / "t"))
    tables = sorted(Path(trained).glob("step-*.csv"))
    assert tables and [r["body"] for r in csv.DictReader(open(tables[-1]))] == ["bipedal-s01-k0", "bipedal-s04-k3"]
    assert max(lags) <= cfg.service.max_policy_lag
    assert max(lags) >= 1   # the workers sampled during updates with the weights they had (sample_while_learning)
    assert max(reused) == 0  # ... so their fragments carry no values to reuse: every update recomputes them
    steps = [m.step for m in client.get_metric_history(result.run_id, "time/env_steps_per_s")]
    assert steps == sorted(steps) and steps[-1] == result.env_steps

    # checkpoints: run artifacts and LoggedModels, each validated, metrics linked to the model
    files = [f.path for f in client.list_artifacts(result.run_id, "checkpoints")]
    assert len(files) >= 2 and files == sorted(files)
    models = logged_models(result.run_id)
    assert len(models) == len(files) == len(result.checkpoints) >= 2
    scores = {m.model_id: model_metrics(m)["Valid/return_mean"] for m in models}
    # a checkpoint's model carries what compares checkpoints: validation (and the final evaluation, on the
    # champion), not the learner's losses or throughput logged at its step
    assert all(set(model_metrics(m)) <= {*VALID_METRICS, *(k for k in keys if k.startswith("final/"))}
               for m in models), [sorted(model_metrics(m)) for m in models]
    valid_steps = [m.step for m in client.get_metric_history(result.run_id, "Valid/return_mean")]
    assert sorted(valid_steps) == sorted(c["step"] for c in result.checkpoints)
    assert len(client.list_artifacts(result.run_id, "validation")) == len(models)

    # the champion: the best validated checkpoint, behind the registered model alias
    best = max(scores, key=scores.get)
    assert result.champion["model_id"] == best
    version = client.get_model_version_by_alias(cfg.tracking.experiment, "champion")
    assert best in (version.model_id, version.source.removeprefix("models:/"))
    assert run.data.tags["jsonwalker.champion_model_id"] == best
    assert version.tags["env_steps"] == str(result.champion["step"]) and "valid_solved_fraction" in version.tags
    assert f"{result.champion['step']:,} env steps" in version.description and "champion" in version.description
    assert len({m.name for m in models}) == len(models) and all(m.name.startswith("step-") for m in models)
    # each checkpoint's model page says its step, its validation scores and how it compared with the alias
    # holder when validated (validations finish in any order); `champion` says whether it holds the alias now
    for m in models:
        step, note = int(m.params["env_steps"]), m.tags["mlflow.note.content"]
        assert m.tags["env_steps"] == str(step) and f"Checkpoint `step-{step:09d}` at {step:,} env steps" in note
        assert f"validation/step-{step:09d}.csv" in note and f"mean return {scores[m.model_id]:.1f}" in note
        assert f"Validation on 2 bodies x {cfg.service.valid_episodes} episodes" in note
        assert m.tags["champion"] == ("yes" if m.model_id == best else "no")
        if "it took `smoke@champion`" not in note:
            holder = float(note.split("did not beat the holder")[1].split("mean return ")[1].split(")")[0])
            assert holder >= round(scores[m.model_id], 1)

    # the final table: multitask (train bodies) and zero-shot (test bodies), markdown, CSV, plot
    assert {f.path for f in client.list_artifacts(result.run_id, "results")} == {
        "results/results.md", "results/results.csv", "results/per_body.csv", "results/per_body.png",
        "results/learning_curve.png"}
    local = mlflow.artifacts.download_artifacts(run_id=result.run_id, artifact_path="results", dst_path=str(tmp_path / "r"))
    rows = list(csv.DictReader(open(f"{local}/results.csv")))
    # the final episodes run on terrains of their own, never the validation ones
    final_seeds = {seed for r in driver.final.values() for _, seed in r.pairs}
    assert final_seeds == set(range(cfg.eval.final_seed, cfg.eval.final_seed + cfg.service.final_episodes))
    assert [(r["split"], r["bodies"], r["episodes_per_body"]) for r in rows] == [("multitask", "2", "2"), ("zero-shot", "1", "2")]
    bodies = [r["body"] for r in csv.DictReader(open(f"{local}/per_body.csv"))]
    assert bodies == ["bipedal-s01-k0", "bipedal-s04-k3", "bipedal-s05-k0"]
    md = open(f"{local}/results.md").read()
    assert "| model | multitask | zero-shot |" in md and f"models:/{best}" in md   # says which checkpoint
    assert f"`step-{result.champion['step']:09d}`" in md                           # by its step name
    table = mlflow.artifacts.load_text(f"runs:/{result.run_id}/checkpoints.md")
    assert all(f"| step-{c['step']:09d} |" in table for c in result.checkpoints)
    assert f"| step-{result.champion['step']:09d} | {result.champion['step']:,} |" in table and "**yes**" in table
    assert result.url.startswith("http://127.0.0.1:5000/#/experiments/") and result.run_id in result.url
    from PIL import Image

    for png in ("per_body.png", "learning_curve.png"):
        with Image.open(f"{local}/{png}") as im:
            assert im.format == "PNG" and im.size[0] <= 1000, (png, im.size)   # readable in the UI

    # a video of the champion walking (validation bodies, one with the grid overlay), made off the training path
    videos = [f.path for f in client.list_artifacts(result.run_id, "videos")]
    assert videos and all(v.startswith("videos/best-step-") and v.endswith(".mp4") for v in videos)
    assert f"videos/best-step-{result.champion['step']:09d}.mp4" in videos
    tagged = {m.tags.get("video") for m in logged_models(result.run_id) if m.model_id == best}   # model -> video
    assert f"run artifact videos/best-step-{result.champion['step']:09d}.mp4" in tagged
    import imageio.v2 as imageio

    clip = mlflow.artifacts.download_artifacts(run_id=result.run_id, artifact_path=videos[-1], dst_path=str(tmp_path / "v"))
    with imageio.get_reader(clip) as reader:
        frames = [f for f in reader]
    media = [m for m in result.media if m["kind"] == "video"]
    assert len(frames) == media[-1]["frames"] >= 3 and frames[0].ndim == 3     # 2 bodies + 1 with the grid
    # bounded: one when the first champion came, one at the end for a later champion, none per validation
    # (its time is the validation actor's, a cost benchmarks measure, not this test)
    assert 1 <= len(media) <= 2 and len(videos) == len(media)
    for key in ("final/multitask/solved_fraction", "final/zero-shot/solved_fraction"):
        assert key in run.data.metrics

    # every fragment: trained once, or accounted for; per worker 0..n-1
    ledger = result.ledger
    ledger.check()
    assert ledger.steps["trained"] == result.env_steps and ledger.rejected == 0
    assert set(ledger.next_seq) == {0, 1} and all(n >= 3 for n in ledger.next_seq.values())

    # Table 1's tools on this real run: a committed row folder, the gathered table and figures, a zoo entry
    table1 = _load_benchmark("table1")
    out, zoo_dir = tmp_path / "table1", tmp_path / "zoo"
    table1.export("mlp", result.run_id, "jsonwalker train --config configs/smoke.yaml", "abc123", out_dir=out,
                  zoo_dir=zoo_dir)
    meta = json.loads((out / "rows/mlp/meta.json").read_text())
    assert meta["run_id"] == result.run_id and meta["env_steps"] == result.env_steps
    assert meta["champion_model_id"] == best and meta["minutes"] > 0
    [row] = table1.gather(out)
    solved = [r["solved"] == "True" for r in csv.DictReader(open(out / "rows/mlp/per_body.csv")) if r["split"] == "multitask"]
    assert row["multitask"] == sum(solved) / 2 and row["multitask_low"] <= row["multitask"] <= row["multitask_high"]
    assert list(csv.DictReader(open(out / "table1.csv")))[0].keys() >= set(table1.FIELDS)
    assert "| MLP (+LSTM) |" in (out / "table1.md").read_text() and "84.6%" in (out / "table1.md").read_text()
    for png in ("figure3.png", "by_segments.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from jsonwalker.learner import zoo

    [entry] = zoo.entries(zoo_dir)
    assert entry.name == "table1-mlp" and entry.results["multitask"] == row["multitask"]
    ckpt = zoo.checkpoint("table1-mlp", zoo_dir)
    assert "optimizer" not in ckpt and set(ckpt["bodies"]) == {"bipedal-s01-k0", "bipedal-s04-k3"}
    assert all(recorded["return"] == now for recorded, now in zoo.verify("table1-mlp", zoo_dir))


def _load_benchmark(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_grid_model_job_runs_end_to_end(ray_session, mlflow_store, tiny_job):
    """obs_mode "grid": rollout actors ship compact grids (encoded in batch), the learner densifies them,
    validation and the final table evaluate the CNN on batched grids too."""
    cfg = load_config(CONFIG, tiny_job + ["env.obs_mode=grid", "model.name=cnn", "model.channels=[4, 4]",
                                          "train.total_steps=512", "tracking.experiment=smoke-grid",
                                          "tracking.video_every_minutes=0"])
    result = Driver(cfg, progress=False).run()
    assert result.status == "FINISHED" and result.env_steps >= 512
    result.ledger.check()
    assert result.ledger.steps["trained"] == result.env_steps and result.ledger.rejected == 0
    run = mlflow.MlflowClient().get_run(result.run_id)
    assert run.data.params["env.obs_mode"] == "grid" and run.data.params["model.name"] == "cnn"
    assert float(run.data.tags["jsonwalker.ledger.bytes_per_transition"]) < 2000  # compact grids (a dense one is 46 KB)
    assert result.champion and "final/zero-shot/solved_fraction" in run.data.metrics


class _Prequeued(Driver):
    """The real driver, noting the sample calls outstanding each time it has just submitted an update."""

    def _maybe_update(self) -> None:
        before = self.update
        super()._maybe_update()
        if self.update is not None and self.update is not before:
            self.at_submit.append(sum(len(w.pending) for w in self.fleet.workers.values()))


def test_without_sampling_while_learning_sampling_and_learning_alternate(ray_session, mlflow_store, tiny_job):
    """service.sample_while_learning false: the next update's sample calls go out with the update, carrying
    the weights it will make, so every fragment is sampled with the newest weights (policy lag 0 in every
    update; by default it is 1 from the second update on: the smoke test) and no worker waits for the
    driver to see the update end; the last update gets no calls after it. Every update takes the values
    its fragments carry (algo.reuse_values) instead of a value pass."""
    cfg = load_config(CONFIG, tiny_job + ["service.sample_while_learning=false", "train.checkpoint_every=0",
                                          "train.total_steps=768", "tracking.experiment=smoke-alternate",
                                          "tracking.video_every_minutes=0"])
    lags, reused = [], []
    driver = _Prequeued(cfg, progress=False,
                        on_update=lambda d, m: (lags.append(m["policy_lag_max"]), reused.append(m["values_reused"])))
    driver.at_submit = []
    result = driver.run()
    assert result.status == "FINISHED" and result.env_steps >= cfg.train.total_steps
    assert len(lags) == 3 and max(lags) == 0 and reused == [1.0] * 3
    assert driver.at_submit == [2] * 2 + [0]         # one call per worker (fragments_per_update 2), none after the last
    result.ledger.check()
    assert result.ledger.steps["trained"] == result.env_steps and result.ledger.rejected == 0
    assert result.ledger.count("unused") == 0


class _Watched(Driver):
    """The real driver, noting how many validations were pending whenever it started an update."""

    def _maybe_update(self) -> None:
        before = self.update
        super()._maybe_update()
        if self.update is not None and self.update is not before:
            self.pending_at_updates.append(self.pool.pending)


def test_training_holds_while_the_validation_backlog_is_full(ray_session, mlflow_store, tiny_job):
    """service.max_validation_backlog 1, a checkpoint every update: no update starts while a validation is
    pending, so every checkpoint's validation is in before the next update; the held time is logged."""
    cfg = load_config(CONFIG, tiny_job + ["train.checkpoint_every=1", "train.total_steps=1024",
                                          "service.max_validation_backlog=1", "tracking.experiment=smoke-hold",
                                          "tracking.video_every_minutes=0"])
    driver = _Watched(cfg, progress=False)
    driver.pending_at_updates = []
    result = driver.run()
    assert result.status == "FINISHED" and len(result.checkpoints) >= 4
    assert len(driver.pending_at_updates) >= 4 and set(driver.pending_at_updates) == {0}
    held = mlflow.MlflowClient().get_metric_history(result.run_id, "time/validation_hold_s")
    assert held and held[-1].value > 0 and driver.hold_s == pytest.approx(held[-1].value)


def test_resources_fit_the_cluster_and_body_splits_follow_the_dataset():
    cfg = load_config(CONFIG)
    plan = plan_resources(cfg, {"CPU": 2.0})
    assert plan.cpus <= 2.0 and plan.rollout_workers == 2 and plan.learner_gpus == 0
    big = plan_resources(load_config(None), {"CPU": 16.0, "GPU": 1.0})
    assert (big.rollout_workers, big.learner_gpus, big.cpus) == (14, 1.0, 16.0)
    small = plan_resources(load_config(None, ["service.rollout_workers=3"]), {"CPU": 2.0})
    assert small.scaled < 1 and small.cpus <= 2.0 + 1e-9
    assert split_specs(cfg) == ("paper-bipedal:train", "paper-bipedal:valid", "paper-bipedal:test")
    assert split_specs(load_config(None, ["env.bodies=dog"])) == ("dog", "dog", "")


@pytest.mark.parametrize("text", ["service.prefetch=0", "service.learner_gpu=always",
                                  "service.max_validation_backlog=-1"])
def test_bad_service_options_are_config_errors(text):
    with pytest.raises(ValueError, match="service"):
        load_config(CONFIG, [text])
