"""Fault tolerance on the session's local Ray: actors killed mid-job (ray.kill) are replaced and re-synced
and the job completes with every fragment counted once; a killed job resumes from its last checkpoint;
SIGTERM to the job's whole process group stops it cleanly with a final checkpoint (Ctrl-C's SIGINT takes the
same handler)."""

import csv
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mlflow
import numpy as np
import pytest
import ray
import torch

from jsonwalker.learner.checkpoint import load_checkpoint
from jsonwalker.learner.config import load_config
from jsonwalker.learner.tracking import metric_history
from jsonwalker.service.driver import Driver
from jsonwalker.service.selection import logged_models, model_metrics

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "smoke.yaml"


@pytest.fixture(scope="module")
def faulty_job(ray_session, tmp_path_factory, new_store):
    """One tiny job during which a rollout actor and a validation actor are killed."""
    from jsonwalker.bodies.datasets import dataset_path

    tmp = tmp_path_factory.mktemp("faults")
    d = dataset_path("paper-bipedal")
    overrides = [f"env.bodies=[{d / 'train/bipedal-s01-k0.json'}, {d / 'train/bipedal-s04-k3.json'}]",
                 f"service.valid_bodies=[{d / 'valid/bipedal-s03-k0.json'}, {d / 'valid/bipedal-s07-k1.json'}]",
                 f"service.test_bodies=[{d / 'test/bipedal-s05-k0.json'}]",
                 "env.num_envs=4", "algo.fragment_length=32", "env.max_episode_steps=100",
                 "train.total_steps=2048", "train.checkpoint_every=2", "service.eval_chunk=1",
                 "service.valid_episodes=3", "service.final_episodes=1", "tracking.video_every_minutes=0"]
    cfg = load_config(CONFIG, overrides)
    events = {}

    def chaos(driver, metrics):
        if driver.iteration == 2 and "rollout" not in events:
            w = driver.fleet.workers[0]
            events["rollout"] = {"version": driver.version, "next_seq": driver.fleet.ledger.next_seq[0],
                                 "incarnation": w.incarnation}
            ray.kill(w.handle)
        elif "rollout" in events and "replaced" not in events and driver.fleet.workers[0].incarnation > 0:
            # on a loaded machine the replacement may start slowly: wait (behind its first queued sample)
            events["replaced"] = ray.get(driver.fleet.workers[0].handle.info.remote())
        if driver.pool.running and "validation" not in events:
            i, task = next(iter(driver.pool.running.values()))
            events["validation"] = {"actor": i, "job": task.job.key,
                                    "niceness": ray.get(driver.pool.actors[i].niceness.remote())}
            ray.kill(driver.pool.actors[i])

    with pytest.MonkeyPatch.context() as mp:
        uri = new_store(tmp)
        mp.setenv("MLFLOW_TRACKING_URI", uri)
        mp.chdir(tmp)
        mlflow.set_tracking_uri(uri)
        result = Driver(cfg, progress=False, on_update=chaos).run()
        yield cfg, result, events, mlflow.MlflowClient().get_run(result.run_id), logged_models(result.run_id)


def test_killed_rollout_actor_is_replaced_resynced_and_nothing_is_lost(faulty_job):
    cfg, result, events, run, _ = faulty_job
    assert result.status == "FINISHED" and result.env_steps >= cfg.train.total_steps
    assert "rollout" in events and result.restarts["rollout"] == 1
    ledger = result.ledger
    assert ledger.incarnation[0] == events["rollout"]["incarnation"] + 1 and ledger.incarnation[1] == 0
    ledger.check()                                             # each worker's fragments are exactly 0..n-1
    assert ledger.rejected == 0
    assert ledger.steps["trained"] == result.env_steps         # no fragment counted twice, none lost
    assert sum(t.env_steps for k, t in ledger.tags.items() if ledger.outcomes[k] == "trained") == result.env_steps
    after = [t for t in ledger.tags.values() if t.worker_id == 0 and t.incarnation == 1]
    assert after, "the replacement produced no fragment"
    assert min(t.seq for t in after) >= events["rollout"]["next_seq"]
    assert min(t.version for t in after) >= events["rollout"]["version"]   # re-synced to the current weights
    assert run.data.metrics["service/rollout_restarts"] == 1 and run.info.status == "FINISHED"


