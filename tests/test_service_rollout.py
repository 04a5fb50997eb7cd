"""Rollout workers: fragments packed into a few contiguous buffers, tagged (worker, seq), arriving complete
and in order per worker, across the replacement of a dead actor."""

from pathlib import Path

import numpy as np
import pytest
import ray

from jsonwalker.learner.config import load_config, to_dict
from jsonwalker.learner.learner import Learner
from jsonwalker.learner.sampler import Sampler
from jsonwalker.service.rollout import FragmentLedger, FragmentTag, RolloutActor, pack, unpack, worker_seed

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "smoke.yaml"


@pytest.fixture
def cfg(tiny_job):
    return load_config(CONFIG, tiny_job)


@pytest.mark.parametrize("preset", ["smoke.yaml", "paper-convlstm-cpu.yaml"])   # flat; compact grid + ConvLSTM state
def test_pack_unpack_round_trip_is_exact_and_compact(preset, tiny_job):
    cfg = load_config(ROOT / "configs" / preset, tiny_job[:1] + ["env.num_envs=2", "algo.fragment_length=8"])
    sampler = Sampler(cfg, seed=3)
    frag = sampler.sample()
    sampler.close()
    tag = FragmentTag(0, 0, 0, 0, frag.env_steps, len(frag.episodes["return"]), 0.0, 0.0)
    packed = pack(frag, tag)
    dtypes = {a.dtype.str for a in frag.arrays().values()}
    assert len(packed.buffers) == len(dtypes) <= 6
    assert all(b.ndim == 1 and b.flags.c_contiguous for b in packed.buffers.values())
    assert packed.nbytes == frag.nbytes
    back = unpack(packed, frag.body_names)
    back.validate()
    assert back.body_names == frag.body_names
    for name, a in frag.arrays().items():
        b = back.arrays()[name]
        assert b.dtype == a.dtype and b.shape == a.shape and np.array_equal(a, b, equal_nan=True), name
    assert set(back.state) == set(frag.state) and set(back.episodes) == set(frag.episodes)


def test_worker_seeds_differ_per_worker_incarnation_and_segment():
    seeds = {worker_seed(0, w, i, s) for w in range(3) for i in range(3) for s in (0, 7)}
    assert len(seeds) == 18 and worker_seed(0, 1, 2, 7) == worker_seed(0, 1, 2, 7)


def test_ledger_accepts_in_order_once_and_refuses_gaps():
    ledger = FragmentLedger()
    assert ledger.start(0, 0) == 0
    tag = lambda seq, inc=0: FragmentTag(0, inc, seq, 0, 10, 0, 0.0, 0.0)  # noqa: E731
    assert ledger.accept(tag(0)) and ledger.accept(tag(1))
    assert not ledger.accept(tag(1))                      # a duplicate is not counted twice
    with pytest.raises(RuntimeError, match="lost"):
        ledger.accept(tag(3))                             # a gap would be a lost fragment
    assert ledger.start(0, 1) == 2                        # a replacement continues at the next seq
    assert not ledger.accept(tag(2, inc=0))               # ... and the dead incarnation is refused
    assert ledger.accept(tag(2, inc=1))
    for s in range(3):
        ledger.outcome(tag(s, inc=0 if s < 2 else 1), "trained")
    ledger.check()
    assert ledger.summary()["fragments_trained"] == 3 and ledger.summary()["env_steps_trained"] == 30
    with pytest.raises(RuntimeError):
        ledger.outcome(tag(0), "trained")                 # an outcome is recorded once


