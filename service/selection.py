"""Model selection in MLflow: validation results on each checkpoint, and the champion alias.

    protocol = validation_protocol("paper-bipedal:valid", bodies, episodes=2, seed=1_000_000, ...)
    selection = ModelSelection(tracker, name="paper-mlp", alias="champion", protocol=protocol)
    best = selection.record(checkpoint, result)   # valid/* metrics; True if it is the run's best so far
    selection.champion                            # {"model_id", "step", "score", ...}: the run's best
    todo = selection.restore(run_id)              # resume: the run's best so far, and checkpoints never validated

A checkpoint is a dict {"model_id", "step", "version"} (its LoggedModel, env steps, weights version).
Validation metrics (VALID_METRICS: `Valid/return_mean`, `Valid/solved_fraction`, `Valid/success_rate`; capitalised
so that MLflow's charts page shows them right after `Train/`, learner.tracking.METRIC_NAMES) are
logged once, at the checkpoint's step, with `model_id=`, so they show both in the run's history and on the
LoggedModel; the per-body table goes to `validation/step-N.csv` (no metric key per body). The score is the
validation mean return (all bodies, all episodes; each body has the same number of episodes).

Two bests, kept apart: the run's best checkpoint (`selection.champion`, what the final evaluation and the
videos show; run tags `jsonwalker.best_*`) and the registered model's alias (`service.champion_alias` of
`tracking.register_as`, or of the experiment's name), which any number of runs compete for. The alias moves
only to a checkpoint whose score beats the alias holder's, read from the store at that moment, and only
within one **validation protocol**: the same bodies (their definitions' hash), episodes per body, terrain
seed, episode length and terrain (`validation_protocol`). The registered model and each of its versions
carry the protocol as tags (`protocol`, `protocol.*`); a run validated differently competes in a registered
model of its own, `NAME-p<protocol id>`, and says why (a log line and the run tag
`jsonwalker.registered_model_note`). Only a checkpoint that takes the alias becomes a version.

What stays true: a version's description says what it beat when it took the alias (which holder, with what
score), never "the best"; a LoggedModel's description says how it compared when it was validated; its tag
`champion` says whether it holds the alias now (yes/no, rewritten when the alias moves), its tags
`champion_since` / `champion_until` its history. The run tags `jsonwalker.champion_*` (model id, step,
score, version, registered model) are set on the run whose checkpoint holds the alias and removed from the
run that loses it (which keeps `jsonwalker.champion_history`), so they never disagree with the alias.
Two jobs moving one alias at the same moment can race (MLflow has no compare-and-set on aliases); each
re-reads the holder just before it moves it. Only the driver writes (MLflow's SQLite store allows one writer).
"""

from __future__ import annotations

import hashlib
import json
import tempfile
import time
from pathlib import Path
from typing import Any, Sequence

from jsonwalker.learner.evaluate import EvalResult
from jsonwalker.learner.tracking import run_metric


def prepare_experiment(name: str) -> str:
    """Configure tracking; with a SQLite store, a new experiment keeps its artifacts beside the database
    file (so a job started anywhere, e.g. in a `ray job submit` working dir, writes where the db is)."""
    from jsonwalker.learner.mlflow_store import setup

    uri = setup()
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


VALID_METRICS = ("Valid/return_mean", "Valid/solved_fraction", "Valid/success_rate")   # valid/* before issue 34
CHAMPION_TAGS = ("jsonwalker.champion_model_id", "jsonwalker.champion_step", "jsonwalker.champion_score",
                 "jsonwalker.champion_version", "jsonwalker.champion_registered_model")


def validation_metrics(result: EvalResult) -> dict[str, float]:
    summary = {k.replace("eval/", "Valid/"): v for k, v in result.summary().items()}
    return {k: summary[k] for k in VALID_METRICS}


def spec_label(spec: str | Sequence[str], bodies: Sequence[Any]) -> str:
    """A body spec as people read it: `paper-bipedal:valid (30 bodies)`, or the bodies' names for a list."""
    if isinstance(spec, str) and spec:
        return f"{spec} ({len(bodies)} bodies)"
    names = [b.name for b in bodies]
    shown = ", ".join(names[:5]) + (f", ... ({len(names)} bodies)" if len(names) > 5 else "")
    return f"{len(names)} bodies: {shown}" if len(names) <= 5 else shown


