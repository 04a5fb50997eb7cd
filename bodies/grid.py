"""Body space and motor space: the grids that let one convolutional policy drive bodies of any shape.

    spec = GridSpec()                                  # 24 x 24 cells over 10.88 m, 2 depth groups: 20 channels
    layout = BodyGrid(load_body("dog"), spec)          # the body's static index maps (once per body)
    grid, motor_cells = layout.encode(layout.read(box2d_parts), flat_obs)   # every step
    # or, with the environment doing it: JSONWalker(body="dog", obs_mode="grid")

## Body space: layout and orientation

A body grid is a float32 array indexed `[channel, row, col]`, shape (C, H, W) = (20, 24, 24) by default,
laid out like an image: **col grows with world x** (to the right, the walking direction) and **row grows
downwards** (row 0 is the top, world y decreases with the row), so `imshow(grid[c])` shows the body upright.
The grid is centred on the Hull's origin and axis-aligned with the world (it does not turn with the hull).
Cells are square, `cell = extent / W` metres (10.88 / 24 = 0.4533 m). A point (dx, dy) metres away from the
Hull's origin lies in the cell

    col = floor(dx / cell + W / 2)        row = floor(H / 2 - dy / cell)

each **clamped** to [0, W-1] and [0, H-1]: a part beyond an edge is written into the edge cell (never wrapped
round to the far side, as negative indices did in the original code). Cell (row, col) thus covers
dx in [(col - W/2) cell, (col + 1 - W/2) cell) and dy in ((H/2 - row - 1) cell, (H/2 - row) cell]; the Hull's
origin, on the corner shared by the four central cells, belongs to cell (H/2, W/2), the one below-right of it.

## Channels

Two depth groups (a part's or joint's `Depth`, 0 front and 1 back; with `depths=1` everything is group 0,
and depths beyond the last group join it), ten channels each, at offset 10 * depth:

    0 angle  1 angular velocity  2 vx  3 vy  4 contact    body features, at the part's origin
    5 joint angle  6 joint speed                          joint features, at the joint's anchor on BodyA
    7 joint angle  8 joint speed                          the same joint features, at its anchor on BodyB
    9 occupancy                                           how many of the above points fall in the cell

The feature values are exactly those of the flat observation (the same scaling: `2*angvel/FPS`,
`0.3*vx*(VIEWPORT_W/SCALE)/FPS`, ..., `speed/Speed`), and only what the flat observation reports is written:
parts and joints with `ReportState` true. Positions are recomputed every step, since the body moves relative
to the Hull. The occupancy channel counts points: a reported part's origin counts 1 and a reported joint 2
(its anchors A and B), so a cell's occupancy is the number of sensor sites it holds (0 = empty).

**Several writers of one cell** (same channel, same cell: two parts of one depth group whose origins share a
cell, two joints' anchors, ...) are averaged: each channel holds the mean of its writers' values, and the
occupancy channel says how many points were combined (a lone writer's value is stored exactly; a mean is
taken in float64 and rounded to float32). The sum runs in the order of the writers' *names*, not the file's
key order, so the grid is bitwise the same whatever the key order of the body file.

## Motor space

A grid policy outputs an action grid of shape (Q, H', W') with Q = depths; motor i's action is read from the
cell of its position, in its depth's channel, and the value estimate is the mean of the value grid at the
motors' cells. A motor's position is the world position of its joint's anchor on BodyA.

The output grid's geometry is that of the convolutions between the two grids, `motor_layers` (kernel,
padding, stride) each; later 3x3 padding-1 stride-1 layers keep both size and cell centres, so only the
paper's first layer, (4, 1, 1), counts: 24 -> 24 + 2*1 - 4 + 1 = 23. Measure positions along a row in
input-cell units from the grid's left edge, `u = dx / cell + W / 2` (input cell i spans [i, i+1), centre
i + 1/2). Output cell j of a layer (k, p, s) sees input cells s*j - p ... s*j - p + k - 1, so its receptive
field is centred at `u = s*j - p + k/2`; for (4, 1, 1) that is **u = j + 1**: the 23 output cells are centred
on the 23 boundaries between neighbouring input cells (output 0 on the boundary between input cells 0 and 1,
output 11 on the grid's centre line, output 22 between input cells 22 and 23). A stack of layers composes to
`u = S*j + O`. A motor at u goes to the output cell with the nearest centre, computed from u itself (not
from its input cell, which would be off by half a cell):

    j = floor((u - O) / S + 1/2),  clamped to [0, W'-1]          (default: j = floor(u - 1/2))

and rows the same way with `v = H/2 - dy / cell`. A motor exactly between two centres (on an input cell's
centre line) goes to the larger index. `BodyGrid.encode` returns `motor_cells`, (max_motors, 3) int64 rows
of (depth, row, col), padded with zeros beyond the body's motors, and `BodyGrid.motor_mask` says which rows
are real; the model gathers `out[depth, row, col]` (learner.grids does it in torch).

## Compact transport

A dense grid is 46 KB, of which a few dozen cells are non-zero. `to_sparse(grids)` keeps, per grid, the flat
positions (int16 while C*H*W < 32768) and values of the non-zero entries, padded to a common width, with a
count; `densify` restores the dense array bit for bit. "Zero" means all bits zero (+0.0): such entries are not
stored, while -0.0 and NaN are, so the round trip is exact for any input.

## Speed

Everything static is computed once per body (`BodyGrid`). Per step, `read` takes one Box2D position and angle
per part it needs (joint anchors are computed from those rather than read from Box2D), and `encode` is a
fixed sequence of about a dozen numpy calls whatever the body, with no Python loop over parts or cells:
cell coordinates by one matrix product (they are affine in the parts' positions, cosines and sines), floor
and clamp by one table lookup, flat indices by a second product, then one scatter; the average is taken
only when some writers collide. `benchmarks/grid_speed.py` measures it against the env's own step.
"""

