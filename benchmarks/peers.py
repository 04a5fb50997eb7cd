"""PPO throughput against the peers, side by side: SB3 and RLlib beside ours on the canonical walker.

    pip install -e ".[bench]"          # the peers (stable-baselines3, ray[rllib]); never needed to train
    python benchmarks/peers.py [--rounds 3] [--updates 3] [--only sb3 rllib ours-serial ...] [--out FILE.md]

Equal settings for the peers and `ours-serial` / `ours-service` (SETTINGS below): BipedalWalker-v3 (ours: the
canonical `bipedal` body, which reproduces v3 exactly), a feed-forward 256-256-128-128 policy and value net,
8192 samples per update, 10 epochs of minibatch 2048, GAE 0.99 / 0.95, clip 0.2, torch on `--threads` CPU
threads. Env steps/s include learning: after one warm-up update, the wall clock of `--updates` more.
- sb3:          Stable-Baselines3 PPO, 32 envs in one process (DummyVecEnv) x 256 steps.
- sb3-subproc:  2 envs in SubprocVecEnv workers (one per core) x 4096 steps.
- rllib:        RLlib PPO (new API stack), 2 env runners x 16 envs, the learner in the driver.
- ours-serial:  the serial loop (`learner.serial`): `learner.learner.Learner` in the process, the 32 envs x 256
                steps in one `learner.sampler_pool` worker per torch thread (`train.sampler_workers`).
- ours-serial-1: the same with one `learner.sampler.Sampler` in the learning process (sampler_workers 1).
- ours-service: `service.driver.Driver`, 2 rollout actors x 16 envs x 256 steps + the learner actor (Ray start
                and the end-of-job evaluation excluded: the rate between the first and the last update).
- ours-service-alternate: the same with `service.sample_while_learning: false` (sampling and learning take turns,
                as in the serial loop) and the learner on `--threads` threads, as ours-serial's.
Also ours at the Table 1 recipe, for scale (not equal settings): `ours-lstm` (the MLP + LSTM 128 serial),
`ours-convlstm` (configs/paper-convlstm-cpu.yaml's 8-16-16 ConvLSTM serial on paper-bipedal:train with the
recipe's PPO, 32 envs x 64 steps per update: a quarter of the recipe's batch, one timed update, for time).
Every measurement runs in its own subprocess (fresh imports, Ray started and stopped inside), the contenders
take turns for `--rounds` rounds, and the table gives medians and each one's ratio to the best peer.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SETTINGS = dict(hidden=[256, 256, 128, 128], batch=8192, epochs=10, minibatch=2048, gamma=0.99, gae_lambda=0.95,
                clip=0.2, lr=3e-4)
RECIPE = ["algo.name=ppo", "algo.epochs=10", "algo.minibatches=4", "algo.gae_lambda=0.95", "algo.lr=3e-4",
          "algo.adam_eps=1e-5", "algo.amsgrad=false", "algo.ent_coef=0", "algo.normalize_advantages=true",
          "algo.reward_clip=0"]  # the Table 1 recipe's algorithm (configs/table1/mlp.yaml)
PEERS = ("sb3", "sb3-subproc", "rllib")
OURS = ("ours-serial", "ours-serial-1", "ours-service", "ours-service-alternate", "ours-lstm", "ours-convlstm")


def _ours_cfg(extra: list[str], preset: str = "canonical-mlp"):
    from jsonwalker.learner.config import load_config

    s = SETTINGS
    return load_config(ROOT / "configs" / f"{preset}.yaml",
                       [f"model.hidden={s['hidden']}", f"algo.epochs={s['epochs']}", f"algo.gamma={s['gamma']}",
                        f"algo.gae_lambda={s['gae_lambda']}", f"algo.clip={s['clip']}", f"algo.lr={s['lr']}",
                        "env.bodies=bipedal", *extra])


def _serial(cfg, updates: int) -> tuple[int, float]:
    """The serial loop (sample, update, new weights) as `learner.serial` runs it, without tracking."""
    from jsonwalker.learner.learner import Learner
    from jsonwalker.learner.sampler_pool import make_sampler

    learner, sampler = Learner(cfg), make_sampler(cfg, seed=0)
    steps, t0 = 0, 0.0
    for i in range(updates + 1):
        if i == 1:
            t0, steps = time.perf_counter(), 0
        sampler.set_weights(*reversed(learner.weights()))
        frag = sampler.sample()
        learner.update(frag)
        steps += frag.env_steps
    sampler.close()
    return steps, time.perf_counter() - t0


def run_one(name: str, updates: int, threads: int) -> dict[str, float]:
    """One measurement: env steps and the seconds they took, learning included."""
    import torch

    torch.set_num_threads(threads)
    s = SETTINGS
    if name in ("sb3", "sb3-subproc"):
        from stable_baselines3 import PPO
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

        n_envs = 32 if name == "sb3" else 2
        env = make_vec_env("BipedalWalker-v3", n_envs=n_envs, vec_env_cls=DummyVecEnv if name == "sb3" else SubprocVecEnv)
        model = PPO("MlpPolicy", env, n_steps=s["batch"] // n_envs, batch_size=s["minibatch"], n_epochs=s["epochs"],
                    gamma=s["gamma"], gae_lambda=s["gae_lambda"], clip_range=s["clip"], learning_rate=s["lr"],
                    policy_kwargs=dict(net_arch=dict(pi=s["hidden"], vf=s["hidden"])), device="cpu", verbose=0)
        model.learn(s["batch"])
        t0 = time.perf_counter()
        model.learn(updates * s["batch"], reset_num_timesteps=False)
        env.close()
        return {"env_steps": updates * s["batch"], "seconds": time.perf_counter() - t0}
    if name == "rllib":
        import ray
        from ray.rllib.algorithms.ppo import PPOConfig
        from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

        ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
        algo = (PPOConfig().environment("BipedalWalker-v3")
                .env_runners(num_env_runners=2, num_envs_per_env_runner=16, rollout_fragment_length="auto")
                .learners(num_learners=0)
                .training(train_batch_size_per_learner=s["batch"], minibatch_size=s["minibatch"],
                          num_epochs=s["epochs"], gamma=s["gamma"], lambda_=s["gae_lambda"], clip_param=s["clip"],
                          lr=s["lr"])
                .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=s["hidden"], vf_share_layers=False))
                .build_algo())
        def sampled(result) -> int:
            return int(result["env_runners"]["num_env_steps_sampled_lifetime"])
        first, t0 = sampled(algo.train()), time.perf_counter()
        for _ in range(updates):
            last = algo.train()
        out = {"env_steps": sampled(last) - first, "seconds": time.perf_counter() - t0}
        algo.stop()
        ray.shutdown()
        return out
    if name in ("ours-serial", "ours-serial-1"):
        return dict(zip(("env_steps", "seconds"), _serial(_ours_cfg(
            ["model.lstm=0", "env.num_envs=32", "algo.fragment_length=256", f"train.threads={threads}",
             f"algo.minibatches={s['batch'] // s['minibatch']}",
             f"train.sampler_workers={1 if name == 'ours-serial-1' else threads}"]), updates)))
    if name == "ours-lstm":
        return dict(zip(("env_steps", "seconds"), _serial(_ours_cfg(
            [f"train.threads={threads}", f"train.sampler_workers={threads}"]), updates)))
    if name == "ours-convlstm":
        from jsonwalker.learner.config import load_config

        cfg = load_config(ROOT / "configs" / "paper-convlstm-cpu.yaml",
                          [*RECIPE, "env.bodies=paper-bipedal:train", "env.num_envs=32", "algo.fragment_length=64",
                           f"train.threads={threads}"])
        return dict(zip(("env_steps", "seconds"), _serial(cfg, 1)))
    if name in ("ours-service", "ours-service-alternate"):
        from jsonwalker.service.driver import Driver

        cfg = _ours_cfg(["model.lstm=0", "env.num_envs=16", "algo.fragment_length=256",
                         f"algo.minibatches={s['batch'] // s['minibatch']}",
                         f"train.total_steps={(updates + 1) * s['batch']}", "train.checkpoint_every=0",
                         "service.rollout_workers=2", "service.rollout_cpus=0.5", "service.learner_cpus=0.5",
                         "service.validation_cpus=0.5", "service.valid_bodies=[bipedal]", "service.valid_episodes=1",
                         "service.final_episodes=1", "service.test_bodies=''", "tracking.video_every_minutes=0",
                         "tracking.experiment=peers",
                         f"service.sample_while_learning={name == 'ours-service'}",
                         f"train.threads={threads if name == 'ours-service-alternate' else 1}"])
        marks: list[tuple[float, int]] = []
        with tempfile.TemporaryDirectory() as tmp:
            os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{tmp}/mlflow.db"
            Driver(cfg, progress=False, on_update=lambda d, m: marks.append((time.perf_counter(), d.env_steps)),
                   log=lambda line: None).run()
        (t0, s0), (t1, s1) = marks[0], marks[-1]
        return {"env_steps": s1 - s0, "seconds": t1 - t0}
    raise ValueError(f"unknown contender {name!r} ({', '.join(PEERS + OURS)})")


def measure(name: str, updates: int, threads: int, timeout: float) -> float | None:
    """Env steps/s of `name` in a fresh subprocess; None (and the error printed) when it fails."""
    env = dict(os.environ, RAY_USAGE_STATS_ENABLED="0", MLFLOW_DISABLE_TELEMETRY="true",
               PYTHONPATH=f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")
    try:
        p = subprocess.run([sys.executable, __file__, "--one", name, "--updates", str(updates), "--threads",
                            str(threads)], capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        print(f"{name}: over {timeout:.0f} s", file=sys.stderr)
        return None
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if p.returncode or not lines:
        print(f"{name} failed (exit {p.returncode}):\n{p.stderr[-2000:]}", file=sys.stderr)
        return None
    r = json.loads(lines[-1])
    return r["env_steps"] / r["seconds"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", nargs="+", default=list(PEERS + OURS), metavar="NAME")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--updates", type=int, default=3, help="timed updates per measurement, after one warm-up")
    parser.add_argument("--threads", type=int, default=2, help="torch threads of the learning process")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per measurement")
    parser.add_argument("--out", type=Path, help="also write the table here (markdown)")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(run_one(args.one, args.updates, args.threads)))
        return 0
    from rich.console import Console
    from rich.progress import track
    from rich.table import Table

    unknown = [n for n in args.only if n not in PEERS + OURS]
    if unknown:
        parser.error(f"unknown contender(s) {unknown}: choose from {', '.join(PEERS + OURS)}")
    rates: dict[str, list[float]] = {n: [] for n in args.only}
    load0 = os.getloadavg()[0]
    for _, name in track([(r, n) for r in range(args.rounds) for n in args.only], description="measuring"):
        rate = measure(name, args.updates, args.threads, args.timeout)
        if rate is not None:
            rates[name].append(rate)
    med = {n: statistics.median(v) for n, v in rates.items() if v}
    best_peer = max((n for n in med if n in PEERS), key=med.get, default=None)
    title = (f"PPO env steps/s incl. learning, {os.cpu_count()} CPUs, {args.rounds} rounds x {args.updates} updates "
             f"of {SETTINGS['batch']} samples, load average {load0:.1f} -> {os.getloadavg()[0]:.1f}")
    table = Table(title=title)
    for c in ("contender", "env steps/s (median)", "rounds", f"vs best peer ({best_peer or '-'})"):
        table.add_column(c, justify="left" if c == "contender" else "right")
    rows = []
    for n in args.only:
        if n not in med:
            rows.append((n, "failed", "0", "-"))
            continue
        ratio = f"{med[n] / med[best_peer]:.2f}x" if best_peer else "-"
        rows.append((n, f"{med[n]:.0f}", str(len(rates[n])), ratio))
    for r in rows:
        table.add_row(*r)
    Console(width=150).print(table)
    if args.out:
        lines = [f"{title}\n", "| contender | env steps/s | rounds | vs best peer |", "|---|---:|---:|---:|"]
        lines += [f"| {' | '.join(r)} |" for r in rows]
        args.out.write_text("\n".join(lines) + "\n")
    return 0 if len(med) == len(args.only) else 1


if __name__ == "__main__":
    sys.exit(main())
