"""Speed of `jsonwalker train --serial` on a preset: env steps per second including learning, this tree
beside another commit's code.

    python benchmarks/serial_speed.py --presets table1/mlp table1/convlstm --against 9e6ed53 --rounds 2
    python benchmarks/serial_speed.py --presets table1/mlp --variant "2 cores=train.sampler_workers=2 train.threads=2"

Each candidate runs the serial loop of `learner/serial.py` (weights to the sampler, `sampler.sample()`,
`learner.update(fragment)`; `make_sampler`, so `train.sampler_workers` > 1 steps the envs in that many
processes, during the update with `train.sample_while_learning`; torch threads `train.threads`) on its own tree's preset file with the `--set` overrides, in a
fresh process: one warm-up iteration, then `--iterations` timed (no MLflow). Candidates alternate round by
round in A B, B A order; reported are the medians over rounds of env steps/s and each one's ratio to the first.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from against import alternating, run_worker, trees  # noqa: E402

WORKER = r"""
import json, sys, time, torch
args = json.loads(sys.argv[1])
cfg = M("learner.config").load_config(args["config"], args["set"])
if cfg.train.threads:
    torch.set_num_threads(cfg.train.threads)
learner = M("learner.learner").Learner(cfg)
sampler = M("learner.sampler_pool").make_sampler(cfg, seed=cfg.env.seed)


overlap = getattr(cfg.train, "sample_while_learning", False)
sampling = False


def iteration():
    global sampling
    t0 = time.perf_counter()
    if sampling:
        frag = sampler.collect()
    else:
        sampler.set_weights(*reversed(learner.weights()))
        frag = sampler.sample()
    t1 = time.perf_counter()
    if overlap:
        sampler.set_weights(*reversed(learner.weights()))
        sampler.start()
        sampling = True
    learner.update(frag)
    return frag.env_steps, t1 - t0, time.perf_counter() - t1


iteration()
steps = sample_s = update_s = 0.0
for _ in range(args["iterations"]):
    n, s, u = iteration()
    steps, sample_s, update_s = steps + n, sample_s + s, update_s + u
if sampling:
    sampler.collect()
sampler.close()
print(json.dumps({"env_steps": steps, "sample_s": sample_s, "update_s": update_s}))
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--presets", nargs="+", default=["table1/mlp", "table1/convlstm"],
                   help="configs/NAME.yaml of each tree")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides for every candidate")
    p.add_argument("--iterations", type=int, default=3, help="timed iterations per candidate and round")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--against", metavar="COMMIT", help="also measure this commit's code (a temporary worktree)")
    p.add_argument("--variant", action="append", default=[], metavar='"LABEL=KEY=VALUE ..."',
                   help="this tree with these overrides as one more candidate")
    a = p.parse_args()
    with trees(ROOT, a.against) as found:
        candidates = {name: (tree, []) for name, tree in found.items()}
        for v in a.variant:
            label, _, sets = v.partition("=")
            if not sets:
                raise SystemExit(f"--variant {v!r}: use LABEL=KEY=VALUE [KEY=VALUE ...]")
            candidates[label] = (ROOT, sets.split())
        for preset in a.presets:
            runs: dict[str, list[dict]] = {name: [] for name in candidates}
            for name in alternating(candidates, a.rounds):
                tree, sets = candidates[name]
                job = {"config": str(tree / "configs" / f"{preset}.yaml"), "set": a.set + sets,
                       "iterations": a.iterations}
                runs[name].append(run_worker(tree, WORKER, job))
            base = None
            for name, rs in runs.items():
                sps = statistics.median(x["env_steps"] / (x["sample_s"] + x["update_s"]) for x in rs)
                sample = statistics.median(x["env_steps"] / x["sample_s"] for x in rs)
                update = statistics.median(x["env_steps"] / x["update_s"] for x in rs)
                base = base or sps
                each = ", ".join(f"{x['env_steps'] / (x['sample_s'] + x['update_s']):.0f}" for x in rs)
                print(f"{preset:18s} {name:14s} {sps:7.0f} env steps/s ({sps / base:.2f}x)  sampling {sample:6.0f}/s"
                      f"  learning {update:6.0f} samples/s  [{each}]", flush=True)


if __name__ == "__main__":
    main()
