"""Throughput of the learner package: sampler env steps/s, learner samples/s, the serial loop's env steps/s.

    python benchmarks/learner_speed.py [--presets canonical-mlp paper-convlstm-cpu] [--threads 2] [--rounds 2]
    python benchmarks/learner_speed.py --presets table1/mlp table1/convlstm table1/transformer   # Table 1 rows
    python benchmarks/learner_speed.py --presets table1/convlstm --variants dense occupied    # first layer
    python benchmarks/learner_speed.py --presets table1/convlstm --variants two-pass occupied  # PPO's value pass
    python benchmarks/learner_speed.py --presets table1/convlstm --variants unfused occupied   # gate convolutions
    python benchmarks/learner_speed.py --presets table1/convlstm --variants full-heads occupied  # the heads
    python benchmarks/learner_speed.py --presets table1/convlstm --variants torch-tanh occupied  # the cells' tanh
    python benchmarks/learner_speed.py --presets table1/convlstm --variants autograd-conv occupied  # first layer
    python benchmarks/learner_speed.py --presets table1/convlstm --variants recompute-values occupied  # value pass
    python benchmarks/learner_speed.py --presets table1/convlstm --variants occupied bf16-cells compiled-cells
    python benchmarks/learner_speed.py --presets table1/mlp --threads 1 --profile 25   # where an update goes

For each preset (configs/NAME.yaml, its own num_envs and fragment_length): the time of `Sampler.sample()`
(batched inference + env steps), of `Learner.update()` (the whole PPO/A2C update on that fragment), and the
serial rate that alternates the two. Medians over rounds; the device is the learner's (CUDA when present).
`--variants` measures a ConvLSTM preset once per variant per round, alternated, and prints each one's ratio
to the first:
- `occupied` (what training runs): the first layer from the occupied cells (learner.sparse_conv), and with
  `algo.bptt_length` the value pass also yields the BPTT chunks' start states (`evaluate_along`, one pass);
- `dense`: the first layer as a dense convolution of the whole grid;
- `two-pass`: the chunks' start states from a second recurrent pass (`Policy.evaluate_along`'s default);
- `unfused`: each layer after the first convolves x and h separately (two calls) instead of [x, h] in one;
- `full-heads`: the heads convolve the whole output grids, then the motors' cells are read (training: the
  motors' kernel windows only, `GridPolicy.heads_at_motors`);
- `torch-tanh`: the cells' tanh is torch.tanh (training, on CPU: `learner.convnets.fast_tanh`);
- `autograd-conv`: the first layer from the occupied cells as before learner.sparse_conv's hand-written
  backward: differentiable torch ops (zeros, index_add, the bias added after), a contiguous N x C x H x W copy;
- `recompute-values`: the update recomputes the values and BPTT chunk states in a value pass even on data of
  its own weights (training: `algo.reuse_values`, the sampler's numbers at lag 0; any preset);
- `bf16-cells`: each ConvLSTM cell step under CPU autocast to bfloat16 (training: float32 throughout);
- `compiled-cells`: each ConvLSTM cell step through `torch.compile` (training: eager).
`--profile N` then profiles one more update of each preset (torch.profiler, CPU) and prints its N operators
with the most self time: where the update's time goes, as shares.
"""

from __future__ import annotations

import argparse
import contextlib
import statistics
import time
from pathlib import Path
from typing import Iterator

import torch
from rich.console import Console
from rich.table import Table

from jsonwalker.learner import convnets
from jsonwalker.learner.config import load_config
from jsonwalker.learner.convnets import ConvLSTMCell, ConvLSTMPolicy, GridPolicy
from jsonwalker.learner.learner import Learner
from jsonwalker.learner.models import Policy
from jsonwalker.learner.sampler import Sampler
from jsonwalker.learner.sparse_conv import _scatter_plan

ROOT = Path(__file__).resolve().parents[1]


VARIANTS = ("occupied", "dense", "two-pass", "unfused", "full-heads", "torch-tanh", "autograd-conv",
            "recompute-values", "bf16-cells", "compiled-cells")


def bf16_cell(forward):
    """A ConvLSTMCell step under CPU autocast to bfloat16 (the gate convolutions in bf16; h and c back to
    float32), for the `bf16-cells` variant."""
    def step(self, *args, **kwargs):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            h, c = forward(self, *args, **kwargs)
        return h.float(), c.float()
    return step


def autograd_occupied_conv2d(x, weight, bias, padding, cells=None):
    """learner.sparse_conv.occupied_conv2d as it was before its own backward (commit f2c3951)."""
    b, c, h, w = x.shape
    out_ch, _, kh, kw = weight.shape
    oh, ow = h + 2 * padding - kh + 1, w + 2 * padding - kw + 1
    bi, (ri, ci), target = _scatter_plan(x, kh, kw, padding, oh, ow)   # the same cells and targets
    values = x[bi, :, ri, ci]
    z = (values if cells is None else cells(values)) @ weight.permute(1, 2, 3, 0).reshape(c, kh * kw * out_ch)
    n = b * oh * ow
    out = x.new_zeros(n + 1, out_ch).index_add_(0, target.flatten(), z.view(-1, out_ch))
    out = out[:n].view(b, oh, ow, out_ch).permute(0, 3, 1, 2).contiguous()
    return out if bias is None else out + bias[:, None, None]


