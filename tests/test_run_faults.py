"""Failures that must leave MLflow true and lose no work (issue 10 §2-§4), on real Ray, MLflow and Box2D:
runs that fail early are never FINISHED, a failed --resume never touches its run, --resume refuses a live
run and takes the newest intact checkpoint, SIGTERM during a checkpoint upload still ends with a complete
final checkpoint, the learner actor's death does not end the job, a locked MLflow
store only delays metrics, and a validation job that keeps killing its actors is dropped with a record."""

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import mlflow
import pytest
import ray

from jsonwalker.learner.config import load_config
from jsonwalker.learner.serial import train_serial
from jsonwalker.service.driver import Driver
from jsonwalker.service.selection import logged_models

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "smoke.yaml"


def _runs(experiment: str = "smoke"):
    exp = mlflow.get_experiment_by_name(experiment)
    return [] if exp is None else mlflow.MlflowClient().search_runs([exp.experiment_id])


def _serial(overrides, **kw):
    cfg = load_config(CONFIG, overrides)
    return cfg, train_serial(cfg, log=lambda m: None, **kw)


# -- §2: runs stay true ---------------------------------------------------------------------------------------


def test_a_job_with_test_bodies_its_policy_cannot_drive_fails_before_any_run(ray_session, mlflow_store, tiny_job):
    cfg = load_config(CONFIG, tiny_job + ["service.test_bodies=dog"])   # dog has more motors than bipedals
    with pytest.raises(ValueError, match=r"service.test_bodies 'dog'.*does not fit"):
        Driver(cfg, progress=False).run()
    assert _runs() == []


def test_a_serial_job_with_missing_eval_bodies_fails_before_any_run(mlflow_store, tiny_job):
    with pytest.raises(ValueError, match="no-such-body"):
        _serial(tiny_job + ["eval.bodies=no-such-body"])
    assert _runs() == []


def test_a_crash_during_training_ends_the_run_failed(ray_session, mlflow_store, tiny_job):
    cfg = load_config(CONFIG, tiny_job)

    def crash(driver, metrics):
        if driver.iteration == 2:
            raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        Driver(cfg, progress=False, on_update=crash).run()
    (run,) = _runs()
    assert run.info.status == "FAILED"


def test_a_failed_resume_never_touches_the_run(mlflow_store, tiny_job):
    overrides = tiny_job + ["train.total_steps=512"]
    _, done = _serial(overrides)
    client = mlflow.MlflowClient()
    before = client.get_run(done.run_id)
    assert before.info.status == "FINISHED"
    cfg = load_config(CONFIG, overrides + ["model.hidden=[32]"])          # another network: cannot load it
    with pytest.raises(ValueError, match="does not fit the run's checkpoint"):
        train_serial(cfg, resume=done.run_id, log=lambda m: None)
    with pytest.raises(ValueError, match="does not fit the run's checkpoint"):
        Driver(cfg, resume=done.run_id, progress=False)._prepare()
    after = client.get_run(done.run_id)
    assert after.info.status == "FINISHED" and after.info.end_time == before.info.end_time
    assert after.data.metrics == before.data.metrics


def test_resume_refuses_a_run_a_live_job_is_writing(mlflow_store, tiny_job, tmp_path):
    env = dict(os.environ, MLFLOW_TRACKING_URI=mlflow_store, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "jsonwalker.service.cli", "train", "--serial", "--config", str(CONFIG),
                             "--set", *tiny_job, "train.total_steps=10000000"], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        lines, end = [], time.monotonic() + 120
        while time.monotonic() < end and not any("MLflow run " in line for line in lines):
            lines.append(proc.stdout.readline())
        run_id = next(line.split("MLflow run ")[1].split()[0] for line in lines if "MLflow run " in line)
        cfg = load_config(CONFIG, tiny_job)
        with pytest.raises(ValueError, match=f"run {run_id} is being written by a live job"):
            train_serial(cfg, resume=run_id, log=lambda m: None)
    finally:
        proc.send_signal(signal.SIGTERM)       # serial jobs stop on SIGTERM too: final checkpoint, KILLED
        out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, out
    assert mlflow.MlflowClient().get_run(run_id).info.status == "KILLED"
    assert "continue with" in out


