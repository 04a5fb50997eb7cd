"""Serial training: sampling and learning in one process (`jsonwalker train --config X --serial`).

The loop the distributed service is measured against, and the easiest one to debug:

    sample a fragment with the current weights -> learner.update(fragment) -> log metrics
    (with train.sampler_workers W > 1 the envs step in W processes at once: learner.sampler_pool; with
    train.sample_while_learning as well they sample the next fragment during the update, at policy lag 1)
    every train.checkpoint_every iterations: checkpoint to MLflow; every eval.every: deterministic eval
    every train.resume_point_minutes between checkpoints: a resume point (the state only, learner.tracking)

Metrics per iteration (MLflow step = env steps; learner.tracking.RUN_METRICS and eval/*, logged under the keys
of learner.tracking.METRIC_NAMES, e.g. Train/return_mean): return_mean
(episodes finished in the last 100), episode_length_mean, episodes, env_steps_per_s (whole loop),
sample_steps_per_s, learner_samples_per_s, the losses, entropy, approx_kl, clip_fraction, grad_norm,
explained_variance, lr, policy_lag_*.
`resume` continues a run from its newest intact checkpoint: same step count, optimizer and normaliser state;
given a state file (`state_file` of an earlier job, learner.stored_checkpoints) it continues that state in a new run.

The run stays true: everything that can fail on the input (config, bodies, the checkpoint to resume and
its fit) is checked before the MLflow run is created or reopened; a crash ends it FAILED; Ctrl-C (SIGTERM)
writes a final checkpoint and ends it KILLED.
"""

from __future__ import annotations

import signal
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from jsonwalker.learner.checkpoint import episodes_of, with_episodes
from jsonwalker.learner.config import Config
from jsonwalker.learner.envs import resolve_bodies
from jsonwalker.learner.learner import Learner, restored_learner
from jsonwalker.learner.sampler_pool import make_sampler
from jsonwalker.learner.tracking import RUN_METRICS


@dataclass
class TrainResult:
    run_id: str | None
    env_steps: int
    iterations: int
    seconds: float
    return_mean: float
    final_model_id: str | None = None
    status: str = "FINISHED"


def train_serial(cfg: Config, resume: str | None = None, track: bool = True, max_seconds: float = 0.0,
                 log: Callable[[str], None] = print, state_file: str | None = None) -> TrainResult:
    """Train `cfg` serially (see the module docstring). SIGTERM raises KeyboardInterrupt from the first line
    on, so a stop at any moment after the MLflow run exists ends it KILLED with a final checkpoint (a stop
    before it exists creates none)."""
    previous = _on_sigterm_interrupt()
    try:
        return _train(cfg, resume, track, max_seconds, log, state_file)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if track and resume:   # a resume that failed before its run reopened gives its claim back
            from jsonwalker.learner.run_claims import release_run

            release_run(resume)


