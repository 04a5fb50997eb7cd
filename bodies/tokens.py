"""Limb tokens: a body as a set of vectors, one per part, for attention policies (obs_mode "tokens").

    layout = BodyTokens(load_body("dog"), max_motors=8)   # once per body
    obs = layout.encode(flat_obs)                        # one env's token observation
    tok = TokenObservations(walkers, width=tokens_bound(bodies))   # many envs (obs_mode "flat"), batched
    obs = tok.observe(flat)                              # flat (N, D): every env's flat observation
    # or, with the environment doing it: JSONWalker(body="dog", obs_mode="tokens", max_tokens=8)

What the body grid says by place (where each sensor sits on the body, which depth group) a token says by
its features. The body is the joint tree grown from the Hull, breadth first, parts and joints in name order
(as `bodies.grid_layout` grows it, so the tokens are the same whatever the key order of the file):

- the **hull token** ("hull", HULL_FEATURES = 18): the Hull's 5 readings (angle, angular velocity, vx, vy,
  contact; zero when it reports none), the 10 lidar fractions, then 3 static entries: reported (1/0) and
  the Hull's size (width, height of its fixtures' bounding box, metres);
- one **limb token** per other part ("tokens", K x TOKEN_FEATURES = 22), in tree order: the part together
  with the joint that attaches it to its parent in the tree (a limb and the hinge that moves it, as
  MetaMorph's limb tokens). Entries 0-6 are readings: the part's 5 (zero when not reported), then its
  joint's angle and normalised speed (zero for a weld or an unreported hinge); entries 7-21 are static:
  part reported, joint reported, joint actuated, joint is a hinge, has a part (1/0), the part's rest origin
  (dx, dy, metres from the Hull's origin, as the file places it), the joint's anchor at rest (dx, dy: where
  the grid puts a motor), the part's size (width, height), depth, the hinge's limits (lower, upper; 0 without
  a limit) and the part's rest angle.
- a hinge that closes a loop of the tree (both its parts already reached) gets a token of its own, after
  the limb tokens: its readings and static entries with "has a part" 0, so every motor has a token.
- a part with nothing to read or drive (it reports no state, and its joint is neither reported nor actuated:
  the passive hull segments of the randomized bodies) has no token. Like the grid and the flat observation,
  which show only what is reported, the tokens carry no part that has no readings; and a paper-bipedal body,
  1 to 12 hull segments, is always 4 limb tokens (plus the hull's), not up to 15.

The readings are the flat observation's own numbers (the same scalings; `obs_names`), gathered by an index
map computed once per body (`source`); the static entries never change while the body moves. "motor_tokens"
(M,) gives each motor's token (action order; rows past the body's motors 0, cleared in "motor_mask" (M,)),
and "token_mask" (K,) the real tokens: bodies of different sizes share a batch padded to K tokens (padding
is all zero). Per step the batch costs one gather and one concatenation (`TokenObservations.observe`).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np

from jsonwalker.bodies.body import Body, Part
from jsonwalker.bodies.grid import LIDAR_RAYS, SCALE

TOKEN_READINGS = 7                    # part angle, angular velocity, vx, vy, contact; joint angle, speed
TOKEN_STATIC = 15
TOKEN_FEATURES = TOKEN_READINGS + TOKEN_STATIC
HULL_READINGS = 5 + LIDAR_RAYS
HULL_FEATURES = HULL_READINGS + 3
TOKEN_KEYS = ("hull", "tokens", "token_mask", "motor_tokens", "motor_mask")


def part_size(body: Body, part: Part) -> tuple[float, float]:
    """Width and height (metres) of the bounding box of a part's fixtures, in the part's own frame."""
    xs, ys = [], []
    for name in part.fixtures:
        f = body.fixtures[name]
        if f.shape == "circle":
            xs += [-f.radius, f.radius]
            ys += [-f.radius, f.radius]
        else:
            xs += [v[0] for v in f.vertices]
            ys += [v[1] for v in f.vertices]
    return (max(xs) - min(xs)) / SCALE, (max(ys) - min(ys)) / SCALE


def _rotate(angle: float, v: tuple[float, float]) -> tuple[float, float]:
    c, s = math.cos(angle), math.sin(angle)
    return c * v[0] - s * v[1], s * v[0] + c * v[1]


class BodyTokens:
    """The static token layout of one body: which flat entries feed which token, the static features, the
    motors' tokens. `max_motors` pads the motor maps (the env's action size)."""

    def __init__(self, body: Body, max_motors: int | None = None):
        self.body = body
        motors = body.motors
        self.max_motors = len(motors) if max_motors is None else int(max_motors)
        if self.max_motors < len(motors):
            raise ValueError(f"body '{body.name}' has {len(motors)} motors; max_motors={max_motors} is too few")
        parts = {p.name: p for p in body.parts}
        reported = {p.name: k for k, p in enumerate(body.reported_parts)}
        n_body = 5 * len(body.reported_parts)
        hinge_at = {h.name: n_body + 2 * k for k, h in enumerate(body.reported_hinges)}
        self.obs_size = body.obs_size
        zero = body.obs_size  # the index of the zero appended to the flat observation
        hull = parts["Hull"]

        # The joint tree from the Hull, breadth first, joints and parts in name order (bodies.grid_layout's).
        joints = sorted([*body.hinges, *body.welds], key=lambda j: j.name)
        origin: dict[str, tuple[float, float]] = {"Hull": (0.0, 0.0)}
        limbs: list[tuple[str, Any, tuple[float, float]]] = []  # (part, its joint, the joint's anchor at rest)
        used, level = set(), ["Hull"]
        while level:
            nxt = []
            for name in level:
                for j in joints:
                    for here, there, l_here in ((j.body_a, j.body_b, j.anchor_a), (j.body_b, j.body_a, j.anchor_b)):
                        if here == name and there not in origin and j.name not in used:
                            used.add(j.name)
                            p = parts[here]
                            dx, dy = _rotate(p.angle, (l_here[0] / SCALE, l_here[1] / SCALE))
                            anchor = (origin[here][0] + dx, origin[here][1] + dy)
                            q = parts[there]
                            origin[there] = ((q.position[0] - hull.position[0]) / SCALE,
                                             (q.position[1] - hull.position[1]) / SCALE)
                            limbs.append((there, j, anchor))
                            nxt.append(there)
            level = sorted(nxt)
        loops = [h for h in sorted(body.hinges, key=lambda h: h.name)
                 if h.name not in used and (h.enable_motor or h.name in hinge_at)]

        source, static, token_of = [], [], {}
        for name, j, anchor in limbs:
            if name not in reported and j.name not in hinge_at and not getattr(j, "enable_motor", False):
                continue  # nothing to read and nothing to drive (a passive hull segment): no token
            p = parts[name]
            src = [5 * reported[name] + c for c in range(5)] if name in reported else [zero] * 5
            static.append(self._static(body, p, j, anchor, name in reported))
            source.append(src + self._joint_source(j, hinge_at, zero))
            token_of[j.name] = len(source) - 1
        for h in loops:
            p = parts[h.body_a]
            dx, dy = _rotate(p.angle, (h.anchor_a[0] / SCALE, h.anchor_a[1] / SCALE))
            anchor = (origin[h.body_a][0] + dx, origin[h.body_a][1] + dy)
            static.append(self._static(body, None, h, anchor, False))
            source.append([zero] * 5 + self._joint_source(h, hinge_at, zero))
            token_of[h.name] = len(source) - 1
        self.n_tokens = len(source)
        self.source = np.array(source, np.intp).reshape(-1, TOKEN_READINGS)
        self.static = np.array(static, np.float32).reshape(-1, TOKEN_STATIC)
        hull_src = [5 * reported["Hull"] + c for c in range(5)] if "Hull" in reported else [zero] * 5
        self.hull_source = np.array(hull_src + list(range(body.obs_size - LIDAR_RAYS, body.obs_size)), np.intp)
        self.hull_static = np.array(["Hull" in reported, *part_size(body, hull)], np.float32)
        self.motor_tokens = np.zeros(self.max_motors, np.int16)
        self.motor_tokens[: len(motors)] = [token_of[m.name] for m in motors]
        self.motor_mask = (np.arange(self.max_motors) < len(motors)).astype(np.int8)

    @staticmethod
    def _joint_source(j: Any, hinge_at: dict[str, int], zero: int) -> list[int]:
        at = hinge_at.get(j.name)
        return [at, at + 1] if at is not None else [zero, zero]

    @staticmethod
    def _static(body: Body, p: Part | None, j: Any, anchor: tuple[float, float], reported: bool) -> list[float]:
        hinge = hasattr(j, "enable_motor")
        hull = body.hull
        at = ((p.position[0] - hull.position[0]) / SCALE, (p.position[1] - hull.position[1]) / SCALE) if p else anchor
        size = part_size(body, p) if p else (0.0, 0.0)
        limits = (j.lower_angle, j.upper_angle) if hinge and j.enable_limit else (0.0, 0.0)
        depth = p.depth if p else j.depth
        return [float(reported), float(hinge and j.report_state), float(hinge and j.enable_motor), float(hinge),
                float(p is not None), *at, *anchor, *size, float(depth), *limits, p.angle if p else 0.0]

    def encode(self, flat: np.ndarray, width: int | None = None) -> dict[str, np.ndarray]:
        """One env's token observation from its flat observation (D,), padded to `width` tokens."""
        k = self.n_tokens if width is None else int(width)
        ext = np.append(np.asarray(flat, np.float32)[: self.obs_size], np.float32(0.0))
        tokens = np.zeros((k, TOKEN_FEATURES), np.float32)
        tokens[: self.n_tokens, :TOKEN_READINGS] = ext[self.source]
        tokens[: self.n_tokens, TOKEN_READINGS:] = self.static
        return {"hull": np.concatenate([ext[self.hull_source], self.hull_static]),
                "tokens": tokens, "token_mask": (np.arange(k) < self.n_tokens).astype(np.int8),
                "motor_tokens": self.motor_tokens.copy(), "motor_mask": self.motor_mask.copy()}


