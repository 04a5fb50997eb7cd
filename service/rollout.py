"""Rollout workers: Ray actors that sample fragments with the learner's `Sampler`, tagged and packed.

    worker = RolloutActor.remote(to_dict(cfg), worker_id=0)          # N JSONWalkers + a policy copy
    meta_ref, frag_ref = worker.sample.remote(version, [weights_ref])  # one fragment: small meta + packed
    meta = ray.get(meta_ref)                                          # {"tag": FragmentTag, "episodes": ...}
    ledger.accept(meta["tag"])                                        # (worker_id, seq) checked
    frag = unpack(ray.get(frag_ref), body_names)                      # a learner.fragments.Fragment
                                                                      # (or frag_ref goes to the learner)

A worker hosts one `learner.sampler.Sampler`: `cfg.env.num_envs` JSONWalkers stepped together with
batched policy inference, each episode's body and terrain drawn from a seeded stream (the seed depends on
the job's `env.seed`, the worker id and the actor's incarnation, so a replacement actor does not replay
its predecessor's episodes). The envs keep running between calls; each `sample` call returns the next
`algo.fragment_length` steps of every env.

Weights arrive by reference: `sample(version, [ref])` takes the published weights' ObjectRef wrapped in
a list (so Ray does not fetch it on every call) and loads it only when `version` differs from the one it
holds. The fragment records the version that sampled it, so the learner measures and bounds the lag.

**Transport.** A fragment is about fifteen arrays; `pack` lays them out by dtype in a few contiguous 1-D
buffers (float32, bool, int32, int64, and whatever the compact grid uses), which Ray ships zero-copy
through the object store; `unpack` restores the `Fragment` as views of those buffers.

**Tags.** Every fragment carries a `FragmentTag`: worker id, actor incarnation, and `seq`, the worker's
fragment counter (a replacement actor continues at the next seq its predecessor did not deliver). The
driver's `FragmentLedger` accepts a worker's fragments only in order, exactly once, and records what
became of each (trained or dropped as too stale), so the job can prove that no fragment was lost or
counted twice.

Timing: each worker measures the wall time inside `env.step`/`env.reset` and inside `sample`, so the
benchmark can report the share of an actor's life spent stepping environments.
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import dataclass, field, fields
from typing import Any, NamedTuple, Sequence

import gymnasium as gym
import numpy as np
import ray
import torch

from jsonwalker.learner.config import Config, config_from_dict
from jsonwalker.learner.fragments import Fragment
from jsonwalker.learner.sampler import Sampler


def worker_seed(base: int, worker_id: int, incarnation: int = 0, segment: int = 0) -> int:
    """The sampler seed of one actor: distinct per (job seed, job segment, worker, incarnation), reproducible.
    `segment` is the learner iteration the job (or its resumed continuation) started from."""
    return int(np.random.SeedSequence([int(base), int(segment), int(worker_id), int(incarnation)]).generate_state(1)[0])


# -- transport -------------------------------------------------------------------------------------------


class FragmentTag(NamedTuple):
    worker_id: int
    incarnation: int
    seq: int                 # the worker's fragment counter: 0, 1, 2, ... across incarnations
    version: int             # weights version that sampled the fragment
    env_steps: int
    episodes: int            # episodes that finished inside the fragment
    sample_seconds: float    # wall time of the sample() call inside the actor
    env_seconds: float       # of which inside env.step / env.reset
    nbytes: int = 0          # size of the packed fragment


@dataclass
class Packed:
    """A fragment as a few contiguous buffers (one per dtype) plus the layout to cut them apart."""

    tag: FragmentTag
    buffers: dict[str, np.ndarray]                           # dtype name -> 1-D array
    layout: tuple[tuple[str, str, tuple[int, ...], int], ...]  # (dotted name, dtype, shape, offset)

    @property
    def nbytes(self) -> int:
        return sum(b.nbytes for b in self.buffers.values())


_DICT_FIELDS = tuple(f.name for f in fields(Fragment) if str(f.type).startswith("dict"))


def pack(frag: Fragment, tag: FragmentTag) -> Packed:
    """Every array of `frag` (its `arrays()`), grouped by dtype into one contiguous buffer each."""
    groups: dict[str, list[tuple[str, np.ndarray]]] = {}
    for name, a in frag.arrays().items():
        groups.setdefault(a.dtype.str, []).append((name, a))
    buffers, layout = {}, []
    for dt, items in groups.items():
        buf = np.empty(sum(a.size for _, a in items), np.dtype(dt))
        offset = 0
        for name, a in items:
            buf[offset:offset + a.size] = a.reshape(-1)
            layout.append((name, dt, a.shape, offset))
            offset += a.size
        buffers[dt] = buf
    return Packed(tag, buffers, tuple(layout))


def unpack(packed: Packed, body_names: Sequence[str] = ()) -> Fragment:
    """The `Fragment` back (arrays are views of the packed buffers, made writable by one copy if needed)."""
    bufs = {dt: (b if b.flags.writeable else b.copy()) for dt, b in packed.buffers.items()}
    kw: dict[str, Any] = {name: {} for name in _DICT_FIELDS}
    for name, dt, shape, offset in packed.layout:
        size = int(np.prod(shape, dtype=np.int64))
        a = bufs[dt][offset:offset + size].reshape(shape)
        group, _, key = name.partition(".")
        if key:
            kw[group][key] = a
        else:
            kw[group] = a
    return Fragment(body_names=tuple(body_names), **kw)


# -- the ledger ------------------------------------------------------------------------------------------


@dataclass
class FragmentLedger:
    """What became of every fragment, per worker: accepted only in seq order, exactly once.

    `accept(tag)` returns True for the worker's next seq and False (counting it) for a duplicate or a
    fragment from a dead incarnation; a gap (a seq skipped) raises, since it would mean a lost fragment.
    `outcome(tag, "trained" | "stale" | "unused" | "lost")` records the fate of an accepted fragment (stale:
    dropped for exceeding the policy-lag bound; unused: still buffered when the job reached its step budget;
    lost: in an update that died with the learner actor, or whose object a dead node held).
    """

    next_seq: dict[int, int] = field(default_factory=dict)
    incarnation: dict[int, int] = field(default_factory=dict)
    outcomes: dict[tuple[int, int], str] = field(default_factory=dict)   # (worker, seq) -> outcome
    tags: dict[tuple[int, int], FragmentTag] = field(default_factory=dict)
    steps: dict[str, int] = field(default_factory=lambda: {"trained": 0, "stale": 0, "unused": 0, "lost": 0, "pending": 0})
    rejected: int = 0

    def start(self, worker_id: int, incarnation: int) -> int:
        """A (new) actor for `worker_id`: the seq it must start at."""
        self.incarnation[worker_id] = incarnation
        return self.next_seq.setdefault(worker_id, 0)

    def accept(self, tag: FragmentTag) -> bool:
        expected = self.next_seq.get(tag.worker_id, 0)
        if tag.incarnation != self.incarnation.get(tag.worker_id, tag.incarnation) or tag.seq < expected:
            self.rejected += 1
            return False
        if tag.seq > expected:
            raise RuntimeError(f"worker {tag.worker_id}: fragment seq {tag.seq} arrived, expected {expected} "
                               f"(a fragment was lost)")
        self.next_seq[tag.worker_id] = expected + 1
        self.outcomes[(tag.worker_id, tag.seq)] = "pending"
        self.tags[(tag.worker_id, tag.seq)] = tag
        self.steps["pending"] += tag.env_steps
        return True

    def outcome(self, tag: FragmentTag, what: str) -> None:
        key = (tag.worker_id, tag.seq)
        if self.outcomes.get(key) != "pending":
            raise RuntimeError(f"fragment {key} is {self.outcomes.get(key, 'unknown')}, cannot become {what}")
        self.outcomes[key] = what
        self.steps["pending"] -= tag.env_steps
        self.steps[what] += tag.env_steps

    def count(self, what: str) -> int:
        return sum(1 for v in self.outcomes.values() if v == what)

    def check(self) -> None:
        """Every worker's accepted seqs are exactly 0..next-1 (raises otherwise)."""
        for w, n in self.next_seq.items():
            seqs = sorted(s for (ww, s) in self.outcomes if ww == w)
            if seqs != list(range(n)):
                raise RuntimeError(f"worker {w}: fragments {seqs} are not 0..{n - 1}")

    def summary(self) -> dict[str, float]:
        return {"fragments_trained": self.count("trained"), "fragments_stale": self.count("stale"),
                "fragments_unused": self.count("unused"), "fragments_lost": self.count("lost"),
                "fragments_rejected": self.rejected,
                "env_steps_trained": self.steps["trained"], "env_steps_stale": self.steps["stale"]}


