"""Every bundled body loads, rests on the start pad without a first-step snap, and runs in JSONWalker.

The start pad is flat at y = 100 px from x = 0 to 280 px. `bipedal` is BipedalWalker-v3's own robot, built
exactly as v3 builds it (its leg anchors do not meet at rest and its knees start outside their limits, so
Box2D pulls the legs into place on the first step); the parity tests need that, so it is exempt from the
rest-pose checks that every other bundled body passes.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.box2d.bipedal_walker import SCALE
from gymnasium.utils.env_checker import check_env

from jsonwalker import bodies
from jsonwalker.bodies.geometry import circle_outline

NAMES = bodies.list_bodies()
DESIGNED = [n for n in NAMES if n != "bipedal"]  # bodies written for this project (see the module docstring)
STANDING = ["dog", "centipede"]  # stand on their joint stops with zero action
PAD_Y, PAD_X = 100.0, (0.0, 280.0)


def _world(part: bodies.Part, local: tuple[float, float]) -> tuple[float, float]:
    c, s = math.cos(part.angle), math.sin(part.angle)
    x, y = local
    return (part.position[0] + c * x - s * y, part.position[1] + s * x + c * y)


def _outline(body: bodies.Body) -> list[tuple[float, float]]:
    points = []
    for part in body.parts:
        for name in part.fixtures:
            f = body.fixtures[name]
            local = f.vertices if f.shape != "circle" else circle_outline(f.radius, 64)
            points += [_world(part, v) for v in local]
    return points


def _env(name: str) -> gym.Env:
    return gym.make("jsonwalker/JSONWalker-v0", body=name)


def test_the_bundled_bodies_are_there():
    assert {"bipedal", "humanoid", "humanoid-feet", "raptor", "dog", "centipede"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_loads_with_one_proper_hull(name):
    body = bodies.load_body(name)
    hull = body.hull
    assert [p.name for p in body.parts].count("Hull") == 1
    assert not hull.can_touch_ground and hull.initial_force_scale == 5 and hull.report_state
    assert body.action_size >= 1 and body.obs_size == len(_env(name).unwrapped.obs_names)
    for f in body.fixtures.values():
        assert (f.category_bits, f.mask_bits) == (32, 1), f.name
    for h in body.hinges:
        assert h.enable_limit and h.lower_angle <= h.upper_angle, h.name


@pytest.mark.parametrize("name", DESIGNED)
def test_joint_anchors_meet_at_rest(name):
    body = bodies.load_body(name)
    parts = {p.name: p for p in body.parts}
    for joint in (*body.hinges, *body.welds):
        a = _world(parts[joint.body_a], joint.anchor_a)
        b = _world(parts[joint.body_b], joint.anchor_b)
        assert math.dist(a, b) < 1e-6, f"{joint.name}: {a} vs {b}"


@pytest.mark.parametrize("name", DESIGNED)
def test_rest_pose_is_inside_the_joint_limits(name):
    # Box2D measures a hinge's angle from the rest pose (pybox2d sets referenceAngle to the parts' angle
    # difference at creation), so the limits must hold 0.
    for h in bodies.load_body(name).hinges:
        assert h.lower_angle <= 0.0 <= h.upper_angle, h.name


@pytest.mark.parametrize("name", NAMES)
def test_rests_just_above_the_start_pad(name):
    xs, ys = zip(*_outline(bodies.load_body(name)))
    assert PAD_Y + 2 <= min(ys) <= PAD_Y + 10
    assert PAD_X[0] + 20 <= min(xs) and max(xs) <= PAD_X[1] - 10


@pytest.mark.filterwarnings("ignore:.*A Box observation space m")  # v3's unbounded observation space
@pytest.mark.parametrize("name", NAMES)
def test_check_env(name):
    check_env(_env(name).unwrapped, skip_render_check=True)


@pytest.mark.parametrize("name", NAMES)
def test_random_actions_stay_finite(name):
    env = _env(name)
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(300):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert np.isfinite(obs).all() and np.isfinite(reward) and not info.get("physics_diverged")
        if terminated or truncated:
            env.reset()


@pytest.mark.parametrize("name", NAMES)
def test_zero_action_keeps_the_body_together(name):
    env = _env(name)
    env.reset(seed=0)
    u = env.unwrapped
    ended = None
    for t in range(100):
        obs, _, terminated, _, _ = env.step(np.zeros(env.action_space.shape, np.float32))
        assert np.isfinite(obs).all()
        if terminated and ended is None:
            ended = t
    hx, hy = u.hull.position
    for part in u.parts:
        assert max(abs(part.position[0] - hx), abs(part.position[1] - hy)) * SCALE < 200
    if name in STANDING:
        assert ended is None, f"{name} fell after {ended} zero-action steps"
