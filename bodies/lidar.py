"""The lidar of many JSONWalkers in one numpy pass, bit for bit what Box2D's ray casts give.

    lidar = LidarBatch(envs)                 # envs in obs_mode "flat" (wrapped or not)
    results = lidar.step(envs, actions)      # [(obs, reward, terminated, truncated, info), ...]

A walker's ten lidar rays are a third of its step's time when Box2D casts them (`world.RayCast` with a
Python callback per hit, ten times a step). On v3's normal terrain a ray can only hit the terrain's edges,
a polyline over x, so all rays of all envs are intersected with the edges near each Hull at once, with
Box2D's own float32 arithmetic in Box2D's order (`b2EdgeShape::RayCast`, and the hit point as `b2World`
reports it): the fractions and hit points are Box2D's bit for bit where its build does not fuse multiply-adds
(x86-64; `tests/test_lidar.py` checks it over many bodies, terrains and steps). Each ray's hit is the
nearest of its candidate edges, as Box2D's callback clipping the ray to each hit leaves it.

The batch holds the envs it can cast for (flat observation, normal terrain, no render mode: there the
lidar only feeds the observation); others cast their own rays in `step` as before. While held, an env's
`step` leaves its observation's lidar entries at 1 (no hit) and `step` here fills them, in the env's own
buffer and in the returned observation: step held envs through the batch (`release` gives them back).
`JSONWalker.lidar_points()` (the grid's lidar channel) reads the batch's hit points. Resets cast their
own rays (one step per episode).
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
from gymnasium.envs.box2d.bipedal_walker import TERRAIN_LENGTH, TERRAIN_STEP

from jsonwalker.bodies.walker import _RAY_DX, _RAY_DY, JSONWalker

_F = np.float32
_EDGES = TERRAIN_LENGTH - 1
_WINDOW = 15  # edges from the one left of the Hull's: the longest ray spans 5.2 m, 11.2 edges, of x
_DX, _DY = np.array(_RAY_DX), np.array(_RAY_DY)
_ONE, _INF = _F(1.0), _F(np.inf)


def terrain_edges(walker: JSONWalker) -> np.ndarray:
    """(7, edges) float32 of the walker's terrain edges as Box2D stores and tests them: first vertex x, y,
    edge vector x, y, unit normal x, y (`b2EdgeShape::RayCast`'s, normalised as `b2Vec2::Normalize`) and
    the squared length."""
    tx = np.asarray(walker.terrain_x, np.float64).astype(_F)
    ty = np.asarray(walker.terrain_y, np.float64).astype(_F)
    v1x, v1y = tx[:-1], ty[:-1]
    ex, ey = tx[1:] - v1x, ty[1:] - v1y
    rr = ex * ex + ey * ey
    inv = _ONE / np.sqrt(rr)
    return np.stack([v1x, v1y, ex, ey, ey * inv, -ex * inv, rr])


def cast(edges: np.ndarray, origins: np.ndarray, rows: np.ndarray | None = None
         ) -> tuple[np.ndarray, np.ndarray]:
    """The lidar of E walkers: `edges` (7, N, edges) from `terrain_edges`, `origins` (E, 2) float64 the
    Hulls' positions, `rows` (E,) each walker's row of `edges` (default: the first E). Returns the fractions
    (E, 10) float32 (1 where a ray hits nothing) and the hit points relative to the origins (E, 10, 2)
    float64, NaN where a ray hits nothing (`JSONWalker.lidar_points`)."""
    x, y = origins[:, 0], origins[:, 1]
    p1x, p1y = x.astype(_F)[:, None], y.astype(_F)[:, None]
    p2x, p2y = (x[:, None] + _DX).astype(_F), (y[:, None] - _DY).astype(_F)  # as pybox2d rounds the ends
    dx, dy = p2x - p1x, p2y - p1y
    first = np.floor(x / TERRAIN_STEP).astype(np.intp) - 1
    n = edges.shape[2]
    rows = np.arange(len(x)) if rows is None else rows
    near = np.clip(first + np.arange(_WINDOW)[:, None], 0, n - 1) + rows * n  # (window, E)
    v1x, v1y, ex, ey, nx, ny, rr = edges.reshape(7, -1)[:, near][..., None]  # each (window, E, 1)
    ax, ay = v1x - p1x, v1y - p1y
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (nx * ax + ny * ay) / (nx * dx + ny * dy)  # (window, E, 10); a parallel ray: inf or NaN
        s = ((p1x + t * dx - v1x) * ex + (p1y + t * dy - v1y) * ey) / rr
        np.putmask(t, ~(t >= 0) | (s < 0) | (s > 1), _INF)
    t = t.min(0)
    hit = t <= 1
    fraction = np.where(hit, t, _ONE)
    px = (_ONE - fraction) * p1x + fraction * p2x
    py = (_ONE - fraction) * p1y + fraction * p2y
    points = np.stack([px - x[:, None], py - y[:, None]], -1)
    points[~hit] = np.nan
    return fraction, points


class LidarBatch:
    """Casts the lidar of the envs it holds together, after each of them stepped (see the module)."""

    def __init__(self, envs: Sequence[Any]):
        self.walkers: list[JSONWalker] = [e.unwrapped for e in envs]
        self.held = np.array([w.obs_mode == "flat" and not w.hardcore and w.render_mode is None
                              for w in self.walkers])
        for w, held in zip(self.walkers, self.held):
            w.lidar_deferred = bool(held)
        self._edges = np.zeros((7, len(self.walkers), _EDGES), _F)
        self._terrain: list[Any] = [None] * len(self.walkers)  # the terrain_x list each row was made from

    def step(self, envs: Sequence[Any], actions: Sequence[np.ndarray], live: Sequence[bool] | None = None
             ) -> list[tuple | None]:
        """`envs[i].step(actions[i])` for each env (those with `live[i]`; None for the others), then the
        lidar of those it holds cast at once into their observations."""
        out = [env.step(a) if live is None or live[i] else None for i, (env, a) in enumerate(zip(envs, actions))]
        pending = [i for i, w in enumerate(self.walkers) if w.lidar_origin is not None]
        if not pending:
            return out
        for i in pending:
            w = self.walkers[i]
            if w.terrain_x is not self._terrain[i]:
                self._edges[:, i] = terrain_edges(w)
                self._terrain[i] = w.terrain_x
        rows = np.asarray(pending)
        origins = np.array([self.walkers[i].lidar_origin for i in pending])
        fraction, points = cast(self._edges, origins, rows)
        for k, i in enumerate(pending):
            at = self.walkers[i].set_lidar(fraction[k], points[k])
            if out[i] is not None:
                out[i][0][at] = fraction[k]
        return out

    def release(self) -> None:
        """Give the envs back to their own ray casts."""
        for w in self.walkers:
            w.lidar_deferred = False
