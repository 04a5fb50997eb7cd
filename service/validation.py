"""The validation pool: separate Ray actors that evaluate checkpoints while training goes on.

    pool = ValidationPool(cfg, size=2)
    pool.submit("step-0000012288", weights_ref, "paper-bipedal:valid", episodes=100, seed=cfg.eval.seed,
                meta={"model_id": ..., "step": ...})
    for done in pool.poll():          # never blocks: ray.wait(timeout=0)
        done.key, done.meta, done.result   # a learner.evaluate.EvalResult, pairs in their fixed order
    pool.wait_all()                   # the end of the job: block until every submitted job is done
    pool.completed("final/multitask")  # {pair index: (return, length)} of a job's finished tasks so far

A job is one checkpoint judged on one set of bodies: the fixed (body, seed) pairs of
`learner.evaluate.evaluation_pairs` (the same terrains for every checkpoint), cut into tasks of
`chunk` episodes (default: one body's episodes). Each actor runs one task at a time with the learner's
deterministic `evaluate` function; tasks queue in the pool and go to whichever actor is free, so a slow
evaluation never holds up training (the driver only ever polls). The weights travel as one object-store
reference per checkpoint; an actor loads them once per version. A job can start with pairs already
evaluated (`submit(..., done=...)`: the results an interrupted job kept): only the others are queued.

Fault tolerance: an actor that dies shows up as `RayActorError` on its task; the pool starts a
replacement and puts the task back at the front of the queue, so every job still completes with each
pair evaluated exactly once. `restarts` counts replacements. A task that has killed MAX_ATTEMPTS actors is
failing on its own: its whole job is dropped and comes back as a `Finished` with `error` set (no result).
"""

from __future__ import annotations

import os
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import ray
import torch

from jsonwalker.bodies.body import unique_names
from jsonwalker.learner.config import Config, config_from_dict, to_dict
from jsonwalker.learner.envs import resolve_bodies
from jsonwalker.learner.evaluate import EvalResult, evaluate, evaluation_pairs
from jsonwalker.learner.learner import build_policy


def _key(spec: str | Sequence[str]) -> str | tuple[str, ...]:
    return spec if isinstance(spec, str) else tuple(spec)


class Evaluator:
    """One validation actor's state: the policy (rebuilt from the job config) and resolved body lists."""

    def __init__(self, config: dict[str, Any] | Config, threads: int = 1):
        torch.set_num_threads(max(1, int(threads)))
        self.cfg = config if isinstance(config, Config) else config_from_dict(config, "validation config")
        if self.cfg.service.validation_nice > 0:  # validation takes the CPU that training leaves
            os.nice(self.cfg.service.validation_nice)
        self.policy = build_policy(self.cfg)
        self.version: Any = None
        self._bodies: dict[Any, list] = {}

    def niceness(self) -> int:
        return os.getpriority(os.PRIO_PROCESS, 0)

    def bodies(self, spec: str | Sequence[str]) -> list:
        k = _key(spec)
        if k not in self._bodies:
            self._bodies[k] = resolve_bodies(spec if isinstance(spec, str) else list(spec))
        return self._bodies[k]

    def evaluate(self, version: Any, weights: dict[str, torch.Tensor], spec: str | Sequence[str],
                 pairs: Sequence[tuple[int, int]]) -> dict[str, Any]:
        """Returns and lengths of `pairs` (indices into the bodies of `spec`), in pair order."""
        if version != self.version:
            self.policy.load_state_dict(weights)
            self.version = version
        e = self.cfg.env
        result = evaluate(self.policy, self.bodies(spec), pairs, e.max_episode_steps, e.hardcore,
                          num_envs=self.cfg.eval.num_envs, obs_mode=e.obs_mode)
        return {"returns": result.returns, "lengths": result.lengths, "pid": os.getpid()}


    def video(self, version: Any, weights: dict[str, torch.Tensor], spec: str | Sequence[str], count: int,
              seed: int, steps: int, overlay: bool = True, label: str | None = None) -> dict[str, Any]:
        """An mp4 (bytes) of the policy walking `steps` steps on each of the first `count` bodies of `spec`,
        the first body again with the body-grid overlay; with the returns and the seconds it took. `label`
        (the checkpoint's step name) is captioned on every frame with the body and the return so far."""
        import tempfile
        import time

        from jsonwalker.bodies.video import save_video
        from jsonwalker.learner.render import record_episode

        t0 = time.perf_counter()
        if version != self.version:
            self.policy.load_state_dict(weights)
            self.version = version
        bodies = self.bodies(spec)[:max(1, count)]
        clips, returns = [], []
        for i, body in enumerate(bodies + (bodies[:1] if overlay else [])):
            frames, ret = record_episode(self.policy, body, seed=seed, max_episode_steps=steps,
                                         hardcore=self.cfg.env.hardcore, obs_mode=self.cfg.env.obs_mode,
                                         grid_overlay=overlay and i == len(bodies),
                                         label=None if label is None else
                                         f"{label}{' (grid)' if overlay and i == len(bodies) else ''}")
            clips += frames
            returns.append({"body": body.name, "return": ret, "overlay": overlay and i == len(bodies)})
        with tempfile.TemporaryDirectory() as tmp:
            path = save_video(clips, f"{tmp}/video.mp4")
            data = path.read_bytes()
        return {"mp4": data, "returns": returns, "seconds": time.perf_counter() - t0, "frames": len(clips)}

    def sheet(self, dataset: str, split: str) -> dict[str, Any]:
        """The PNG (bytes) of every body of a dataset split (bodies.sheet), and the seconds it took."""
        import tempfile
        import time

        from jsonwalker.bodies.sheet import save_sheet

        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            data = save_sheet(dataset, f"{tmp}/sheet.png", split=split).read_bytes()
        return {"png": data, "seconds": time.perf_counter() - t0}