# -- the worker ------------------------------------------------------------------------------------------


class _Timed(gym.Wrapper):
    """Adds the wall time spent in step/reset to a shared counter (the actors' env-stepping share)."""

    def __init__(self, env: gym.Env, clock: list[float]):
        super().__init__(env)
        self._clock = clock

    def step(self, action):
        t = time.perf_counter()
        out = self.env.step(action)
        self._clock[0] += time.perf_counter() - t
        return out

    def reset(self, **kw):
        t = time.perf_counter()
        out = self.env.reset(**kw)
        self._clock[0] += time.perf_counter() - t
        return out


class RolloutWorker:
    """One rollout actor's state: a Sampler and its fragment counter (plain class; `RolloutActor` is remote)."""

    def __init__(self, config: dict[str, Any] | Config, worker_id: int, incarnation: int = 0, start_seq: int = 0,
                 threads: int = 1, segment: int = 0):
        torch.set_num_threads(max(1, int(threads)))
        self.cfg = config if isinstance(config, Config) else config_from_dict(config, "rollout worker config")
        self.worker_id, self.incarnation, self.seq = int(worker_id), int(incarnation), int(start_seq)
        self.sampler = Sampler(self.cfg, seed=worker_seed(self.cfg.env.seed, worker_id, incarnation, segment))
        # beside the learner a fragment arrives a version late: the update recomputes its values anyway
        self.sampler.record_values = self.cfg.algo.reuse_values and not self.cfg.service.sample_while_learning
        self._env_clock = [0.0]
        self.sampler.envs = [_Timed(e, self._env_clock) for e in self.sampler.envs]
        self.born, self.cpu0 = time.perf_counter(), time.process_time()
        self.busy = 0.0

    def info(self) -> dict[str, Any]:
        return {"worker_id": self.worker_id, "incarnation": self.incarnation, "pid": os.getpid(),
                "host": socket.gethostname(), "num_envs": len(self.sampler.envs), "seq": self.seq,
                "niceness": os.getpriority(os.PRIO_PROCESS, 0)}

    @ray.method(num_returns=2)
    def sample(self, version: int, weights: Sequence[Any] = ()) -> tuple[dict[str, Any], Packed]:
        """The next fragment, sampled with weights `version` (loaded from `weights[0]` if not held yet; a ref
        to weights not made yet is waited for, and if they never come the weights held are used).

        Two results: a small `meta` ({"tag": FragmentTag, "episodes": {body_id, return, length}}) for the
        driver's bookkeeping, and the packed fragment, which can go on to the learner without the driver
        ever fetching it."""
        if weights and int(version) != self.sampler.version:
            w = weights[0]
            try:  # a ref of an update still running: wait for it here (a blocked worker wakes rarely)
                self.sampler.set_weights(ray.get(w) if isinstance(w, ray.ObjectRef) else w, int(version))
            except ray.exceptions.RayError:
                pass  # that update failed (its learner died, its fragments were lost): sample with the weights held
        start, env0 = time.perf_counter(), self._env_clock[0]
        frag = self.sampler.sample()
        seconds = time.perf_counter() - start
        self.busy += seconds
        tag = FragmentTag(self.worker_id, self.incarnation, self.seq, self.sampler.version, frag.env_steps,
                          len(frag.episodes.get("return", ())), seconds, self._env_clock[0] - env0)
        packed = pack(frag, tag)
        packed.tag = tag = tag._replace(nbytes=packed.nbytes)
        self.seq += 1
        return {"tag": tag, "episodes": frag.episodes}, packed

    def timing(self, reset: bool = False) -> dict[str, float]:
        """Seconds alive (since the last reset), inside sample(), inside the envs, of CPU; and their shares
        of the time alive (cpu_share < busy_share: the actor waited for a core, the machine is oversubscribed)."""
        alive = time.perf_counter() - self.born
        env, cpu = self._env_clock[0], time.process_time() - self.cpu0
        out = {"alive_s": alive, "sample_s": self.busy, "env_s": env, "cpu_s": cpu,
               "busy_share": self.busy / max(alive, 1e-9), "env_share": env / max(alive, 1e-9),
               "cpu_share": cpu / max(alive, 1e-9)}
        if reset:
            self.born, self.cpu0, self.busy, self._env_clock[0] = time.perf_counter(), time.process_time(), 0.0, 0.0
        return out


RolloutActor = ray.remote(max_restarts=0, max_task_retries=0)(RolloutWorker)