from __future__ import annotations

import math
from math import cos, sin
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np
from Box2D import _Box2D

from bodies.body import Body

SCALE = 30.0  # pixels per metre (BipedalWalker's), as in bodies.walker
_REACH = 1024  # cells (464 m by default): the floor-and-clamp table's half width; offsets are fenced to half that

CHANNELS = ("angle", "angular_velocity", "vx", "vy", "contact",
            "joint_angle_a", "joint_speed_a", "joint_angle_b", "joint_speed_b", "occupancy")
GROUP = len(CHANNELS)  # channels per depth group
BODY_CHANNELS = (0, 1, 2, 3, 4)
JOINT_A_CHANNELS = (5, 6)
JOINT_B_CHANNELS = (7, 8)
OCCUPANCY = 9


@dataclass(frozen=True)
class GridSpec:
    """Geometry of the body grid and of the motor (output) grid. Defaults: the paper's 24 x 24 x 20 -> 23 x 23 x 2.

    `extent` is the grid's width in metres (cells are square, so its height is `extent * height / width`);
    `depths` the number of depth groups; `motor_layers` the (kernel, padding, stride) of the convolutions
    that change the geometry between the body grid and the motor grid (size-preserving layers do not count).
    """

    width: int = 24
    height: int = 24
    extent: float = 10.88
    depths: int = 2
    motor_layers: tuple[tuple[int, int, int], ...] = ((4, 1, 1),)

    def __post_init__(self) -> None:
        object.__setattr__(self, "motor_layers", tuple(tuple(int(v) for v in layer) for layer in self.motor_layers))
        for name in ("width", "height", "depths"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"GridSpec.{name} must be a positive integer, not {v!r}")
        if not (isinstance(self.extent, (int, float)) and math.isfinite(self.extent) and self.extent > 0):
            raise ValueError(f"GridSpec.extent must be a positive number of metres, not {self.extent!r}")
        for layer in self.motor_layers:
            if len(layer) != 3 or layer[0] < 1 or layer[1] < 0 or layer[2] < 1:
                raise ValueError(f"GridSpec.motor_layers: {layer} is not (kernel >= 1, padding >= 0, stride >= 1)")
        if min(self.motor_size) < 1:
            raise ValueError(f"GridSpec.motor_layers {self.motor_layers} leave no output cells of a "
                             f"{self.height} x {self.width} grid")

    @classmethod
    def of(cls, spec: "GridSpec | Mapping[str, Any] | None") -> "GridSpec":
        """A spec from a GridSpec, a mapping of its fields (e.g. from a config file), or None (the defaults)."""
        if spec is None:
            return cls()
        if isinstance(spec, GridSpec):
            return spec
        if isinstance(spec, Mapping):
            unknown = set(spec) - set(cls.__dataclass_fields__)
            if unknown:
                raise ValueError(f"unknown grid option(s) {sorted(unknown)}; known: {list(cls.__dataclass_fields__)}")
            return cls(**spec)
        raise TypeError(f"grid spec must be a GridSpec, a mapping or None, not {type(spec).__name__}")

    @property
    def cell(self) -> float:
        """Cell size in metres."""
        return self.extent / self.width

    @property
    def channels(self) -> int:
        return GROUP * self.depths

    @property
    def shape(self) -> tuple[int, int, int]:
        """(C, H, W) of a body grid."""
        return (self.channels, self.height, self.width)

    @property
    def size(self) -> int:
        return self.channels * self.height * self.width

    @property
    def occupancy_channels(self) -> tuple[int, ...]:
        return tuple(GROUP * d + OCCUPANCY for d in range(self.depths))

    def channel_names(self) -> list[str]:
        return [f"d{d}.{c}" for d in range(self.depths) for c in CHANNELS]

    @property
    def motor_size(self) -> tuple[int, int]:
        """(H', W') of the motor grid."""
        h, w = self.height, self.width
        for k, p, s in self.motor_layers:
            h, w = (h + 2 * p - k) // s + 1, (w + 2 * p - k) // s + 1
        return (h, w)

    @property
    def motor_shape(self) -> tuple[int, int, int]:
        """(Q, H', W') of a motor grid: one channel per depth group."""
        return (self.depths, *self.motor_size)

    @property
    def motor_centre(self) -> tuple[float, float]:
        """(S, O): output cell j is centred at u = S*j + O input cells from the grid's left (or top) edge."""
        scale, offset = 1.0, 0.5  # identity layer stack: cell j centred at u = j + 1/2
        for k, p, s in self.motor_layers:
            offset += scale * (-p + (k - 1) / 2)
            scale *= s
        return (scale, offset)


