"""JSONWalker: Gymnasium's BipedalWalker with the robot read from a JSON body file.

    import gymnasium as gym
    env = gym.make("jsonwalker/JSONWalker-v0", body="bipedal", hardcore=False, render_mode=None)
    obs, info = env.reset(seed=0, options={"body": "dog"})   # the body can change at any reset

## The world

Terrain, clouds, constants and rendering are BipedalWalker-v3's own (this class extends it), so with the
canonical body (`body="bipedal"`) JSONWalker *is* v3: for the same seed and actions the rewards, the episode
end and the hull trajectory agree, in normal and hardcore terrain. Random draws at reset come in v3's order
(terrain, clouds, then the Hull's horizontal push of `uniform(-s, s)`, `s` = the Hull's `InitialForceScale`),
parts and joints are created in file order, and `reset` ends, like v3's, with one zero-action step.
Unlike v3, every `reset` builds a fresh Box2D world: v3 reuses its world, whose state left over from earlier
episodes changes later ones (the same seed and actions give another trajectory on a used env), so with
JSONWalker an episode depends only on its seed, body and actions, as seeded evaluation needs. (The
parity with v3 holds for v3's first episode after construction.)

## Action

One value in [-1, 1] per actuated joint (`EnableMotor: true`), in file order. As in v3, joint i gets
motor speed `Speed_i * sign(a_i)` and torque limit `MaxMotorTorque_i * clip(|a_i|, 0, 1)`. With
`pad_action=M` the action space has M entries and those past the body's motors are ignored.

## Observation (flat)

For each reported part (`ReportState`, default true), in file order, 5 numbers:
`angle, 2*angular_velocity/FPS, 0.3*vx*(VIEWPORT_W/SCALE)/FPS, 0.3*vy*(VIEWPORT_H/SCALE)/FPS, contact`
(the scalings are v3's; contact is 1 while the part touches terrain). Then for each reported `JointMotor`,
2 numbers: `angle, speed/Speed`. Then 10 lidar fractions cast from the Hull as in v3. `obs_names` labels
every entry. With `pad_obs=N` the vector is zero-padded to length N, so one MLP input fits many bodies.

For the canonical body this holds v3's 24 numbers (Hull: entries 0-3; joints: angle and speed; lower-leg
contacts; lidar) rearranged, except that v3 shifts knee angles by +1 and clears a leg's contact flag at
the end of *any* of its contacts, where JSONWalker reports contact while *some* contact lasts.

## Observation (grids)

`obs_mode="grid"` observes the body through the body-space grid of `bodies.grid` (the spec: `grid=`, a
`GridSpec` or a dict of its fields; default 24 x 24 cells over 10.88 m, 20 channels): a dict with
`body_grid` (C, H, W) float32, `motor_cells` (M, 3) int64 (depth, row, col of each motor in the motor grid,
M = the action size, rows past the body's motors zero), `motor_mask` (M,) int8 and `lidar` (10,).
With `grid={"lidar": True}` the body grid has a 21st channel, the lidar's: 1.0 in the cell of each ray's hit
point (rays that hit terrain within range; `lidar_points()`, relative to the Hull's origin, as the rays
are cast from it), as the original paper code's grid had.
`obs_mode="flat+grid"` gives a dict of `flat` (the flat vector above) and `body_grid` (for FlatMLP).
`render_grid=True` overlays the occupied grid cells and the motor cells on "rgb_array" frames, with a legend,
the view shifted so the whole grid's width shows (`render`).
Many envs are cheaper to encode together: in obs_mode "flat", `grid_layout` and `grid_rotations()` are
all `bodies.grid_batch.GridBatch` needs (the sampler and evaluation do this, `bodies.grid_observations`).
The lidar too: `bodies.lidar.LidarBatch` casts the rays of many envs in one numpy pass, bit for bit Box2D's
(a third of a step's time otherwise); while it holds an env (`lidar_deferred`), `step` leaves the lidar
entries at 1 (no hit) and records `lidar_origin` for it to fill.

## Observation (tokens)

`obs_mode="tokens"` observes the body as limb tokens (`bodies.tokens`: one per part with readings or a motor,
carrying its readings, rest position relative to the Hull and size, and a hull token with the lidar), for
attention policies: a dict of `hull` (18,), `tokens` (K, 22) float32, `token_mask` (K,) int8,
`motor_tokens` (M,) int16 and `motor_mask` (M,) int8. K is `max_tokens` (default: the first body's token
count; a later body must fit it, as `pad_obs`). A batch of envs in obs_mode "flat" is cheaper to tokenise
together (`bodies.tokens.TokenObservations`, what the sampler does: the same arrays).

## Reward and episode end

`shaping = 130 * hull_x / SCALE - 5 * |hull_angle|` (the Hull's angle, whatever the key order); reward is
its change minus `0.00035 * MaxMotorTorque_i * clip(|a_i|, 0, 1)` summed over motors. A part with
`CanTouchGround: false` touching terrain, or the Hull leaving the left edge, ends the episode with -100;
passing the finish line ends it too. `max_episode_steps` (default 1600) truncates. Should the physics ever
blow up (non-finite Hull position), the episode ends with -100, a zero observation and
`info["physics_diverged"]`, instead of Box2D asserting in the lidar.
"""