def test_fragments_arrive_complete_and_in_order_per_worker(ray_session, cfg):
    learner = Learner(cfg)
    version, weights = learner.weights()
    weights_ref = ray.put(weights)
    names = tuple(b.name for b in Sampler(cfg, seed=0).bodies)
    ledger = FragmentLedger()
    actors = {w: RolloutActor.options(num_cpus=0.5).remote(to_dict(cfg), w, 0, ledger.start(w, 0)) for w in (0, 1)}
    calls = [(w, actors[w].sample.remote(7, [weights_ref])) for _ in range(3) for w in actors]  # queued, 3 each
    metas = ray.get([m for _, (m, _) in calls])
    for (w, (_, frag_ref)), meta in zip(calls, metas):
        tag = meta["tag"]
        assert tag.worker_id == w and tag.version == 7 and tag.env_steps == 4 * 32
        assert ledger.accept(tag)                         # in submission order = seq order
        frag = unpack(ray.get(frag_ref), names)
        frag.validate()
        assert frag.shape == (32, 4) and (frag.versions == 7).all() and tag.nbytes == frag.nbytes
        assert len(meta["episodes"]["return"]) == tag.episodes
    assert ledger.next_seq == {0: 3, 1: 3}

    # a dead worker is replaced: the new incarnation continues at seq 3 with the current weights
    ray.kill(actors[0])
    with pytest.raises(ray.exceptions.RayActorError):
        ray.get(actors[0].sample.remote(7, [weights_ref])[0])
    replacement = RolloutActor.options(num_cpus=0.5).remote(to_dict(cfg), 0, 1, ledger.start(0, 1))
    meta = ray.get(replacement.sample.remote(8, [weights_ref])[0])
    assert (meta["tag"].seq, meta["tag"].incarnation, meta["tag"].version) == (3, 1, 8)
    assert ledger.accept(meta["tag"])
    timing = ray.get(replacement.timing.remote())
    assert 0 < timing["env_share"] <= timing["busy_share"] <= 1
    for a in (actors[1], replacement):
        ray.kill(a)


@ray.remote
def _later(value, seconds):
    import time

    time.sleep(seconds)
    return value


@ray.remote
def _failing_update():
    raise RuntimeError("the update failed")


def test_a_call_waits_for_weights_not_made_yet_and_samples_with_its_own_if_they_never_come(ray_session, cfg):
    """The alternating service sends the next sample call with the ref of the update still running: the
    worker waits for those weights inside the call; when that update fails, it samples with the weights it
    holds and its tag says so (the driver then judges the fragment's lag as for any other)."""
    version, weights = Learner(cfg).weights()
    changed = {k: v + 1.0 if v.is_floating_point() else v for k, v in weights.items()}
    actor = RolloutActor.options(num_cpus=0.5).remote(to_dict(cfg), 0, 0, 0)
    first = ray.get(actor.sample.remote(1, [ray.put(weights)])[0])
    assert first["tag"].version == 1

    meta_ref, frag_ref = actor.sample.remote(2, [_later.remote(changed, 2.0)])   # made 2 s from now
    assert not ray.wait([meta_ref], timeout=1.0)[0]                               # the call waits for them
    assert ray.get(meta_ref)["tag"].version == 2
    names = tuple(b.name for b in Sampler(cfg, seed=0).bodies)
    assert (unpack(ray.get(frag_ref), names).versions == 2).all()

    meta = ray.get(actor.sample.remote(3, [_failing_update.remote()])[0])           # weights that never come
    assert meta["tag"].version == 2 and meta["tag"].seq == 2
    ray.kill(actor)


def test_the_fleet_spreads_calls_over_its_workers_under_the_gate(ray_session, cfg):
    """prefetch 2, gate of 2 fragments, not sampling ahead: one call to each worker, not two to the first."""
    from jsonwalker.service.cluster import Plan
    from jsonwalker.service.fleet import RolloutFleet

    fleet = RolloutFleet(to_dict(cfg), Plan(2, 0.5, 0.5, 0.0, 1, 0.5, 2.0), prefetch=2, start_iteration=0,
                         log=lambda s: None)
    weights_ref = ray.put(Learner(cfg).weights()[1])
    fleet.feed(1, weights_ref, gate=2, ahead=False)
    assert [len(w.pending) for w in fleet.workers.values()] == [1, 1]
    fleet.feed(1, weights_ref, gate=8)
    assert [len(w.pending) for w in fleet.workers.values()] == [2, 2]
    ray.get([m for w in fleet.workers.values() for m, _ in w.pending])
    assert len(fleet.collect()) == 4
    fleet.stop()
