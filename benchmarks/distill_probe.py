"""Can a grid model represent a walker at all? Distil a walking teacher into it and see how far it walks.

    python benchmarks/distill_probe.py --teacher zoo:table1-canonical-mlp --config configs/table1/convlstm.yaml \\
        --set env.bodies=bipedal --rounds 4 --out results/table1/studies/convlstm-distill

Reinforcement learning of the Table 1 ConvLSTM stalls far below the MLP on the same body (the studies in
results/table1/studies/). This separates the two possible causes: if the student network, trained by
supervision alone to do what a walking teacher does, walks, then the architecture can hold a walker and the
gap is in how PPO finds one; if it cannot, the architecture (width, receptive field) is the limit.

The student is the model of `--config` (with `--set` overrides, as `jsonwalker train` takes them), built for
the bodies of `env.bodies`; the teacher any checkpoint `jsonwalker evaluate --model` takes (a flat MLP). DAgger
(Ross, Gordon and Bagnell, 2011), with beta 1 for the first round and 0 after it: round 0 runs the teacher,
every later round the student (its mean action); every step is labelled with the teacher's mean action
(clipped to the action box) for the state the student saw, and the rounds' data are pooled. After each round
the student trains `--epochs` epochs on the pool (mean squared error of its mean action over the body's
motors; Adam; the truncated backprop of the Table 1 recipe: `algo.bptt_length` chunks whose start states are
recomputed from each fragment's stored start state with the current weights), then both are evaluated on the
same `--episodes` episodes per body (deterministic, terrain seeds from 3,000,000: neither training's
validation nor the final evaluation's). With `--ppo-steps`, the distilled student then trains on with the
preset's PPO (the serial loop, in `train.sampler_workers` sampler processes; the value head starts
untrained): does PPO keep and improve a walking grid policy, or lose it? Writes into --out: `distill.json` (every
round's data size, loss, returns per body; the PPO curve; the command), `distill.png` (the student's mean
return per round against the teacher's; the PPO curve), `student.pt` (the distilled student, a checkpoint
`jsonwalker evaluate --model` takes) and `student-ppo.pt`.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jsonwalker.bodies.grid_layout import entries_bound  # noqa: E402
from jsonwalker.bodies.grid_observations import GridObservations  # noqa: E402
from jsonwalker.learner.checkpoint import policy_from_checkpoint, resolve_checkpoint, save_checkpoint  # noqa: E402
from jsonwalker.learner.config import load_config  # noqa: E402
from jsonwalker.learner.envs import EnvSizes, grid_spec, make_env, policy_env_config, resolve_bodies  # noqa: E402
from jsonwalker.learner.evaluate import EvalResult, evaluate, evaluation_pairs  # noqa: E402
from jsonwalker.learner.learner import Learner  # noqa: E402
from jsonwalker.learner.models import Policy, State  # noqa: E402
from jsonwalker.learner.observations import obs_to_torch, with_flat_size  # noqa: E402
from jsonwalker.learner.sampler_pool import make_sampler  # noqa: E402
from jsonwalker.learner.zoo import slim  # noqa: E402

EVAL_SEED = 3_000_000


@dataclass
class Fragment:
    """T steps of N envs: the student's compact grid observations, the teacher's labels, the motor mask,
    episode starts and the student's recurrent state before the first step."""

    obs: dict[str, np.ndarray]     # T x N x ...
    target: np.ndarray             # T x N x A float32
    mask: np.ndarray               # T x N x A bool
    starts: np.ndarray             # T x N bool
    state: State                   # N x ...


