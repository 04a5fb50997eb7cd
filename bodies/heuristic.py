"""Gymnasium's hand-written BipedalWalker controller, driving JSONWalker's canonical body.

The controller reads v3's 24-number observation; `v3_observation` rebuilds it from JSONWalker's flat
observation of the canonical body (`bipedal`), which carries the same numbers in another layout.
"""

from __future__ import annotations

import numpy as np
from gymnasium.envs.box2d.bipedal_walker import BipedalWalkerHeuristics

_HULL = ["Hull.angle", "Hull.angular_velocity", "Hull.vx", "Hull.vy"]
_LEG = ["{s}Hip.angle", "{s}Hip.speed", "{s}Knee.angle", "{s}Knee.speed", "{s}Shin.contact"]


def v3_indices(obs_names: list[str]) -> list[int]:
    """Where each of v3's first 14 observation entries sits in JSONWalker's canonical observation."""
    names = _HULL + [n.format(s=s) for s in ("Back", "Front") for n in _LEG]
    try:
        return [obs_names.index(n) for n in names]
    except ValueError as exc:
        raise ValueError("the heuristic controller needs the canonical 'bipedal' body") from exc


def v3_observation(obs: np.ndarray, indices: list[int]) -> np.ndarray:
    """v3's observation from JSONWalker's: v3 offsets knee angles by +1.0."""
    v3 = np.concatenate([obs[indices], obs[len(obs) - 10:]]).astype(np.float32)
    v3[[6, 11]] += 1.0
    return v3


class HeuristicPolicy:
    """`policy(obs) -> action` for the canonical body, after Gymnasium's BipedalWalkerHeuristics."""

    def __init__(self, obs_names: list[str]):
        self._indices = v3_indices(obs_names)
        self._controller = BipedalWalkerHeuristics()

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(self._controller.step_heuristic(v3_observation(obs, self._indices)), np.float32)