# -- the reference formulas (vectorised; the encoder computes the same in one matrix product) ---------------


def cell_of(spec: GridSpec, dx: Any, dy: Any) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) of points (dx, dy) metres from the Hull's origin, clamped to the grid."""
    u = np.asarray(dx, np.float64) / spec.cell + spec.width / 2
    v = spec.height / 2 - np.asarray(dy, np.float64) / spec.cell
    col = np.clip(np.floor(u), 0, spec.width - 1).astype(np.intp)
    row = np.clip(np.floor(v), 0, spec.height - 1).astype(np.intp)
    return row, col


def motor_cell_of(spec: GridSpec, dx: Any, dy: Any) -> tuple[np.ndarray, np.ndarray]:
    """(row, col) in the motor grid of points (dx, dy) metres from the Hull's origin: the nearest centre."""
    scale, offset = spec.motor_centre
    h, w = spec.motor_size
    u = np.asarray(dx, np.float64) / spec.cell + spec.width / 2
    v = spec.height / 2 - np.asarray(dy, np.float64) / spec.cell
    col = np.clip(np.floor((u - offset) / scale + 0.5), 0, w - 1).astype(np.intp)
    row = np.clip(np.floor((v - offset) / scale + 0.5), 0, h - 1).astype(np.intp)
    return row, col


