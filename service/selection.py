"""Model selection in MLflow: validation results on each checkpoint, and the champion alias.

    selection = ModelSelection(tracker, name="paper-mlp", alias="champion")
    best = selection.record(checkpoint, result)   # valid/* metrics on the run and on the checkpoint's model
    selection.champion                            # {"model_id", "step", "score", ...} of the best so far
    todo = selection.restore(run_id)              # resume: the champion so far, and checkpoints never validated

A checkpoint is a dict {"model_id", "step", "version"} (its LoggedModel, env steps, weights version).
Validation metrics (VALID_METRICS: `valid/return_mean`, `valid/solved_fraction`, `valid/success_rate`) are
logged once, at the checkpoint's step, with `model_id=`, so they show both in the run's history and on the
LoggedModel; the per-body table goes to `validation/step-N.csv` (no metric key per body). The score is the validation mean return (all bodies, all episodes; each body has
the same number of episodes); a better score moves the registered model alias (`service.champion_alias`)
to a new version of `tracking.register_as`, or of the experiment's name when that is empty, and sets the
run tags `jsonwalker.champion_*`. Only the driver writes (MLflow's SQLite store allows one writer).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

from learner.evaluate import EvalResult


def prepare_experiment(name: str) -> str:
    """Configure tracking; with a SQLite store, a new experiment keeps its artifacts beside the database
    file (so a job started anywhere, e.g. in a `ray job submit` working dir, writes where the db is)."""
    from learner import tracking

    uri = tracking.setup()
    import mlflow

    if uri.startswith("sqlite:///") and mlflow.get_experiment_by_name(name) is None:
        db = Path(uri[len("sqlite:///"):]).resolve()
        mlflow.create_experiment(name, artifact_location=(db.parent / "mlruns").as_uri())
    return uri


def logged_models(run_id: str) -> list[Any]:
    """The LoggedModels (checkpoints) a run logged."""
    import mlflow

    run = mlflow.get_run(run_id)
    return mlflow.search_logged_models(experiment_ids=[run.info.experiment_id],
                                       filter_string=f"source_run_id = '{run_id}'", output_format="list")


def model_metrics(model: Any) -> dict[str, float]:
    return {m.key: m.value for m in (model.metrics or [])}


VALID_METRICS = ("valid/return_mean", "valid/solved_fraction", "valid/success_rate")


def validation_metrics(result: EvalResult) -> dict[str, float]:
    summary = {k.replace("eval/", "valid/"): v for k, v in result.summary().items()}
    return {k: summary[k] for k in VALID_METRICS}


class ModelSelection:
    def __init__(self, tracker: Any, name: str, alias: str = "champion"):
        self.tracker, self.name, self.alias = tracker, name, alias
        self.champion: dict[str, Any] | None = None

    def record(self, checkpoint: dict[str, Any], result: EvalResult) -> bool:
        """Log one checkpoint's validation; True if it is the new champion (alias moved)."""
        import mlflow

        metrics = validation_metrics(result)
        if checkpoint.get("model_id"):
            mlflow.log_metrics(metrics, step=checkpoint["step"], model_id=checkpoint["model_id"])
        else:
            self.tracker.log_metrics(metrics, step=checkpoint["step"])
        with tempfile.TemporaryDirectory() as tmp:
            self.tracker.log_artifact(result.write(Path(tmp) / f"step-{checkpoint['step']:09d}.csv"), "validation")
        checkpoint["score"] = score = metrics["valid/return_mean"]
        checkpoint["solved_fraction"] = metrics["valid/solved_fraction"]
        previous = self.champion
        best = previous is None or score > previous["score"]
        if best:
            self.champion = checkpoint
            self._register()
        self._describe(checkpoint, result, previous, best)
        return best

    def _describe(self, c: dict[str, Any], result: EvalResult, previous: dict[str, Any] | None, best: bool) -> None:
        """The LoggedModel's description (its page in the UI) and tags: step, validation scores, champion or not."""
        if not c.get("model_id"):
            return
        import mlflow

        from learner.tracking import retry

        episodes = {v["episodes"] for v in result.per_body.values()}
        verdict = (f"It became the champion (`{self.alias}`, version {c.get('registered_version')} of `{self.name}`)"
                   + (f", beating step {previous['step']:,} ({previous['score']:.1f})." if previous else ", the first one.")
                   if best else f"Not the champion: step {previous['step']:,} scored {previous['score']:.1f}.")
        note = (f"Checkpoint at {c['step']:,} env steps. Validation on {len(result.per_body)} bodies x "
                f"{'/'.join(str(e) for e in sorted(episodes))} episodes: mean return {c['score']:.1f}, "
                f"{100 * c['solved_fraction']:.0f}% of the bodies solved (mean return > 200). {verdict} "
                f"Per-body table: artifact `validation/step-{c['step']:09d}.csv` of run {self.tracker.run_id}.")
        tags = {"mlflow.note.content": note, "env_steps": str(c["step"]), "valid_return_mean": f"{c['score']:.2f}",
                "valid_solved_fraction": f"{c['solved_fraction']:.3f}", "champion": "yes" if best else "no"}
        retry(lambda: mlflow.MlflowClient().set_logged_model_tags(c["model_id"], tags),
              f"describing model step-{c['step']:09d}", log=self.tracker.log)

    def _register(self) -> None:
        from learner.tracking import register_model

        c = self.champion
        if not c.get("model_id"):
            return
        c["registered_version"] = version = register_model(f"models:/{c['model_id']}", self.name, alias=self.alias)
        import mlflow

        client = mlflow.MlflowClient()
        for key, value in (("env_steps", c["step"]), ("valid_return_mean", f"{c['score']:.2f}"),
                           ("valid_solved_fraction", f"{c['solved_fraction']:.3f}"),
                           ("run_id", self.tracker.run_id)):
            client.set_model_version_tag(self.name, version, key, str(value))
        client.update_model_version(
            self.name, version,
            description=f"Checkpoint at {c['step']:,} env steps. It became `{self.alias}` because its mean validation "
                        f"return, {c['score']:.1f} (bodies solved: {100 * c['solved_fraction']:.0f}%), beat every "
                        f"earlier checkpoint of run {self.tracker.run_id}. Per-body validation table: the run's "
                        f"artifact `validation/step-{c['step']:09d}.csv`.")
        self.tracker.set_tags({"jsonwalker.champion_model_id": c["model_id"], "jsonwalker.champion_step": str(c["step"]),
                               "jsonwalker.champion_score": f"{c['score']:.3f}"})

    def restore(self, run_id: str) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        """(checkpoints of the run, those never validated): the champion is set from the validated ones."""

        def step_of(m: Any) -> int:
            return int((m.params or {}).get("env_steps", 0))

        checkpoints, todo = [], []
        for m in sorted(logged_models(run_id), key=step_of):
            checkpoint = {"model_id": m.model_id, "step": step_of(m), "version": None}
            checkpoints.append(checkpoint)
            score = model_metrics(m).get("valid/return_mean")
            if score is None:
                todo.append(checkpoint)
            elif self.champion is None or score > self.champion["score"]:
                self.champion = {**checkpoint, "score": score}
        return checkpoints, todo

    def line(self) -> str:
        c = self.champion
        return "-" if c is None else f"step {c['step']} ({c['score']:.1f})"
