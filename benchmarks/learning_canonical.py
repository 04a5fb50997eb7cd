"""Learning benchmark: PPO with configs/canonical-mlp.yaml on the canonical body, then 100 deterministic episodes.

    python benchmarks/learning_canonical.py [--config configs/canonical-mlp.yaml] [--minutes 95] [--resume RUN_ID]
                                            [KEY=VALUE ...]
    python benchmarks/learning_canonical.py --plot RUN_ID=LABEL [RUN_ID=LABEL ...] --out curve.png

Target: a 100-episode deterministic mean return >= 300 on the canonical body (BipedalWalker-v3 "solved");
RL Zoo's PPO reaches 213 +- 129 after 5M steps. Trains in serial mode (one process) until
train.total_steps or the wall-clock limit, evaluating the policy every eval.every updates on 100 fixed
(body, seed) pairs (eval.episodes, 100 unless overridden), then evaluates the final policy the same way
and logs the result to the same MLflow run. Prints env steps, wall clock, mean/std return, the run id, and
the time to solve: the wall clock (and the wall clock net of the periodic evaluations) at which a periodic
evaluation first reached a mean of 300. With --resume, times count from the resume.
MLflow store: MLFLOW_TRACKING_URI, else sqlite:///benchmarks/runs/mlflow.db (artifacts next to it).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "canonical-mlp.yaml"))
    parser.add_argument("--minutes", type=float, default=95.0, help="wall-clock limit for training")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--resume", metavar="RUN_ID", help="continue this run from its last checkpoint first")
    parser.add_argument("--plot", nargs="+", metavar="RUN_ID=LABEL",
                        help="no training: draw these runs' curves (training and periodic evaluation return "
                             "against env steps and wall clock) into --out")
    parser.add_argument("--out", default="learning_canonical.png")
    parser.add_argument("set", nargs="*", metavar="KEY=VALUE", help="config overrides")
    args = parser.parse_args()
    if args.plot:
        bad = [a for a in args.plot if "=" not in a]
        if bad:
            parser.error(f"--plot takes RUN_ID=LABEL, not {bad[0]!r}")
        plot_runs(dict(a.split("=", 1) for a in args.plot), Path(args.out))
        return 0

    runs = ROOT / "benchmarks" / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    os.chdir(runs)  # sqlite:///mlflow.db and ./mlruns artifacts land here
    os.environ.setdefault("MLFLOW_TRACKING_URI", f"sqlite:///{runs / 'mlflow.db'}")

    from jsonwalker.learner.config import load_config
    from jsonwalker.learner.envs import resolve_bodies
    from jsonwalker.learner.evaluate import evaluate, evaluation_pairs
    from jsonwalker.learner.serial import train_serial
    from jsonwalker.learner.stored_checkpoints import latest_checkpoint
    from jsonwalker.learner.tracking import Tracker
    from jsonwalker.learner.checkpoint import policy_from_checkpoint

    cfg = load_config(args.config, ["eval.episodes=100", *args.set])
    start = time.perf_counter()
    result = train_serial(cfg, resume=args.resume, max_seconds=args.minutes * 60)
    train_seconds = time.perf_counter() - start

    policy, _ = policy_from_checkpoint(latest_checkpoint(result.run_id))
    bodies = resolve_bodies(cfg.eval.bodies or cfg.env.bodies)
    pairs = evaluation_pairs(bodies, args.episodes, cfg.eval.seed)
    t0 = time.perf_counter()
    ev = evaluate(policy, bodies, pairs, cfg.env.max_episode_steps, cfg.env.hardcore, num_envs=16)
    eval_seconds = time.perf_counter() - t0

    tracker = Tracker.start(cfg, resume_run_id=result.run_id)
    tracker.log_metrics({f"final_{k.replace('/', '_')}": v for k, v in ev.summary().items()}, step=result.env_steps)
    out = runs / f"eval-{result.run_id}.json"
    ev.write(out)
    tracker.log_artifact(out, "evaluation")
    tracker.end()

    print(f"\nconfig        {args.config}")
    print(f"env steps     {result.env_steps}")
    print(f"wall clock    {train_seconds:.0f} s training ({result.env_steps / train_seconds:.0f} env steps/s), "
          f"{eval_seconds:.0f} s evaluation")
    for name, stats in ev.per_body.items():
        print(f"{name:12s}  mean {stats['mean']:.1f} +- {stats['std']:.1f} over {stats['episodes']} episodes, "
              f"success rate (>= 300) {stats['success_rate']:.2f}, {'SOLVED (>= 300)' if stats['mean'] >= 300 else 'not solved'}")
    print(f"time to 300   {time_to_solve(result.run_id)}")
    print(f"MLflow run    {result.run_id} ({os.environ['MLFLOW_TRACKING_URI']})")
    return 0


def time_to_solve(run_id: str, target: float = 300.0) -> str:
    """When the periodic evaluation's mean first reached `target`: env steps, wall clock, wall clock net of the
    evaluations (from the run's eval/* metric histories)."""
    from mlflow import MlflowClient

    client = MlflowClient()
    hist = {k: {m.step: m.value for m in client.get_metric_history(run_id, f"eval/{k}")}
            for k in ("return_mean", "wall_seconds", "eval_seconds")}
    for step in sorted(hist["return_mean"]):
        if hist["return_mean"][step] >= target:
            wall, spent = hist["wall_seconds"].get(step), hist["eval_seconds"].get(step, 0.0)
            if wall is None:
                return f"{step} env steps (no wall clock logged)"
            return (f"{step} env steps, {wall / 60:.1f} min wall clock, {(wall - spent) / 60:.1f} min without "
                    f"the periodic evaluations (mean {hist['return_mean'][step]:.1f})")
    return f"not reached (best periodic mean {max(hist['return_mean'].values(), default=float('nan')):.1f})"


def plot_runs(runs: dict[str, str], out: Path, target: float = 300.0) -> None:
    """Training return (last 100 episodes) and the periodic evaluations' mean against env steps, and the
    evaluations against wall clock, for each run (MLFLOW_TRACKING_URI's)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mlflow import MlflowClient

    from jsonwalker.learner.tracking import metric_history

    client = MlflowClient()
    fig, (by_steps, by_time) = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for k, (run_id, label) in enumerate(runs.items()):
        colour = f"C{k}"
        train = sorted((m.step, m.value) for m in metric_history(client, run_id, "return_mean"))
        evals = sorted((m.step, m.value) for m in client.get_metric_history(run_id, "eval/return_mean"))
        wall = {m.step: m.value for m in client.get_metric_history(run_id, "eval/wall_seconds")}
        by_steps.plot([s / 1e6 for s, _ in train], [v for _, v in train], color=colour, alpha=0.5, lw=1,
                      label=f"{label}: training")
        by_steps.plot([s / 1e6 for s, _ in evals], [v for _, v in evals], "o-", color=colour, ms=3,
                      label=f"{label}: evaluation (100 episodes)")
        by_time.plot([wall[s] / 60 for s, _ in evals if s in wall], [v for s, v in evals if s in wall], "o-",
                     color=colour, ms=3, label=label)
    for ax, xlabel in ((by_steps, "env steps (millions)"), (by_time, "wall clock (minutes, evaluations included)")):
        ax.axhline(target, color="k", ls="--", lw=0.8)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    by_steps.set_ylabel("mean episode return")
    by_steps.legend(fontsize=7, loc="lower right")
    by_time.legend(fontsize=7, loc="lower right")
    fig.suptitle("canonical walker, PPO serial (dashed: solved, 300)", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    print(f"wrote {out}")


if __name__ == "__main__":
    sys.exit(main())