def validation_protocol(spec: str | Sequence[str], bodies: Sequence[Any], episodes: int, seed: int,
                        max_episode_steps: int, hardcore: bool) -> dict[str, str]:
    """What a validation score depends on, as string tags: the bodies (a label and the SHA-256 of their
    definitions, so renamed or edited bodies differ), episodes per body, the first terrain seed, the episode
    length and the terrain; `protocol` is an id of all but the label (the same bodies named another way are
    the same protocol)."""
    defs = json.dumps([b.to_dict() if hasattr(b, "to_dict") else str(b) for b in bodies], sort_keys=True)
    p = {"protocol.bodies": spec_label(spec, bodies),
         "protocol.bodies_sha256": hashlib.sha256(defs.encode()).hexdigest()[:16],
         "protocol.episodes": str(int(episodes)), "protocol.seed": str(int(seed)),
         "protocol.max_episode_steps": str(int(max_episode_steps)), "protocol.hardcore": str(bool(hardcore)).lower()}
    core = json.dumps({k: v for k, v in p.items() if k != "protocol.bodies"}, sort_keys=True)
    return {"protocol": hashlib.sha256(core.encode()).hexdigest()[:12], **p}


def protocol_text(p: dict[str, str]) -> str:
    """One protocol in words, from its tags (`protocol.*`)."""
    if not p.get("protocol"):
        return "an unrecorded validation protocol (registered before protocols were stored)"
    return (f"{p.get('protocol.bodies', '?')} x {p.get('protocol.episodes', '?')} episodes, terrain seeds from "
            f"{p.get('protocol.seed', '?')}, {p.get('protocol.max_episode_steps', '?')} steps, "
            f"{'hardcore' if p.get('protocol.hardcore') == 'true' else 'normal'} terrain "
            f"(protocol {p['protocol']})")


def _now() -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())


def _not_found(exc: Exception) -> bool:
    return getattr(exc, "error_code", "") == "RESOURCE_DOES_NOT_EXIST" or "not found" in str(exc).lower()


def competing_registry(name: str, alias: str, protocol: dict[str, str] | None) -> tuple[str, str]:
    """(the registered model whose `alias` this run's checkpoints compete for, why it is not `name`: '' when
    it is). A registered model holds one validation protocol (its `protocol` tag, set when it is created, or
    adopted when it has none and no alias holder); a run validated otherwise goes to `NAME-p<protocol id>`."""
    import mlflow
    from mlflow.exceptions import MlflowException

    from jsonwalker.learner.mlflow_store import retry

    client = mlflow.MlflowClient()
    ours = (protocol or {}).get("protocol", "")
    try:
        model = client.get_registered_model(name)
    except MlflowException as exc:
        if not _not_found(exc):
            raise
        tags = dict(protocol or {})
        try:
            retry(lambda: client.create_registered_model(
                name, tags=tags, description=f"Checkpoints validated on {protocol_text(tags)}. `@{alias}`: the "
                                             "best by mean validation return, among every run that registered here."),
                f"creating registered model {name}")
        except MlflowException as again:  # another job created it meanwhile: compare with that
            if getattr(again, "error_code", "") != "RESOURCE_ALREADY_EXISTS":
                raise
            return competing_registry(name, alias, protocol)
        return name, ""
    theirs = model.tags.get("protocol", "")
    if theirs == ours:
        return name, ""
    holder = (model.aliases or {}).get(alias) if isinstance(model.aliases, dict) else None
    if not theirs and holder is None:  # nothing to compare with yet: it takes this run's protocol
        for k, v in (protocol or {}).items():
            client.set_registered_model_tag(name, k, v)
        return name, ""
    own = f"{name}-p{ours[:8]}"
    why = (f"registered model `{name}` holds checkpoints validated on {protocol_text(dict(model.tags))}; this run "
           f"validates on {protocol_text(protocol or {})}. Scores of different protocols do not compare, so this "
           f"run's checkpoints compete for `{own}@{alias}` instead")
    return competing_registry(own, alias, protocol)[0], why


