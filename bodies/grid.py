"""Body space and motor space: the grids that let one convolutional policy drive bodies of any shape.

    spec = GridSpec()                                  # 24 x 24 cells over 10.88 m, 2 depth groups: 20 channels
    spec = GridSpec(lidar=True)                        # and the lidar channel: 21
    layout = BodyGrid(load_body("dog"), spec)          # bodies.grid_layout: the body's static maps (once)
    grid, motor_cells = layout.encode(layout.read(box2d_parts), flat_obs)   # every step (bodies.grid_layout)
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
parts and joints with `ReportState` true. Positions (see Positions below) change every step, since the body moves relative
to the Hull. The occupancy channel counts points: a reported part's origin counts 1 and a reported joint 2
(its anchors A and B), so a cell's occupancy is the number of sensor sites it holds (0 = empty).

**Several writers of one cell** (same channel, same cell: two parts of one depth group whose origins share a
cell, two joints' anchors, ...) are averaged: each channel holds the mean of its writers' values, and the
occupancy channel says how many points were combined (a lone writer's value is stored exactly, a -0.0 as
+0.0; a mean is taken in float64 and rounded to float32). The sum runs in the order of the writers' *names*,
not the file's key order, so the grid is bitwise the same whatever the key order of the body file.

With `GridSpec(lidar=True)` one more channel follows the depth groups' (index 10 * depths: channel 20 of
21 by default, named "lidar", as the original paper code's 21st):

    lidar                                                 1 in the cell of each lidar ray's hit point

Each of the 10 lidar rays that hits terrain within its range (fraction < 1 in the flat observation) writes
1.0 in the cell (`cell_of`, clamped alike) of its hit point relative to the Hull's origin: the ray's end
point minus its start, the Hull's position, where the rays are cast (no extra Box2D reads). Several hits in
one cell still write 1.0 (an indicator, no mean), rays that hit nothing write nothing, and hits count in no
occupancy channel. The encoders take the hits as an argument (`JSONWalker.lidar_points()`); a grid encoded
without them (a pose, the rest grid) has the channel empty. Off (the default), the grid is the 20 channels
above, unchanged.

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

A dense grid is 46 KB, of which a few dozen cells are non-zero: `bodies.grid_sparse` holds the compact
form, and `bodies.grid_batch` encodes many environments' grids straight into it (with the lidar channel,
room for one entry per ray).

## Positions

The grid reads only the parts' angles from Box2D. Positions follow from them through the joint tree
(grown breadth first from the Hull, in name order): a part's origin is its joint's anchor minus its
rotated local anchor, the anchor being the parent's origin plus the parent's rotated local anchor. So a
joint's anchors A and B coincide exactly, where Box2D lets them drift by its joint tolerance (and by up
to decimetres for a few steps after a reset's kick); the grid shows the body as its joints define it.

## Speed

Everything static is computed once per body (`bodies.grid_layout.BodyGrid`). Per step, `read` takes one Box2D angle per part
it needs, and the rest is a fixed sequence of numpy calls whatever the body, with no Python loop over parts
or cells: positions by `kinematics` (linear in the rotations), cell coordinates by `coordinates` (affine
in positions and rotations), floor and clamp by one table lookup, flat positions by `positions`, one
scatter; means (`entry_values`) only when writers collide. The same calls over a whole batch of envs
(`bodies.grid_batch.GridBatch`, what the sampler uses) cost a fraction per grid: `benchmarks/grid_speed.py`
measures both against the env's own step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

SCALE = 30.0  # pixels per metre (BipedalWalker's), as in bodies.walker
LIDAR_RAYS = 10  # v3's lidar: rays cast from the Hull each step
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
    that change the geometry between the body grid and the motor grid (size-preserving layers do not count);
    `lidar` adds the lidar channel (the lidar rays' hit points) after the depth groups' channels.
    """

    width: int = 24
    height: int = 24
    extent: float = 10.88
    depths: int = 2
    motor_layers: tuple[tuple[int, int, int], ...] = ((4, 1, 1),)
    lidar: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "motor_layers", tuple(tuple(int(v) for v in layer) for layer in self.motor_layers))
        for name in ("width", "height", "depths"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"GridSpec.{name} must be a positive integer, not {v!r}")
        if not isinstance(self.lidar, (bool, np.bool_)):
            raise ValueError(f"GridSpec.lidar must be true or false, not {self.lidar!r}")
        object.__setattr__(self, "lidar", bool(self.lidar))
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
        return GROUP * self.depths + int(self.lidar)

    @property
    def lidar_channel(self) -> int:
        """The lidar channel's index (with `lidar`): after every depth group's channels."""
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
        return [f"d{d}.{c}" for d in range(self.depths) for c in CHANNELS] + (["lidar"] if self.lidar else [])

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


# -- the reference formulas (vectorised, plainly written; the encoder computes the same with its own maps) --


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


def grid_spaces(spec: GridSpec, max_motors: int | None = None, lidar: int = LIDAR_RAYS) -> dict[str, Any]:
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
