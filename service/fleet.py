"""The rollout fleet: the job's rollout actors kept sampling ahead of the learner, and what they deliver.

    fleet = RolloutFleet(config_dict, plan, prefetch=2, start_iteration=0, log=print)
    fleet.feed(version, weights_ref, gate=fragments_per_update)   # keep every actor `prefetch` calls ahead
    fleet.feed(version, weights_ref, gate=fragments_per_update, ahead=False)   # ... but one update's calls at most
    fleet.feed(version + 1, update_weights_ref, gate=..., ahead=False)        # calls that wait for an update's weights
    for meta in fleet.collect():                                  # finished calls, checked into the ledger
        ...                                                        # meta["tag"], meta["episodes"]
    batch = fleet.take(n)                                          # (FragmentTag, fragment ref), oldest first

Each actor (`service.rollout.RolloutActor`) always has `prefetch` `sample(version, [weights_ref])` calls
queued. A finished call yields a small meta (its `FragmentTag` and finished episodes), checked into the
`FragmentLedger` (per worker, in seq order, exactly once), and a packed fragment ref that goes on, unfetched,
into the buffer. Feeding stops while the buffer holds a full update (`gate`), so actors keep sampling while
the learner trains and fragments do not pile up. A call may carry the weights ref of an update still
running: the actor waits inside the call (`ray.get`) and samples the moment the weights exist; if that
update fails, it samples with the weights it holds (the fragment's tag says which version).

An actor that stops delivering (SIGSTOPped, a hung env, a node that stopped answering) is noticed by
`check_stalls`: delivering nothing for `warn_s` while its weights exist (counted from its last fragment, its
first queued call or the last update's weights, whichever is latest) logs a warning and counts in the
`rollout_stalled` metric; after `replace_s` it is killed and replaced as a dead one would be (an actor yet to
deliver its first fragment gets `START_GRACE_S` more: it is starting up).

An actor whose call fails with `RayActorError` is replaced (incarnation + 1, a fresh seed) and continues at
the ledger's next seq; fragments it delivered stay counted, the call it died in never existed. One that dies
`MAX_FAILURES` times in a row without delivering a fragment is a bug, not bad luck: the job stops.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import ray

from jsonwalker.service.cluster import Plan
from jsonwalker.service.rollout import FragmentLedger, FragmentTag, RolloutActor

MAX_FAILURES = 3
START_GRACE_S = 300.0   # check_stalls: what a new actor may take beyond the bounds before its first fragment


@dataclass
class _Worker:
    id: int
    incarnation: int
    handle: Any
    pending: deque = field(default_factory=deque)   # (meta_ref, fragment_ref), in submission order
    delivered: int = 0                              # fragments accepted from this incarnation
    failures: int = 0                               # deaths in a row without a fragment delivered
    versions: deque = field(default_factory=deque)  # the weights version of each pending call
    waiting_since: float = 0.0                      # monotonic: its last fragment, or its first queued call
    warned: bool = False                            # its current stall was logged


class RolloutFleet:
    """`plan.rollout_workers` rollout actors, the ledger of their fragments and the buffer the learner takes from."""

    def __init__(self, config_dict: dict[str, Any], plan: Plan, prefetch: int, start_iteration: int,
                 log: Callable[[str], None]):
        self.config_dict, self.plan, self.prefetch, self.start_iteration, self.log = \
            config_dict, plan, prefetch, start_iteration, log
        self.ledger = FragmentLedger()
        self.buffer: deque[tuple[FragmentTag, Any]] = deque()
        self.restarts = self.stall_replacements = 0
        self.weights_at: dict[int, float] = {}         # weights version -> when it came to exist (check_stalls)
        self.latest_version = -1
        self.sampled_steps = self.sampled_bytes = 0
        self.workers = {i: self._start(i, 0) for i in range(plan.rollout_workers)}

    def _start(self, wid: int, incarnation: int) -> _Worker:
        start_seq = self.ledger.start(wid, incarnation)
        handle = RolloutActor.options(num_cpus=self.plan.rollout_cpus).remote(
            self.config_dict, wid, incarnation, start_seq, max(1, int(self.plan.rollout_cpus)), self.start_iteration)
        return _Worker(wid, incarnation, handle)

    def refs(self) -> list[Any]:
        """The oldest outstanding call of each actor (what the driver's `ray.wait` watches)."""
        return [w.pending[0][0] for w in self.workers.values() if w.pending]

    def feed(self, version: int, weights_ref: Any, gate: int, ahead: bool = True) -> None:
        """Top every actor up to `prefetch` calls; `ahead` False: only until the buffered and outstanding
        calls make one update (`gate`), so no actor samples past the next update with these weights."""
        if len(self.buffer) >= gate:
            return  # a full update is waiting already
        for depth in range(1, self.prefetch + 1):  # round-robin: under the gate, the calls spread over the actors
            for w in self.workers.values():
                if len(w.pending) >= depth:
                    continue
                if not ahead and len(self.buffer) + sum(len(x.pending) for x in self.workers.values()) >= gate:
                    return
                if not w.pending:
                    w.waiting_since = time.monotonic()
                w.pending.append(tuple(w.handle.sample.remote(version, [weights_ref])))
                w.versions.append(version)

    def collect(self) -> list[dict[str, Any]]:
        """The metas of the fragments that arrived since the last call and were accepted (now buffered)."""
        heads = {w.pending[0][0]: w for w in self.workers.values() if w.pending}
        if not heads:
            return []
        accepted = []
        ready, _ = ray.wait(list(heads), num_returns=len(heads), timeout=0)
        for ref in ready:
            w = heads[ref]
            while w.pending:
                meta_ref, frag_ref = w.pending[0]
                if not ray.wait([meta_ref], timeout=0)[0]:
                    break
                w.pending.popleft()
                w.versions.popleft()
                try:
                    meta = ray.get(meta_ref)
                except ray.exceptions.RayActorError as exc:
                    self._replace(w, exc)
                    break
                w.delivered += 1
                w.waiting_since, w.warned = time.monotonic(), False
                tag = meta["tag"]
                if self.ledger.accept(tag):
                    self.buffer.append((tag, frag_ref))
                    self.sampled_steps += tag.env_steps
                    self.sampled_bytes += tag.nbytes
                    accepted.append(meta)
        return accepted

    def weights_ready(self, version: int) -> None:
        """Weights `version` exist (an update finished): calls that waited for them start sampling only now."""
        self.weights_at[version] = time.monotonic()
        self.latest_version = max(self.latest_version, version)
        for old in [v for v in self.weights_at if v < version - 100]:
            del self.weights_at[old]

    def check_stalls(self, warn_s: float, replace_s: float) -> int:
        """Warn about, and after `replace_s` replace, actors that deliver nothing; the number stalled now."""
        now, stalled = time.monotonic(), 0
        for w in list(self.workers.values()):
            if not w.pending or w.versions[0] > self.latest_version:
                continue   # its call waits for an update's weights: not its stall
            quiet = now - max(w.waiting_since, self.weights_at.get(w.versions[0], 0.0))
            if not w.delivered:
                quiet -= START_GRACE_S   # a new actor imports torch and builds its envs first
            if quiet >= replace_s:
                self.stall_replacements += 1
                self.log(f"rollout worker {w.id} delivered nothing for {quiet:.0f} s: replacing it")
                self._replace(w, TimeoutError(f"stalled for {quiet:.0f} s"))
            elif quiet >= warn_s:
                stalled += 1
                if not w.warned:
                    w.warned = True
                    self.log(f"warning: rollout worker {w.id} has delivered nothing for {quiet:.0f} s (stopped, "
                             f"hung or unreachable?); it is replaced at {replace_s:.0f} s")
        return stalled

    def _replace(self, w: _Worker, exc: Exception) -> None:
        try:
            ray.kill(w.handle)
        except Exception:
            pass
        failures = 1 if w.delivered else w.failures + 1
        if failures >= MAX_FAILURES:
            raise RuntimeError(f"rollout worker {w.id} died {failures} times in a row without delivering a "
                               f"fragment: {exc}") from exc
        self.workers[w.id] = nw = self._start(w.id, w.incarnation + 1)
        nw.failures = failures
        self.restarts += 1
        self.log(f"rollout worker {w.id} died ({type(exc).__name__}); replaced (incarnation {nw.incarnation}, "
                 f"continues at fragment {self.ledger.next_seq[w.id]})")

    def take(self, n: int) -> list[tuple[FragmentTag, Any]]:
        return [self.buffer.popleft() for _ in range(min(n, len(self.buffer)))]

    def put_back(self, fragments: list[tuple[FragmentTag, Any]]) -> None:
        """Fragments of an update that did not happen, to the front of the buffer in their order."""
        self.buffer.extendleft(reversed(fragments))

    def stop(self) -> None:
        """Kill the actors; what the buffer still holds is recorded unused."""
        self.kill()
        for w in self.workers.values():
            w.pending.clear()
            w.versions.clear()
        self.workers = {}
        while self.buffer:
            self.ledger.outcome(self.buffer.popleft()[0], "unused")

    def kill(self) -> None:
        for w in self.workers.values():
            try:
                ray.kill(w.handle)
            except Exception:
                pass