class Walkers:
    """N envs that each draw a body and a terrain seed per episode, observed flat (teacher) and as grids (student)."""

    def __init__(self, student: Policy, bodies: list, n: int, seed: int, max_episode_steps: int = 1600):
        spec = student.spec
        self.sizes = EnvSizes(spec.obs_dim, spec.action_dim)
        env_cfg = policy_env_config(spec, hardcore=False, max_episode_steps=max_episode_steps, obs_mode="grid")
        self.envs = [make_env(env_cfg, bodies[0], self.sizes, flat=True) for _ in range(n)]
        self.grids = GridObservations([e.unwrapped for e in self.envs], "grid",
                                      entries_bound(bodies, grid_spec(env_cfg)))
        self.bodies, self.rng = bodies, np.random.default_rng(seed)
        self.flat = np.zeros((n, self.sizes.obs), np.float32)
        self.motors = np.zeros(n, int)
        self.obs_sizes = np.zeros(n, np.int16)
        self.starts = np.ones(n, bool)
        self.returns = np.zeros(n)
        self.finished: list[float] = []
        for i in range(n):
            self._reset(i)

    def _reset(self, i: int) -> None:
        body = self.bodies[int(self.rng.integers(len(self.bodies)))]
        self.flat[i], _ = self.envs[i].reset(seed=int(self.rng.integers(2**31)), options={"body": body})
        self.motors[i], self.obs_sizes[i] = body.action_size, body.obs_size
        self.returns[i] = 0.0

    def mask(self) -> np.ndarray:
        return np.arange(self.sizes.action)[None] < self.motors[:, None]

    def step(self, actions: np.ndarray) -> None:
        for i, env in enumerate(self.envs):
            o, r, term, trunc, _ = env.step(np.clip(actions[i], -1.0, 1.0))
            self.returns[i] += r
            self.starts[i] = term or trunc
            if self.starts[i]:
                self.finished.append(float(self.returns[i]))
                self._reset(i)
            else:
                self.flat[i] = o


def _teacher_obs(walkers: Walkers, teacher: Policy) -> dict[str, torch.Tensor]:
    flat = np.zeros((len(walkers.envs), teacher.spec.obs_dim), np.float32)
    d = min(flat.shape[1], walkers.flat.shape[1])
    flat[:, :d] = walkers.flat[:, :d]
    return obs_to_torch(with_flat_size({"flat": flat}, walkers.obs_sizes))