def test_two_resumes_of_one_run_cannot_both_hold_it(mlflow_store, tiny_job, tmp_path):
    """The claim is atomic: while this process holds run R (between open_for_resume's first read and the run's
    end, before any tag says so), a second `train --resume R` is refused naming the holder and writes nothing.
    Before, both passed the status/heartbeat check (a FINISHED run has neither) and wrote every step twice."""
    from jsonwalker.learner.run_claims import release_run
    from jsonwalker.learner.stored_checkpoints import open_for_resume

    _, done = _serial(tiny_job + ["train.total_steps=512"])
    client = mlflow.MlflowClient()
    before = client.get_run(done.run_id)
    open_for_resume(done.run_id)                       # the first resume: claimed, nothing written yet
    env = dict(os.environ, MLFLOW_TRACKING_URI=mlflow_store)
    try:
        second = subprocess.run([sys.executable, "-m", "jsonwalker.service.cli", "train", "--serial", "--resume", done.run_id,
                                 "--set", "train.total_steps=1024"], cwd=tmp_path, env=env, capture_output=True,
                                text=True, timeout=300)
    finally:
        release_run(done.run_id)
    assert second.returncode == 2, second.stdout + second.stderr
    assert second.stderr.startswith(f"jsonwalker: error: run {done.run_id} is being written by a live job ("
                                    f"{socket.gethostname()}:{os.getpid()} since "), second.stderr
    after = client.get_run(done.run_id)
    assert after.info.status == "FINISHED" and after.data.metrics == before.data.metrics
    assert after.info.end_time == before.info.end_time


def test_a_claim_dies_with_its_holder_and_one_of_two_racing_claimers_wins(mlflow_store, tmp_path):
    """flock: a SIGKILLed holder leaves no stale claim; of claimers started together exactly one wins (and
    holds the claim until it is killed; the losers exit once they have tried)."""
    run = mlflow.MlflowClient().create_run("0").info.run_id
    code = ("import sys, time, mlflow; from learner import mlflow_store, run_claims; mlflow_store.setup(); "
            "mlflow.set_tracking_uri(sys.argv[1])\n"
            "try:\n    run_claims.claim_run(sys.argv[2]); print('won', flush=True)\n"
            "except ValueError as e:\n    print('lost', e, flush=True)\n    sys.exit()\n"
            "time.sleep(float(sys.argv[3]))")
    env = dict(os.environ, MLFLOW_TRACKING_URI=mlflow_store, PYTHONPATH=str(ROOT))
    racers = [subprocess.Popen([sys.executable, "-c", code, mlflow_store, run, "300"], env=env, text=True,
                               stdout=subprocess.PIPE) for _ in range(3)]
    try:
        lines = [p.stdout.readline() for p in racers]
        assert sorted(line.split()[0] for line in lines) == ["lost", "lost", "won"], lines
        winner = racers[[line.startswith("won") for line in lines].index(True)]
        assert all(f":{winner.pid} since" in line for line in lines if line.startswith("lost"))
        winner.kill()                                   # SIGKILL: no chance to release anything
        for p in racers:
            p.wait(timeout=30)
    finally:
        for p in racers:
            if p.poll() is None:
                p.kill()
    from jsonwalker.learner.run_claims import claim_run

    claim_run(run).release()                            # free at once: not stale until some timeout


def test_a_sigterm_the_moment_the_run_exists_ends_it_killed(mlflow_store, tiny_job):
    """SIGTERM is handled from train_serial's first line: one that lands as the MLflow run is announced (raised
    from inside that log call) ends the run KILLED with a final checkpoint. Before, the handler came later and
    such a signal killed the job with its run left RUNNING (CI, under load: exit -15 where 130 was due)."""
    raised, before = [], signal.getsignal(signal.SIGTERM)   # the default, or the session's Ray's own

    def log(line: str) -> None:
        if line.startswith("MLflow run ") and not raised:
            raised.append(signal.getsignal(signal.SIGTERM))
            assert raised[0] is not before, "not train_serial's SIGTERM handler yet: the signal would end the job"
            signal.raise_signal(signal.SIGTERM)

    result = train_serial(load_config(CONFIG, tiny_job), log=log)
    assert raised and result.status == "KILLED" and result.env_steps == 0
    run = mlflow.MlflowClient().get_run(result.run_id)
    assert run.info.status == "KILLED"
    assert logged_models(result.run_id)                                  # the final checkpoint
    assert signal.getsignal(signal.SIGTERM) is before                    # the handler is handed back


