"""Rollout service throughput: 1 and 2 rollout actors against a bare single-process loop; then learning on.

    python benchmarks/rollout_scaling.py [--seconds 10] [--rounds 3] [--envs 16] [--fragment 128] [--learn-steps 40960]

Part 1, sampling only (the learner idle), the same MLP policy (the paper's 256-256-128-128 + LSTM 128)
everywhere, one torch thread per sampler:
- bare loop: `learner.sampler.Sampler.sample()` in this process (env step + batched policy inference);
- service with 1 and 2 rollout actors (`service.rollout.RolloutActor`, 1 CPU each): every actor keeps
  `prefetch` sample calls queued, the driver collects the metas as the job driver does and drops the
  fragment refs. Env steps/s over a window after a warm-up fragment, and the share of each actor's time
  spent inside env.step/reset, inside sample() at all, and on a CPU (less CPU than busy time: the actor
  waited for a core, i.e. something else was running on the machine).
The candidates take turns for `--rounds` rounds (the actors stay up between turns), so machine noise hits
them alike; the table gives medians over rounds (throughput, and the per-round ratios).
Targets (2 cores): 2 actors >= 1.8x one actor; one actor >= 0.85x the bare loop.

Part 2, learning on: the same config trained for `--learn-steps` env steps by the serial mode
(`learner.serial.train_serial`) and by the service (`service.driver.Driver`, 2 rollout actors,
validation of one checkpoint at the end), the service twice: sampling beside the learner (the default) and
alternating with it (`service.sample_while_learning: false`), each logging its metrics to a MLflow store
of its own (a temporary sqlite file) as a job does: env steps/s from the end of the first update on
(start-up excluded, alike for all three), learner samples/s (inside `Learner.update()`), the seconds
of each update's cycle spent outside `Learner.update()` (sampling, transport, the driver; beside the learner
the sampling overlaps it), policy lag, bytes per transition. The runs go
one after the other in one process, `--learn-rounds` times in turn (the order reversed every other round),
so machine noise hits them alike; the table gives medians. `--learn-modes serial alternating` runs only those. `--learn-config` trains a preset instead of the small MLP config, with its own learner
threads; its serial run samples the service's 2 x `env.num_envs` envs in 2 sampler processes (the README's
`--serial` recipe). The ConvLSTM row's recipe:

    python benchmarks/rollout_scaling.py --rounds 1 --seconds 2 --learn-config table1/convlstm \
        --learn-steps 163840 --learn-rounds 2
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

import numpy as np  # noqa: E402
import ray  # noqa: E402
import torch  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from jsonwalker.learner.config import load_config, to_dict  # noqa: E402
from jsonwalker.learner.learner import Learner  # noqa: E402
from jsonwalker.learner.sampler import Sampler  # noqa: E402
from jsonwalker.service.rollout import RolloutActor  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def config(args, extra=()):
    return load_config(None, [f"env.bodies={args.bodies}", f"env.num_envs={args.envs}",
                              f"algo.fragment_length={args.fragment}", *extra])


def bare_loop(sampler: Sampler, seconds: float) -> float:
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        steps += sampler.sample().env_steps
    return steps / (time.perf_counter() - start)


def start_actors(cfg, weights_ref, n: int, first_id: int) -> list:
    # 0.5 CPU reserved each, so the 1-actor and 2-actor sets fit 2 CPUs together (one torch thread each)
    handles = [RolloutActor.options(num_cpus=0.5).remote(to_dict(cfg), first_id + i, 0, 0, 1) for i in range(n)]
    ray.get([h.sample.remote(1, [weights_ref])[0] for h in handles])        # start-up and warm-up
    return handles


def service_sampling(handles, weights_ref, seconds: float, prefetch: int) -> dict[str, float]:
    """Env steps/s of `handles` sampling with `prefetch` calls queued each, collected as the driver does."""
    ray.get([h.timing.remote(reset=True) for h in handles])
    pending = {}
    for h in handles:
        for _ in range(prefetch):
            meta, _ = h.sample.remote(1, [weights_ref])
            pending[meta] = h
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
        for ref in ready:
            h = pending.pop(ref)
            steps += ray.get(ref)["tag"].env_steps
            meta, _ = h.sample.remote(1, [weights_ref])
            pending[meta] = h
    window = time.perf_counter() - start
    timing = ray.get([h.timing.remote() for h in handles])
    ray.get(list(pending))  # drain, so the next candidate's window starts on an idle machine
    return {"steps_per_s": steps / window, **{k: float(np.mean([t[k] for t in timing]))
                                               for k in ("env_share", "busy_share", "cpu_share")}}


def learning_configs(args) -> dict[str, tuple[Callable[[Any], dict[str, float]], Any]]:
    """The part-2 candidates of `--learn-modes`, serial first (the ratios' base), each (how it runs, its
    config): serial, service sampling beside the learner, service alternating with it."""
    extra = [f"train.total_steps={args.learn_steps}", "train.checkpoint_every=0", "service.rollout_workers=2",
             "service.rollout_cpus=0.5", "service.learner_cpus=0.5", "service.validation_cpus=0.5",
             "service.valid_bodies=[bipedal]", "service.valid_episodes=1", "service.final_episodes=1",
             "service.test_bodies=''", "service.multitask_bodies=[bipedal]", "tracking.experiment=rollout-scaling"]
    if args.learn_config:
        cfg = load_config(ROOT / "configs" / f"{args.learn_config}.yaml", extra)
        serial = load_config(ROOT / "configs" / f"{args.learn_config}.yaml",
                             [*extra, f"env.num_envs={2 * cfg.env.num_envs}", "train.sampler_workers=2"])
    else:
        extra += ["train.threads=1", "env.max_episode_steps=400"]
        cfg = serial = config(args, extra)
    modes = {"serial": ("serial (--serial)", (serial_run, serial)),
             "beside": ("service, sampling beside the learner", (service_run, _with(cfg, True))),
             "alternating": ("service, alternating (sample_while_learning false)", (service_run, _with(cfg, False)))}
    return dict(modes[m] for m in ["serial", *[m for m in args.learn_modes if m != "serial"]])


def _with(cfg, sample_while_learning: bool):
    return dataclasses.replace(cfg, service=dataclasses.replace(cfg.service,
                                                                sample_while_learning=sample_while_learning))


def serial_run(cfg) -> dict[str, float]:
    """train_serial's env steps/s from the end of its first update (the log line each iteration marks)."""
    from jsonwalker.learner.serial import train_serial

    marks: list[tuple[float, int]] = []
    learner: list[float] = []

    def log(line: str) -> None:
        if line.startswith("it "):
            words = line.split()
            marks.append((time.perf_counter(), int(words[3])))
            learner.append(float(words[words.index("learner") + 1].rstrip("/s")))

    torch.set_num_threads(cfg.train.threads or 1)
    with tempfile.TemporaryDirectory() as tmp:   # tracked as the README's --serial is, and as the service is
        os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{tmp}/mlflow.db"
        train_serial(cfg, track=True, log=log)
    (t0, s0), (t1, s1) = marks[0], marks[-1]
    outside = [(tb - ta) - (sb - sa) / rate for (ta, sa), (tb, sb), rate in zip(marks, marks[1:], learner[1:])]
    return {"sps": (s1 - s0) / (t1 - t0), "learner": float(np.median(learner[1:])), "outside": float(np.median(outside))}