@torch.no_grad()
def collect(walkers: Walkers, teacher: Policy, student: Policy, t_len: int, student_acts: bool,
            t_state: State, s_state: State) -> tuple[Fragment, State, State]:
    """One fragment; the teacher's and the student's recurrent states run along whichever of them acts."""
    a_t = teacher.spec.action_dim
    rows: list[dict[str, np.ndarray]] = []
    targets, masks, starts = [], [], []
    state0 = {k: v.clone() for k, v in s_state.items()}
    for _ in range(t_len):
        g = walkers.grids.observe(walkers.flat)
        g = {k: v.copy() for k, v in g.items()}
        s = torch.as_tensor(walkers.starts)
        mask = walkers.mask()
        t_step = teacher.act(_teacher_obs(walkers, teacher), t_state, s,
                             torch.as_tensor(mask[:, :a_t]), deterministic=True)
        s_step = student.act(obs_to_torch(g, "cpu", walkers.grids.grid_shape), s_state, s,
                             torch.as_tensor(mask), deterministic=True)
        t_state, s_state = t_step.state, s_step.state
        label = np.zeros(mask.shape, np.float32)
        label[:, :a_t] = np.clip(t_step.actions.numpy(), -1.0, 1.0)
        rows.append(g)
        targets.append(label * mask)
        masks.append(mask)
        starts.append(walkers.starts.copy())
        walkers.step(s_step.actions.numpy() if student_acts else label)
    obs = {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    frag = Fragment(obs, np.stack(targets), np.stack(masks), np.stack(starts), state0)
    return frag, t_state, s_state


def _take(frag: Fragment, tt: np.ndarray, ee: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[tt, ee] for k, v in frag.obs.items()}


def train(student: Policy, optimizer: torch.optim.Optimizer, pool: list[Fragment], epochs: int, bptt: int,
          minibatch: int, rng: np.random.Generator, grid_shape: tuple[int, int, int]) -> float:
    """`epochs` passes over every chunk of every fragment; the mean loss of the last epoch."""
    student.train()
    loss_mean = float("nan")
    for _ in range(epochs):
        chunks = []   # (fragment index, chunk start state, chunk's (t, n) indices)
        for f, frag in enumerate(pool):
            t_len, n = frag.starts.shape
            with torch.no_grad():
                along = student.states_along(obs_to_torch(frag.obs, "cpu", grid_shape), frag.state,
                                             torch.as_tensor(frag.starts))
            for t0 in range(0, t_len, bptt):
                for e in range(n):
                    chunks.append((f, {k: v[e] for k, v in along[t0].items()}, t0, e))
        order = rng.permutation(len(chunks))
        losses = []
        for lo in range(0, len(order), minibatch):
            part = [chunks[j] for j in order[lo:lo + minibatch]]
            obs_parts, targets, masks, starts = [], [], [], []
            for f, _, t0, e in part:
                frag = pool[f]
                tt = np.arange(t0, t0 + bptt)
                obs_parts.append(_take(frag, tt, np.full(bptt, e)))
                targets.append(frag.target[tt, e])
                masks.append(frag.mask[tt, e])
                starts.append(frag.starts[tt, e])
            obs = {k: np.stack([o[k] for o in obs_parts], 1) for k in obs_parts[0]}
            state = {k: torch.stack([c[1][k] for c in part]) for k in part[0][1]}
            mean = student.core(obs_to_torch(obs, "cpu", grid_shape), state,
                                torch.as_tensor(np.stack(starts, 1)))[0]
            mask = torch.as_tensor(np.stack(masks, 1), dtype=mean.dtype)
            loss = ((mean - torch.as_tensor(np.stack(targets, 1))).pow(2) * mask).sum() / mask.sum()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(student.parameters(), 0.5)
            optimizer.step()
            losses.append(loss.item())
        loss_mean = float(np.mean(losses))
    student.eval()
    return loss_mean


def _returns(result: EvalResult) -> dict[str, float]:
    return {name: round(v["mean"], 1) for name, v in result.per_body.items()}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--teacher", required=True, help="a checkpoint: zoo:NAME, a .pt file, runs:/..., models:/...")
    p.add_argument("--config", required=True, help="the student's preset")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides of the preset")
    p.add_argument("--rounds", type=int, default=4, help="DAgger rounds (the first runs the teacher)")
    p.add_argument("--fragments", type=int, default=8, help="fragments collected per round")
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--epochs", type=int, default=5, help="epochs over the pool after each round")
    p.add_argument("--minibatch", type=int, default=64, help="chunks per gradient step")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--episodes", type=int, default=5, help="evaluation episodes per body after each round")
    p.add_argument("--max-episode-steps", type=int, default=1600, help="of every episode, collected or evaluated")
    p.add_argument("--ppo-steps", type=int, default=0,
                   help="then train the distilled student on with the preset's PPO (serial) for this many env steps")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, type=Path)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    cfg = load_config(args.config, args.set)
    bodies = resolve_bodies(cfg.env.bodies)
    learner = Learner(cfg, device="cpu")
    student = learner.policy.eval()
    teacher, _ = policy_from_checkpoint(resolve_checkpoint(args.teacher))
    if teacher.spec.grid_shape[0]:
        raise SystemExit(f"--teacher {args.teacher}: a flat model is needed, this one reads grids")
    walkers = Walkers(student, bodies, args.envs, args.seed, args.max_episode_steps)
    grid_shape = walkers.grids.grid_shape
    optimizer = torch.optim.Adam(student.parameters(), lr=args.lr)
    rng = np.random.default_rng(args.seed)
    pairs = evaluation_pairs(bodies, args.episodes, EVAL_SEED)
    t0 = time.time()
    teacher_eval = evaluate(teacher, bodies, pairs, args.max_episode_steps, num_envs=args.envs)
    print(f"teacher: mean return {teacher_eval.mean:.1f}, solved {teacher_eval.solved_fraction:.0%} "
          f"({time.time() - t0:.0f} s)", flush=True)
    t_state, s_state = teacher.initial_state(args.envs), student.initial_state(args.envs)
    pool: list[Fragment] = []
    rounds = []
    for r in range(args.rounds):
        t0 = time.time()
        walkers.finished.clear()
        for _ in range(args.fragments):
            frag, t_state, s_state = collect(walkers, teacher, student, cfg.algo.fragment_length, r > 0,
                                             t_state, s_state)
            student.update_normalizers(obs_to_torch(frag.obs, "cpu", grid_shape))
            pool.append(frag)
        collect_s = time.time() - t0
        acting = list(walkers.finished)
        loss = train(student, optimizer, pool, args.epochs, cfg.algo.bptt_length or 16, args.minibatch, rng,
                     grid_shape)
        train_s = time.time() - t0 - collect_s
        result = evaluate(student, bodies, pairs, args.max_episode_steps, num_envs=args.envs,
                          obs_mode=cfg.env.obs_mode)
        row = {"round": r, "acting": "teacher" if r == 0 else "student",
               "samples": int(sum(f.starts.size for f in pool)), "loss": loss,
               "acting_return_mean": float(np.mean(acting)) if acting else None,
               "eval_return_mean": result.mean, "eval_solved_fraction": result.solved_fraction,
               "eval_per_body": _returns(result), "collect_s": round(collect_s), "train_s": round(train_s)}
        rounds.append(row)
        print(f"round {r}: {row['samples']:,} samples, loss {loss:.4f}, student mean return {result.mean:.1f} "
              f"(solved {result.solved_fraction:.0%}); collect {collect_s:.0f} s, train {train_s:.0f} s", flush=True)
        _write(args, cfg, student, teacher_eval, rounds, [])
    save_checkpoint(slim(learner.checkpoint()), args.out / "student.pt")
    if args.ppo_steps:
        curve = ppo(learner, cfg, args.ppo_steps, args.seed)
        result = evaluate(student, bodies, pairs, args.max_episode_steps, num_envs=args.envs,
                          obs_mode=cfg.env.obs_mode)
        curve[-1].update(eval_return_mean=result.mean, eval_solved_fraction=result.solved_fraction,
                         eval_per_body=_returns(result))
        print(f"after {learner.env_steps:,} env steps of PPO: student mean return {result.mean:.1f} "
              f"(solved {result.solved_fraction:.0%})", flush=True)
        save_checkpoint(slim(learner.checkpoint()), args.out / "student-ppo.pt")
        _write(args, cfg, student, teacher_eval, rounds, curve)