EvaluatorActor = ray.remote(max_restarts=0, max_task_retries=0)(Evaluator)
MAX_ATTEMPTS = 3  # a task whose actor dies this often is failing on its own, not unlucky


@dataclass
class _Job:
    key: str
    meta: dict[str, Any]
    body_names: list[str]
    pairs: list[tuple[int, int]]
    returns: list[float | None]
    lengths: list[int]
    left: int                      # tasks not yet finished


@dataclass
class _Task:
    job: _Job
    version: Any
    weights: Any                   # ObjectRef
    spec: Any
    index: list[int]               # positions of the task's pairs in job.pairs
    attempts: int = 0              # actors that died running it


@dataclass
class Finished:
    key: str
    meta: dict[str, Any]
    result: EvalResult | None
    error: str | None = None       # why the job was dropped (then result is None)


@dataclass
class ValidationPool:
    cfg: Config
    size: int = 1
    cpus: float = 1.0
    chunk: int = 0                                 # episodes per task; 0: one body per task
    actors: list[Any] = field(default_factory=list)
    queue: deque = field(default_factory=deque)
    running: dict[Any, tuple[int, _Task]] = field(default_factory=dict)   # ref -> (actor index, task)
    jobs: dict[str, _Job] = field(default_factory=dict)
    restarts: int = 0
    ready: list[Finished] = field(default_factory=list)   # jobs submitted with every pair done already

    def __post_init__(self) -> None:
        self._config = to_dict(self.cfg)
        self._names: dict[Any, list[str]] = {}
        self.resize(self.size)

    # -- actors ---------------------------------------------------------------------------------------------

    def _new_actor(self) -> Any:
        return EvaluatorActor.options(num_cpus=self.cpus, name=None).remote(self._config, max(1, int(self.cpus)))

    def resize(self, size: int) -> None:
        """Grow the pool to `size` actors (it never shrinks while tasks may run on the extra actors)."""
        while len(self.actors) < size:
            self.actors.append(self._new_actor())
        self.size = len(self.actors)

    def _replace(self, i: int) -> None:
        try:
            ray.kill(self.actors[i])
        except Exception:  # already gone
            pass
        self.actors[i] = self._new_actor()
        self.restarts += 1

    def side(self, method: str, *args: Any) -> Any:
        """A one-off task (`video`, `sheet`) on the pool's first actor, queued behind its evaluation task: the
        ObjectRef of its result. Pictures and videos are made here, off the training path."""
        return getattr(self.actors[0], method).remote(*args)

    def shutdown(self) -> None:
        for a in self.actors:
            try:
                ray.kill(a)
            except Exception:
                pass
        self.actors.clear()
        self.running.clear()

    # -- jobs -----------------------------------------------------------------------------------------------

    def body_names(self, spec: str | Sequence[str]) -> list[str]:
        k = _key(spec)
        if k not in self._names:
            self._names[k] = unique_names(resolve_bodies(spec if isinstance(spec, str) else list(spec)))
        return self._names[k]

    def submit(self, key: str, weights: Any, spec: str | Sequence[str], episodes: int, seed: int,
               meta: dict[str, Any] | None = None, version: Any = None,
               done: dict[int, tuple[float, int]] | None = None) -> None:
        """Queue the evaluation of one checkpoint (`weights`: an ObjectRef of its state dict) on `spec`;
        `done`: {pair index: (return, length)} evaluated already, not queued again."""
        if key in self.jobs:
            raise ValueError(f"validation job {key!r} is already queued")
        names = self.body_names(spec)
        pairs = evaluation_pairs(names, episodes, seed)  # only len() of the bodies is used
        job = _Job(key, dict(meta or {}), names, pairs, [None] * len(pairs), [0] * len(pairs), 0)
        for j, (r, n) in (done or {}).items():
            if not 0 <= j < len(pairs):
                raise ValueError(f"validation job {key!r}: pair {j} of a finished part is out of range "
                                 f"0..{len(pairs) - 1}")
            job.returns[j], job.lengths[j] = float(r), int(n)
        per_task = self.chunk if self.chunk > 0 else max(1, episodes)
        for body_or_chunk in np.array_split(np.arange(len(pairs)), max(1, -(-len(pairs) // per_task))):
            todo = [j for j in body_or_chunk.tolist() if job.returns[j] is None]
            if todo:
                self.queue.append(_Task(job, key if version is None else version, weights, spec, todo))
                job.left += 1
        if job.left == 0:
            self.ready.append(Finished(key, job.meta, EvalResult(names, pairs, job.returns, job.lengths)))
            return
        self.jobs[key] = job
        self._dispatch()

    def completed(self, key: str) -> dict[int, tuple[float, int]]:
        """{pair index: (return, length)} of the pairs of queued job `key` evaluated so far ({} if none)."""
        job = self.jobs.get(key)
        if job is None:
            return {}
        return {j: (r, job.lengths[j]) for j, r in enumerate(job.returns) if r is not None}

    @property
    def pending(self) -> int:
        """Jobs submitted and not finished."""
        return len(self.jobs) + len(self.ready)

    def refs(self) -> list[Any]:
        """The refs of running tasks (the driver may include them in its own ray.wait)."""
        return list(self.running)

    def _dispatch(self) -> None:
        busy = {i for i, _ in self.running.values()}
        for i in range(len(self.actors)):
            if not self.queue:
                return
            if i in busy:
                continue
            task = self.queue.popleft()
            pairs = [task.job.pairs[j] for j in task.index]
            ref = self.actors[i].evaluate.remote(task.version, task.weights, task.spec, pairs)
            self.running[ref] = (i, task)

    def poll(self, timeout: float = 0.0) -> list[Finished]:
        """Collect finished tasks (waiting at most `timeout` s), dispatch queued ones; finished jobs."""
        done, self.ready = self.ready, []
        if self.running:
            ready, _ = ray.wait(list(self.running), num_returns=len(self.running), timeout=timeout)
            for ref in ready:
                i, task = self.running.pop(ref)
                job = task.job
                try:
                    out = ray.get(ref)
                except ray.exceptions.RayActorError as exc:
                    self._replace(i)
                    task.attempts += 1
                    if self.jobs.get(job.key) is not job:
                        continue  # its job was dropped already
                    if task.attempts >= MAX_ATTEMPTS:
                        done.append(self._drop(job, f"a task of it killed {task.attempts} validation actors "
                                                    f"({type(exc).__name__})"))
                        continue
                    self.queue.appendleft(task)
                    continue
                if self.jobs.get(job.key) is not job:
                    continue
                for j, r, n in zip(task.index, out["returns"], out["lengths"]):
                    job.returns[j], job.lengths[j] = float(r), int(n)
                job.left -= 1
                if job.left == 0:
                    del self.jobs[job.key]
                    done.append(Finished(job.key, job.meta,
                                         EvalResult(job.body_names, job.pairs, job.returns, job.lengths)))
        self._dispatch()
        return done

    def _drop(self, job: _Job, why: str) -> Finished:
        del self.jobs[job.key]
        self.queue = deque(t for t in self.queue if t.job is not job)
        return Finished(job.key, job.meta, None, why)

    def wait_all(self, timeout: float | None = None) -> list[Finished]:
        """Block until every submitted job is done (or `timeout` s pass); the jobs finished meanwhile."""
        import time

        end = None if timeout is None else time.monotonic() + timeout
        done: list[Finished] = []
        while self.jobs or self.ready:
            if end is not None and time.monotonic() > end:
                break
            done += self.poll(timeout=1.0)
        return done
