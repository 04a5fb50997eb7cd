"""Robot bodies from JSON files, and the JSONWalker environment that walks them.

    import gymnasium as gym
    env = gym.make("bodies:JSONWalker-v0", body="bipedal")

`load_body` reads and validates a body (a bundled name, a file path or a dict); `list_bodies` names the
bundled ones. `load_dataset` gives the train/valid/test bodies of a dataset of randomized bodies (a bundled
name such as "paper-bipedal", see `list_datasets`, or a folder made by `jsonwalker bodies generate`).
This package uses numpy, gymnasium and Box2D only (no torch, no ray).
"""

import gymnasium as _gym

from bodies.body import Body, Fixture, Hinge, Part, Weld
from bodies.catalog import list_bodies
from bodies.datasets import Dataset, list_datasets, load_dataset
from bodies.loader import BodyError, load_body

__all__ = ["Body", "BodyError", "Dataset", "Fixture", "Hinge", "Part", "Weld", "list_bodies", "list_datasets",
           "load_body", "load_dataset"]

if "JSONWalker-v0" not in _gym.registry:
    _gym.register("JSONWalker-v0", entry_point="bodies.walker:JSONWalker", max_episode_steps=1600,
                  vector_entry_point="bodies.vector:make_vector")