def service_run(cfg) -> dict[str, float]:
    from jsonwalker.service.driver import Driver

    metrics: list[dict[str, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{tmp}/mlflow.db"

        def hook(driver, m):
            metrics.append(dict(m, t=time.perf_counter(),
                                bytes_per_transition=driver.fleet.sampled_bytes / max(1, driver.fleet.sampled_steps)))

        Driver(cfg, progress=False, on_update=hook, log=lambda s: None).run()
    later = metrics[1:]  # from the end of the first update: start-up excluded
    steps = later[-1]["env_steps_total"] - metrics[0]["env_steps_total"]
    return {"sps": steps / (later[-1]["t"] - metrics[0]["t"]),
            "learner": float(np.median([m["learner_samples_per_s"] for m in later])),
            "outside": float(np.median([(b["t"] - a["t"]) - b["learner_seconds"] for a, b in zip(metrics, later)])),
            "lag_mean": float(np.mean([m["policy_lag_mean"] for m in later])),
            "lag_max": max(m["policy_lag_max"] for m in later),
            "bytes": later[-1]["bytes_per_transition"]}


def learning(args, configs) -> Table:
    runs: dict[str, list[dict[str, float]]] = {name: [] for name in configs}
    for r in range(args.learn_rounds):   # in reverse order every other round: A B, B A, ...
        for name, (run, cfg) in list(configs.items())[::-1 if r % 2 else 1]:
            runs[name].append(run(cfg))
    med = lambda name, k: float(np.median([r[k] for r in runs[name]]))  # noqa: E731
    first = next(iter(configs))
    what = args.learn_config or f"MLP, {args.envs} envs x {args.fragment} steps per fragment"
    table = Table(title=f"learning on: {what}, {args.learn_steps} env steps, {args.learn_rounds} rounds (medians)")
    for c in ("mode", "env steps/s", "vs serial", "per round", "learner samples/s", "s per update outside update()",
              "policy lag mean / max", "bytes / transition"):
        table.add_column(c, justify="right")
    table.add_row(first, f"{med(first, 'sps'):.0f}", "1.00x", "", f"{med(first, 'learner'):.0f}",
                  f"{med(first, 'outside'):.2f}", "0 / 0", "-")
    for name in list(configs)[1:]:
        ratios = [r["sps"] / b["sps"] for r, b in zip(runs[name], runs[first])]
        table.add_row(name, f"{med(name, 'sps'):.0f}", f"{float(np.median(ratios)):.2f}x",
                      " ".join(f"{x:.2f}" for x in ratios), f"{med(name, 'learner'):.0f}",
                      f"{med(name, 'outside'):.2f}",
                      f"{med(name, 'lag_mean'):.2f} / {max(r['lag_max'] for r in runs[name]):.0f}",
                      f"{med(name, 'bytes'):.0f}")
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="measurement window per candidate and round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--fragment", type=int, default=128)
    parser.add_argument("--bodies", default="paper-bipedal:train")
    parser.add_argument("--prefetch", type=int, default=2)
    parser.add_argument("--learn-steps", type=int, default=40960, help="0: skip part 2")
    parser.add_argument("--learn-rounds", type=int, default=1)
    parser.add_argument("--learn-config", default="", help="part 2 trains this preset (configs/NAME.yaml)")
    parser.add_argument("--learn-modes", nargs="+", choices=["serial", "beside", "alternating"],
                        default=["serial", "beside", "alternating"], help="part 2's candidates (serial always)")
    args = parser.parse_args()
    console = Console(width=150)
    learn = learning_configs(args) if args.learn_steps else {}  # a bad --learn-config fails before part 1

    cfg = config(args)
    _, weights = Learner(cfg).weights()
    ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
    weights_ref = ray.put(weights)
    torch.set_num_threads(1)
    sampler = Sampler(cfg, seed=0)
    sampler.set_weights(weights, 1)
    sampler.sample()  # warm-up
    one_set, two_set = start_actors(cfg, weights_ref, 1, 0), start_actors(cfg, weights_ref, 2, 1)
    load0 = os.getloadavg()[0]
    rounds = []
    for _ in range(args.rounds):
        bare = bare_loop(sampler, args.seconds)
        one = service_sampling(one_set, weights_ref, args.seconds, args.prefetch)
        two = service_sampling(two_set, weights_ref, args.seconds, args.prefetch)
        rounds.append((bare, one, two))
    sampler.close()
    med = lambda xs: float(np.median(xs))  # noqa: E731
    bare = med([r[0] for r in rounds])
    one = {k: med([r[1][k] for r in rounds]) for k in rounds[0][1]}
    two = {k: med([r[2][k] for r in rounds]) for k in rounds[0][2]}
    one_vs_bare = med([r[1]["steps_per_s"] / r[0] for r in rounds])
    two_vs_one = med([r[2]["steps_per_s"] / r[1]["steps_per_s"] for r in rounds])
    two_vs_bare = med([r[2]["steps_per_s"] / r[0] for r in rounds])

    table = Table(title=f"sampling only: MLP (256-256-128-128 + LSTM 128), {args.envs} envs x {args.fragment} steps "
                        f"per fragment, {os.cpu_count()} CPUs, {args.rounds} rounds x {args.seconds:.0f} s, "
                        f"load average {load0:.1f} -> {os.getloadavg()[0]:.1f}")
    for c in ("sampler", "env steps/s", "vs bare loop", "vs 1 actor", "env-step share", "busy share", "CPU share",
              "target"):
        table.add_column(c, justify="right")
    table.add_row("bare loop (1 process)", f"{bare:.0f}", "1.00x", "-", "-", "-", "-", "")
    table.add_row("service, 1 actor", f"{one['steps_per_s']:.0f}", f"{one_vs_bare:.2f}x", "1.00x",
                  f"{one['env_share']:.0%}", f"{one['busy_share']:.0%}", f"{one['cpu_share']:.0%}", ">= 0.85x bare")
    table.add_row("service, 2 actors", f"{two['steps_per_s']:.0f}", f"{two_vs_bare:.2f}x", f"{two_vs_one:.2f}x",
                  f"{two['env_share']:.0%}", f"{two['busy_share']:.0%}", f"{two['cpu_share']:.0%}", ">= 1.8x 1 actor")
    console.print(table)
    for h in one_set + two_set:
        ray.kill(h)
    if args.learn_steps:
        ray.shutdown()  # the driver starts its own embedded Ray, sized to the machine
        console.print(learning(args, learn))


if __name__ == "__main__":
    main()