def ppo(learner: Learner, cfg, steps: int, seed: int) -> list[dict]:
    """The serial training loop (learner.serial's, without MLflow) from the learner's weights: per update the
    env steps so far, the training return over the last 100 episodes, entropy, explained variance, seconds."""
    sampler = make_sampler(cfg, seed=seed + 1)
    recent: deque[float] = deque(maxlen=100)
    curve, start = [], time.perf_counter()
    try:
        while learner.env_steps < steps:
            sampler.set_weights(*reversed(learner.weights()))
            frag = sampler.sample()
            m = learner.update(frag)
            recent.extend(float(r) for r in frag.episodes["return"])
            curve.append({"env_steps": learner.env_steps, "return_mean": float(np.mean(recent)) if recent else None,
                          "entropy": m["entropy"], "explained_variance": m["explained_variance"],
                          "clip_fraction": m["clip_fraction"], "seconds": round(time.perf_counter() - start, 1)})
            print(f"ppo {learner.env_steps:,} env steps: training return {curve[-1]['return_mean']}, "
                  f"entropy {m['entropy']:.2f}, explained variance {m['explained_variance']:.2f}", flush=True)
    finally:
        sampler.close()
    return curve


def _write(args: argparse.Namespace, cfg, student: Policy, teacher_eval: EvalResult, rounds: list[dict],
           curve: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    args.out.mkdir(parents=True, exist_ok=True)
    command = "python benchmarks/distill_probe.py " + shlex.join(sys.argv[1:])
    params = sum(p.numel() for p in student.parameters())
    record = {"command": command, "teacher": args.teacher, "student": {"config": args.config, "set": args.set,
              "model": cfg.model.name, "channels": list(cfg.model.channels), "parameters": params},
              "bodies": cfg.env.bodies, "episodes_per_body": args.episodes, "eval_seed": EVAL_SEED,
              "max_episode_steps": args.max_episode_steps,
              "teacher_eval": {"return_mean": teacher_eval.mean, "solved_fraction": teacher_eval.solved_fraction,
                               "per_body": _returns(teacher_eval)}, "rounds": rounds, "ppo": curve}
    (args.out / "distill.json").write_text(json.dumps(record, indent=1))
    fig, axes = plt.subplots(1, 2 if curve else 1, figsize=(11 if curve else 6, 4), squeeze=False)
    ax = axes[0, 0]
    ax.plot([r["round"] for r in rounds], [r["eval_return_mean"] for r in rounds], "o-", label="student (ConvLSTM)")
    ax.axhline(teacher_eval.mean, color="k", ls="--", label="teacher")
    ax.axhline(200, color="grey", ls=":", label="solved (200)")
    ax.set_xticks([r["round"] for r in rounds])
    ax.set_xlabel("DAgger round (0: the teacher acts)")
    ax.set_ylabel(f"mean return, {args.episodes} episodes per body")
    ax.set_title(f"{cfg.model.name} {'-'.join(map(str, cfg.model.channels))} distilled from {args.teacher}")
    ax.legend()
    if curve:
        bx = axes[0, 1]
        pts = [c for c in curve if c["return_mean"] is not None]
        bx.plot([c["env_steps"] for c in pts], [c["return_mean"] for c in pts], label="training return (100 episodes)")
        bx.axhline(teacher_eval.mean, color="k", ls="--", label="teacher (deterministic)")
        bx.set_xlabel("env steps of PPO from the distilled student")
        bx.set_ylabel("return")
        bx.set_title("PPO from the distilled student")
        bx.legend()
    fig.tight_layout()
    fig.savefig(args.out / "distill.png", dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    main()
