"""Robot bodies from JSON files, and the JSONWalker environment that walks them.

    import gymnasium as gym
    env = gym.make("bodies:JSONWalker-v0", body="bipedal")

`load_body` reads and validates a body (a bundled name, a file path or a dict); `list_bodies` names the
bundled ones. This package uses numpy, gymnasium and Box2D only (no torch, no ray).
"""

import gymnasium as _gym

from bodies.body import Body, Fixture, Hinge, Part, Weld
from bodies.catalog import list_bodies
from bodies.loader import BodyError, load_body

__all__ = ["Body", "BodyError", "Fixture", "Hinge", "Part", "Weld", "list_bodies", "load_body"]

if "JSONWalker-v0" not in _gym.registry:
    _gym.register("JSONWalker-v0", entry_point="bodies.walker:JSONWalker", max_episode_steps=1600)