from __future__ import annotations

import math
import os
import threading
from typing import Any, Mapping

import numpy as np
from Box2D.b2 import (
    circleShape,
    contactListener,
    edgeShape,
    fixtureDef,
    polygonShape,
    rayCastCallback,
    revoluteJointDef,
    weldJointDef,
    world as b2World,
)
from gymnasium import spaces
from gymnasium.envs.box2d.bipedal_walker import (
    FPS,
    LIDAR_RANGE,
    SCALE,
    TERRAIN_GRASS,
    TERRAIN_LENGTH,
    TERRAIN_STEP,
    VIEWPORT_H,
    VIEWPORT_W,
    BipedalWalker,
)
from gymnasium.utils import EzPickle

from jsonwalker.bodies.body import Body, Fixture
from jsonwalker.bodies.geometry import is_centred_box
from jsonwalker.bodies.grid import LIDAR_RAYS, GridSpec, grid_spaces
from jsonwalker.bodies.grid_layout import BodyGrid
from jsonwalker.bodies.loader import load_body
from jsonwalker.bodies.tokens import BodyTokens, token_spaces

FINISH_X = (TERRAIN_LENGTH - TERRAIN_GRASS) * TERRAIN_STEP
_RAY_DX = [math.sin(1.5 * i / 10.0) * LIDAR_RANGE for i in range(LIDAR_RAYS)]
_RAY_DY = [math.cos(1.5 * i / 10.0) * LIDAR_RANGE for i in range(LIDAR_RAYS)]
_NO_HITS = (1.0,) * LIDAR_RAYS
_VX = 0.3 * (VIEWPORT_W / SCALE) / FPS
_VY = 0.3 * (VIEWPORT_H / SCALE) / FPS

BodySource = "str | os.PathLike[str] | Mapping[str, Any] | Body"
OBS_MODES = ("flat", "grid", "flat+grid", "tokens")
_LAYOUTS: dict[tuple, tuple[Body, BodyGrid]] = {}  # JSONWalker.grid_layout's cache (oldest dropped first)
_MAX_LAYOUTS = 1024
GRID_MARGIN_PX = 4  # the grid overlay's gap to the frame's left edge


class _Contacts(contactListener):
    """Counts each part's terrain contacts; a forbidden contact sets `fell`.

    Part fixtures carry their part index as userData; terrain fixtures carry None.
    """

    def __init__(self, forbidden: list[bool]):
        contactListener.__init__(self)
        self.forbidden = forbidden
        self.count = [0] * len(forbidden)
        self.fell = False

    def _part(self, contact: Any) -> int | None:
        a, b = contact.fixtureA.userData, contact.fixtureB.userData
        if (a is None) == (b is None):
            return None
        return a if b is None else b

    def BeginContact(self, contact: Any) -> None:
        i = self._part(contact)
        if i is not None:
            self.count[i] += 1
            if self.forbidden[i]:
                self.fell = True

    def EndContact(self, contact: Any) -> None:
        i = self._part(contact)
        if i is not None and self.count[i] > 0:
            self.count[i] -= 1