def token_spaces(n_tokens: int, max_motors: int) -> dict[str, Any]:
    """The gymnasium spaces of a token observation (`BodyTokens.encode`) of `n_tokens` tokens."""
    from gymnasium import spaces

    return {"hull": spaces.Box(-np.inf, np.inf, (HULL_FEATURES,), np.float32),
            "tokens": spaces.Box(-np.inf, np.inf, (n_tokens, TOKEN_FEATURES), np.float32),
            "token_mask": spaces.Box(0, 1, (n_tokens,), np.int8),
            "motor_tokens": spaces.Box(0, max(n_tokens - 1, 0), (max_motors,), np.int16),
            "motor_mask": spaces.Box(0, 1, (max_motors,), np.int8)}


def tokens_bound(bodies: Sequence[Body]) -> int:
    """The most tokens any of `bodies` has (hull excluded): a fixed token width for a batch of them."""
    return max(BodyTokens(b).n_tokens for b in bodies)


class TokenObservations:
    """The token observations of `walkers` (JSONWalkers in obs_mode "flat"), padded to `width` tokens, in one
    gather per step; a new body in a slot (a reset) is noticed by `observe` itself."""

    def __init__(self, walkers: Sequence[Any], width: int):
        self.walkers = list(walkers)
        n = len(self.walkers)
        first = self.walkers[0]
        self.obs_size, self.max_motors = first.observation_space.shape[0], first.action_space.shape[0]
        self.width = width
        self._bodies: list[Body | None] = [None] * n
        self._layouts: dict[int, BodyTokens] = {}
        self._source = np.full((n, width, TOKEN_READINGS), self.obs_size, np.intp)   # into flat + a zero
        self._static = np.zeros((n, width, TOKEN_STATIC), np.float32)
        self._hull_source = np.full((n, HULL_READINGS), self.obs_size, np.intp)
        self._hull_static = np.zeros((n, 3), np.float32)
        self._token_mask = np.zeros((n, width), np.int8)
        self._motor_tokens = np.zeros((n, self.max_motors), np.int16)
        self._motor_mask = np.zeros((n, self.max_motors), np.int8)

    def layout(self, body: Body) -> BodyTokens:
        lay = self._layouts.get(id(body))
        if lay is None or lay.body is not body:
            lay = self._layouts[id(body)] = BodyTokens(body, self.max_motors)
            if lay.n_tokens > self.width:
                raise ValueError(f"body '{body.name}' has {lay.n_tokens} tokens, more than width={self.width}")
        return lay

    def _track(self, i: int) -> None:
        body = self.walkers[i].body
        lay = self.layout(body)
        k = lay.n_tokens
        self._source[i] = self.obs_size
        self._source[i, :k] = np.where(lay.source == lay.obs_size, self.obs_size, lay.source)
        self._static[i] = 0.0
        self._static[i, :k] = lay.static
        self._hull_source[i] = np.where(lay.hull_source == lay.obs_size, self.obs_size, lay.hull_source)
        self._hull_static[i] = lay.hull_static
        self._token_mask[i] = np.arange(self.width) < k
        self._motor_tokens[i], self._motor_mask[i] = lay.motor_tokens, lay.motor_mask
        self._bodies[i] = body

    def observe(self, flat: np.ndarray) -> dict[str, np.ndarray]:
        """Every env's token observation (the keys of `BodyTokens.encode`, batched); `flat` (N, D)."""
        for i, w in enumerate(self.walkers):
            if w.body is not self._bodies[i]:
                self._track(i)
        n = len(self.walkers)
        ext = np.concatenate([np.asarray(flat, np.float32), np.zeros((n, 1), np.float32)], 1)
        rows = np.arange(n)[:, None]
        readings = ext[rows[:, :, None], self._source]                        # N x K x 7
        return {"hull": np.concatenate([ext[rows, self._hull_source], self._hull_static], 1),
                "tokens": np.concatenate([readings, self._static], 2),
                "token_mask": self._token_mask.copy(), "motor_tokens": self._motor_tokens.copy(),
                "motor_mask": self._motor_mask.copy()}

    def observe_one(self, i: int, flat: np.ndarray) -> dict[str, np.ndarray]:
        """Env i's token observation of flat observation `flat` (D,) with its current body (e.g. an episode's
        final state, before the reset that may change the slot's body)."""
        return self.layout(self.walkers[i].body).encode(flat, self.width)