def test_killed_validation_actor_is_replaced_and_every_checkpoint_is_validated(faulty_job):
    cfg, result, events, run, models = faulty_job
    assert "validation" in events and result.restarts["validation"] >= 1
    # validation runs on the CPU that training leaves: its actors are niced above the job
    assert events["validation"]["niceness"] >= min(19, events["replaced"]["niceness"] + cfg.service.validation_nice)
    assert len(models) == len(result.checkpoints) >= 2
    for m in models:
        metrics = model_metrics(m)
        assert "Valid/return_mean" in metrics, m.model_id
    client = mlflow.MlflowClient()
    tables = client.list_artifacts(result.run_id, "validation")
    assert len(tables) == len(models)
    for table in tables:                                       # every pair evaluated: 3 episodes per body
        local = mlflow.artifacts.download_artifacts(run_id=result.run_id, artifact_path=table.path)
        rows = list(csv.DictReader(open(local)))
        assert [(r["body"], r["episodes"]) for r in rows] == [("bipedal-s03-k0", "3"), ("bipedal-s07-k1", "3")]
    assert result.champion is not None and "results/results.md" in result.report.values()


def _start_job(args, tmp_path, ray_address):
    env = dict(os.environ, RAY_ADDRESS=ray_address, PYTHONUNBUFFERED="1",
               MLFLOW_TRACKING_URI=f"sqlite:///{tmp_path / 'mlflow.db'}")
    return subprocess.Popen([sys.executable, "-m", "jsonwalker.service.cli", "train", "--config", str(CONFIG), *args],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def _read_until(proc, needle, timeout=150.0):
    """Lines of the job's output up to the first one containing `needle`."""
    lines, end = [], time.monotonic() + timeout
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if needle in line:
            return lines
    proc.kill()
    raise AssertionError(f"no {needle!r} in the job's output:\n{''.join(lines)}")


def _run_id(lines):
    return next(line.split("MLflow run ")[1].split()[0] for line in lines if "MLflow run " in line)


def test_killed_job_resumes_from_its_last_checkpoint(ray_session, mlflow_store, tiny_job, tmp_path):
    """SIGKILL (no clean-up at all) after a checkpoint and a newer resume point: --resume continues from the
    resume point (no model of its own, not validated), and the finished run keeps no resume point."""
    overrides = tiny_job + ["tracking.video_every_minutes=0", "train.total_steps=1536", "train.checkpoint_every=2",
                            "train.resume_point_minutes=0.0001"]
    proc = _start_job(["--set", *overrides], tmp_path, ray_session)
    lines = _read_until(proc, "checkpoint at")
    lines += _read_until(proc, "resume point at")
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    proc.stdout.close()
    run_id = _run_id(lines)
    client = mlflow.MlflowClient()
    assert client.get_run(run_id).info.status == "RUNNING"  # killed: never ended
    from jsonwalker.learner.stored_checkpoints import resume_checkpoint

    ckpt, source, _ = resume_checkpoint(run_id)
    assert source == f"checkpoints/resume-step-{ckpt['step']:09d}.pt"
    assert ckpt["step"] > max(int(m.params["env_steps"]) for m in logged_models(run_id))
    before = len(logged_models(run_id))

    carried = ckpt["episodes"]["returns"]               # the return window goes on from the checkpoint's
    assert carried and len(ckpt["episodes"]["lengths"]) == len(carried)
    cfg = load_config(CONFIG, overrides)
    first, window = [], []
    state = tmp_path / "state.pt"
    result = Driver(cfg, resume=run_id, progress=False, state_file=str(state),
                    on_update=lambda d, m: (first.append(dict(m)), window.append(list(d.recent))) if not first
                    else None).run()
    assert window[0][:len(carried)] == carried and first[0]["return_mean"] == pytest.approx(np.mean(window[0]))
    assert result.run_id == run_id and result.status == "FINISHED"
    assert first[0]["iteration"] == ckpt["iteration"] + 1   # the same step count, continued
    assert ckpt["step"] < first[0]["env_steps_total"] <= ckpt["step"] + 256
    assert first[0]["version"] == ckpt["version"] + 1
    assert result.env_steps >= cfg.train.total_steps
    result.ledger.check()
    assert result.ledger.steps["trained"] == result.env_steps - ckpt["step"]
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    models = logged_models(run_id)
    assert len(models) > before
    assert all("Valid/return_mean" in model_metrics(m) for m in models)   # incl. the killed job's checkpoints
    assert result.champion["model_id"] in {m.model_id for m in models}
    assert {f.path for f in client.list_artifacts(run_id, "results")} >= {"results/results.md", "results/results.csv"}
    stored = {f.path for f in client.list_artifacts(run_id, "checkpoints")}
    assert stored == {f"checkpoints/step-{int(m.params['env_steps']):09d}.pt" for m in models}, stored

    # the state file (--state-file) holds the resumed run's last state, its lineage the one run (test_state_file
    # continues a state file through the service in a new run)
    saved = load_checkpoint(state)
    assert (saved["step"], saved["run_id"], saved["lineage"]) == (result.env_steps, run_id, [run_id])
    assert (saved["best"]["step"], saved["best"]["run_id"]) == (result.champion["step"], run_id)   # the run's best


def test_sigterm_to_the_jobs_process_group_stops_it_cleanly_with_its_embedded_ray(mlflow_store, tiny_job, tmp_path):
    """`timeout`, `kill -TERM -PGID` and supervisors signal the job's whole process group. The embedded Ray's
    processes live in sessions of their own, so only the driver gets it: a final checkpoint, the run KILLED,
    and then the driver stops its Ray (none of its processes left)."""
    import psutil

    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")}
    env.update(PYTHONUNBUFFERED="1", MLFLOW_TRACKING_URI=mlflow_store)
    proc = subprocess.Popen([sys.executable, "-m", "jsonwalker.service.cli", "train", "--config", str(CONFIG), "--set",
                             *tiny_job, "train.total_steps=100000", "train.checkpoint_every=1"], cwd=tmp_path,
                            env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines = _read_until(proc, "checkpoint at")
    ray_procs = psutil.Process(proc.pid).children(recursive=True)
    assert {"gcs_server", "raylet"} <= {p.name() for p in ray_procs}, [p.name() for p in ray_procs]
    assert all(os.getpgid(p.pid) != proc.pid for p in ray_procs)
    os.killpg(proc.pid, signal.SIGTERM)
    out, _ = proc.communicate(timeout=120)
    out = "".join(lines) + out
    assert proc.returncode == 130, out
    assert "stopped at" in out and "--resume" in out, out
    run_id = _run_id(lines)
    client = mlflow.MlflowClient()
    assert client.get_run(run_id).info.status == "KILLED"
    stopped = int(out.split("stopped at ")[1].split()[0])
    files = [f.path for f in client.list_artifacts(run_id, "checkpoints")]
    assert files[-1] == f"checkpoints/step-{stopped:09d}.pt"
    gone, alive = psutil.wait_procs(ray_procs, timeout=30)
    assert not alive, [p.name() for p in alive]


def test_an_interrupt_swallowed_by_a_library_still_stops_the_job():
    """Ray prints a KeyboardInterrupt raised inside one of its Cython callbacks as "Exception ignored" and goes
    on (ray#7734); the driver's handler also records the signal, and its loop stops at the next step."""
    from jsonwalker.service import interrupts

    with interrupts.stop_on_signals():
        try:
            interrupts.on_signal(signal.SIGINT, None)
        except KeyboardInterrupt:
            pass  # what such a callback does with it
        with pytest.raises(KeyboardInterrupt, match=str(int(signal.SIGINT))):
            interrupts.raise_if_signalled()
    interrupts.raise_if_signalled()  # the block's end clears the record: no interrupt
    before = signal.getsignal(signal.SIGTERM)
    for sig in (signal.SIGINT, signal.SIGTERM):   # Ctrl-C and SIGTERM both come to the handler
        with interrupts.stop_on_signals(), pytest.raises(KeyboardInterrupt, match=str(int(sig))):
            os.kill(os.getpid(), sig)
            time.sleep(1)
    assert signal.getsignal(signal.SIGTERM) == before and not interrupts.SIGNALLED


def test_a_stop_while_an_update_is_collected_keeps_the_step_count_with_the_learner(ray_session, mlflow_store,
                                                                                     tiny_job, monkeypatch):
    """A signal that lands while the driver waits for an update's result (ray.get) leaves the update in flight:
    the final checkpoint collects it, so the step count it reports, the checkpoint's step and the ledger's trained
    steps agree (the update used to be dropped: "stopped at 768", checkpoint at 1024)."""
    from jsonwalker.service import interrupts

    cfg = load_config(CONFIG, tiny_job)
    real_get, real_maybe_update, fired, submitted = ray.get, Driver._maybe_update, [], []

    def recording_maybe_update(self):
        real_maybe_update(self)
        if self.update is not None:
            submitted[:] = [self.update[0]]  # the metrics of the update in flight

    def interrupted_get(ref, *args, **kwargs):
        if not fired and submitted and ref is submitted[0] and driver.iteration == 2:
            fired.append(driver.env_steps)
            interrupts.SIGNALLED.append(signal.SIGTERM)
            raise KeyboardInterrupt("signal 15")
        return real_get(ref, *args, **kwargs)

    monkeypatch.setattr(ray, "get", interrupted_get)
    monkeypatch.setattr(Driver, "_maybe_update", recording_maybe_update)
    driver = Driver(cfg, progress=False)
    result = driver.run()
    assert fired == [512] and result.status == "KILLED"
    assert result.env_steps == 768 == result.checkpoints[-1]["step"]
    assert result.ledger.steps["trained"] == result.env_steps
    files = [f.path for f in mlflow.MlflowClient().list_artifacts(result.run_id, "checkpoints")]
    assert files[-1] == f"checkpoints/step-{result.env_steps:09d}.pt"


def test_a_signal_inside_a_deferred_block_is_raised_at_its_end():
    from jsonwalker.service import interrupts

    done = []
    with interrupts.stop_on_signals():
        with pytest.raises(KeyboardInterrupt, match=str(int(signal.SIGTERM))):
            with interrupts.signals_deferred():
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(0.5)
                done.append("the block ran to its end")
        assert done == ["the block ran to its end"]
        with interrupts.signals_deferred():  # a signal from before the block is not raised again
            pass


def test_a_job_stopped_during_its_final_evaluation_resumes_it_where_it_stopped(ray_session, mlflow_store, tiny_job,
                                                                                request):
    """The final evaluation keeps its finished episodes in the run: a stop mid-way (Ctrl-C, SIGTERM, the end of
    a session) loses none of them, and --resume runs only the others, to the result one uninterrupted
    evaluation gives."""
    import json

    from jsonwalker.learner.envs import resolve_bodies
    from jsonwalker.learner.evaluate import evaluate, evaluation_pairs
    from jsonwalker.learner.learner import build_policy
    from jsonwalker.learner.stored_checkpoints import checkpoint_from_model_uri
    from jsonwalker.service.final_evaluation import PARTIAL

    cfg = load_config(CONFIG, tiny_job + ["train.total_steps=512", "tracking.video_every_minutes=0",
                                          "service.eval_chunk=1", "service.final_episodes=2"])
    total = (2 + 1) * 2
    seen = []

    def stop(driver, done, of):
        seen.append((done, of))
        if done:
            raise KeyboardInterrupt("the session ends")

    first = Driver(cfg, progress=False, on_evaluation=stop).run()
    assert first.status == "KILLED" and not first.report
    kept_n, of = seen[-1]
    assert of == total and 0 < kept_n < total       # a task at a time per actor: the stop came mid-way
    client = mlflow.MlflowClient()
    run_id = first.run_id
    with tempfile.TemporaryDirectory() as tmp:
        kept = json.loads(Path(mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path=PARTIAL,
                                                                   dst_path=tmp)).read_text())
    assert kept["champion"] == first.champion["model_id"]
    assert sum(len(s["done"]) for s in kept["splits"].values()) == kept_n

    lines, progress, shown = [], [], []
    resumed = Driver(cfg, resume=run_id, progress=False, log=lines.append,
                     on_evaluation=lambda d, done, of: (progress.append(done), shown.append(dict(d.progress.stats))))
    result = resumed.run()
    assert result.status == "FINISHED", "\n".join(lines)
    assert result.champion["model_id"] == first.champion["model_id"]
    c = first.champion   # the progress display shows the restored champion, not "-" until a new validation
    assert shown[0].get("champion") == f"step {c['step']} ({c['score']:.1f})" and shown[0]["env_steps"] == first.env_steps
    assert any(f"{kept_n:,} episodes kept by an earlier job" in line for line in lines), "\n".join(lines)
    assert progress[0] >= kept_n and progress[-1] == total
    assert result.report and client.get_run(run_id).info.status == "FINISHED"

    policy = build_policy(cfg)
    policy.load_state_dict(checkpoint_from_model_uri(f"models:/{first.champion['model_id']}")["model"])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the validation actors: one thread, one batch order, the same float sums
    request.addfinalizer(lambda: torch.set_num_threads(threads))
    for split, spec in (("multitask", cfg.env.bodies), ("zero-shot", cfg.service.test_bodies)):
        bodies = resolve_bodies(spec)
        pairs = evaluation_pairs(bodies, 2, cfg.eval.final_seed)
        fresh = evaluate(policy, bodies, pairs, cfg.env.max_episode_steps, num_envs=1)  # as the pool's tasks
        assert resumed.final[split].returns == pytest.approx(fresh.returns, abs=1e-6), split
        assert resumed.final[split].lengths == fresh.lengths
        for j, r, n in kept["splits"][split]["done"]:
            assert (resumed.final[split].returns[j], resumed.final[split].lengths[j]) == (r, n)


def test_a_stalled_rollout_actor_is_warned_about_counted_and_replaced(ray_session, mlflow_store, tiny_job):
    """SIGSTOP one rollout actor: it never dies, so nothing used to notice; training went on at half speed for
    ever. Now: a warning and the rollout_stalled metric after stall_warn_s, a replacement after
    stall_replace_s (its fragments before the stop stay counted, the calls it hung in never existed)."""
    cfg = load_config(CONFIG, tiny_job + ["train.total_steps=1000000", "train.checkpoint_every=0",
                                          "service.stall_warn_s=2", "service.stall_replace_s=6",
                                          "service.final_episodes=1", "tracking.video_every_minutes=0"])
    events: dict = {}
    lines: list[str] = []

    def stall(driver, metrics):
        if driver.iteration == 2 and "pid" not in events:
            w = driver.fleet.workers[0]
            events["pid"] = ray.get(w.handle.info.remote())["pid"]
            os.kill(events["pid"], signal.SIGSTOP)
            events["stopped_at"] = time.monotonic()
        elif "pid" in events and any(t.worker_id == 0 and t.incarnation == 1
                                     for t in driver.fleet.ledger.tags.values()):
            driver.cfg.train.total_steps = driver.env_steps     # the replacement delivers: enough, end the job
        elif "pid" in events and time.monotonic() - events["stopped_at"] > 120:
            raise AssertionError("the stalled actor was not replaced within 120 s")

    try:
        result = Driver(cfg, progress=False, on_update=stall, log=lines.append).run()
    finally:
        if "pid" in events:
            try:
                os.kill(events["pid"], signal.SIGCONT)   # if it still exists (ray.kill should have ended it)
            except ProcessLookupError:
                pass
    assert result.status == "FINISHED" and result.restarts["rollout"] == 1
    assert any("warning: rollout worker 0 has delivered nothing for" in line for line in lines), lines
    assert any("rollout worker 0 delivered nothing for" in line and "replacing it" in line for line in lines)
    result.ledger.check()
    history = metric_history(mlflow.MlflowClient(), result.run_id, "rollout_stalled")
    assert max(m.value for m in history) >= 1 and history[-1].value == 0
    with pytest.raises(ProcessLookupError):
        os.kill(events["pid"], 0)                        # the stopped process was killed, not left behind
