"""jsonwalker: one walking policy for many robot bodies.

    import gymnasium as gym
    import jsonwalker                                   # registers the Gymnasium id jsonwalker/JSONWalker-v0
    env = gym.make("jsonwalker/JSONWalker-v0", body="bipedal-s11-k1")
    agent = jsonwalker.load_policy("zoo:table1-mlp")    # a trained policy for one's own loop (learner/agent.py)

The project's folders install under this one name: `jsonwalker.bodies` (bodies/: JSON bodies, the
environment, grids; numpy, no torch), `jsonwalker.learner` (learner/: models, PPO, evaluation; torch) and
`jsonwalker.service` (service/: the Ray service and the `jsonwalker` CLI). Importing `jsonwalker` loads
neither torch nor Box2D; `load_policy` imports them when called.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium as _gym

if TYPE_CHECKING:
    from jsonwalker.learner.agent import Agent

__version__ = "0.1.0"
__all__ = ["ENV_ID", "load_policy", "__version__"]

ENV_ID = "jsonwalker/JSONWalker-v0"
OLD_ENV_ID = "JSONWalker-v0"


def _old_env_id(**_: Any) -> None:
    raise _gym.error.Error(f"the Gymnasium id {OLD_ENV_ID!r} is now {ENV_ID!r}: "
                           f"gym.make({ENV_ID!r}, body=...) after `import jsonwalker`")


if ENV_ID not in _gym.registry:
    _gym.register(ENV_ID, entry_point="jsonwalker.bodies.walker:JSONWalker", max_episode_steps=1600,
                  vector_entry_point="jsonwalker.bodies.vector:make_vector")
if OLD_ENV_ID not in _gym.registry:
    _gym.register(OLD_ENV_ID, entry_point=_old_env_id)


def load_policy(model: str, device: str = "cpu") -> "Agent":
    """A trained policy to act with in one's own loop: zoo:NAME, a .pt checkpoint, an MLflow run id or a
    models:/ URI (see `jsonwalker.learner.agent`)."""
    from jsonwalker.learner.agent import load_policy as _load

    return _load(model, device)