def test_resume_takes_the_newest_intact_checkpoint_and_says_which(mlflow_store, tiny_job, tmp_path):
    from jsonwalker.learner.stored_checkpoints import resume_checkpoint

    _, done = _serial(tiny_job + ["train.total_steps=1024", "train.checkpoint_every=1"])
    files = sorted((tmp_path / "mlruns").rglob("checkpoints/step-*.pt"))
    assert len(files) >= 3
    newest = files[-1]
    newest.write_bytes(newest.read_bytes()[: newest.stat().st_size // 2])   # a torn upload
    ckpt, source, skipped = resume_checkpoint(done.run_id)
    assert source == f"checkpoints/{files[-2].name}" and ckpt["step"] == int(files[-2].stem.split("-")[1])
    assert len(skipped) == 1 and skipped[0].startswith(f"checkpoints/{newest.name}")


def test_a_job_that_dies_between_checkpoints_resumes_from_its_newest_resume_point(mlflow_store, tiny_job,
                                                                                  monkeypatch):
    """Between checkpoints the learner's state is stored every train.resume_point_minutes as
    checkpoints/resume-step-N.pt (no LoggedModel, never validated); a job that dies without a clean stop
    resumes from the newest one, and each newer stored state deletes the older resume points."""
    from jsonwalker.learner.learner import Learner
    from jsonwalker.learner.stored_checkpoints import resume_checkpoint

    base = load_config(CONFIG, tiny_job)
    per = base.env.num_envs * base.algo.fragment_length
    overrides = tiny_job + [f"train.total_steps={8 * per}", "train.checkpoint_every=3",
                            "train.resume_point_minutes=0.0001"]      # a resume point after every other update
    update, lines = Learner.update, []

    def dies_after_5(self, fragment):
        if self.iteration == 5:
            raise MemoryError("killed")            # the 6th update: no final checkpoint, the job just ends
        return update(self, fragment)

    def names(*iterations, resume=()):
        return sorted([f"checkpoints/step-{i * per:09d}.pt" for i in iterations]
                      + [f"checkpoints/resume-step-{i * per:09d}.pt" for i in resume])

    monkeypatch.setattr(Learner, "update", dies_after_5)
    cfg = load_config(CONFIG, overrides)
    with pytest.raises(MemoryError):
        train_serial(cfg, log=lines.append)
    monkeypatch.setattr(Learner, "update", update)
    assert sum("resume point at" in line for line in lines) == 4                 # after updates 1, 2, 4, 5
    (run,) = _runs()
    client = mlflow.MlflowClient()
    files = sorted(f.path for f in client.list_artifacts(run.info.run_id, "checkpoints"))
    assert files == names(3, resume=[5]), files       # 1 and 2 went with the checkpoint, 4 with 5
    assert [m.params["env_steps"] for m in logged_models(run.info.run_id)] == [str(3 * per)]   # no model of it
    ckpt, source, _ = resume_checkpoint(run.info.run_id)
    assert source == names(resume=[5])[0] and (ckpt["step"], ckpt["iteration"]) == (5 * per, 5)

    resumed = train_serial(cfg, resume=run.info.run_id, log=lines.append)
    assert f"resuming from {source}" in lines, lines
    assert resumed.env_steps == 8 * per and client.get_run(run.info.run_id).info.status == "FINISHED"
    files = sorted(f.path for f in client.list_artifacts(run.info.run_id, "checkpoints"))
    assert files == names(3, 6, 8), files              # the resume points went with the newer states


def test_a_relative_sqlite_store_is_refused_inside_ray_job_submit(monkeypatch, tmp_path):
    from jsonwalker.learner.mlflow_store import setup

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("RAY_JOB_CONFIG_JSON_ENV_VAR", json.dumps({"metadata": {"job_submission_id": "raysubmit_1"}}))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    with pytest.raises(ValueError, match="relative SQLite path inside `ray job submit`.*MLFLOW_TRACKING_URI"):
        setup()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert setup().endswith("mlflow.db")
    assert not (tmp_path / "mlflow.db").exists() or sqlite3.connect(tmp_path / "mlflow.db").execute(
        "PRAGMA journal_mode").fetchone()[0] == "wal"


# -- §3: checkpoints survive anything --------------------------------------------------------------------------


def test_sigterm_during_a_checkpoint_upload_still_ends_with_a_complete_final_checkpoint(
        ray_session, mlflow_store, tiny_job, monkeypatch):
    from jsonwalker.learner.stored_checkpoints import resume_checkpoint

    cfg = load_config(CONFIG, tiny_job + ["train.total_steps=100000"])
    real = mlflow.log_artifact
    hits = []

    def upload(local, artifact_path=None, **kw):
        real(local, artifact_path=artifact_path, **kw)
        if artifact_path == "checkpoints" and not hits:   # the file is stored; verification and model not yet
            hits.append(Path(local).name)
            os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(mlflow, "log_artifact", upload)
    result = Driver(cfg, progress=False).run()
    assert hits and result.status == "KILLED"
    assert mlflow.MlflowClient().get_run(result.run_id).info.status == "KILLED"
    ckpt, source, skipped = resume_checkpoint(result.run_id)
    assert ckpt["step"] == result.env_steps and source == f"checkpoints/step-{result.env_steps:09d}.pt"
    assert skipped == []
    steps = sorted(int((m.params or {})["env_steps"]) for m in logged_models(result.run_id))
    assert steps[-1] == result.env_steps                # the final checkpoint is a logged model too


def test_evaluate_and_render_need_no_training_body_files(mlflow_store, tiny_job, tmp_path):
    import shutil

    from jsonwalker.bodies.datasets import dataset_path

    own = tmp_path / "bodies"
    own.mkdir()
    for name in ("bipedal-s01-k0", "bipedal-s04-k3"):
        shutil.copy(dataset_path("paper-bipedal") / "train" / f"{name}.json", own / f"{name}.json")
    overrides = [o for o in tiny_job if not o.startswith("env.bodies")] + [
        f"env.bodies=[{own / 'bipedal-s01-k0.json'}, {own / 'bipedal-s04-k3.json'}]", "train.total_steps=256"]
    _, done = _serial(overrides)
    shutil.rmtree(own)                                   # e.g. ray job submit's temporary working dir, gone
    env = dict(os.environ, MLFLOW_TRACKING_URI=mlflow_store)
    ev = subprocess.run([sys.executable, "-m", "jsonwalker.service.cli", "evaluate", "--model", done.run_id, "--episodes", "1",
                         "--steps", "50", "--out", str(tmp_path / "e.csv")], cwd=tmp_path, env=env,
                        capture_output=True, text=True, timeout=300)
    assert ev.returncode == 0, ev.stderr
    rows = (tmp_path / "e.csv").read_text().splitlines()
    assert len(rows) == 3 and {r.split(",")[0] for r in rows[1:]} == {"bipedal-s01-k0", "bipedal-s04-k3"}
    rd = subprocess.run([sys.executable, "-m", "jsonwalker.service.cli", "render", "--model", done.run_id, "--body",
                         str(own / "bipedal-s04-k3.json"), "--steps", "5", "--out", str(tmp_path / "r.gif")],
                        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert rd.returncode == 0, rd.stderr
    assert (tmp_path / "r.gif").stat().st_size > 0


# -- §4: faults do not end the job -----------------------------------------------------------------------------


def test_an_mlflow_error_at_the_end_neither_hides_the_crash_nor_leaves_actors(ray_session, mlflow_store, tiny_job,
                                                                                monkeypatch):
    from mlflow.exceptions import MlflowException

    cfg = load_config(CONFIG, tiny_job)
    real_end = mlflow.end_run

    handles = []

    def crash(driver, metrics):
        if driver.iteration == 2:
            handles.extend([driver.learner, *driver.pool.actors, *(w.handle for w in driver.fleet.workers.values())])
            raise RuntimeError("boom")

    def store_gone(*args, **kwargs):
        raise MlflowException("the tracking server went away")

    driver = Driver(cfg, progress=False, on_update=crash)
    monkeypatch.setattr(mlflow, "end_run", store_gone)
    try:
        with pytest.raises(RuntimeError, match="boom"):
            driver.run()
    finally:
        monkeypatch.undo()
        real_end()
    assert len(handles) >= 4
    for handle in handles:                                   # the actors were stopped all the same
        assert _dies_within(handle, 60), f"actor {handle} still answers 60 s after the job ended"


def _dies_within(handle, seconds: float) -> bool:
    """Whether the actor stops answering within `seconds`: ray.kill is asynchronous, so a call made just after it
    may still be served by the dying actor (CI saw this once)."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            ray.get(handle.__ray_ready__.remote(), timeout=max(1.0, deadline - time.monotonic()))
        except ray.exceptions.RayActorError:
            return True
        except ray.exceptions.GetTimeoutError:
            continue
        time.sleep(0.5)
    return False


@pytest.mark.parametrize("sample_while_learning", [True, False])   # False: calls wait for the dead learner's weights
def test_the_learner_actors_death_does_not_end_the_job(ray_session, mlflow_store, tiny_job, sample_while_learning):
    cfg = load_config(CONFIG, tiny_job + ["train.total_steps=1536", "tracking.video_every_minutes=0",
                                          f"service.sample_while_learning={sample_while_learning}"])
    events = {}

    def chaos(driver, metrics):
        if "killed" not in events and driver.restore_point is not None:
            events["killed"] = {"env_steps": driver.env_steps, "version": driver.version}
            ray.kill(driver.learner)
        elif "killed" in events and "after" not in events and driver.learner_restarts:
            events["after"] = {"metrics": dict(metrics), "restored": dict(step=driver.restore_point["step"],
                                                                            iteration=driver.restore_point["iteration"])}

    result = Driver(cfg, progress=False, on_update=chaos).run()
    assert result.status == "FINISHED" and result.env_steps >= cfg.train.total_steps
    after = events["after"]
    assert after["metrics"]["version"] > events["killed"]["version"]           # versions never go back
    assert after["metrics"]["iteration"] == after["restored"]["iteration"] + 1  # continued from the checkpoint
    ledger = result.ledger
    ledger.check()
    rolled_back = events["killed"]["env_steps"] - after["restored"]["step"]
    assert ledger.steps["trained"] == result.env_steps + rolled_back      # the rolled-back updates were trained once
    assert ledger.steps["pending"] == 0
    run = mlflow.MlflowClient().get_run(result.run_id)
    assert run.data.metrics["service/learner_restarts"] == 1 and run.info.status == "FINISHED"
    assert result.champion is not None and result.report


def test_a_locked_mlflow_store_delays_metrics_but_loses_none(mlflow_store, tiny_job, tmp_path):
    db = tmp_path / "mlflow.db"
    cfg = load_config(CONFIG, tiny_job + ["train.total_steps=1024", "train.checkpoint_every=0"])
    messages = []
    reader = locker = None
    hold = threading.Event()

    def lock_for(seconds):
        con = sqlite3.connect(db, timeout=60, isolation_level=None)
        con.execute("BEGIN EXCLUSIVE")                 # no other writer until it ends (busy_timeout is 20 s)
        hold.set()
        time.sleep(seconds)
        con.execute("COMMIT")
        con.close()

    def log(message):
        nonlocal reader, locker
        messages.append(message)
        if message.startswith("MLflow run") and locker is None:
            reader = sqlite3.connect(db, isolation_level=None)   # `mlflow ui` reading throughout: WAL lets it
            reader.execute("BEGIN")
            reader.execute("SELECT count(*) FROM metrics").fetchone()
            locker = threading.Thread(target=lock_for, args=(25,))
            locker.start()
            hold.wait(10)

    result = train_serial(cfg, log=log)
    locker.join()
    reader.close()
    assert result.status == "FINISHED"
    assert any("buffering" in m for m in messages) and any("back; stored" in m for m in messages)
    client = mlflow.MlflowClient()
    run = client.get_run(result.run_id)
    assert run.info.status == "FINISHED"
    history = client.get_metric_history(result.run_id, "time/env_steps_per_s")
    assert len(history) == result.iterations                  # every iteration's metrics, none lost
    per_update = cfg.env.num_envs * cfg.algo.fragment_length
    assert sorted(m.step for m in history) == [per_update * (i + 1) for i in range(result.iterations)]


def test_a_validation_job_that_keeps_killing_its_actors_is_dropped_with_a_record(ray_session, mlflow_store,
                                                                                   tiny_job):
    # the chaos strikes between updates: training must not hold for the validations it keeps failing; once
    # the job is dropped and recorded, training ends (total_steps is only the bound)
    cfg = load_config(CONFIG, tiny_job + ["train.total_steps=8192", "train.checkpoint_every=4",
                                          "service.valid_episodes=20", "service.eval_chunk=20",
                                          "service.max_validation_backlog=0", "tracking.video_every_minutes=0"])
    kills = []

    def chaos(driver, metrics):
        if driver.validation_dropped:
            driver.cfg.train.total_steps = driver.env_steps
        if len(kills) >= 3:
            return
        for ref, (i, task) in list(driver.pool.running.items()):
            if task.job.key.startswith("valid/") and (not kills or task.job.key == kills[0]):
                kills.append(task.job.key)
                ray.kill(driver.pool.actors[i])
                return

    result = Driver(cfg, progress=False, on_update=chaos).run()
    assert len(kills) == 3 and len(set(kills)) == 1
    assert result.status == "FINISHED"
    client = mlflow.MlflowClient()
    run = client.get_run(result.run_id)
    assert run.data.metrics["service/validation_dropped"] == 1
    assert [m.value for m in client.get_metric_history(result.run_id, "service/validation_restarts")][-1] >= 3
    dropped = [f.path for f in client.list_artifacts(result.run_id, "validation") if "dropped" in f.path]
    assert dropped == [f"validation/dropped-{kills[0].replace('/', '-')}.txt"]
    model_id = kills[0].split("/", 1)[1]
    assert all(m.model_id != model_id or "Valid/return_mean" not in {x.key for x in (m.metrics or [])}
               for m in logged_models(result.run_id))
    assert result.champion is not None and result.champion["model_id"] != model_id


def test_a_lost_node_costs_its_fragments_not_the_job(mlflow_store, tiny_job, tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")}
    env.update(MLFLOW_TRACKING_URI=mlflow_store, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, str(ROOT / "tests" / "programs" / "lose_a_node.py"), str(CONFIG),
                           mlflow_store, *tiny_job, "train.total_steps=2048", "service.max_policy_lag=8",
                           "train.checkpoint_every=4", "service.final_episodes=1", "tracking.video_every_minutes=0"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    line = next((x for x in proc.stdout.splitlines() if x.startswith("RESULT ")), None)
    assert line, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads(line[len("RESULT "):])
    assert out["status"] == "FINISHED" and out["env_steps"] >= 2048
    assert out["removed"], "no fragment was buffered when the node went"
    lost = {k for k, o in out["outcomes"].items() if o == "lost"}
    held = {f"{w}:{s}" for w, s in out["removed"]}
    assert held <= lost | {k for k, o in out["outcomes"].items() if o == "stale"}   # what the buffer held is gone
    # only the dead node's fragments: those buffered, and any its actors had finished that were still on the way
    assert {int(k.split(":")[0]) for k in lost} <= set(out["victim_workers"])
    assert out["steps"]["pending"] == 0 and out["restarts"]["rollout"] >= 1      # the lost node's actors replaced
    run = mlflow.MlflowClient().get_run(out["run_id"])
    assert run.info.status == "FINISHED" and run.data.tags["jsonwalker.ledger.fragments_lost"] == str(len(lost))
