"""Throughput of the learner package: sampler env steps/s, learner samples/s, the serial loop's env steps/s.

    python benchmarks/learner_speed.py [--presets canonical-mlp paper-convlstm-cpu] [--threads 2] [--rounds 2]
    python benchmarks/learner_speed.py --presets table1/convlstm --first-layer both   # occupied vs dense

For each preset (configs/NAME.yaml, its own num_envs and fragment_length): the time of `Sampler.sample()`
(batched inference + env steps), of `Learner.update()` (the whole PPO/A2C update on that fragment), and the
serial rate that alternates the two. Medians over rounds; the device is the learner's (CUDA when present).
`--first-layer both` measures a ConvLSTM preset twice per round, its first layer from the occupied cells
(learner.sparse_conv, the default) and dense, alternated, and prints the ratios.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch
from rich.console import Console
from rich.table import Table

from learner.config import load_config
from learner.convnets import ConvLSTMPolicy
from learner.learner import Learner
from learner.sampler import Sampler

ROOT = Path(__file__).resolve().parents[1]


def measure(preset: str, rounds: int, overrides: list[str], variants: tuple[bool, ...] = (True,)
            ) -> dict[bool, dict[str, float]]:
    """Per variant (ConvLSTMPolicy.occupied_first_layer), the medians over rounds; variants alternate."""
    cfg = load_config(ROOT / "configs" / f"{preset}.yaml", overrides)
    runs = {}
    for v in variants:
        ConvLSTMPolicy.occupied_first_layer = v
        learner = Learner(cfg)
        sampler = Sampler(cfg, seed=0)
        sampler.set_weights(*reversed(learner.weights()))
        sampler.sample()  # warm-up (env resets, first allocations)
        runs[v] = (learner, sampler, [], [])
    for _ in range(rounds):
        for v, (learner, sampler, sample_s, update_s) in runs.items():
            ConvLSTMPolicy.occupied_first_layer = v
            t0 = time.perf_counter()
            frag = sampler.sample()
            t1 = time.perf_counter()
            learner.update(frag)
            t2 = time.perf_counter()
            sampler.set_weights(*reversed(learner.weights()))
            sample_s.append(t1 - t0)
            update_s.append(t2 - t1)
    ConvLSTMPolicy.occupied_first_layer = True
    out = {}
    for v, (learner, sampler, sample_s, update_s) in runs.items():
        steps = frag.env_steps
        s, u = statistics.median(sample_s), statistics.median(update_s)
        out[v] = {"steps": steps, "sampler": steps / s, "learner": steps / u, "serial": steps / (s + u),
                  "fragment_kb": frag.nbytes / 1024, "device": str(learner.device)}
        sampler.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+", default=["canonical-mlp", "paper-mlp", "paper-convlstm-cpu"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--first-layer", choices=("occupied", "dense", "both"), default="occupied",
                        help="the ConvLSTM's first layer (learner.sparse_conv); both: side by side, with ratios")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    table = Table(title=f"learner throughput (torch threads {args.threads})")
    for col in ("preset", "fragment (T x N)", "KB", "sampler steps/s", "learner samples/s", "serial steps/s", "device"):
        table.add_column(col, justify="left" if col == "preset" else "right")
    variants = {"occupied": (True,), "dense": (False,), "both": (False, True)}[args.first_layer]
    for preset in args.presets:
        cfg = load_config(ROOT / "configs" / f"{preset}.yaml", args.set)
        runs = measure(preset, args.rounds, args.set, variants if cfg.model.name == "convlstm" else (True,))
        for v, r in runs.items():
            name = preset + ("" if len(runs) == 1 else (" (occupied)" if v else " (dense)"))
            table.add_row(name, f"{cfg.algo.fragment_length} x {cfg.env.num_envs}", f"{r['fragment_kb']:.0f}",
                          f"{r['sampler']:.0f}", f"{r['learner']:.0f}", f"{r['serial']:.0f}", r["device"])
        if len(runs) == 2:
            table.add_row(f"{preset}: occupied / dense", "", "",
                          *(f"{runs[True][k] / runs[False][k]:.2f}x" for k in ("sampler", "learner", "serial")), "")
    Console(width=max(Console().width, 120)).print(table)  # a pipe or a log gets the whole table


if __name__ == "__main__":
    main()
