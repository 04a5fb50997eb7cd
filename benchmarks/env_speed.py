"""Env steps/s with random actions: JSONWalker against Gymnasium's BipedalWalker-v3, side by side.

    python benchmarks/env_speed.py [--steps 4000] [--rounds 5]

Each round times every candidate for the same number of steps (episode resets included, same seeded
actions), one after the other, so machine noise hits all of them alike; the table gives the median
steps/s over rounds and the median per-round ratio to v3. Candidates: v3, JSONWalker with the canonical
body, and paper-style bipedal bodies with 4 and 12 hull segments (from the randomizer).
"""

from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable

import gymnasium as gym
import numpy as np
from rich.console import Console
from rich.table import Table

from jsonwalker import bodies  # noqa: F401  (registers jsonwalker/JSONWalker-v0)
from jsonwalker.bodies.randomizer import bipedal


def steps_per_second(env: gym.Env, actions: np.ndarray, seed: int) -> float:
    env.reset(seed=seed)
    start = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - start)


def candidates() -> dict[str, Callable[[], gym.Env]]:
    segmented = {n: bipedal(np.random.default_rng(n), n_segments=n, tolerance=0.25)[0] for n in (4, 12)}
    return {
        "BipedalWalker-v3": lambda: gym.make("BipedalWalker-v3"),
        "JSONWalker bipedal": lambda: gym.make("jsonwalker/JSONWalker-v0", body="bipedal"),
        "JSONWalker 4 segments": lambda: gym.make("jsonwalker/JSONWalker-v0", body=segmented[4]),
        "JSONWalker 12 segments": lambda: gym.make("jsonwalker/JSONWalker-v0", body=segmented[12]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()

    envs = {name: make() for name, make in candidates().items()}
    rng = np.random.default_rng(0)
    rates: dict[str, list[float]] = {name: [] for name in envs}
    for r in range(args.rounds):
        for name, env in envs.items():
            actions = rng.uniform(-1, 1, (args.steps, env.action_space.shape[0])).astype(np.float32)
            rates[name].append(steps_per_second(env, actions, seed=r))

    base = rates["BipedalWalker-v3"]
    table = Table(title=f"env steps/s, random actions, {args.rounds} rounds x {args.steps} steps, one process")
    for col in ("env", "motors", "median steps/s", "ratio to v3 (median)", "ratio min..max"):
        table.add_column(col, justify="right" if col != "env" else "left")
    for name, env in envs.items():
        ratios = [x / b for x, b in zip(rates[name], base)]
        table.add_row(name, str(env.action_space.shape[0]), f"{statistics.median(rates[name]):,.0f}",
                      f"{statistics.median(ratios):.2f}", f"{min(ratios):.2f}..{max(ratios):.2f}")
    Console(width=120).print(table)


if __name__ == "__main__":
    main()
