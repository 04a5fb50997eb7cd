"""What Ray costs the learner: one update in a process with no Ray running, the same update with the
service's embedded Ray up, and inside the service's learner actor.

    python benchmarks/learner_actor_speed.py [--preset table1/convlstm] [--rounds 5] [--workers 2]

`--workers` samplers (`env.num_envs` envs each, as the service's rollout actors) sample each update's
fragments with the weights of the learner it feeds (lag 0, as the alternating service: the update takes the
values they carry), packed as the rollout actors ship them; sampling is not timed. Each round runs, in turn:
1. no Ray: `CentralLearner.update()` (the actor's own class, here in this process) on the packed fragments;
2. Ray up: an embedded Ray started as a job starts it (`service.cluster.connect_ray`), with the service's
   idle actors beside (2 rollout-sized actors waiting blocked in `ray.get`, as between their calls in the
   alternating service, and 1 idle validation-sized actor), the same in-process update on fragments that
   now come from the object store;
3. actor: the same update in a `LearnerActor` (the preset's `train.threads`), its first update discarded
   (warm-up). Ray is stopped at the end of each round. The candidates take turns in A B C, C B A order
   (every other round reversed), so a machine slowing down or speeding up within a round hits them alike.
   `--set algo.reuse_values=false`: every update recomputes its values (the value pass).
Reported, medians over rounds: samples/s inside `Learner.update()` (the `learner_samples_per_s` metric the
service logs), per call from the caller's side (unpacking and the weights returned included), the share of
the learner threads' time spent waiting for a CPU (`learner_cpu_wait_threads`: other processes' wake-ups
preempting them), and each candidate's ratio to no Ray, per round. Nothing else of ours runs meanwhile.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")

import ray  # noqa: E402
import torch  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from jsonwalker.learner.config import load_config, to_dict  # noqa: E402
from jsonwalker.learner.sampler import Sampler  # noqa: E402
from jsonwalker.service.cluster import connect_ray  # noqa: E402
from jsonwalker.service.learner_actor import CentralLearner, LearnerActor  # noqa: E402
from jsonwalker.service.rollout import FragmentTag, Packed, pack  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CANDIDATES = ("no Ray", "Ray up, in this process", "Ray up, learner actor")


class Fragments:
    """`workers` samplers (seeds 0..workers-1) that sample one update's fragments, packed as the rollout
    actors ship them, with the weights and version of the learner they will feed (lag 0, as in the
    alternating service: the update takes the values they carry, `algo.reuse_values`)."""

    def __init__(self, cfg, workers: int):
        self.samplers = [Sampler(cfg, seed=w) for w in range(workers)]

    def sample(self, weights: dict[str, torch.Tensor], version: int) -> tuple[list[Packed], int]:
        """The packed fragments and their env steps."""
        packed = []
        for w, s in enumerate(self.samplers):
            s.set_weights(weights, version)
            frag = s.sample()
            packed.append(pack(frag, FragmentTag(w, 0, version, version, frag.env_steps, 0, 0.0, 0.0)))
        return packed, sum(p.tag.env_steps for p in packed)

    def close(self) -> None:
        for s in self.samplers:
            s.close()


@ray.remote(num_cpus=0.5)
class Bystander:
    """An actor doing nothing, as the service's rollout and validation actors between their calls."""

    def ready(self) -> int:
        return os.getpid()

    def wait_for(self, refs: list) -> None:
        ray.get(refs[0])


@ray.remote(num_cpus=0)
def _release(seconds: float) -> int:
    time.sleep(seconds)
    return 0


def timed(update, steps: int) -> tuple[float, float, float, float]:
    """One update: (samples/s inside it, samples/s per call, its threads' CPU wait share, values reused)."""
    t0 = time.perf_counter()
    metrics = update()
    return metrics["learner_samples_per_s"], steps / (time.perf_counter() - t0), \
        metrics.get("learner_cpu_wait_threads", 0.0), metrics["values_reused"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="table1/convlstm")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--workers", type=int, default=2, help="fragments per update (the service's rollout actors)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    args = p.parse_args()
    cfg = load_config(ROOT / "configs" / f"{args.preset}.yaml", args.set)
    config = to_dict(cfg)
    torch.set_num_threads(1)
    local = CentralLearner(config, [])              # sets this process's torch threads to train.threads
    threads = torch.get_num_threads()
    source = Fragments(cfg, args.workers)
    lag0 = lambda: source.sample(local.weights(), local.learner.version)  # noqa: E731
    local.update(*lag0()[0])                        # warm-up
    rows: dict[str, list[tuple[float, float, float, float]]] = {c: [] for c in CANDIDATES}
    actor_threads = None
    steps = 0

    def no_ray() -> None:
        nonlocal steps
        packed, steps = lag0()
        rows[CANDIDATES[0]].append(timed(lambda: local.update(*packed)[0], steps))

    def in_process() -> None:
        packed, n = lag0()
        refs = [ray.put(x) for x in packed]
        rows[CANDIDATES[1]].append(timed(lambda: local.update(*ray.get(refs))[0], n))

    def in_actor(actor) -> None:
        packed, n = source.sample(ray.get(actor.weights.remote()), 1)
        refs = [ray.put(x) for x in packed]
        rows[CANDIDATES[2]].append(timed(lambda: ray.get(list(actor.update.remote(*refs)))[0], n))

    for r in range(args.rounds):
        if r % 2 == 0:
            no_ray()
        connect_ray()
        try:
            bystanders = [Bystander.remote() for _ in range(3)]   # 2 rollout-sized (blocked) + 1 validation (idle)
            ray.get([b.ready.remote() for b in bystanders])
            release = _release.remote(600)
            for b in bystanders[:2]:
                b.wait_for.remote([release])
            actor = LearnerActor.options(num_cpus=0.5).remote(config, [], threads=threads)
            actor_threads = ray.get(actor.info.remote())["threads"]
            refs = [ray.put(x) for x in source.sample(ray.get(actor.weights.remote()), 0)[0]]
            ray.get(actor.update.remote(*refs)[0])  # warm-up
            in_ray = [in_process, lambda: in_actor(actor)]
            for measure in (in_ray if r % 2 == 0 else in_ray[::-1]):
                measure()
        finally:
            ray.shutdown()
        if r % 2 == 1:
            no_ray()
    source.close()
    table = Table(title=f"{args.preset}: one update of {steps:,} samples ({args.workers} fragments), "
                        f"{args.rounds} rounds; torch threads {threads} here, {actor_threads} in the actor")
    for col in ("learner", "samples/s inside update()", "samples/s per call", "CPU wait share", "values reused",
                "vs no Ray"):
        table.add_column(col, justify="left" if col == "learner" else "right")
    for name, values in rows.items():
        ratio = statistics.median(v[0] / b[0] for v, b in zip(values, rows[CANDIDATES[0]]))
        table.add_row(name, *(f"{statistics.median(v[i] for v in values):,.0f}" for i in (0, 1)),
                      f"{statistics.median(v[2] for v in values):.1%}", f"{sum(v[3] for v in values):.0f}/{len(values)}",
                      f"{ratio:.2f}x")
    Console(width=max(Console().width, 120)).print(table)


if __name__ == "__main__":
    main()