def motor_cell_centres(spec: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    """(dy of each output row's centre, dx of each output column's centre), metres from the Hull's origin."""
    scale, offset = spec.motor_centre
    h, w = spec.motor_size
    dx = ((scale * np.arange(w) + offset) - spec.width / 2) * spec.cell
    dy = (spec.height / 2 - (scale * np.arange(h) + offset)) * spec.cell
    return dy, dx


# -- one body's index maps -----------------------------------------------------------------------------------


class BodyGrid:
    """The static index maps of one body on one grid spec; `read` and `encode` run every step.

    Everything that does not change while the body moves is computed once, here: which Box2D parts to read
    (`pose_parts`, indices into the body's parts), where each sensor point sits on its part, which channel
    every value goes to and which entry of the flat observation it comes from. Per step, `read` takes each
    needed part's position and angle, and `encode` maps the poses to cell coordinates with one matrix product
    (they are affine in the parts' positions, cosines and sines), floors and clamps them by a table lookup,
    maps them to flat grid indices with a second product and scatters the values; only when two writers share
    a channel and cell does it take means (an `np.add.at` of value + 1j, real part over imaginary part).

    A BodyGrid keeps a scratch accumulator: use one per environment (not shared between threads).
    """

    def __init__(self, body: Body, spec: GridSpec | Mapping[str, Any] | None = None, max_motors: int | None = None):
        spec = GridSpec.of(spec)
        self.spec, self.body = spec, body
        motors = body.motors
        self.n_motors = n_m = len(motors)
        self.max_motors = n_m if max_motors is None else int(max_motors)
        if self.max_motors < n_m:
            raise ValueError(f"body '{body.name}' has {n_m} motors; max_motors={max_motors} is too few")

        index = {p.name: i for i, p in enumerate(body.parts)}
        reported, hinges = body.reported_parts, body.reported_hinges
        need = {index["Hull"]} | {index[p.name] for p in reported}
        need |= {index[n] for h in hinges for n in (h.body_a, h.body_b)} | {index[m.body_a] for m in motors}
        # Pose rows: the Hull, then the others in name order (not file order: the arithmetic is then the same
        # for any key order).
        self.pose_parts: tuple[int, ...] = tuple(sorted(need, key=lambda i: (i != index["Hull"], body.parts[i].name)))
        row = {part: r for r, part in enumerate(self.pose_parts)}
        n_rows = len(self.pose_parts)

        def group(depth: int) -> int:
            return min(depth, spec.depths - 1)

        # Sensor points: (pose row, local x, local y in metres, depth group, writer name, channels, sources).
        n_body = 5 * len(reported)
        self.n_features = nf = n_body + 2 * len(hinges)  # the flat observation's prefix the grid reads
        points = []
        for k, p in enumerate(reported):
            points.append((row[index[p.name]], 0.0, 0.0, group(p.depth), p.name, BODY_CHANNELS,
                           tuple(5 * k + c for c in range(5))))
        for k, h in enumerate(hinges):
            src = (n_body + 2 * k, n_body + 2 * k + 1)
            points.append((row[index[h.body_a]], h.anchor_a[0] / SCALE, h.anchor_a[1] / SCALE, group(h.depth),
                           h.name, JOINT_A_CHANNELS, src))
            points.append((row[index[h.body_b]], h.anchor_b[0] / SCALE, h.anchor_b[1] / SCALE, group(h.depth),
                           h.name, JOINT_B_CHANNELS, src))
        self.n_points = n = len(points)
        self.point_depth = np.array([pt[3] for pt in points], np.intp)
        self._point_rows = np.array([pt[0] for pt in points], np.intp)
        self._point_local = np.array([(pt[1], pt[2]) for pt in points], np.float64).reshape(-1, 2).T

        # The affine map from the pose vector q = [dx, dy, cos, sin per pose row..., 1] to coordinates t:
        # u of every point, v of every point, motor-grid row and then column of every motor, and 1.
        inv = 1.0 / spec.cell
        scale, offset = spec.motor_centre
        mh, mw = spec.motor_size
        affine = np.zeros((2 * n + 2 * n_m + 1, 4 * n_rows + 1))

        def put(i: int, r: int, lx: float, ly: float, axis: int, mul: float = 1.0, bias: float = 0.0) -> None:
            # u = (x / cell + W/2) * mul + bias, x = dx + cos lx - sin ly;
            # v = (H/2 - y / cell) * mul + bias, y = dy + sin lx + cos ly.
            k = inv * mul
            if axis == 0:
                affine[i, 4 * r: 4 * r + 4] = (k, 0.0, k * lx, -k * ly)
                affine[i, -1] = spec.width / 2 * mul + bias
            else:
                affine[i, 4 * r: 4 * r + 4] = (0.0, -k, -k * ly, -k * lx)
                affine[i, -1] = spec.height / 2 * mul + bias

        for i, (r, lx, ly, *_) in enumerate(points):
            put(i, r, lx, ly, 0)
            put(n + i, r, lx, ly, 1)
        for i, m in enumerate(motors):  # nearest output centre: j = floor((u - O) / S + 1/2)
            r, lx, ly = row[index[m.body_a]], m.anchor_a[0] / SCALE, m.anchor_a[1] / SCALE
            put(2 * n + i, r, lx, ly, 1, 1.0 / scale, 0.5 - offset / scale)
            put(2 * n + n_m + i, r, lx, ly, 0, 1.0 / scale, 0.5 - offset / scale)
        affine[-1, -1] = 1.0
        # Floor and clamp in one lookup: coordinate x in (-REACH, REACH) cells is shifted into its own segment
        # of a table holding clamp(floor(x), 0, top) for each upper bound `top` (W-1, H-1, H'-1, W'-1, and 1
        # for the constant row). Offsets are fenced to half the reach (`limit`); a NaN coordinate (a NaN
        # angle) indexes the table's first entry, 0.
        tops = [spec.width - 1] * n + [spec.height - 1] * n + [mh - 1] * n_m + [mw - 1] * n_m + [1]
        segments = sorted(set(tops))
        affine[:, -1] += [segments.index(top) * 2 * _REACH + _REACH for top in tops]
        self._affine = affine
        self.limit = _REACH / 2 * spec.cell  # metres: read() and poses() fence offsets to +-limit
        self._clamp = np.concatenate([np.clip(np.arange(-_REACH, _REACH), 0, top) for top in segments]).astype(float)

        # Writes: every feature in (channel, writer name) order, so that colliding writes are summed in name
        # order whatever the file's key order; each reads entry s of the flat observation.
        writes = []
        for i, (_, _, _, d, name, channels, sources) in enumerate(points):
            writes += [(GROUP * d + c, name, i, s) for c, s in zip(channels, sources)]
        writes.sort(key=lambda w: (w[0], w[1]))
        self._n_writes = kf = len(writes)
        self.max_entries = kf + n  # an upper bound on a grid's non-zero entries (features and occupancy)
        # The second matrix maps the floored coordinates to integers, rows: the flat index
        # channel*H*W + row*W + col of every feature write, of every point's occupancy entry, a key per point
        # that is equal for two points exactly when their feature writes collide (same kind, depth group and
        # cell), and (depth, row, col) of every motor slot (zeros beyond the body's motors).
        hw = spec.height * spec.width
        gather = np.zeros((kf + 2 * n + 3 * self.max_motors, len(affine)))

        def cell_row(r: int, i: int, base: float) -> None:
            gather[r, i], gather[r, n + i], gather[r, -1] = 1.0, spec.width, base

        for w, (channel, _, i, _) in enumerate(writes):
            cell_row(w, i, channel * hw)
        for i, pt in enumerate(points):
            cell_row(kf + i, i, (GROUP * pt[3] + OCCUPANCY) * hw)
            kind = (BODY_CHANNELS, JOINT_A_CHANNELS, JOINT_B_CHANNELS).index(pt[5])
            cell_row(kf + n + i, i, (kind * spec.depths + pt[3]) * hw)
        for i, m in enumerate(motors):
            r = kf + 2 * n + 3 * i
            gather[r, -1] = group(m.depth)
            gather[r + 1, 2 * n + i] = gather[r + 2, 2 * n + n_m + i] = 1.0
        self._gather = gather
        self._w_src = np.array([w[3] for w in writes], np.intp)
        self._acc = np.zeros(spec.size, complex)  # scratch for averaging; zero between calls
        self._ones = np.ones(n, np.float32)
        self._size, self._shape, self._motor_rows = spec.size, spec.shape, kf + 2 * n

        self.motor_depth = np.array([group(m.depth) for m in motors], np.int64)
        self.motor_mask = np.zeros(self.max_motors, np.int8)
        self.motor_mask[:n_m] = 1

    # -- per step ----------------------------------------------------------------------------------------

    def read(self, parts: Sequence[Any]) -> np.ndarray:
        """The pose vector of the Box2D bodies `parts` (the environment's parts at `pose_parts`, in that
        order, the Hull first): dx, dy (metres from the Hull's origin), cos and sin of the angle per part,
        then a 1. Offsets beyond `self.limit` metres (or NaN: a physics blow-up) are fenced to it."""
        hull = parts[0]
        p, a = _position(hull), _angle(hull)
        hx, hy = p.x, p.y
        lim = self.limit
        out = [0.0, 0.0, cos(a), sin(a)]
        for b in parts[1:]:
            p, a = _position(b), _angle(b)
            x, y = p.x - hx, p.y - hy
            if not (-lim < x < lim and -lim < y < lim):
                x, y = _fence(x, lim), _fence(y, lim)
            out += (x, y, cos(a), sin(a))
        out.append(1.0)
        return np.array(out)

    def encode(self, q: np.ndarray, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The body grid (C, H, W) float32 and the motor cells (max_motors, 3) int64 of one step.

        `q` is a pose vector (`read`, `poses`); `features` the flat observation, of which the first
        `n_features` entries are read (reported parts' 5 numbers, then reported joints' 2).
        """
        t = self._clamp.take(self._affine.dot(q).astype(np.int64), mode="clip")  # floored, clamped coordinates
        ints = self._gather.dot(t).astype(np.int64)
        kf, n = self._n_writes, self.n_points
        flat = ints[:kf]
        grid = np.zeros(self._size, np.float32)
        keys = ints[kf + n:kf + 2 * n].tolist()
        if len(set(keys)) == n:  # no two writers share a channel and cell: every value stands alone
            grid[flat] = features[self._w_src]
        else:  # average: sum value + 1j per write, then divide the real part by the imaginary part
            acc = self._acc
            np.add.at(acc, flat, features[self._w_src] + 1j)
            z = acc[flat]
            acc[flat] = 0.0
            grid[flat] = z.real / z.imag
        np.add.at(grid, ints[kf:kf + n], self._ones)  # occupancy
        return grid.reshape(self._shape), ints[self._motor_rows:].reshape(-1, 3)

    def poses(self, dx: Any, dy: Any, angle: Any) -> np.ndarray:
        """A pose vector from arrays over `pose_parts`: Hull-relative positions (metres, fenced to
        +-`limit`) and angles."""
        angle = np.asarray(angle, np.float64)
        dx, dy = (np.clip(np.nan_to_num(np.asarray(v, np.float64), nan=self.limit), -self.limit, self.limit)
                  for v in (dx, dy))
        rows = np.stack([dx, dy, np.cos(angle), np.sin(angle)], 1)
        return np.append(rows.reshape(-1), 1.0)

    def point_positions(self, q: np.ndarray) -> np.ndarray:
        """(n_points, 2) Hull-relative positions (metres) of the sensor points: the reported parts' origins,
        then anchor A and anchor B of each reported joint, in that order (for pictures and tests)."""
        rows = q[:-1].reshape(-1, 4)[self._point_rows]
        (lx, ly), c, s = self._point_local, rows[:, 2], rows[:, 3]
        return np.stack((rows[:, 0] + c * lx - s * ly, rows[:, 1] + s * lx + c * ly), axis=1)

    def motor_positions(self, q: np.ndarray) -> np.ndarray:
        """(n_motors, 2) Hull-relative positions (metres) of the motors (their joints' anchors on BodyA)."""
        index = {p.name: i for i, p in enumerate(self.body.parts)}
        rows = q[:-1].reshape(-1, 4)[[self.pose_parts.index(index[m.body_a]) for m in self.body.motors]]
        local = np.array([m.anchor_a for m in self.body.motors], np.float64).reshape(-1, 2) / SCALE
        c, s = rows[:, 2], rows[:, 3]
        return np.stack((rows[:, 0] + c * local[:, 0] - s * local[:, 1],
                         rows[:, 1] + s * local[:, 0] + c * local[:, 1]), axis=1)

    # -- at rest -----------------------------------------------------------------------------------------

    def rest_poses(self) -> np.ndarray:
        """The pose vector of the body as the file places it."""
        parts = [self.body.parts[i] for i in self.pose_parts]
        hx, hy = parts[0].position
        return self.poses([(p.position[0] - hx) / SCALE for p in parts], [(p.position[1] - hy) / SCALE for p in parts],
                          [p.angle for p in parts])

    def rest_features(self) -> np.ndarray:
        """The flat observation's body and joint features at rest: part angles as written; joint angles 0
        (they count from the rest pose: the env's hinges take angle_B - angle_A as reference angle);
        velocities and contacts zero."""
        out: list[float] = []
        for p in self.body.reported_parts:
            out += (p.angle, 0.0, 0.0, 0.0, 0.0)
        out += [0.0, 0.0] * len(self.body.reported_hinges)
        return np.array(out, np.float32)

    def rest(self) -> tuple[np.ndarray, np.ndarray]:
        """`encode` of the body at rest, as the file places it."""
        return self.encode(self.rest_poses(), self.rest_features())


def _fence(x: float, limit: float) -> float:
    return limit if x != x else max(-limit, min(limit, x))  # NaN (x != x) to the far edge


# Box2D's own accessors behind `body.position` and `body.angle`, without the property indirection (read()
# runs every step for every part).
_position = _Box2D.b2Body___GetPosition
_angle = _Box2D.b2Body___GetAngle


def grid_spaces(spec: GridSpec, max_motors: int | None = None, lidar: int = 10) -> dict[str, Any]:
    """The gymnasium spaces of a grid observation: `body_grid`, and with `max_motors` also `motor_cells`,
    `motor_mask` and `lidar` (as JSONWalker's obs_mode="grid" gives them)."""
    from gymnasium import spaces

    out: dict[str, Any] = {"body_grid": spaces.Box(-np.inf, np.inf, spec.shape, np.float32)}
    if max_motors is not None:
        q, h, w = spec.motor_shape
        high = np.tile(np.array([q - 1, h - 1, w - 1], np.int64), (max_motors, 1))
        out["motor_cells"] = spaces.Box(np.zeros_like(high), high, (max_motors, 3), np.int64)
        out["motor_mask"] = spaces.MultiBinary(max_motors)
        out["lidar"] = spaces.Box(-np.inf, np.inf, (lidar,), np.float32)
    return out


# -- compact transport ---------------------------------------------------------------------------------------


class SparseGrids(NamedTuple):
    """A batch of grids without their zeros. Leading dims (...) are the batch's; K is the padded width.

    index   (..., K) int16 (int32 for grids of 32768 entries or more): flat positions in one grid, ascending
    values  (..., K) the grid's dtype: the entries there (index and value are 0 beyond `count`)
    count   (...)    int32: how many entries each grid stores
    shape   the shape of one grid, e.g. (20, 24, 24)
    """

    index: Any
    values: Any
    count: Any
    shape: tuple[int, ...]

    @property
    def nbytes(self) -> int:
        return int(self.index.nbytes + self.values.nbytes + self.count.nbytes)


def index_dtype(n: int) -> type:
    return np.int16 if n <= np.iinfo(np.int16).max else np.int32


def _bits(x: np.ndarray) -> np.ndarray:
    return x.view(np.dtype(f"u{x.dtype.itemsize}"))


def to_sparse(grids: np.ndarray, grid_ndim: int = 3, width: int | None = None) -> SparseGrids:
    """The compact form of `grids` (..., *shape), where the last `grid_ndim` dims are one grid.

    Entries whose bits are all zero (+0.0) are dropped; everything else (-0.0, NaN) is kept, so `densify`
    gives back the same bits. `width` pads every grid's entries to that many (a ValueError if one has more);
    None uses the batch's largest count.
    """
    grids = np.ascontiguousarray(grids)
    if grids.ndim < grid_ndim:
        raise ValueError(f"grids of shape {grids.shape} have fewer than grid_ndim={grid_ndim} dims")
    batch, shape = grids.shape[:grids.ndim - grid_ndim], grids.shape[grids.ndim - grid_ndim:]
    n = math.prod(shape)
    flat = grids.reshape(-1, n)
    rows, cols = np.nonzero(_bits(flat))
    count = np.bincount(rows, minlength=flat.shape[0]).astype(np.int32)
    k = int(count.max(initial=0))
    if width is not None:
        if k > width:
            raise ValueError(f"a grid has {k} non-zero entries, more than width={width}")
        k = width
    starts = np.cumsum(count) - count
    slot = np.arange(rows.size) - np.repeat(starts, count)
    index = np.zeros((flat.shape[0], k), index_dtype(n))
    values = np.zeros((flat.shape[0], k), grids.dtype)
    index[rows, slot] = cols
    values[rows, slot] = flat[rows, cols]
    return SparseGrids(index.reshape(*batch, k), values.reshape(*batch, k), count.reshape(batch), tuple(shape))


def densify(sparse: SparseGrids) -> np.ndarray:
    """The dense grids (..., *shape) of a `to_sparse` result, bit for bit."""
    index, values, count = np.asarray(sparse.index), np.asarray(sparse.values), np.asarray(sparse.count)
    n = math.prod(sparse.shape)
    k = index.shape[-1]
    index, values = index.reshape(count.size, k), values.reshape(count.size, k)
    out = np.zeros((count.size, n + 1), values.dtype)  # column n takes the padding
    idx = np.where(np.arange(k) < count.reshape(-1, 1), index, n)
    np.put_along_axis(out, idx.astype(np.intp), values, axis=1)
    return out[:, :n].reshape(*count.shape, *sparse.shape)


def entries_bound(bodies: Sequence[Body], spec: GridSpec | Mapping[str, Any] | None = None) -> int:
    """The most non-zero entries a grid of any of `bodies` can have: a fixed `to_sparse` width for them."""
    return max(BodyGrid(b, spec).max_entries for b in bodies)
