"""What the body grid costs: encoder time against the env's own step, and bytes per transition, side by side.

    python benchmarks/grid_speed.py [--steps 2000] [--rounds 5] [--envs 16]

For each body (the canonical bipedal, paper-style bipedals with 1, 4 and 12 hull segments from the
randomizer, the humanoid, and a mix of 16 paper-bipedal train bodies), every round runs the same seeded
random actions through
  - one JSONWalker with obs_mode="flat" (the env's own step), timing, after each step, the single-grid
    encoder alone (`JSONWalker.encode_grid`: what the env's own obs_mode="grid" adds per step);
  - one JSONWalker with obs_mode="grid" (the whole step with the dense grid observation);
  - `--envs` JSONWalkers in obs_mode="flat" stepped one after the other as a sampler steps them, timing
    the steps and then `bodies.grid_observations.GridObservations.observe` (reading every env's rotations and
    encoding all grids in one `GridBatch` pass, compact; with taking a new episode's body into the batch,
    on the encoder's side): the grid modes' cost in training, per env step. Episodes reset with a body
    drawn from the batch's, as a sampler's do;
one after the other, so machine noise hits them alike. Times are per-step medians (a preempted step does
not count), for the batched runs means of the steps under 5x the median (so resets count); the table gives
medians over rounds, and of the per-round ratios (min..max in brackets).
Bytes per transition: the grid observation dense (body_grid 46 KB + motor cells, mask, lidar) against the
compact form (mean non-zero entries of the canonical `to_sparse` form, and the fixed width the sampler's
fragments ship: `entries_bound` of the bodies, 6 bytes an entry).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from rich.console import Console
from rich.table import Table

from jsonwalker.bodies import load_body
from jsonwalker.bodies.grid_layout import entries_bound
from jsonwalker.bodies.grid_sparse import to_sparse
from jsonwalker.bodies.datasets import load_dataset
from jsonwalker.bodies.randomizer import bipedal
from jsonwalker.bodies.walker import JSONWalker
from jsonwalker.bodies.grid_observations import GridObservations


def bodies_to_measure(n_envs: int) -> dict[str, list]:
    """Name -> the bodies of the batch (one body repeated, or a mix); the single-env runs use the first."""
    out = {"bipedal (canonical)": [load_body("bipedal")]}
    for n in (1, 4, 12):
        out[f"{n} segment{'s' if n > 1 else ''}"] = [load_body(bipedal(np.random.default_rng(n), n_segments=n)[0])]
    out["humanoid"] = [load_body("humanoid")]
    out["paper-bipedal mix"] = load_dataset("paper-bipedal").train[::4][:n_envs]
    return {k: (v * n_envs)[:n_envs] for k, v in out.items()}


def run_batch(envs: list[JSONWalker], grid_obs: GridObservations, actions: np.ndarray, seed: int
              ) -> tuple[float, float]:
    """(mean seconds per env of stepping all envs, of observing all their grids) over the unpreempted
    steps. Resets are timed out of both; taking a new episode's body into the batch happens in `observe`,
    so it counts as encoder time."""
    bodies = [e.body for e in envs]
    rng = np.random.default_rng(seed)
    flat = np.stack([e.reset(seed=seed + i)[0] for i, e in enumerate(envs)])
    step, enc = np.empty(len(actions)), np.empty(len(actions))
    clock = time.perf_counter
    for t, acts in enumerate(actions):
        t0 = clock()
        resets = 0.0
        for i, e in enumerate(envs):
            o, _, terminated, truncated, _ = e.step(acts[i])
            if terminated or truncated:
                t_reset = clock()
                o = e.reset(options={"body": bodies[rng.integers(len(bodies))]})[0]
                resets += clock() - t_reset
            flat[i] = o
        t1 = clock()
        grid_obs.observe(flat)
        t2 = clock()
        step[t], enc[t] = (t1 - t0 - resets) / len(envs), (t2 - t1) / len(envs)
    return _mean_unpreempted(step), _mean_unpreempted(enc)


def _mean_unpreempted(x: np.ndarray) -> float:
    """Mean of the steps not over 5x the median (those were preempted): unlike the median, it keeps the
    occasional dearer step (a new episode's body taken into the batch)."""
    return float(np.mean(x[x <= 5 * np.median(x)]))


def run_flat(env: JSONWalker, actions: np.ndarray, seed: int) -> tuple[float, float, list[int]]:
    """(median seconds of env.step, median seconds of the encoder, non-zero entries) for the flat env:
    per-step medians, so that the other processes' preemptions do not count."""
    env.reset(seed=seed)
    step, enc = np.empty(len(actions)), np.empty(len(actions))
    counts = []
    clock = time.perf_counter
    for i, a in enumerate(actions):
        t0 = clock()
        _, _, terminated, truncated, _ = env.step(a)
        t1 = clock()
        grid, _ = env.encode_grid()
        t2 = clock()
        step[i], enc[i] = t1 - t0, t2 - t1
        if i % 50 == 0:
            counts.append(int(np.count_nonzero(grid.view(np.uint32))))
        if terminated or truncated:
            env.reset()
    return float(np.median(step)), float(np.median(enc)), counts


def run_grid(env: JSONWalker, actions: np.ndarray, seed: int) -> float:
    """Median seconds of a grid-mode env.step."""
    env.reset(seed=seed)
    clock = time.perf_counter
    step = np.empty(len(actions))
    for i, a in enumerate(actions):
        t0 = clock()
        _, _, terminated, truncated, _ = env.step(a)
        step[i] = clock() - t0
        if terminated or truncated:
            env.reset()
    return float(np.median(step))


def transition_bytes(env: JSONWalker, width: int, nnz: float) -> tuple[int, float, int]:
    """(dense, compact at the mean count, compact at the fixed width) bytes of one grid observation."""
    obs, _ = env.reset(seed=0)
    others = sum(v.nbytes for k, v in obs.items() if k != "body_grid")
    dense = obs["body_grid"].nbytes + others
    s = to_sparse(obs["body_grid"][None], width=width)
    per_entry = s.index.itemsize + s.values.itemsize
    return dense, nnz * per_entry + s.count.itemsize + others, width * per_entry + s.count.itemsize + others


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--envs", type=int, default=16, help="envs per batch (a sampler's num_envs)")
    args = parser.parse_args()

    bodies = bodies_to_measure(args.envs)
    flat_envs = {k: JSONWalker(body=b[0], render_grid=True) for k, b in bodies.items()}  # render_grid: the layout
    grid_envs = {k: JSONWalker(body=b[0], obs_mode="grid") for k, b in bodies.items()}
    batches = {}
    for k, bs in bodies.items():
        pad_obs, pad_act = max(b.obs_size for b in bs), max(b.action_size for b in bs)
        envs = [JSONWalker(body=b, pad_obs=pad_obs, pad_action=pad_act) for b in bs]
        batches[k] = (envs, GridObservations(envs, "grid", entries_bound(bs)))
    rng = np.random.default_rng(0)
    res: dict[str, dict[str, list[float]]] = {k: {"step": [], "enc": [], "grid": [], "nnz": [], "bstep": [],
                                                  "benc": []} for k in bodies}
    from rich.progress import track

    for r in track(range(args.rounds), description="rounds"):
        for name in bodies:
            n_act = flat_envs[name].action_space.shape[0]
            actions = rng.uniform(-1, 1, (args.steps, n_act)).astype(np.float32)
            step_s, enc_s, counts = run_flat(flat_envs[name], actions, seed=r)
            grid_s = run_grid(grid_envs[name], actions, seed=r)
            envs, grid_obs = batches[name]
            b_actions = rng.uniform(-1, 1, (args.steps // 4, args.envs, envs[0].action_space.shape[0]))
            bstep_s, benc_s = run_batch(envs, grid_obs, b_actions.astype(np.float32), seed=r)
            m = res[name]
            m["step"].append(step_s)
            m["enc"].append(enc_s)
            m["grid"].append(grid_s)
            m["nnz"] += counts
            m["bstep"].append(bstep_s)
            m["benc"].append(benc_s)

    table = Table(title=f"grid cost per env step, random actions, {args.rounds} rounds x {args.steps} steps "
                        f"(batched: {args.envs} envs x {args.steps // 4} steps), one process")
    for col in ("body", "parts (rep.)", "flat step us", "single encoder us", "single / step",
                "grid-mode step / flat", f"batched ({args.envs} envs) us per env", "batched / step",
                "nnz (mean)", "bytes dense", "bytes compact", "as shipped (fixed width)"):
        table.add_column(col, justify="left" if col == "body" else "right")

    def ratio(num: list[float], den: list[float]) -> str:
        r = [a / b for a, b in zip(num, den)]
        return f"{statistics.median(r):.1%} ({min(r):.1%}..{max(r):.1%})"

    for name, bs in bodies.items():
        m, body = res[name], bs[0]
        nnz = float(np.mean(m["nnz"]))
        width = entries_bound(bs)
        dense, compact, fixed = transition_bytes(grid_envs[name], width, nnz)
        mixed = len({b.name for b in bs}) > 1
        table.add_row(name, f"{len(body.parts)} ({len(body.reported_parts)})" + (" ..." if mixed else ""),
                      f"{statistics.median(m['step']) * 1e6:.0f}", f"{statistics.median(m['enc']) * 1e6:.1f}",
                      ratio(m["enc"], m["step"]),
                      f"{statistics.median([g / s for g, s in zip(m['grid'], m['step'])]):.3f}",
                      f"{statistics.median(m['benc']) * 1e6:.1f}", ratio(m["benc"], m["bstep"]),
                      f"{nnz:.0f}", f"{dense:,}", f"{compact:,.0f} ({dense / compact:.0f}x)",
                      f"{fixed:,} (K={width}, {dense / fixed:.0f}x)")
    Console(width=240).print(table)


if __name__ == "__main__":
    main()