class ModelSelection:
    def __init__(self, tracker: Any, name: str, alias: str = "champion", protocol: dict[str, str] | None = None):
        self.tracker, self.alias, self.protocol = tracker, alias, dict(protocol or {})
        self.asked_for = name
        self.name, self.note = competing_registry(name, alias, self.protocol)
        self.champion: dict[str, Any] | None = None          # the run's best checkpoint
        self.validated: list[dict[str, Any]] = []            # the run's validated checkpoints (checkpoints.md)
        tags = {"jsonwalker.registered_model": self.name}   # the protocol in full: the registered model's tags
        if self.protocol.get("protocol"):
            tags["jsonwalker.valid_protocol"] = self.protocol["protocol"]
        if self.note:
            tags["jsonwalker.registered_model_note"] = self.note
            tracker.log(f"MLflow: {self.note}")
        tracker.set_tags(tags)

    # -- the alias holder, as the store has it now ------------------------------------------------------------

    def holder(self) -> dict[str, Any] | None:
        """The version holding the alias now: {"version", "model_id", "run_id", "step", "score"}; None if none."""
        import mlflow
        from mlflow.exceptions import MlflowException

        try:
            v = mlflow.MlflowClient().get_model_version_by_alias(self.name, self.alias)
        except MlflowException as exc:
            if _not_found(exc):
                return None
            raise
        tags = v.tags or {}
        model_id = tags.get("model_id") or getattr(v, "model_id", None) or (v.source or "").removeprefix("models:/")
        try:
            score = float(tags["valid_return_mean"])
        except (KeyError, ValueError):
            score = float("-inf")  # a version that says no score: any scored checkpoint beats it
        return {"version": str(v.version), "model_id": model_id, "run_id": tags.get("run_id", v.run_id or ""),
                "step": int(tags.get("env_steps", 0) or 0), "score": score}

    def record(self, checkpoint: dict[str, Any], result: EvalResult) -> bool:
        """Log one checkpoint's validation; True if it is the run's best so far. It takes the alias (and
        `checkpoint["champion"]` is True) only if it beats the holder the store has now."""
        import mlflow

        metrics = validation_metrics(result)
        if checkpoint.get("model_id"):
            mlflow.log_metrics(metrics, step=checkpoint["step"], model_id=checkpoint["model_id"])
        else:
            self.tracker.log_metrics(metrics, step=checkpoint["step"])
        with tempfile.TemporaryDirectory() as tmp:
            self.tracker.log_artifact(result.write(Path(tmp) / f"step-{checkpoint['step']:09d}.csv"), "validation")
        checkpoint["score"] = score = metrics["Valid/return_mean"]
        checkpoint["solved_fraction"] = metrics["Valid/solved_fraction"]
        best = self.champion is None or score > self.champion["score"]
        if best:
            self.champion = checkpoint
            self.tracker.set_tags({"jsonwalker.best_model_id": str(checkpoint.get("model_id") or ""),
                                   "jsonwalker.best_step": str(checkpoint["step"]),
                                   "jsonwalker.best_score": f"{score:.3f}"})
        holder = self.holder() if checkpoint.get("model_id") else None
        checkpoint["champion"] = bool(checkpoint.get("model_id")) and (holder is None or score > holder["score"])
        if checkpoint["champion"]:
            self._take_alias(checkpoint, holder)
        self._describe(checkpoint, result, holder)
        self.validated.append(checkpoint)
        self.write_table()
        return best

    def table(self) -> str:
        """`checkpoints.md`: the run's validated checkpoints by step, their scores, and which holds the alias
        (as the store says now, with the time: another run can take it later)."""
        holder = self.holder()
        target = f"`{self.name}@{self.alias}`"
        lines = [f"# Checkpoints of run {self.tracker.run_id}", "",
                 f"Validation: {protocol_text(self.protocol) if self.protocol else 'protocol not recorded'}. "
                 f"Run's best: {'-' if self.champion is None else 'step-%09d' % self.champion['step']}. "
                 f"{target} as of {_now()}: " + (f"version {holder['version']} (step {holder['step']:,} of run "
                                                  f"{holder['run_id']})." if holder else "none."), "",
                 f"| checkpoint | env steps | validation return | bodies solved | took {target} | holds it now |",
                 "|---|---|---|---|---|---|"]
        for c in sorted(self.validated, key=lambda c: c["step"]):
            now = holder is not None and c.get("model_id") == holder["model_id"]
            took = f"version {c['registered_version']}" if c.get("registered_version") else (
                "yes" if c.get("champion") else "no")
            lines.append(f"| step-{c['step']:09d} | {c['step']:,} | {c['score']:.1f} | "
                         f"{100 * c.get('solved_fraction', 0.0):.0f}% | {took} | {'**yes**' if now else 'no'} |")
        return "\n".join(lines) + "\n"

    def write_table(self) -> None:
        """The run's artifact `checkpoints.md` (table), rewritten after each validation."""
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "checkpoints.md"
            path.write_text(self.table())
            self.tracker.log_artifact(path)

    def _describe(self, c: dict[str, Any], result: EvalResult, holder: dict[str, Any] | None) -> None:
        """The LoggedModel's description (its page in the UI) and tags: step, validation scores, and how it
        compared with the alias holder when it was validated (true whatever happens later)."""
        if not c.get("model_id"):
            return
        import mlflow

        from jsonwalker.learner.mlflow_store import retry

        episodes = {v["episodes"] for v in result.per_body.values()}
        target = f"`{self.name}@{self.alias}`"
        if c["champion"]:
            verdict = (f"On validation ({_now()}) it took {target} as version {c.get('registered_version')}"
                       + (f", beating the holder, version {holder['version']} (step {holder['step']:,} of run "
                          f"{holder['run_id']}, mean return {holder['score']:.1f})." if holder
                          else ", the first checkpoint to hold it."))
        else:
            verdict = (f"On validation ({_now()}) it did not beat the holder of {target}, version "
                       f"{holder['version']} (step {holder['step']:,} of run {holder['run_id']}, mean return "
                       f"{holder['score']:.1f})." if holder else f"It was not registered in {target}.")
        note = (f"Checkpoint `step-{c['step']:09d}` at {c['step']:,} env steps. Validation on "
                f"{len(result.per_body)} bodies x {'/'.join(str(e) for e in sorted(episodes))} episodes "
                f"({protocol_text(self.protocol) if self.protocol else 'no protocol recorded'}): mean return "
                f"{c['score']:.1f}, {100 * c['solved_fraction']:.0f}% of the bodies solved (mean return > 200). "
                f"{verdict} Whether it holds the alias now: tag `champion`. Per-body table: artifact "
                f"`validation/step-{c['step']:09d}.csv` of run {self.tracker.run_id}.")
        tags = {"mlflow.note.content": note, "env_steps": str(c["step"]), "valid_return_mean": f"{c['score']:.2f}",
                "valid_solved_fraction": f"{c['solved_fraction']:.3f}", "champion": "yes" if c["champion"] else "no"}
        if self.protocol.get("protocol"):
            tags["protocol"] = self.protocol["protocol"]
        retry(lambda: mlflow.MlflowClient().set_logged_model_tags(c["model_id"], tags),
              f"describing model step-{c['step']:09d}", log=self.tracker.log)

    def _take_alias(self, c: dict[str, Any], holder: dict[str, Any] | None) -> None:
        """Register `c` as a version, say what it beat, move the alias to it; the old holder's model and run
        say it no longer holds it (their history kept)."""
        import mlflow

        from jsonwalker.learner.mlflow_store import retry
        from jsonwalker.learner.tracking import register_model

        client = mlflow.MlflowClient()
        c["registered_version"] = version = register_model(f"models:/{c['model_id']}", self.name)
        c["alias"] = f"{self.name}@{self.alias}"
        run_id, now = self.tracker.run_id, _now()
        tags = {"env_steps": str(c["step"]), "valid_return_mean": repr(float(c["score"])),
                "valid_solved_fraction": f"{c['solved_fraction']:.3f}", "run_id": run_id,
                "model_id": c["model_id"], "checkpoint": f"step-{c['step']:09d}", "champion_since": now, **self.protocol}
        for key, value in tags.items():
            retry(lambda: client.set_model_version_tag(self.name, version, key, value), f"tagging version {version}")
        beat = (f"It took `{self.alias}` on {now} from version {holder['version']} (step {holder['step']:,} of run "
                f"{holder['run_id']}, mean validation return {holder['score']:.1f})" if holder
                else f"It was the first version to hold `{self.alias}`, on {now}")
        retry(lambda: client.update_model_version(
            self.name, version,
            description=f"Checkpoint `step-{c['step']:09d}` ({c['step']:,} env steps) of run {run_id}: mean "
                        f"validation return {c['score']:.1f}, bodies solved {100 * c['solved_fraction']:.0f}%, on "
                        f"{protocol_text(self.protocol)}. {beat}, with a higher score on the same protocol. "
                        f"Whether it holds `{self.alias}` now: the registered model's aliases. Per-body validation "
                        f"table: the run's artifact `validation/step-{c['step']:09d}.csv`."),
            f"describing version {version}")
        retry(lambda: client.set_registered_model_alias(self.name, self.alias, version), f"moving alias {self.alias}")
        retry(lambda: client.set_logged_model_tags(c["model_id"], {"champion": "yes", "champion_since": now,
                                                                   "registered_version": f"{self.name}/{version}"}),
              "tagging the new champion")
        if holder is not None:
            until = f"{now}, replaced by version {version} (step {c['step']:,} of run {run_id})"
            try:  # the old holder's model and version say so; a deleted one has nothing to say
                client.set_logged_model_tags(holder["model_id"], {"champion": "no", "champion_until": until})
                client.set_model_version_tag(self.name, holder["version"], "champion_until", until)
            except Exception as exc:
                self.tracker.log(f"MLflow: the previous holder (version {holder['version']}) not updated: {exc}")
            if holder["run_id"] and holder["run_id"] != run_id:
                self._release(holder, until)
        self.tracker.set_tags({"jsonwalker.champion_model_id": c["model_id"], "jsonwalker.champion_step": str(c["step"]),
                               "jsonwalker.champion_score": f"{c['score']:.3f}",
                               "jsonwalker.champion_version": version,
                               "jsonwalker.champion_registered_model": self.name})

    def _release(self, holder: dict[str, Any], until: str) -> None:
        """The run that held the alias loses its `jsonwalker.champion_*` tags and keeps a history line."""
        import mlflow

        client = mlflow.MlflowClient()
        try:
            tags = client.get_run(holder["run_id"]).data.tags
            history = tags.get("jsonwalker.champion_history", "")
            line = (f"version {holder['version']} of {self.name} (step {holder['step']:,}) held @{self.alias} "
                    f"until {until}")
            client.set_tag(holder["run_id"], "jsonwalker.champion_history", (history + "; " if history else "") + line)
            for key in CHAMPION_TAGS:
                if key in tags:
                    client.delete_tag(holder["run_id"], key)
        except Exception as exc:  # a deleted run: nothing disagrees with the alias there
            self.tracker.log(f"MLflow: run {holder['run_id']} (the previous holder's) not updated: {exc}")

    def restore(self, run_id: str) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        """(checkpoints of the run, those never validated): the run's best is set from the validated ones."""

        def step_of(m: Any) -> int:
            return int((m.params or {}).get("env_steps", 0))

        checkpoints, todo = [], []
        for m in sorted(logged_models(run_id), key=step_of):
            checkpoint = {"model_id": m.model_id, "step": step_of(m), "version": None}
            if (m.tags or {}).get("carried_from"):   # an earlier part's best (Driver._take_carried)
                checkpoint["carried_from"] = m.tags["carried_from"]
            checkpoints.append(checkpoint)
            metrics = model_metrics(m)
            score = run_metric(metrics, "Valid/return_mean")   # a run validated before issue 34: valid/*
            if score is None:
                todo.append(checkpoint)
                continue
            checkpoint.update(score=score, solved_fraction=run_metric(metrics, "Valid/solved_fraction") or 0.0,
                              champion=bool((m.tags or {}).get("registered_version")))
            if checkpoint["champion"]:   # "NAME/VERSION": the version it became when it took the alias
                checkpoint["registered_version"] = m.tags["registered_version"].rpartition("/")[2]
            self.validated.append(checkpoint)
            if self.champion is None or score > self.champion["score"]:
                self.champion = checkpoint
        return checkpoints, todo

    def line(self) -> str:
        c = self.champion
        return "-" if c is None else f"step {c['step']} ({c['score']:.1f})"
