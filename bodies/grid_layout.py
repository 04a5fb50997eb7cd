"""One body's static grid maps (`BodyGrid`) and the per-step arithmetic that encodes its grid.

    layout = BodyGrid(load_body("dog"))                                 # once per body
    grid, motor_cells = layout.encode_rotations(rotations, flat_obs)    # every step (what the env does)
    grid, motor_cells = layout.encode(layout.poses(dx, dy, angle), flat_obs)   # any pose

What the grid holds (channels, orientation, clamping, means, motor cells) is specified in `bodies.grid`;
this module is how it is computed. The functions below (`kinematics`, `rotation_coordinates`,
`coordinates`, `positions`, `entry_values`) are shared with `bodies.grid_batch`, which runs the same
arithmetic over many bodies at once, so both give the same grids bit for bit.
"""

from __future__ import annotations

from math import cos, sin
from typing import Any, Mapping, Sequence

import numpy as np
from Box2D import _Box2D

from jsonwalker.bodies.body import Body
from jsonwalker.bodies.grid import (_REACH, BODY_CHANNELS, GROUP, JOINT_A_CHANNELS, JOINT_B_CHANNELS, LIDAR_RAYS, OCCUPANCY,
                         SCALE, GridSpec, cell_of)


class BodyGrid:
    """The static index maps of one body on one grid spec; `read` and `encode` run every step.

    Everything that does not change while the body moves is computed once, here: which Box2D parts to read
    (`angle_parts`, indices into the body's parts; `pose_parts`, the first of them, are those whose pose the
    grid uses), the joint tree, where each sensor point sits on its part, which channel
    every value goes to and which entry of the flat observation it comes from. Per step, `read` takes each
    needed part's angle and derives positions through the joint tree, and `encode` maps the poses to cell
    coordinates (affine in the parts' positions, cosines and sines), floors and clamps them by a table lookup,
    maps them to flat grid positions and scatters the values; only when two writers share a channel and cell
    does it take means (`entry_values`: sums in writer-name order over counts). With the spec's lidar channel,
    the rays' hits given to `encode` are set to 1 in it (`lidar_positions`).

    A BodyGrid keeps a scratch array: do not share one between threads (the envs of one thread may).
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
        self._init_kinematics(index)
        n_rows = len(self.pose_parts)

        def group(depth: int) -> int:
            return min(depth, spec.depths - 1)

        # Sensor points: (pose row, local x, local y in metres, depth group, writer name, channels, sources).
        n_body = 5 * len(reported)
        self.n_features = n_body + 2 * len(hinges)  # the flat observation's prefix the grid reads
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

        # Cell coordinates, one row each: u of every point, v of every point, then the motor-grid row and
        # column of every motor. Each is affine in one pose row's (dx or dy, cos, sin):
        #   u = (x / cell + W/2) * mul + bias, x = dx + cos lx - sin ly;
        #   v = (H/2 - y / cell) * mul + bias, y = dy + sin lx + cos ly,
        # computed as ((q[i0] c0 + q[i1] c1) + q[i2] c2) + c3 by `coordinates`; `_compose` turns these maps
        # into ones from the rotations, which `encode_rotations` and `bodies.grid_batch` share.
        inv = 1.0 / spec.cell
        scale, offset = spec.motor_centre
        const = 4 * n_rows  # the pose vector's trailing 1
        index_rows: list[tuple[int, int, int, int]] = []
        coef_rows: list[tuple[float, float, float, float]] = []

        def put(r: int, lx: float, ly: float, axis: int, mul: float = 1.0, bias: float = 0.0) -> None:
            k = inv * mul
            if axis == 0:
                index_rows.append((4 * r, 4 * r + 2, 4 * r + 3, const))
                coef_rows.append((k, k * lx, -k * ly, spec.width / 2 * mul + bias))
            else:
                index_rows.append((4 * r + 1, 4 * r + 2, 4 * r + 3, const))
                coef_rows.append((-k, -k * ly, -k * lx, spec.height / 2 * mul + bias))

        for axis in (0, 1):
            for r, lx, ly, *_ in points:
                put(r, lx, ly, axis)
        for axis in (1, 0):  # nearest output centre: j = floor((u - O) / S + 1/2)
            for m in motors:
                put(row[index[m.body_a]], m.anchor_a[0] / SCALE, m.anchor_a[1] / SCALE, axis,
                    1.0 / scale, 0.5 - offset / scale)
        # Floor and clamp in one lookup: coordinate x in (-REACH, REACH) cells is shifted into its own segment
        # of a table holding mul * clamp(floor(x), 0, top), one segment per kind of coordinate: u (top W-1),
        # v (top H-1, times W: a v coordinate comes out as the row's offset W * row), motor row and column.
        # Offsets stay within half the reach (`limit`): the joint tree bounds them (checked below), `poses`
        # fences them; a NaN coordinate (a NaN angle) reads entry 0, 0.
        kinds, segments, self.clamp = coordinate_table(spec)
        of_row = [kinds[0]] * n + [kinds[1]] * n + [kinds[2]] * n_m + [kinds[3]] * n_m
        self.coord_index = np.array(index_rows, np.intp).reshape(-1, 4).T.copy()  # (4, R) into the pose vector
        self.coord_coef = np.array(coef_rows, np.float64).reshape(-1, 4).T.copy()  # (4, R)
        self.coord_coef[3] += [segments.index(kind) * 2 * _REACH + _REACH for kind in of_row]
        # A coordinate of value c + constant_bias reads c itself (0 <= c <= its top): a segment of mul 1.
        unit = max((kind for kind in kinds if kind[1] == 1), key=lambda kind: kind[0])
        self.constant_bias, self.constant_top = segments.index(unit) * 2 * _REACH + _REACH, unit[0]
        self.limit = _REACH / 2 * spec.cell  # metres: the largest offset from the Hull the table can take
        reach = max([self._reach[r] + float(np.hypot(lx, ly)) for r, lx, ly, *_ in points] +
                    [self._reach[row[index[m.body_a]]] + float(np.hypot(*m.anchor_a)) / SCALE for m in motors] + [0.0])
        if reach >= self.limit:
            raise ValueError(f"body '{body.name}' ({body.source}) can reach {reach:.1f} m from its Hull through its "
                             f"joints; a grid with {spec.cell:.4g} m cells takes at most {self.limit:.1f} m")

        # Writes: every feature in (channel, writer name) order, so that colliding writes are summed in name
        # order whatever the file's key order; each reads entry s of the flat observation.
        writes = []
        for i, (_, _, _, d, name, channels, sources) in enumerate(points):
            writes += [(GROUP * d + c, name, i, s) for c, s in zip(channels, sources)]
        writes.sort(key=lambda w: (w[0], w[1]))
        self.n_writes = kf = len(writes)
        self.n_entries = kf + n  # the body's entries: features and occupancy
        self.max_entries = kf + n + (LIDAR_RAYS if spec.lidar else 0)  # a bound on a grid's non-zero entries
        self.write_sources = np.array([w[3] for w in writes], np.intp)
        # Entries: every feature write, then every point's occupancy entry; the flat position of an entry is
        # channel*H*W + row*W + col = base + t[u] + t[v] (`entry_cell`: the u and v rows of its point).
        hw = spec.height * spec.width
        pts = [w[2] for w in writes] + list(range(n))
        self.entry_cell = np.array([pts, [n + i for i in pts]], np.intp).reshape(2, -1)
        self.entry_base = np.array([w[0] * hw for w in writes] + [(GROUP * pt[3] + OCCUPANCY) * hw for pt in points],
                                   np.int64)
        # Motor slots: (depth, row, col), the row and column from coordinates 2n + i and 2n + n_m + i.
        self.motor_template = np.zeros((self.max_motors, 3), np.int64)
        self.motor_template[:n_m, 0] = [group(m.depth) for m in motors]
        self.motor_coords = np.array([[2 * n + i for i in range(n_m)], [2 * n + n_m + i for i in range(n_m)]],
                                     np.intp).reshape(2, -1)
        # The same as one gather from the coordinates followed by the depth groups 0, 1, ...
        self._motor_index = np.full((self.max_motors, 3), 2 * n + 2 * n_m, np.intp)  # padding: depth 0, a 0
        self._motor_index[:n_m, 0] += self.motor_template[:n_m, 0]
        self._motor_index[:n_m, 1:] = self.motor_coords.T
        self._depths = np.arange(spec.depths)
        self._ones = np.ones(n, np.float32)
        self._scratch: np.ndarray | None = None  # for `entry_values`, made on the first collision (92 KB)
        self._size, self._shape = spec.size, spec.shape

        self.motor_mask = np.zeros(self.max_motors, np.int8)
        self.motor_mask[:n_m] = 1
        self._compose()

    def _compose(self) -> None:
        """The coordinate maps from the rotations directly (`rot_index`, `rot_coef`): the kinematics
        substituted into the pose-vector maps, so a step's cell coordinates are one gather, product and sum
        over the rotations vector (`read_rotations` and a trailing 1, at index `rot_size - 1`)."""
        n_rows, t_kin = len(self.pose_parts), self.kin_index.shape[0]
        self.rot_size = one = 2 * len(self.angle_parts) + 1

        def of_pose_entry(j: int) -> list[tuple[int, float]]:  # pose-vector entry j as rotation terms
            r, what = divmod(j, 4)
            if r == n_rows:
                return [(one - 1, 1.0)]
            if what >= 2:
                return [(2 * r + what - 2, 1.0)]
            return [(int(self.kin_index[t, r]), float(self.kin_coef[what, t, r])) for t in range(t_kin)
                    if self.kin_coef[what, t, r] != 0.0]

        rows = []
        for i in range(self.coord_index.shape[1]):
            coef: dict[int, float] = {}
            for j, c in zip(self.coord_index[:, i], self.coord_coef[:, i]):
                for m, w in of_pose_entry(int(j)):
                    coef[m] = coef.get(m, 0.0) + float(c) * w
            rows.append(sorted(coef.items()))  # ascending index: the constant (bias) comes last
        t = max([len(r) for r in rows] + [1])
        self.rot_index = np.full((t, max(len(rows), 2)), one - 1, np.intp)  # padding: 0 x the constant
        self.rot_coef = np.zeros((t, max(len(rows), 2)))  # (at least 2 columns: a (T, 1) sum is pairwise)
        for i, terms in enumerate(rows):
            for k, (m, w) in enumerate(terms):
                self.rot_index[k, i], self.rot_coef[k, i] = m, w

    def _init_kinematics(self, index: dict[str, int]) -> None:
        """The joint tree from the Hull: each part's Hull-relative position as a linear map of the rotations
        (cos, sin) of the parts on its path, through the joints' anchors (part B's origin is its joint's
        world anchor minus R(angle_B) anchor_B, the anchor being part A's origin plus R(angle_A) anchor_A).
        The tree is grown breadth first, parts and joints taken in name order, so it is the same for any
        key order of the body file."""
        body = self.body
        joints = sorted([*body.hinges, *body.welds], key=lambda j: j.name)
        parent: dict[int, tuple[int, tuple[float, float], tuple[float, float]]] = {}  # part: (from, l_from, l_part)
        level, seen = [index["Hull"]], {index["Hull"]}
        while level:
            nxt = []
            for part in level:
                for j in joints:
                    a, b = index[j.body_a], index[j.body_b]
                    for here, there, l_here, l_there in ((a, b, j.anchor_a, j.anchor_b), (b, a, j.anchor_b, j.anchor_a)):
                        if here == part and there not in seen:
                            seen.add(there)
                            parent[there] = (here, (l_here[0] / SCALE, l_here[1] / SCALE),
                                             (l_there[0] / SCALE, l_there[1] / SCALE))
                            nxt.append(there)
            level = sorted(nxt, key=lambda i: body.parts[i].name)
        paths = {}
        for part in self.pose_parts:
            path, at = [], part
            while at in parent:
                path.append(at)
                at = parent[at][0]
            paths[part] = path[::-1]
        # How far each pose part's origin can be from the Hull's: the lengths of the anchors on its path.
        self._reach = [sum(float(np.hypot(*parent[c][1]) + np.hypot(*parent[c][2])) for c in paths[part])
                       for part in self.pose_parts]
        on_paths = {p for path in paths.values() for p in path} | {parent[p][0] for path in paths.values() for p in path}
        extra = sorted(on_paths - set(self.pose_parts), key=lambda i: body.parts[i].name)
        self.angle_parts: tuple[int, ...] = self.pose_parts + tuple(extra)  # parts whose angle `read` takes
        k_of = {part: k for k, part in enumerate(self.angle_parts)}
        terms_per_row = []
        for part in self.pose_parts:
            coef: dict[int, list[float]] = {}  # angle part: [dx per cos, dx per sin, dy per cos, dy per sin]
            for child in paths[part]:
                up, (lx, ly), (bx, by) = parent[child]
                for k, (x, y), sign in ((k_of[up], (lx, ly), 1.0), (k_of[child], (bx, by), -1.0)):
                    c = coef.setdefault(k, [0.0, 0.0, 0.0, 0.0])
                    c[0] += sign * x
                    c[1] -= sign * y
                    c[2] += sign * y
                    c[3] += sign * x
            terms_per_row.append([(2 * k + i, c[i], c[2 + i]) for k, c in sorted(coef.items()) for i in (0, 1)])
        t = max([len(terms) for terms in terms_per_row] + [1])
        r = len(self.pose_parts) + 1  # a spare row: a (T, 1) sum would be pairwise, not in order
        self.kin_index = np.zeros((t, r), np.intp)
        self.kin_coef = np.zeros((2, t, r))
        for j, terms in enumerate(terms_per_row):
            for i, (src, cx, cy) in enumerate(terms):
                self.kin_index[i, j], self.kin_coef[0, i, j], self.kin_coef[1, i, j] = src, cx, cy

    # -- per step ----------------------------------------------------------------------------------------

    def read(self, parts: Sequence[Any]) -> np.ndarray:
        """The pose vector of the Box2D bodies `parts` (the environment's parts at `angle_parts`, in that
        order, the Hull first): `pose_of(read_rotations(parts))`."""
        return self.pose_of(np.array(self.read_rotations(parts)))

    @staticmethod
    def read_rotations(parts: Sequence[Any]) -> list[float]:
        """cos and sin of the angle of each Box2D body in `parts` (the environment's parts at `angle_parts`):
        all the grid reads of Box2D per step (positions follow from them, `pose_of`)."""
        angle = _angle
        out: list[float] = []
        for b in parts:
            a = angle(b)
            out += (cos(a), sin(a))
        return out

    def pose_of(self, rotations: np.ndarray) -> np.ndarray:
        """The pose vector (dx, dy, cos, sin per pose row, then a 1) of `rotations` (`read_rotations`):
        positions through the joint tree (`kinematics`), so anchors A and B of a joint coincide exactly
        (Box2D lets them drift apart by its position tolerance, millimetres)."""
        dx, dy = kinematics(rotations, self.kin_index, self.kin_coef)
        n = len(self.pose_parts)
        q = np.empty(4 * n + 1)
        rows = q[:-1].reshape(n, 4)
        rows[:, 0], rows[:, 1] = dx[:n], dy[:n]
        rows[:, 2:] = rotations[: 2 * n].reshape(n, 2)
        q[-1] = 1.0
        return q

    def encode(self, q: np.ndarray, features: np.ndarray, lidar: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """The body grid (C, H, W) float32 and the motor cells (max_motors, 3) int64 of a pose.

        `q` is a pose vector (`read`, `poses`: any positions, e.g. a part placed off the grid); `features`
        the flat observation, of which the first `n_features` entries are read (reported parts' 5 numbers,
        then reported joints' 2); `lidar` the lidar rays' hit points (rays, 2), metres from the Hull's
        origin, NaN for rays that hit nothing (`JSONWalker.lidar_points`), read when the spec has the lidar
        channel. An environment's step uses `encode_rotations` (the same grid, by the composed maps).
        """
        return self._encode(coordinates(q, self.coord_index, self.coord_coef, self.clamp), features, lidar)

    def encode_rotations(self, rotations: np.ndarray, features: np.ndarray, lidar: np.ndarray | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
        """`encode` of the pose that `rotations` (`read_rotations`, then a 1: `rot_size` entries) gives: the
        arithmetic of the environment's grid observation and of `bodies.grid_batch.GridBatch`, bit for bit."""
        return self._encode(rotation_coordinates(rotations, self.rot_index, self.rot_coef, self.clamp), features,
                            lidar)

    def _encode(self, t: np.ndarray, features: np.ndarray, lidar: np.ndarray | None
                ) -> tuple[np.ndarray, np.ndarray]:
        pos = positions(t, self.entry_cell, self.entry_base)
        kf = self.n_writes
        writes = pos[:kf]
        values = features.take(self.write_sources)
        grid = np.zeros(self._size, np.float32)
        if len(set(writes.tolist())) == kf:  # no two writers share a channel and cell: every value stands alone
            grid[writes] = values + np.float32(0.0)  # -0.0 as +0.0, as `entry_values` gives it
        else:
            if self._scratch is None:
                self._scratch = np.zeros(self.spec.size, np.intp)
            grid[writes] = entry_values(writes, values, self._scratch)
        np.add.at(grid, pos[kf:], self._ones)  # occupancy
        if lidar is not None and self.spec.lidar:
            grid[lidar_positions(self.spec, lidar)[1]] = 1.0
        return grid.reshape(self._shape), np.concatenate((t, self._depths)).take(self._motor_index)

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


def coordinate_table(spec: GridSpec) -> tuple[list[tuple[int, int]], list[tuple[int, int]], np.ndarray]:
    """(kinds u, v, motor row, motor column as (top, mul); the table's segments, sorted; the table): the
    floor-and-clamp lookup of `BodyGrid`, the same for every body on `spec`."""
    mh, mw = spec.motor_size
    kinds = [(spec.width - 1, 1), (spec.height - 1, spec.width), (mh - 1, 1), (mw - 1, 1)]
    segments = sorted(set(kinds))
    return kinds, segments, np.concatenate([mul * np.clip(np.arange(-_REACH, _REACH), 0, top) for top, mul in segments])


def kinematics(rotations: np.ndarray, index: np.ndarray, coef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hull-relative (dx, dy) in metres of the rows of `index` / `coef` (`BodyGrid.kin_index`, `kin_coef`):
    sums, in term order, of coefficient times cos or sin of a part's angle."""
    x = rotations.take(index)
    return (x * coef[0]).sum(0), (x * coef[1]).sum(0)


def rotation_coordinates(rotations: np.ndarray, index: np.ndarray, coef: np.ndarray, clamp: np.ndarray
                         ) -> np.ndarray:
    """Floored, clamped cell coordinates (int64; v ones times W) straight from rotation vector(s)
    (flattened) by `BodyGrid.rot_index` / `rot_coef`: per row, the sum in term order of coefficient times
    entry, looked up in `clamp`."""
    x = rotations.take(index)
    x *= coef
    return clamp.take(x.sum(0).astype(np.int64), mode="clip")  # sum(0) adds in row order (rows >= 2 wide)


def coordinates(q: np.ndarray, index: np.ndarray, coef: np.ndarray, clamp: np.ndarray) -> np.ndarray:
    """Floored, clamped cell coordinates (int64; v ones times W) of pose vector(s) `q` (flattened) by the
    maps of `BodyGrid`: ((q[i0] c0 + q[i1] c1) + q[i2] c2) + c3 per row, looked up in `clamp`."""
    x = q.take(index)
    x *= coef
    c = np.add(x[0], x[1])
    c += x[2]
    c += x[3]
    return clamp.take(c.astype(np.int64), mode="clip")


def positions(t: np.ndarray, cell: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Flat grid positions base + t[u] + t[v] of entries whose (u, v) rows of `t` are `cell`."""
    y = t.take(cell)
    y[0] += y[1]
    y[0] += base
    return y[0]


def entry_values(pos: np.ndarray, values: np.ndarray, scratch: np.ndarray, occupancy: np.ndarray | None = None,
                 entries: np.ndarray | None = None) -> np.ndarray:
    """The float32 value each entry (`pos`, `values`) leaves in the grid: the mean of all entries at its
    position, summed in entry order in float64 (a lone entry's value exactly, but -0.0 as +0.0), or, for
    entries flagged in `occupancy`, their count (their `values` are not read). Entries sharing a position
    get the same value, so writing them all (`grid[pos] = result`) is correct. `scratch` is an intp array
    longer than the largest position (any contents: only the entries at `pos` are written, then read);
    `entries` is `arange(len(pos))` if given."""
    n = len(pos)
    scratch[pos] = np.arange(n) if entries is None else entries
    group = scratch[pos]  # one entry of each position stands for all of them: per-group arrays are per entry
    counts = np.bincount(group, minlength=n)
    np.maximum(counts, 1, out=counts)  # entries that stand for no group: never read, but no 0 / 0
    means = np.bincount(group, weights=values, minlength=n)
    means /= counts
    if occupancy is not None:
        means = np.where(occupancy, counts, means)
    return means.astype(np.float32).take(group)


def lidar_positions(spec: GridSpec, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(hit, positions) of lidar hit points (..., 2), metres from the Hull's origin: `hit` (...) marks the
    rows without NaN (NaN: a ray that hit nothing), `positions` the flat grid positions of those hits' cells
    (`cell_of`) in the lidar channel, in row order. `BodyGrid` and `GridBatch` share it: the same cells."""
    points = np.asarray(points, np.float64)
    hit = ~np.isnan(points).any(-1)
    row, col = cell_of(spec, points[..., 0][hit], points[..., 1][hit])
    return hit, (spec.lidar_channel * spec.height + row) * spec.width + col


# Box2D's own accessor behind `body.angle`, without the property indirection (read every step for every part).
_angle = _Box2D.b2Body___GetAngle


def entries_bound(bodies: Sequence[Body], spec: GridSpec | Mapping[str, Any] | None = None) -> int:
    """The most non-zero entries a grid of any of `bodies` can have: a fixed `to_sparse` width for them."""
    return max(BodyGrid(b, spec).max_entries for b in bodies)