def _train(cfg: Config, resume: str | None, track: bool, max_seconds: float,
           log: Callable[[str], None], state_file: str | None) -> TrainResult:
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    ckpt = predecessor = None
    reopen = resume
    if track:
        from jsonwalker.learner.tracking import check_registry_names

        check_registry_names(cfg, serial=True)
    if track and resume:
        from jsonwalker.learner.stored_checkpoints import is_state_file, open_for_resume, open_state_file

        if is_state_file(resume):
            ckpt, notes, predecessor = open_state_file(resume)
            reopen = None
        else:
            ckpt, notes = open_for_resume(resume)
        learner = restored_learner(cfg, ckpt, resume)
        for note in notes:
            log(note)
        log(f"resumed {'run ' if reopen else ''}{resume} at {learner.env_steps} env steps, "
            f"iteration {learner.iteration}")
    else:
        learner = Learner(cfg)
    eval_bodies = resolve_bodies(cfg.eval.bodies or cfg.env.bodies)
    sampler = tracker = None
    returns0, lengths0 = episodes_of(ckpt)
    recent: deque[float] = deque(returns0, maxlen=100)
    lengths: deque[int] = deque(lengths0, maxlen=100)
    start = time.perf_counter()
    eval_seconds = 0.0  # spent in the periodic evaluations (eval/eval_seconds): time to solve net of measuring
    model_id = None
    saved_at, stored_at = -1, time.monotonic()

    def checkpoint(resume_point: bool = False) -> str | None:
        nonlocal saved_at, stored_at, model_id
        if tracker and saved_at != learner.iteration:
            logged = tracker.log_checkpoint(with_episodes(learner.checkpoint(), recent, lengths), learner.policy,
                                            resume_point=resume_point)
            stored_at = time.monotonic()
            if resume_point:
                log(f"resume point at {learner.env_steps} env steps")
            else:
                model_id, saved_at = logged, learner.iteration
        return model_id

    try:  # from the run's creation on, any stop or failure ends it (KILLED, FAILED) and closes the sampler
        sampler = make_sampler(cfg, seed=cfg.env.seed + 7919 * learner.iteration)
        overlap, sampling = cfg.train.sample_while_learning, False
        if track:
            from jsonwalker.learner.tracking import Tracker

            tracker = Tracker.start(cfg, resume_run_id=reopen, log=log, predecessor=predecessor,
                                    state_file=state_file)
            log(f"MLflow run {tracker.run_id}")
        while learner.env_steps < cfg.train.total_steps:
            if max_seconds and time.perf_counter() - start > max_seconds:
                log(f"stopping: wall-clock limit of {max_seconds:.0f} s reached")
                break
            t0 = time.perf_counter()
            if sampling:
                frag = sampler.collect()
            else:
                sampler.set_weights(*reversed(learner.weights()))
                frag = sampler.sample()
            t1 = time.perf_counter()
            sampling = overlap and learner.env_steps + frag.env_steps < cfg.train.total_steps
            if sampling:  # the next fragment, with the weights before this update: trained after it, at lag 1
                sampler.set_weights(*reversed(learner.weights()))
                sampler.start()
            metrics = learner.update(frag)
            t2 = time.perf_counter()
            for r, n in zip(frag.episodes["return"], frag.episodes["length"]):
                recent.append(float(r))
                lengths.append(int(n))
            metrics.update(env_steps_per_s=frag.env_steps / (t2 - t0), sample_steps_per_s=frag.env_steps / (t1 - t0),
                           episodes=float(len(frag.episodes["return"])), wall_seconds=time.perf_counter() - start)
            if recent:
                metrics["return_mean"] = float(np.mean(recent))
                metrics["episode_length_mean"] = float(np.mean(lengths))
            it = learner.iteration
            if cfg.eval.every and it % cfg.eval.every == 0:
                t_eval = time.perf_counter()
                metrics.update(_evaluate(cfg, learner, eval_bodies).summary())
                eval_seconds += time.perf_counter() - t_eval
                metrics.update({"eval/wall_seconds": time.perf_counter() - start, "eval/eval_seconds": eval_seconds})
            if tracker and it % max(1, cfg.train.log_every) == 0:
                tracker.log_metrics({k: v for k, v in metrics.items() if k in RUN_METRICS or k.startswith("eval/")
                                     or k in ("sample_steps_per_s", "episodes")}, step=learner.env_steps)
            if it % max(1, cfg.train.log_every) == 0:
                log(f"it {it:5d} steps {learner.env_steps:9d} t {metrics['wall_seconds']:6.0f}s "
                    f"return {metrics.get('return_mean', float('nan')):7.1f} "
                    f"{'eval ' + format(metrics['eval/return_mean'], '.1f') + ' ' if 'eval/return_mean' in metrics else ''}"
                    f"sps {metrics['env_steps_per_s']:5.0f} learner {metrics['learner_samples_per_s']:.0f}/s "
                    f"kl {metrics['approx_kl']:.4f} "
                    f"ent {metrics['entropy']:.2f} ev {metrics['explained_variance']:.2f}")
            if cfg.train.checkpoint_every and it % cfg.train.checkpoint_every == 0:
                checkpoint()
            elif cfg.train.resume_point_minutes and time.monotonic() - stored_at >= 60 * cfg.train.resume_point_minutes:
                checkpoint(resume_point=True)
        checkpoint()
        if tracker and cfg.tracking.register_as and model_id:
            from jsonwalker.learner.tracking import register_model

            register_model(f"models:/{model_id}", cfg.tracking.register_as, alias="latest-serial")
        status = "FINISHED"
    except KeyboardInterrupt:
        status = "KILLED"
        if tracker:
            log(f"interrupted at {learner.env_steps} env steps: writing a final checkpoint")
        try:
            checkpoint()
        except BaseException as exc:
            log(f"final checkpoint not written: {type(exc).__name__}: {exc}")
            raise
        finally:
            if tracker:
                tracker.end(status)
                log(f"continue with: jsonwalker train --serial --resume {tracker.run_id}"
                    + (f" (or, in another store: --resume {state_file})" if state_file else ""))
    except BaseException:
        status = "FAILED"
        if tracker:
            tracker.end(status)
        raise
    finally:
        if sampler is not None:
            sampler.close()
    if tracker and status == "FINISHED":
        tracker.end(status)
    return TrainResult(tracker.run_id if tracker else None, learner.env_steps, learner.iteration,
                       time.perf_counter() - start, float(np.mean(recent)) if recent else float("nan"), model_id,
                       status)


def _on_sigterm_interrupt():
    """SIGTERM (`kill`, `ray job stop`) raises KeyboardInterrupt, as Ctrl-C does; the previous handler, or None."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def interrupt(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    return signal.signal(signal.SIGTERM, interrupt)


def _evaluate(cfg: Config, learner: Learner, bodies):
    from jsonwalker.learner.evaluate import evaluate, evaluation_pairs

    pairs = evaluation_pairs(bodies, cfg.eval.episodes, cfg.eval.seed)
    return evaluate(learner.policy, bodies, pairs, cfg.env.max_episode_steps, cfg.env.hardcore,
                    num_envs=cfg.eval.num_envs, obs_mode=cfg.env.obs_mode, device=learner.device)
