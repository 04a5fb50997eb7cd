"""Speed of the final evaluation: episodes and env steps per second of `learner.evaluate.evaluate`, the
function the validation pool runs (deterministic episodes to the step limit, `--envs` stepped together).

    python benchmarks/evaluation_speed.py                              # zoo MLP and ConvLSTM, this tree
    python benchmarks/evaluation_speed.py --against 9e6ed53 --rounds 4  # this tree beside that commit's code
    python benchmarks/evaluation_speed.py --envs 16 64 100              # this tree, envs stepped together

The same zoo models, bodies, terrain seeds and episodes for every candidate. With `--against COMMIT` every
candidate loads that commit's zoo file of the model (older code cannot read newer checkpoints' configs; newer
code reads older ones), so the code is compared on the same weights and episodes, whatever the zoo holds now;
without it, this tree's zoo entry. With `--against COMMIT` the commit is checked out into a temporary
git worktree and measured by the same worker program with that tree first on `sys.path`; the candidates take
turns round by round in A B, B A order, so a machine getting faster or slower favours neither. Reported:
medians over rounds of episodes/s and env steps/s (wall clock, one process, `--threads` torch threads) and
each candidate's ratio to the first. Returns are printed too: the same code gives the same returns. Several
`--envs` make one candidate per count on this tree (the commit of `--against` runs the first): a policy
forward batches that many envs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from against import alternating, run_worker, trees  # noqa: E402

WORKER = r"""
import json, sys, time, torch
args = json.loads(sys.argv[1])
torch.set_num_threads(args["threads"])
ck, envs, ev = M("learner.checkpoint"), M("learner.envs"), M("learner.evaluate")
policy, cfg = ck.policy_from_checkpoint(ck.resolve_checkpoint(args["checkpoint"]))
bodies = envs.resolve_bodies(args["bodies"])
pairs = ev.evaluation_pairs(bodies, args["episodes"], args["seed"])
t0 = time.perf_counter()
r = ev.evaluate(policy, bodies, pairs, args["steps"], num_envs=args["envs"], obs_mode=cfg.env.obs_mode)
seconds = time.perf_counter() - t0
print(json.dumps({"seconds": seconds, "episodes": len(pairs), "env_steps": sum(r.lengths),
                  "mean_return": r.mean}))
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", default=["table1-mlp", "table1-convlstm"], help="zoo names")
    p.add_argument("--bodies", default="bipedal-s01-k0,bipedal-s06-k3,bipedal-s04-k3,bipedal-s11-k2",
                   help="bodies evaluated, comma-separated (bundled names or files)")
    p.add_argument("--episodes", type=int, default=4, help="episodes per body")
    p.add_argument("--steps", type=int, default=1600, help="episode step limit")
    p.add_argument("--envs", type=int, nargs="+", default=[16], help="envs stepped together (several: one "
                   "candidate each)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=2_000_000, help="terrain seed of each body's first episode")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--against", metavar="COMMIT", help="also measure this commit's code (a temporary worktree)")
    a = p.parse_args()
    from jsonwalker.bodies.catalog import bundled_path

    files = ",".join(str(bundled_path(b.strip()) or b.strip()) for b in a.bodies.split(","))  # any tree reads files
    with trees(ROOT, a.against) as found:
        if len(a.envs) == 1:
            candidates = {name: (tree, a.envs[0]) for name, tree in found.items()}
        else:  # the commit (if any) at the first count, then this tree at each
            candidates = {name: (tree, a.envs[0]) for name, tree in found.items() if tree != ROOT}
            candidates.update({f"{n} envs": (ROOT, n) for n in a.envs})
        for model in a.models:
            checkpoint = f"zoo:{model}"
            if a.against:
                pinned = found[a.against] / "learner" / "data" / "zoo" / f"{model}.pt"
                if not pinned.is_file():
                    raise SystemExit(f"{a.against} has no zoo file {model}.pt: it cannot be measured on that model")
                checkpoint = str(pinned)
                print(f"{model}: every candidate loads {a.against}'s zoo file", flush=True)
            runs: dict[str, list[dict]] = {name: [] for name in candidates}
            for name in alternating(candidates, a.rounds):
                tree, envs = candidates[name]
                job = {"checkpoint": checkpoint, "bodies": files, "episodes": a.episodes, "steps": a.steps,
                       "envs": envs, "threads": a.threads, "seed": a.seed}
                runs[name].append(run_worker(tree, WORKER, job))
            base = None
            for name, rs in runs.items():
                each = ", ".join(f"{x['episodes'] / x['seconds']:.3f}" for x in rs)
                eps = statistics.median(x["episodes"] / x["seconds"] for x in rs)
                sps = statistics.median(x["env_steps"] / x["seconds"] for x in rs)
                base = base or (eps, sps)
                print(f"{model:18s} {name:12s} {eps:7.3f} episodes/s {sps:8.0f} env steps/s "
                      f"({eps / base[0]:.2f}x)  return {rs[0]['mean_return']:.2f}  "
                      f"[{each}]", flush=True)


if __name__ == "__main__":
    main()