@contextlib.contextmanager
def variant(name: str) -> Iterator[None]:
    """ConvLSTMPolicy as the variant computes (class attributes, restored after)."""
    saved = (ConvLSTMPolicy.occupied_first_layer, ConvLSTMPolicy.__dict__["evaluate_along"],
             ConvLSTMPolicy.fused_gates, GridPolicy.heads_at_motors, ConvLSTMCell.tanh_by_sigmoid,
             convnets.occupied_conv2d, Learner.__dict__["_reusable"], ConvLSTMCell.forward)
    ConvLSTMPolicy.occupied_first_layer = name != "dense"
    ConvLSTMPolicy.fused_gates = name != "unfused"
    GridPolicy.heads_at_motors = name != "full-heads"
    ConvLSTMCell.tanh_by_sigmoid = name != "torch-tanh"
    if name == "autograd-conv":
        convnets.occupied_conv2d = autograd_occupied_conv2d
    if name == "recompute-values":
        Learner._reusable = lambda self, frag: False
    if name == "two-pass":
        ConvLSTMPolicy.evaluate_along = Policy.evaluate_along
    if name == "bf16-cells":
        ConvLSTMCell.forward = bf16_cell(saved[-1])
    if name == "compiled-cells":
        ConvLSTMCell.forward = _compiled(saved[-1])
    try:
        yield
    finally:
        (ConvLSTMPolicy.occupied_first_layer, ConvLSTMPolicy.evaluate_along, ConvLSTMPolicy.fused_gates,
         GridPolicy.heads_at_motors, ConvLSTMCell.tanh_by_sigmoid, convnets.occupied_conv2d, Learner._reusable,
         ConvLSTMCell.forward) = saved


_COMPILED: dict = {}


def _compiled(forward):
    """torch.compile of a ConvLSTMCell step (inductor: the gates' elementwise ops fused into generated C++
    loops, the convolutions oneDNN's), once per process, for the `compiled-cells` variant."""
    if forward not in _COMPILED:
        _COMPILED[forward] = torch.compile(forward, dynamic=True)
    return _COMPILED[forward]


def measure(preset: str, rounds: int, overrides: list[str], variants: tuple[str, ...] = ("occupied",)
            ) -> dict[str, dict[str, float]]:
    """Per variant, the medians over rounds; variants alternate within each round, in reverse order every
    other round (A B, B A, ...: a machine getting faster or slower favours neither)."""
    cfg = load_config(ROOT / "configs" / f"{preset}.yaml", overrides)
    runs = {}
    for v in variants:
        with variant(v):
            learner = Learner(cfg)
            sampler = Sampler(cfg, seed=0)
            sampler.set_weights(*reversed(learner.weights()))
            sampler.sample()  # warm-up (env resets, first allocations)
        runs[v] = (learner, sampler, [], [])
    for r in range(rounds):
        for v, (learner, sampler, sample_s, update_s) in list(runs.items())[::-1 if r % 2 else 1]:
            with variant(v):
                t0 = time.perf_counter()
                frag = sampler.sample()
                t1 = time.perf_counter()
                learner.update(frag)
                t2 = time.perf_counter()
                sampler.set_weights(*reversed(learner.weights()))
            sample_s.append(t1 - t0)
            update_s.append(t2 - t1)
    out = {}
    for v, (learner, sampler, sample_s, update_s) in runs.items():
        steps = frag.env_steps
        s, u = statistics.median(sample_s), statistics.median(update_s)
        out[v] = {"steps": steps, "sampler": steps / s, "learner": steps / u, "serial": steps / (s + u),
                  "fragment_kb": frag.nbytes / 1024, "device": str(learner.device)}
        sampler.close()
    return out


def profile_update(preset: str, overrides: list[str], rows: int) -> str:
    """The torch.profiler table of one `Learner.update()` of `preset` (after a warm-up update), top `rows`
    operators by self CPU time."""
    from torch.profiler import ProfilerActivity, profile

    cfg = load_config(ROOT / "configs" / f"{preset}.yaml", overrides)
    learner, sampler = Learner(cfg), Sampler(cfg, seed=0)
    try:
        sampler.set_weights(*reversed(learner.weights()))
        learner.update(sampler.sample())   # warm-up: first allocations
        sampler.set_weights(*reversed(learner.weights()))
        frag = sampler.sample()
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            learner.update(frag)
    finally:
        sampler.close()
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+",
                        default=["canonical-mlp", "paper-mlp", "paper-convlstm-cpu", "table1/transformer"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=["occupied"],
                        help="ConvLSTM presets: how it computes (see above); several: side by side, with ratios")
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="then profile one update per preset: its N operators with the most self time")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    table = Table(title=f"learner throughput (torch threads {args.threads})")
    for col in ("preset", "fragment (T x N)", "KB", "sampler steps/s", "learner samples/s", "serial steps/s", "device"):
        table.add_column(col, justify="left" if col == "preset" else "right")
    for preset in args.presets:
        cfg = load_config(ROOT / "configs" / f"{preset}.yaml", args.set)
        runs = measure(preset, args.rounds, args.set,
                       tuple(args.variants) if cfg.model.name == "convlstm" else
                       tuple(v for v in args.variants if v in ("occupied", "recompute-values")) or ("occupied",))
        for v, r in runs.items():
            name = preset + ("" if len(runs) == 1 else f" ({v})")
            table.add_row(name, f"{cfg.algo.fragment_length} x {cfg.env.num_envs}", f"{r['fragment_kb']:.0f}",
                          f"{r['sampler']:.0f}", f"{r['learner']:.0f}", f"{r['serial']:.0f}", r["device"])
        base, *others = runs
        for v in others:
            table.add_row(f"{preset}: {v} / {base}", "", "",
                          *(f"{runs[v][k] / runs[base][k]:.2f}x" for k in ("sampler", "learner", "serial")), "")
    Console(width=max(Console().width, 120)).print(table)  # a pipe or a log gets the whole table
    for preset in args.presets if args.profile else ():
        print(f"\n{preset}: one update, operators by self CPU time (torch threads {args.threads})")
        print(profile_update(preset, args.set, args.profile))


if __name__ == "__main__":
    main()