class _Ray(rayCastCallback):
    """Closest terrain hit along one lidar ray (part fixtures, whose userData is set, are skipped): the ray
    runs from `p1` (the Hull's position) to `p2`, the hit point or, with `fraction` 1, the ray's far end."""

    def ReportFixture(self, fixture: Any, point: Any, normal: Any, fraction: float) -> float:
        if fixture.userData is not None:
            return -1
        self.p2 = point
        self.fraction = fraction
        return fraction


def _shape(f: Fixture) -> Any:
    if f.shape == "circle":
        return circleShape(radius=f.radius / SCALE)
    if f.shape == "edge":
        return edgeShape(vertices=[(x / SCALE, y / SCALE) for x, y in f.vertices])
    if is_centred_box(f.vertices):
        hx, hy = abs(f.vertices[0][0]), abs(f.vertices[0][1])
        return polygonShape(box=(hx / SCALE, hy / SCALE))  # as v3 builds its legs: same vertex order
    return polygonShape(vertices=[(x / SCALE, y / SCALE) for x, y in f.vertices])


def _color(rgb: tuple[float, float, float]) -> tuple[int, int, int]:
    return tuple(int(round(255 * c)) for c in rgb)  # type: ignore[return-value]


def observation_space(obs_mode: str, n_obs: int, n_act: int, spec: GridSpec, n_tokens: int = 0) -> spaces.Space:
    """A JSONWalker's observation space: `n_obs` flat entries, `n_act` motors, the grid of `spec`, `n_tokens`
    limb tokens (obs_mode "tokens")."""
    flat = spaces.Box(-np.inf, np.inf, (n_obs,), np.float32)
    if obs_mode == "flat":
        return flat
    if obs_mode == "tokens":
        return spaces.Dict(token_spaces(n_tokens, n_act))
    if obs_mode == "grid":
        return spaces.Dict(grid_spaces(spec, n_act, LIDAR_RAYS))
    return spaces.Dict({"flat": flat, "body_grid": grid_spaces(spec)["body_grid"]})


