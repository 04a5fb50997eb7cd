"""The learner's update in this process against the same update inside the service's Ray actor.

    python benchmarks/learner_actor_speed.py [--preset table1/convlstm] [--rounds 5] [--workers 2]

The service's learner (`service.learner_actor.LearnerActor`) logs fewer samples/s than `Learner.update()`
run in a plain process. This benchmark puts both on the same data: `--workers` samplers (`env.num_envs`
envs each, as the service's rollout actors) sample one update's fragments per round with the initial
weights; the fragments are packed and put in the object store as the rollout actors ship them. Then, in
turn each round, the in-process `CentralLearner` (the actor's own class, here in the driver) and the
`LearnerActor` (1 process, the preset's `train.threads`) each run one update on those same objects. Both
start from the same weights and seed. Reported, medians over rounds: samples/s inside
`Learner.update()` (the `learner_samples_per_s` metric the service logs) and per call from the caller's side
(unpacking, the weights returned through the object store included), with the actor / in-process ratios.
Nothing else runs meanwhile: the gap it shows is the actor's own, not the sampling beside it.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("RAY_worker_niceness", "0")

import ray  # noqa: E402
import torch  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from learner.config import load_config, to_dict  # noqa: E402
from learner.sampler import Sampler  # noqa: E402
from service.learner_actor import CentralLearner, LearnerActor  # noqa: E402
from service.rollout import FragmentTag, pack  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def fragments(cfg, workers: int, rounds: int, weights: dict[str, torch.Tensor]) -> tuple[list[list], int]:
    """`rounds` lists of `workers` packed fragments, sampled with `weights` (version 0), and the env steps
    of one list (one update's samples)."""
    samplers = [Sampler(cfg, seed=w) for w in range(workers)]
    out = []
    for s in samplers:
        s.set_weights(weights, 0)
        s.sample()  # warm-up: env resets, first allocations
    for r in range(rounds):
        packed = []
        for w, s in enumerate(samplers):
            frag = s.sample()
            packed.append(pack(frag, FragmentTag(w, 0, r, 0, frag.env_steps, 0, 0.0, 0.0)))
        out.append([ray.put(p) for p in packed])
    for s in samplers:
        s.close()
    return out, sum(p.tag.env_steps for p in packed)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="table1/convlstm")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--workers", type=int, default=2, help="fragments per update (the service's rollout actors)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    args = p.parse_args()
    cfg = load_config(ROOT / "configs" / f"{args.preset}.yaml", args.set)
    ray.init(address="local", num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
    try:
        config = to_dict(cfg)
        local = CentralLearner(config, [])
        remote = LearnerActor.options(num_cpus=1).remote(config, [])
        info = ray.get(remote.info.remote())
        data, steps = fragments(cfg, args.workers, args.rounds + 1, local.weights())
        inside: dict[str, list[float]] = {"in-process": [], "actor": []}
        call: dict[str, list[float]] = {"in-process": [], "actor": []}
        for r, refs in enumerate(data):
            for name in ("in-process", "actor"):
                t0 = time.perf_counter()
                if name == "in-process":
                    metrics, _ = local.update(*ray.get(refs))
                else:
                    m_ref, w_ref = remote.update.remote(*refs)
                    metrics, _ = ray.get([m_ref, w_ref])
                seconds = time.perf_counter() - t0
                if r:  # round 0 warms both up
                    inside[name].append(metrics["learner_samples_per_s"])
                    call[name].append(steps / seconds)
    finally:
        ray.shutdown()
    table = Table(title=f"{args.preset}: one update of {steps:,} samples ({args.workers} fragments), "
                        f"{args.rounds} rounds; torch threads here {torch.get_num_threads()}, "
                        f"in the actor {info['threads']}")
    for col in ("learner", "samples/s inside update()", "samples/s per call"):
        table.add_column(col, justify="left" if col == "learner" else "right")
    med = {k: (statistics.median(inside[k]), statistics.median(call[k])) for k in inside}
    for name, (a, b) in med.items():
        table.add_row(name, f"{a:,.0f}", f"{b:,.0f}")
    ratios = [statistics.median(x / y for x, y in zip(src["actor"], src["in-process"])) for src in (inside, call)]
    table.add_row("actor / in-process", *(f"{x:.2f}x" for x in ratios))
    Console(width=max(Console().width, 120)).print(table)


if __name__ == "__main__":
    main()
