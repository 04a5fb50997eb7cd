"""Robot bodies from JSON files, and the JSONWalker environment that walks them.

    import gymnasium as gym
    import jsonwalker                     # registers the Gymnasium id
    env = gym.make("jsonwalker/JSONWalker-v0", body="bipedal")

`load_body` reads and validates a body (a bundled name, a file path or a dict); `list_bodies` names the
bundled ones. `load_dataset` gives the train/valid/test bodies of a dataset of randomized bodies (a bundled
name such as "paper-bipedal", see `list_datasets`, or a folder made by `jsonwalker bodies generate`).
This package uses numpy, gymnasium and Box2D only (no torch, no ray).
"""

from jsonwalker.bodies.body import Body, Fixture, Hinge, Part, Weld
from jsonwalker.bodies.catalog import list_bodies
from jsonwalker.bodies.datasets import Dataset, list_datasets, load_dataset
from jsonwalker.bodies.loader import BodyError, load_body

__all__ = ["Body", "BodyError", "Dataset", "Fixture", "Hinge", "Part", "Weld", "list_bodies", "list_datasets",
           "load_body", "load_dataset"]