class JSONWalker(BipedalWalker):
    __doc__ = __doc__

    def __init__(
        self,
        body: BodySource = "bipedal",
        hardcore: bool = False,
        render_mode: str | None = None,
        pad_obs: int | None = None,
        pad_action: int | None = None,
        obs_mode: str = "flat",
        grid: GridSpec | Mapping[str, Any] | None = None,
        render_grid: bool = False,
        max_tokens: int | None = None,
    ):
        super().__init__(render_mode=render_mode, hardcore=hardcore)
        EzPickle.__init__(self, body, hardcore, render_mode, pad_obs, pad_action, obs_mode, grid, render_grid,
                          max_tokens)
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode must be one of {', '.join(OBS_MODES)}, not {obs_mode!r}")
        self.parts: list[Any] = []
        self._grid_parts: list[Any] | None = None
        self.joints: list[Any] = []
        self._pad_obs, self._pad_action = pad_obs, pad_action
        self.obs_mode, self.grid_spec, self.render_grid = obs_mode, GridSpec.of(grid), render_grid
        self.grid_centre_px: tuple[float, float] | None = None  # the last overlay frame's Hull origin (render)
        self._grid_obs = obs_mode in ("grid", "flat+grid")
        first = load_body(body)
        n_obs = pad_obs if pad_obs is not None else first.obs_size
        n_act = pad_action if pad_action is not None else first.action_size
        self._n_tokens = 0  # obs_mode tokens: the observation's tokens, max_tokens or the first body's
        if obs_mode == "tokens":
            self._n_tokens = max_tokens if max_tokens is not None else BodyTokens(first).n_tokens
        self._tokens: BodyTokens | None = None
        self.observation_space = observation_space(obs_mode, n_obs, n_act, self.grid_spec, self._n_tokens)
        self.action_space = spaces.Box(-1.0, 1.0, (n_act,), np.float32)
        self._n_obs = n_obs
        self.lidar_deferred = False  # set by bodies.lidar.LidarBatch: step leaves the rays to it
        self.lidar_origin: tuple[float, float] | None = None  # deferred: the Hull's position the rays start from
        self._lidar_points: np.ndarray | None = None  # the batch's hit points (lidar_points), None: the rays'
        self._set_body(first)

    def _set_body(self, body: Body) -> None:
        """Make `body` the one built at the next reset; it must fit the fixed spaces."""
        for what, need, room, pad in (
            ("observation", body.obs_size, self._n_obs, self._pad_obs),
            ("action", body.action_size, self.action_space.shape[0], self._pad_action),
        ):
            if need > room or (pad is None and need != room):
                hint = "raise the padding" if pad is not None else "create the env with pad_obs and pad_action"
                raise ValueError(f"body '{body.name}' ({body.source}) needs {need} {what} entries but this env's "
                                 f"{what} space has {room}; {hint} to switch between bodies of different sizes")
        tokens = BodyTokens(body, self.action_space.shape[0]) if self.obs_mode == "tokens" else None
        if tokens is not None and tokens.n_tokens > self._n_tokens:
            raise ValueError(f"body '{body.name}' ({body.source}) has {tokens.n_tokens} tokens but this env's "
                             f"observation has {self._n_tokens}; create the env with max_tokens to switch between "
                             "bodies of different sizes")
        self.body = body
        names = [p.name for p in body.parts]
        self._index = {n: i for i, n in enumerate(names)}
        self._fixture_defs = [
            [fixtureDef(shape=_shape(f), density=f.density, friction=f.friction, restitution=f.restitution,
                        categoryBits=f.category_bits, maskBits=f.mask_bits, userData=i)
             for f in (body.fixtures[n] for n in p.fixtures)]
            for i, p in enumerate(body.parts)
        ]
        motors = body.motors
        self._motor_speed = [m.speed for m in motors]
        self._motor_torque = [m.max_motor_torque for m in motors]
        self._n_act = len(motors)
        self._reported_parts = [self._index[p.name] for p in body.reported_parts]
        self.obs_names = [f"{p.name}.{k}" for p in body.reported_parts
                          for k in ("angle", "angular_velocity", "vx", "vy", "contact")]
        self.obs_names += [f"{h.name}.{k}" for h in body.reported_hinges for k in ("angle", "speed")]
        self.obs_names += [f"lidar{i}" for i in range(LIDAR_RAYS)]
        self._lidar_at = len(self.obs_names) - LIDAR_RAYS
        self._obs = np.zeros(self._n_obs, np.float32)
        self._grid = None
        if self._grid_obs or self.render_grid:
            self._grid = self.grid_layout
        self._tokens = tokens

    # -- episode ---------------------------------------------------------------------------------------

    def _destroy(self) -> None:
        if not self.terrain:
            return
        self.world.contactListener = None
        for t in self.terrain:
            self.world.DestroyBody(t)
        self.terrain = []
        for p in self.parts:
            self.world.DestroyBody(p)
        self.parts, self.joints, self.hull = [], [], None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if options and "body" in options:
            self._set_body(load_body(options["body"]))
        super(BipedalWalker, self).reset(seed=seed)
        self._destroy()
        self.world = b2World()  # a fresh world: a reused one carries contact state into the next episode
        self._contacts = _Contacts([not p.can_touch_ground for p in self.body.parts])
        self.world.contactListener_bug_workaround = self._contacts
        self.world.contactListener = self._contacts
        self.game_over = False
        self.prev_shaping = None
        self.scroll = 0.0
        self.lidar_render = 0

        self._generate_terrain(self.hardcore)
        self._generate_clouds()
        self._build()
        self.drawlist = self.terrain + sorted(self.parts, key=lambda b: (b is self.hull, -b.depth))
        self.lidar = [_Ray() for _ in range(LIDAR_RAYS)]
        if self.render_mode == "human":
            self.render()
        deferred, self.lidar_deferred = self.lidar_deferred, False  # the first observation is whole
        try:
            obs = self.step(np.zeros(self._n_act, np.float32))[0]
        finally:
            self.lidar_deferred = deferred
        return obs, {"body": self.body.name}

    def _build(self) -> None:
        body = self.body
        for p, fixtures in zip(body.parts, self._fixture_defs):
            b = self.world.CreateDynamicBody(position=(p.position[0] / SCALE, p.position[1] / SCALE),
                                             angle=p.angle, fixtures=fixtures)
            b.color1, b.color2, b.depth = _color(p.color1), _color(p.color2), p.depth
            self.parts.append(b)
            if p.name == "Hull":
                self.hull = b
                s = p.initial_force_scale
                b.ApplyForceToCenter((self.np_random.uniform(-s, s), 0), True)
        by_name = dict(zip(self._index, self.parts))
        for h in body.hinges:  # pybox2d sets referenceAngle = angle_B - angle_A from the bodies, as v3 relies on
            self.joints.append(self.world.CreateJoint(revoluteJointDef(
                bodyA=by_name[h.body_a], bodyB=by_name[h.body_b],
                localAnchorA=(h.anchor_a[0] / SCALE, h.anchor_a[1] / SCALE),
                localAnchorB=(h.anchor_b[0] / SCALE, h.anchor_b[1] / SCALE),
                enableMotor=h.enable_motor, enableLimit=h.enable_limit,
                maxMotorTorque=h.max_motor_torque, motorSpeed=h.motor_speed,
                lowerAngle=h.lower_angle, upperAngle=h.upper_angle)))
        for w in body.welds:
            self.world.CreateJoint(weldJointDef(
                bodyA=by_name[w.body_a], bodyB=by_name[w.body_b],
                localAnchorA=(w.anchor_a[0] / SCALE, w.anchor_a[1] / SCALE),
                localAnchorB=(w.anchor_b[0] / SCALE, w.anchor_b[1] / SCALE),
                referenceAngle=w.reference_angle, frequencyHz=w.frequency_hz, dampingRatio=w.damping_ratio))
        self._motor_joints = [j for j, h in zip(self.joints, body.hinges) if h.enable_motor]
        self._reported_joints = [(j, h.speed) for j, h in zip(self.joints, body.hinges) if h.report_state]
        self._reported_bodies = [self.parts[i] for i in self._reported_parts]
        self._grid_parts = None if self._grid is None else [self.parts[i] for i in self._grid.angle_parts]

    def step(self, action: np.ndarray):
        assert self.hull is not None, "call reset() before step()"
        # Plain floats beat numpy for a few motors. A float32 action times v3's torque (80) is exact in
        # float64, so Box2D's float32 receives exactly what v3's float32 arithmetic gives.
        values = np.asarray(action, dtype=np.float64).reshape(-1).tolist()
        if len(values) < self._n_act:
            raise ValueError(f"action has {len(values)} entries; body '{self.body.name}' has {self._n_act} motors")
        cost = 0.0
        for joint, speed, torque, x in zip(self._motor_joints, self._motor_speed, self._motor_torque, values):
            joint.motorSpeed = speed if x > 0 else -speed if x < 0 else 0.0
            magnitude = min(-x if x < 0 else x, 1.0)
            joint.maxMotorTorque = torque * magnitude
            cost += 0.00035 * torque * magnitude

        self.world.Step(1.0 / FPS, 6 * 30, 2 * 30)

        hull = self.hull
        x, y = hull.position
        self._lidar_points, self.lidar_origin = None, None
        if not (math.isfinite(x) and math.isfinite(y)):
            self._obs[:] = 0.0
            for ray in self.lidar:  # not cast: no hits
                ray.fraction = 1.0
            obs = self._grid_observation(None) if self._grid_obs else self._observation()
            return obs, -100.0, True, False, {"physics_diverged": True}
        state: list[float] = []
        contacts = self._contacts.count
        for i, b in zip(self._reported_parts, self._reported_bodies):
            vx, vy = b.linearVelocity
            state += (b.angle, 2.0 * b.angularVelocity / FPS, vx * _VX, vy * _VY, 1.0 if contacts[i] else 0.0)
        for j, speed in self._reported_joints:
            state += (j.angle, j.speed / speed)
        if self.lidar_deferred:
            self.lidar_origin = (x, y)
            state += _NO_HITS  # until the LidarBatch casts
        else:
            for ray, dx, dy in zip(self.lidar, _RAY_DX, _RAY_DY):
                ray.fraction = 1.0
                ray.p1 = (x, y)
                ray.p2 = (x + dx, y - dy)
                self.world.RayCast(ray, ray.p1, ray.p2)
                state.append(ray.fraction)
        obs = self._obs
        obs[: len(state)] = state

        self.scroll = x - VIEWPORT_W / SCALE / 5
        shaping = 130 * x / SCALE - 5.0 * abs(hull.angle)
        reward = 0.0 if self.prev_shaping is None else shaping - self.prev_shaping
        self.prev_shaping = shaping
        reward -= cost

        terminated = False
        if self._contacts.fell or x < 0:
            reward = -100
            terminated = True
        if x > FINISH_X:
            terminated = True
        if self.render_mode == "human":
            self.render()
        if self._grid_obs:
            return self._grid_observation(obs), reward, terminated, False, {}
        if self._tokens is not None:
            return self._observation(), reward, terminated, False, {}
        return obs.copy(), reward, terminated, False, {}

    def _observation(self) -> np.ndarray | dict[str, np.ndarray]:
        """The flat observation, or in obs_mode "tokens" its limb tokens."""
        if self._tokens is not None:
            return self._tokens.encode(self._obs, self._n_tokens)
        return self._obs.copy()

    # -- grids -----------------------------------------------------------------------------------------

    @property
    def grid_layout(self) -> BodyGrid:
        """The current body's static grid maps (`bodies.grid_layout.BodyGrid`), built once per body, grid
        spec and motor padding, and shared by the envs of this thread (a sampler's envs draw their bodies
        from one list)."""
        if self._grid is None or self._grid.body is not self.body:
            key = (id(self.body), self.grid_spec, self.action_space.shape[0], threading.get_ident())
            entry = _LAYOUTS.get(key)
            if entry is None or entry[0] is not self.body:
                if len(_LAYOUTS) >= _MAX_LAYOUTS:
                    _LAYOUTS.pop(next(iter(_LAYOUTS)))
                entry = _LAYOUTS[key] = (self.body, BodyGrid(self.body, self.grid_spec,
                                                             max_motors=self.action_space.shape[0]))
            self._grid = entry[1]
        return self._grid

    @property
    def grid_parts(self) -> list[Any]:
        """The Box2D bodies the grid reads this episode (the parts at `grid_layout.angle_parts`)."""
        layout = self.grid_layout
        if self._grid_parts is None:
            if not self.parts:
                raise RuntimeError("call reset() before reading the grid")
            self._grid_parts = [self.parts[i] for i in layout.angle_parts]
        return self._grid_parts

    def grid_rotations(self) -> list[float]:
        """What the grid encoder reads of the current state (`BodyGrid.read_rotations`): all that
        `bodies.grid_batch.GridBatch` needs of an env in obs_mode "flat" to encode its grid elsewhere."""
        return self.grid_layout.read_rotations(self.grid_parts)

    def lidar_points(self) -> np.ndarray:
        """(10, 2) float64: each lidar ray's hit point in metres from the Hull's origin (its end point minus
        its start, the Hull's position), NaN for a ray that hit nothing within range (fraction 1): what the
        grid's lidar channel shows (`GridSpec.lidar`)."""
        if self._lidar_points is not None:
            return self._lidar_points.copy()
        out = np.full((LIDAR_RAYS, 2), np.nan)
        for k, ray in enumerate(self.lidar):
            if ray.fraction < 1.0:
                (x1, y1), (x2, y2) = ray.p1, ray.p2
                out[k] = (x2 - x1, y2 - y1)
        return out

    def set_lidar(self, fraction: np.ndarray, points: np.ndarray) -> slice:
        """The rays of the last (deferred) step as a `bodies.lidar.LidarBatch` cast them: `fraction` (10,) into
        the observation's lidar entries, `points` (10, 2) what `lidar_points` returns; gives the entries' slice
        of the flat observation."""
        at = slice(self._lidar_at, self._lidar_at + LIDAR_RAYS)
        self._obs[at] = fraction
        self._lidar_points, self.lidar_origin = points, None
        return at

    def encode_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """The body grid and motor cells of the current state (after reset or step; see bodies.grid)."""
        layout = self.grid_layout
        rotations = self.grid_rotations()
        rotations.append(1.0)
        lidar = self.lidar_points() if self.grid_spec.lidar else None
        return layout.encode_rotations(np.array(rotations), self._obs, lidar)

    def grid_observation(self, mode: str | None = None) -> dict[str, np.ndarray]:
        """The observation obs_mode `mode` ("grid" or "flat+grid"; default this env's) gives of the current
        state, whatever this env's obs_mode."""
        grid, motors = self.encode_grid()
        return self._grid_dict(self.obs_mode if mode is None else mode, grid, motors)

    def _grid_observation(self, obs: np.ndarray | None) -> dict[str, np.ndarray]:
        """The grid modes' observation from the flat one (None after a physics blow-up: all zero)."""
        if obs is not None:
            return self.grid_observation()
        grid = np.zeros(self.grid_spec.shape, np.float32)
        return self._grid_dict(self.obs_mode, grid, np.zeros((self.action_space.shape[0], 3), np.int64))

    def _grid_dict(self, mode: str, grid: np.ndarray, motors: np.ndarray) -> dict[str, np.ndarray]:
        if mode == "flat+grid":
            return {"flat": self._obs.copy(), "body_grid": grid}
        n = self.body.obs_size
        return {"body_grid": grid, "motor_cells": motors, "motor_mask": self.grid_layout.motor_mask.copy(),
                "lidar": self._obs[n - LIDAR_RAYS:n].copy()}

    def render(self):
        """v3's frame; with `render_grid` (rgb_array) the grid overlay and its legend, the view shifted right
        so that the grid's rear half shows (v3 keeps the Hull 4 m from the frame's left edge, less than half
        the paper grid's 10.88 m): `grid_centre_px` then holds the Hull's origin in the frame's pixels."""
        if not (self.render_grid and self.render_mode == "rgb_array" and self.hull is not None):
            return super().render()
        from jsonwalker.bodies.grid_drawing import draw_legend, overlay_grid

        x, y = self.hull.position
        need = self.grid_spec.width * self.grid_spec.cell / 2 + GRID_MARGIN_PX / SCALE  # metres left of the Hull
        scroll = self.scroll
        view = max(0.0, scroll)  # v3's frame: the last VIEWPORT_W columns of a surface `view` metres wider
        self.scroll = view - min(view, max(0.0, need - (x - view)))  # as far left as the world's start allows
        try:
            frame = super().render()
            left = int(VIEWPORT_W + self.scroll * SCALE) - VIEWPORT_W
        finally:
            self.scroll = scroll
        pad = min(VIEWPORT_W, max(0, math.ceil(need * SCALE - (x * SCALE - left))))
        if pad:  # near the world's start: the frame's left edge column continued leftwards
            frame = np.pad(frame, ((0, 0), (pad, 0), (0, 0)), mode="edge")[:, :VIEWPORT_W]
            left -= pad
        self.grid_centre_px = (x * SCALE - left, VIEWPORT_H - y * SCALE)
        grid, motors = self.encode_grid()
        frame = overlay_grid(frame, self.grid_spec, grid, motors[: self._grid.n_motors], self.grid_centre_px)
        return draw_legend(frame)
