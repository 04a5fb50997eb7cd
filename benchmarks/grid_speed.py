"""What the body grid costs: encoder time against the env's own step, and bytes per transition, side by side.

    python benchmarks/grid_speed.py [--steps 2000] [--rounds 5]

For each body (the canonical bipedal, paper-style bipedals with 1, 4 and 12 hull segments from the
randomizer, the humanoid), every round runs the same seeded random actions through
  - JSONWalker with obs_mode="flat" (the env's own step), timing, after each step, the grid encoder alone
    (`BodyGrid.read` + `encode` on that state: what grid mode adds per step), and
  - JSONWalker with obs_mode="grid" (the whole step with the grid observation),
one after the other, so machine noise hits them alike. Times are per-step medians (a preempted step does
not count); the table gives medians over rounds, and of the per-round ratios (min..max in brackets).
"hot encoder" is the same encoder on one state in a tight loop, caches warm: what a micro-benchmark shows.
Bytes per transition: the grid observation dense (body_grid 46 KB + motor cells, mask, lidar) against the
compact form of `bodies.grid_sparse.to_sparse` (mean non-zero entries, and padded to the
body's fixed width `entries_bound`, as fragments ship it).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from rich.console import Console
from rich.table import Table

from bodies import load_body
from bodies.grid import entries_bound
from bodies.grid_sparse import to_sparse
from bodies.randomizer import bipedal
from bodies.walker import JSONWalker


def bodies_to_measure():
    out = {"bipedal (canonical)": load_body("bipedal")}
    for n in (1, 4, 12):
        out[f"{n} segment{'s' if n > 1 else ''}"] = load_body(bipedal(np.random.default_rng(n), n_segments=n)[0])
    out["humanoid"] = load_body("humanoid")
    return out


def run_flat(env: JSONWalker, actions: np.ndarray, seed: int) -> tuple[float, float, list[int]]:
    """(median seconds of env.step, median seconds of the encoder, non-zero entries) for the flat env:
    per-step medians, so that the other processes' preemptions do not count."""
    layout = env._grid
    env.reset(seed=seed)
    step, enc = np.empty(len(actions)), np.empty(len(actions))
    counts = []
    clock = time.perf_counter
    for i, a in enumerate(actions):
        t0 = clock()
        _, _, terminated, truncated, _ = env.step(a)
        t1 = clock()
        grid, _ = layout.encode(layout.read(env._grid_parts), env._obs)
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


def hot_encoder_seconds(env: JSONWalker, repeat: int = 50) -> float:
    """The encoder on one state in a tight loop (caches warm): a lower bound, for comparison."""
    layout, parts, obs = env._grid, env._grid_parts, env._obs
    best = float("inf")
    for _ in range(100):
        t0 = time.perf_counter()
        for _ in range(repeat):
            layout.encode(layout.read(parts), obs)
        best = min(best, (time.perf_counter() - t0) / repeat)
    return best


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
    args = parser.parse_args()

    bodies = bodies_to_measure()
    flat_envs = {k: JSONWalker(body=b, render_grid=True) for k, b in bodies.items()}  # render_grid: builds the layout
    grid_envs = {k: JSONWalker(body=b, obs_mode="grid") for k, b in bodies.items()}
    rng = np.random.default_rng(0)
    res: dict[str, dict[str, list[float]]] = {k: {"step": [], "enc": [], "grid": [], "nnz": []} for k in bodies}
    for r in range(args.rounds):
        for name in bodies:
            actions = rng.uniform(-1, 1, (args.steps, flat_envs[name].action_space.shape[0])).astype(np.float32)
            step_s, enc_s, counts = run_flat(flat_envs[name], actions, seed=r)
            grid_s = run_grid(grid_envs[name], actions, seed=r)
            res[name]["step"].append(step_s)
            res[name]["enc"].append(enc_s)
            res[name]["grid"].append(grid_s)
            res[name]["nnz"] += counts

    table = Table(title=f"grid cost per step, random actions, {args.rounds} rounds x {args.steps} steps, one process")
    for col in ("body", "parts (rep.)", "flat step us", "encoder us", "encoder / step", "hot encoder us",
                "grid-mode step us", "grid / flat step", "nnz (mean)", "bytes dense", "bytes compact",
                "compact, fixed width"):
        table.add_column(col, justify="left" if col == "body" else "right")
    for name, body in bodies.items():
        m = res[name]
        ratio_enc = [e / s for e, s in zip(m["enc"], m["step"])]
        ratio_grid = [g / s for g, s in zip(m["grid"], m["step"])]
        nnz = float(np.mean(m["nnz"]))
        width = entries_bound([body])
        dense, compact, fixed = transition_bytes(grid_envs[name], width, nnz)
        table.add_row(name, f"{len(body.parts)} ({len(body.reported_parts)})",
                      f"{statistics.median(m['step']) * 1e6:.0f}", f"{statistics.median(m['enc']) * 1e6:.1f}",
                      f"{statistics.median(ratio_enc):.1%} ({min(ratio_enc):.1%}..{max(ratio_enc):.1%})",
                      f"{hot_encoder_seconds(flat_envs[name]) * 1e6:.1f}",
                      f"{statistics.median(m['grid']) * 1e6:.0f}", f"{statistics.median(ratio_grid):.3f}",
                      f"{nnz:.0f}", f"{dense:,}", f"{compact:,.0f} ({dense / compact:.0f}x)",
                      f"{fixed:,} (K={width})")
    Console(width=220).print(table)


if __name__ == "__main__":
    main()
