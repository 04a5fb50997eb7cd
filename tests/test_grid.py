"""Body-space and motor-space grids: geometry by hand, clamping, combining, key-order invariance, the motor map,
the compact form, and the grid observation modes of JSONWalker."""

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pytest
from gymnasium.envs.box2d.bipedal_walker import SCALE

from jsonwalker import bodies
from jsonwalker.bodies import load_body
from jsonwalker.bodies.grid import GROUP, GridSpec, cell_of, motor_cell_of, motor_cell_centres
from jsonwalker.bodies.grid_layout import BodyGrid, entries_bound
from jsonwalker.bodies.grid_sparse import SparseGrids, densify, to_sparse
from jsonwalker.bodies.walker import JSONWalker

HUMANOID = Path(__file__).resolve().parents[2] / "shared" / "reference-bodies" / "HumanoidWalker.json"
CELL_PX = 10.88 / 24 * SCALE  # 13.6 px


def _box(w=6.0, h=4.0):
    return {"DataType": "Fixture", "FixtureShape": {"Type": "PolygonShape",
            "Vertices": [[-w, -h], [w, -h], [w, h], [-w, h]]}, "Density": 1.0}


def _part(x, y, angle=0.0, depth=0, report=True):
    return {"DataType": "DynamicBody", "Position": [x, y], "Angle": angle, "FixtureNames": ["Box"],
            "Depth": depth, "ReportState": report}


def _hinge(a, b, anchor_a, anchor_b, depth=0, motor=True, report=True):
    return {"DataType": "JointMotor", "BodyA": a, "BodyB": b, "LocalAnchorA": anchor_a, "LocalAnchorB": anchor_b,
            "EnableMotor": motor, "MaxMotorTorque": 10, "Speed": 2, "Depth": depth, "ReportState": report}


HX, HY = 140.0, 160.0  # where the hand-made bodies' Hull stands (px)


def _body(parts: dict, hinges: dict) -> dict:
    """Hull at (HX, HY) plus `parts` (name -> (dx px, dy px, angle, depth)), each hinged to the Hull at the
    Hull's origin unless `hinges` gives (anchor on the Hull, anchor on the part, depth)."""
    entries = {"Box": _box(), "Hull": _part(HX, HY)}
    for name, (dx, dy, angle, depth) in parts.items():
        entries[name] = _part(HX + dx, HY + dy, angle, depth)
        anchor_a, anchor_b, hdepth = hinges.get(name, ([0, 0], [-dx, -dy], 0))
        entries[f"{name}Hinge"] = _hinge("Hull", name, anchor_a, anchor_b, hdepth)
    return entries


# -- geometry ------------------------------------------------------------------------------------------------


def test_spec_defaults_are_the_papers():
    spec = GridSpec()
    assert spec.shape == (20, 24, 24) and spec.cell == pytest.approx(0.45333333)
    assert spec.motor_shape == (2, 23, 23) and spec.motor_centre == (1.0, 1.0)  # output j centred at u = j + 1
    assert spec.occupancy_channels == (9, 19) and len(spec.channel_names()) == 20
    assert spec.channel_names()[10] == "d1.angle"
    assert GridSpec.of({"width": 32, "height": 16}).shape == (20, 16, 32)
    assert GridSpec.of({"depths": 1}).shape == (10, 24, 24)
    for bad in ({"width": 0}, {"extent": -1.0}, {"motor_layers": ((30, 0, 1),)}, {"cells": 3}):
        with pytest.raises(ValueError):
            GridSpec.of(bad)


@pytest.mark.parametrize("layers", [((4, 1, 1),), ((3, 1, 1), (4, 1, 1)), ((4, 0, 2),), ((5, 2, 1), (3, 0, 2))])
def test_motor_centres_follow_the_receptive_fields(layers):
    """Brute force: follow each output cell's receptive field back through the layers to input cells."""
    spec = GridSpec(motor_layers=layers)
    scale, offset = spec.motor_centre
    h, w = spec.motor_size
    size = 24
    for k, p, s in layers:
        size = (size + 2 * p - k) // s + 1
    assert (h, w) == (size, size)
    for j in range(w):
        lo, hi = j, j  # the range of cells seen, in the current layer's input
        for k, p, s in reversed(layers):
            lo, hi = s * lo - p, s * hi - p + k - 1
        assert (lo + hi + 1) / 2 == pytest.approx(scale * j + offset)  # centre of cells lo..hi in u units


def test_cell_of_by_hand():
    spec = GridSpec()
    c = spec.cell
    row, col = cell_of(spec, [0.0, 0.1, -0.1, 3 * c + 0.01, -3 * c - 0.01, 0.5 * c], [0.0, 0.1, -0.1, -2 * c - 0.01,
                                                                                     2 * c + 0.01, -0.5 * c])
    assert col.tolist() == [12, 12, 11, 15, 8, 12]  # col grows with x
    assert row.tolist() == [12, 11, 12, 14, 9, 12]  # row 0 is the top: row grows as y falls


def test_motor_cell_of_by_hand():
    spec = GridSpec()
    c = spec.cell
    u = np.array([12.0, 12.6, 12.4, 0.2, 1.49, 1.51, 23.9, 30.0, -5.0])
    row, col = motor_cell_of(spec, (u - 12) * c, np.zeros_like(u))
    # Output j is centred at u = j + 1: the nearest centre, clamped to 0..22.
    assert col.tolist() == [11, 12, 11, 0, 0, 1, 22, 22, 0]
    assert row.tolist() == [11] * len(u)  # dy = 0: v = 12, the centre of output row 11
    dy, dx = motor_cell_centres(spec)
    assert dx[11] == 0.0 and dy[11] == 0.0 and len(dx) == 23


@pytest.mark.parametrize("layers", [((4, 1, 1),), ((4, 0, 2),), ((3, 1, 1),)])
def test_motor_cell_is_the_nearest_output_centre(layers):
    spec = GridSpec(extent=12.0, motor_layers=layers)  # cells of 0.5 m: exact halves stay exact
    scale, offset = spec.motor_centre
    h, w = spec.motor_size
    rng = np.random.default_rng(0)
    u = np.concatenate([rng.uniform(-3, 27, 2000), np.arange(-2, 27, 0.5)])
    _, col = motor_cell_of(spec, (u - 12) * spec.cell, np.zeros_like(u))
    centres = scale * np.arange(w) + offset
    dist = np.abs(u[:, None] - centres[None, :])
    best = dist.min(1)
    # the chosen centre is a nearest one, and of two equally near ones the larger index
    assert np.allclose(dist[np.arange(len(u)), col], best)
    nearest = dist <= best[:, None] + 1e-12
    ties = nearest.sum(1) > 1
    assert ties.sum() >= 10 and np.all(col[ties] == np.array([np.flatnonzero(m).max() for m in nearest[ties]]))


# -- hand-computed grids -------------------------------------------------------------------------------------


def test_a_part_lands_in_its_cell_and_channels():
    # Arm: 2.5 cells right of the Hull and 1.5 cells up, Depth 1, angle 0.3; its elbow (depth 0) at its origin.
    dx, dy = 2.5 * CELL_PX, 1.5 * CELL_PX
    body = load_body(_body({"Arm": (dx, dy, 0.3, 1)}, {"Arm": ([dx, dy], [0, 0], 0)}))
    layout = BodyGrid(body)
    features = layout.rest_features()
    features[-2] = 0.3  # the elbow's angle (at rest it reads 0: joint angles count from the rest pose)
    grid, motors = layout.encode(layout.rest_poses(), features)
    r, c = 12 - 2, 12 + 2  # floor(12 - 1.5), floor(12 + 2.5)
    assert grid[GROUP + 0, r, c] == np.float32(0.3)  # depth 1 angle
    assert grid[GROUP + 9, r, c] == 1  # one point of depth 1
    assert grid[5, r, c] == grid[7, r, c] == np.float32(0.3)  # joint angle at anchors A and B
    assert grid[9, r, c] == 2  # both anchors, depth 0
    assert grid[9, 12, 12] == 1 and grid[0, 12, 12] == 0  # the Hull: origin on the central corner, angle 0
    assert np.count_nonzero(grid) == 6
    # the motor sits at u = 14.5, v = 10.5: output col floor(14.5 - .5) = 14, row 10, in depth 0
    assert motors.tolist() == [[0, 10, 14]]


@pytest.mark.parametrize("where, cell", [((100.0, 0.0), (12, 23)), ((-100.0, 0.0), (12, 0)), ((0.0, 100.0), (0, 12)),
                                         ((0.0, -100.0), (23, 12)), ((-100.0, 100.0), (0, 0)),
                                         ((100.0, -100.0), (23, 23)), ((5.45, 0.0), (12, 23)),
                                         ((-5.44, -5.44), (23, 0))],
                         ids=["right", "left", "top", "bottom", "top-left", "bottom-right", "just-right",
                              "bottom-left-edge"])
def test_parts_beyond_an_edge_clamp_to_it(where, cell):
    entries = {"Box": _box(), "Hull": _part(HX, HY), "Arm": _part(HX + 20, HY, depth=1),
               "Elbow": _hinge("Arm", "Hull", [0, 0], [20, 0], depth=1)}  # anchor A (the motor) on the Arm
    layout = BodyGrid(load_body(entries))
    names = [layout.body.parts[i].name for i in layout.pose_parts]
    assert names == ["Hull", "Arm"]
    features = np.array([0, 0, 0, 0, 0, 0.7, 0, 0, 0, 0, 0.25, 0], np.float32)  # Hull, Arm, Elbow
    grid, motors = layout.encode(layout.poses([0.0, where[0]], [0.0, where[1]], [0.0, 0.0]), features)
    arm = grid[GROUP + 0]  # depth 1 angle: only the Arm writes it
    assert arm[cell] == np.float32(0.7) and np.count_nonzero(arm) == 1  # in the edge cell, not wrapped round
    assert grid[GROUP + 5][cell] == np.float32(0.25)  # the elbow's anchor A went with the Arm...
    assert grid[GROUP + 7][12, 13] == np.float32(0.25)  # ... its anchor B stayed on the Hull, 20 px right
    assert grid[GROUP + 9][cell] == 2 and grid[9, 12, 12] == 1
    expect = {23: 22, 12: 11, 0: 0}  # the motor grid clamps too: edge cells 0 and 22, centre 11
    assert motors.tolist() == [[1, expect[cell[0]], expect[cell[1]]]]


def test_absurd_positions_still_give_a_grid():
    """Kilometres away, infinite or NaN (a physics blow-up): cells stay inside the grid, nothing raises."""
    layout = BodyGrid(load_body("dog"))
    n = len(layout.pose_parts)
    features = np.ones(layout.body.obs_size, np.float32)
    for bad in (1e6, -1e9, np.inf, -np.inf, np.nan):
        dx = np.full(n, bad)
        dx[0] = 0.0
        grid, motors = layout.encode(layout.poses(dx, -dx, np.zeros(n)), features)
        assert grid.shape == (20, 24, 24) and grid[[9, 19]].sum() == layout.n_points
        assert motors.min() >= 0 and motors[:, 1:].max() <= 22


def test_two_parts_sharing_a_cell_are_averaged_and_counted():
    dx = 3.5 * CELL_PX
    body = load_body(_body({"A": (dx, 0.0, 0.2, 0), "B": (dx, 0.0, 0.4, 0), "C": (dx, 0.0, -0.5, 1)}, {}))
    layout = BodyGrid(body)
    features = layout.rest_features()
    assert [h.body_b for h in body.reported_hinges] == ["A", "B", "C"]
    features[5 * len(body.reported_parts)::2] = [0.2, 0.4, -0.5]  # the hinges' angles
    grid, _ = layout.encode(layout.rest_poses(), features)
    r, c = 12, 15
    mean = np.float32((np.float64(np.float32(0.2)) + np.float64(np.float32(0.4))) / 2)
    assert grid[0, r, c] == mean and grid[9, r, c] == 2  # A and B (depth 0) share the cell
    assert grid[GROUP + 0, r, c] == np.float32(-0.5) and grid[GROUP + 9, r, c] == 1  # C alone in depth 1
    # the three hinges (depth 0) have anchor A at the Hull's origin: their angles averaged, in name order
    a, b, c_ = (np.float64(np.float32(x)) for x in (0.2, 0.4, -0.5))
    assert grid[5, 12, 12] == np.float32((a + b + c_) / 3)
    # anchor B turns with its part: only A's (turned by 0.2 rad) stays in the central cell
    assert grid[7, 12, 12] == np.float32(0.2)
    assert grid[9, 12, 12] == 1 + 3 + 1


def test_the_mean_does_not_depend_on_the_key_order():
    """Three writers whose float sum depends on the order (1 + 1e-16 - 1): every key order gives the same bits."""
    dx = -2.5 * CELL_PX
    parts = {"P1": (dx, 0.0, 1.0, 0), "P2": (dx, 0.0, 1e-16, 0), "P3": (dx, 0.0, -1.0, 0)}
    entries = _body(parts, {})
    keys = [k for k in entries if k not in ("Box",)]
    grids = []
    for order in itertools.permutations(["P1", "P2", "P3"]):
        ordered = {"Box": entries["Box"], "Hull": entries["Hull"]}
        for name in order:
            ordered[name] = entries[name]
            ordered[f"{name}Hinge"] = entries[f"{name}Hinge"]
        assert set(ordered) == set(entries) and len(keys) == 7
        grids.append(BodyGrid(load_body(ordered)).rest()[0])
    for g in grids[1:]:
        np.testing.assert_array_equal(g.view(np.uint32), grids[0].view(np.uint32))
    assert grids[0][9, 12, 9] == 3


# -- reference encoder and the environment -------------------------------------------------------------------


def _reference_grid(layout: BodyGrid, q: np.ndarray, features: np.ndarray) -> np.ndarray:
    """The documented rule, written plainly: each point's cell by `cell_of`, values averaged per (channel,
    cell) in writer-name order, occupancy counted."""
    spec, body = layout.spec, layout.body
    pts = layout.point_positions(q)
    rows, cols = cell_of(spec, pts[:, 0], pts[:, 1])
    writes = []  # (channel, name, row, col, value)
    nb = 5 * len(body.reported_parts)
    for k, p in enumerate(body.reported_parts):
        d = min(p.depth, spec.depths - 1)
        writes += [(GROUP * d + c, p.name, rows[k], cols[k], features[5 * k + c]) for c in range(5)]
    n = len(body.reported_parts)
    for k, h in enumerate(body.reported_hinges):
        d = min(h.depth, spec.depths - 1)
        for i, base in ((n + 2 * k, 5), (n + 2 * k + 1, 7)):
            writes += [(GROUP * d + base + c, h.name, rows[i], cols[i], features[nb + 2 * k + c]) for c in range(2)]
    sums: dict = {}
    for channel, name, r, c, v in sorted(writes, key=lambda w: (w[0], w[1])):
        s, m = sums.get((channel, r, c), (0.0, 0))
        sums[(channel, r, c)] = (s + float(v), m + 1)
    grid = np.zeros(spec.shape, np.float32)
    for (channel, r, c), (s, m) in sums.items():
        grid[channel, r, c] = s / m
    np.add.at(grid, (GROUP * layout.point_depth + 9, rows, cols), 1)
    return grid


def _run(env, steps, seed):
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        if term or trunc:
            env.reset(seed=seed + 1)
        yield env


@pytest.mark.parametrize("name", ["bipedal", "humanoid", "centipede"])
def test_encoder_matches_the_plain_reference_in_the_env(name):
    env = JSONWalker(body=name, obs_mode="grid")
    layout = env._grid
    collisions = 0
    for t, env in enumerate(_run(env, 120, 3)):
        q = layout.read(env._grid_parts)
        grid, _ = layout.encode(q, env._obs)
        ref = _reference_grid(layout, q, env._obs)
        np.testing.assert_array_equal(grid, ref)
        pts = layout.point_positions(q)
        keys = {(k, *cell_of(layout.spec, *p)) for k, p in zip(layout.point_depth, pts)}
        collisions += len(keys) < len(pts)
    assert collisions > 0  # both ways of combining were exercised


@pytest.mark.parametrize("name", ["bipedal", "dog", "centipede"])
def test_the_composed_rotation_maps_give_the_pose_maps_grid(name):
    """encode_rotations (the env's path: rotations straight to cells) equals encode of the pose vector."""
    env = JSONWalker(body=name, obs_mode="grid")
    for env in _run(env, 60, 5):
        layout = env._grid
        rotations = np.array(layout.read_rotations(env._grid_parts))
        grid, motors = layout.encode(layout.pose_of(rotations), env._obs)
        rgrid, rmotors = layout.encode_rotations(np.append(rotations, 1.0), env._obs)
        np.testing.assert_array_equal(rgrid.view(np.uint32), grid.view(np.uint32))
        np.testing.assert_array_equal(rmotors, motors)


def test_random_poses_match_the_reference():
    """Poses far from any walking posture (many collisions, parts off the grid) still follow the rule."""
    body = load_body("centipede")
    layout = BodyGrid(body)
    rng = np.random.default_rng(5)
    n = len(layout.pose_parts)
    for scale in (0.3, 2.0, 20.0):
        dx, dy = rng.normal(0, scale, n), rng.normal(0, scale, n)
        dx[0] = dy[0] = 0.0
        q = layout.poses(dx, dy, rng.uniform(-3, 3, n))
        features = rng.normal(0, 1, body.obs_size).astype(np.float32)
        np.testing.assert_array_equal(layout.encode(q, features)[0], _reference_grid(layout, q, features))


def _box2d_points(env):
    """Hull-relative positions straight from Box2D: reported parts' origins, then reported joints' anchors."""
    hx, hy = env.hull.position
    parts = [env.parts[i] for i, p in enumerate(env.body.parts) if p.report_state]
    joints = [j for j, h in zip(env.joints, env.body.hinges) if h.report_state]
    pts = [(b.position.x - hx, b.position.y - hy) for b in parts]
    for j in joints:
        pts += [(j.anchorA.x - hx, j.anchorA.y - hy), (j.anchorB.x - hx, j.anchorB.y - hy)]
    motors = [(j.anchorA.x - hx, j.anchorA.y - hy) for j, h in zip(env.joints, env.body.hinges) if h.enable_motor]
    return np.array(pts), np.array(motors)


def _near_boundary(spec, xy, motor=False, tol=1e-5):
    u = xy[:, 0] / spec.cell + spec.width / 2
    v = spec.height / 2 - xy[:, 1] / spec.cell
    if motor:
        u, v = u - 0.5, v - 0.5  # motor cells change at input-cell centres
    frac = np.minimum(np.abs(u - np.round(u)), np.abs(v - np.round(v)))
    return frac < tol


@pytest.mark.parametrize("name", ["bipedal", "humanoid", "dog"])
def test_points_and_motors_sit_where_box2d_puts_them(name):
    """The encoder derives positions from the parts' angles through the joint tree: they are Box2D's own
    positions and anchors up to Box2D's violation of its joints (which reaches decimetres for a few steps
    after a reset's kick), and a joint's two anchors coincide exactly."""
    env = JSONWalker(body=name, obs_mode="grid")
    spec = env.grid_spec
    n_rep = len(env.body.reported_parts)
    worst = 0.0
    for env in _run(env, 80, 1):
        q = env._grid.read(env._grid_parts)
        grid, motors = env._grid.encode(q, env._obs)
        pts, mpts = _box2d_points(env)
        ours, ours_m = env._grid.point_positions(q), env._grid.motor_positions(q)
        gaps = sum(float(np.hypot(*(j.anchorA - j.anchorB))) for j in env.joints)  # Box2D's own joint errors
        assert np.abs(ours - pts).max() <= gaps + 1e-4 and np.abs(ours_m - mpts).max() <= gaps + 1e-4
        np.testing.assert_allclose(ours[n_rep::2], ours[n_rep + 1::2], atol=1e-12)
        worst = max(worst, float(np.abs(ours - pts).max()))
        ok = ~_near_boundary(spec, ours)
        rows, cols = cell_of(spec, ours[:, 0], ours[:, 1])
        assert np.all(grid[GROUP * env._grid.point_depth[ok] + 9, rows[ok], cols[ok]] >= 1)
        mr, mc = motor_cell_of(spec, ours_m[:, 0], ours_m[:, 1])
        okm = ~_near_boundary(spec, ours_m, motor=True)
        assert np.array_equal(motors[okm, 1], mr[okm]) and np.array_equal(motors[okm, 2], mc[okm])
    assert worst > 1e-6  # positions come from the joint tree, not read back from Box2D


def test_the_motor_map_reads_the_cell_at_each_joints_anchor():
    """An output grid holding, in each cell, the index of the nearest motor anchor... read back per motor."""
    env = JSONWalker(body="dog", obs_mode="grid", pad_action=12)
    spec = env.grid_spec
    dyc, dxc = motor_cell_centres(spec)
    for env in _run(env, 40, 2):
        obs = env._grid_observation(env._obs)
        cells, mask = obs["motor_cells"], obs["motor_mask"].astype(bool)
        _, mpts = _box2d_points(env)
        assert mask.sum() == len(mpts) == 8 and not cells[~mask].any()
        # the value a model would read: out[depth, row, col]; write each output cell's centre into it
        centre_x = np.broadcast_to(dxc[None, None, :], spec.motor_shape)
        centre_y = np.broadcast_to(dyc[None, :, None], spec.motor_shape)
        read_x = centre_x[tuple(cells[mask].T)]
        read_y = centre_y[tuple(cells[mask].T)]
        # ... which is within half an input cell (per axis) of the motor's anchor: the nearest centre
        assert np.all(np.abs(read_x - mpts[:, 0]) <= spec.cell / 2 + 1e-6)
        assert np.all(np.abs(read_y - mpts[:, 1]) <= spec.cell / 2 + 1e-6)
        hinges = env.body.motors
        assert cells[mask][:, 0].tolist() == [min(h.depth, 1) for h in hinges]


@pytest.mark.skipif(not HUMANOID.is_file(), reason="needs ../shared/reference-bodies/HumanoidWalker.json")
def test_key_order_invariance_on_the_reference_humanoid():
    """Every part reported, arms and legs sharing cells: any key order gives the same grid, bit for bit."""
    original = json.loads(HUMANOID.read_text())
    base = load_body(original)
    assert len(base.reported_parts) == len(base.parts) == 10
    env = JSONWalker(body=base, obs_mode="grid")
    layout = env._grid
    rest, _ = layout.rest()
    assert rest[list(GridSpec().occupancy_channels)].max() >= 3  # crowded cells: several writers combined
    rng = np.random.default_rng(0)
    states = [(layout.read(e._grid_parts), e._obs.copy(), np.append(layout.read_rotations(e._grid_parts), 1.0))
              for e in _run(env, 60, 4)][::6]
    names = [f"{p.name}.{k}" for p in base.reported_parts for k in range(5)]
    names += [f"{h.name}.{k}" for h in base.reported_hinges for k in range(2)]
    for _ in range(4):
        keys = list(original)
        rng.shuffle(keys)
        permuted = load_body({k: original[k] for k in keys})
        assert [p.name for p in permuted.parts] != [p.name for p in base.parts]
        other = BodyGrid(permuted)
        assert [permuted.parts[i].name for i in other.pose_parts] == [base.parts[i].name for i in layout.pose_parts]
        pnames = [f"{p.name}.{k}" for p in permuted.reported_parts for k in range(5)]
        pnames += [f"{h.name}.{k}" for h in permuted.reported_hinges for k in range(2)]
        order = [names.index(n) for n in pnames]
        np.testing.assert_array_equal(other.rest()[0].view(np.uint32), rest.view(np.uint32))
        motor_order = [[m.name for m in base.motors].index(m.name) for m in permuted.motors]
        assert [permuted.parts[i].name for i in other.angle_parts] == [base.parts[i].name for i in layout.angle_parts]
        for q, obs, rotations in states:
            grid, motors = layout.encode(q, obs)
            pgrid, pmotors = other.encode(q, obs[order])
            np.testing.assert_array_equal(pgrid.view(np.uint32), grid.view(np.uint32))
            np.testing.assert_array_equal(pmotors, motors[motor_order])
            rgrid, rmotors = other.encode_rotations(rotations, obs[order])  # the env's path
            np.testing.assert_array_equal(rgrid.view(np.uint32), grid.view(np.uint32))
            np.testing.assert_array_equal(rmotors, motors[motor_order])


# -- compact form --------------------------------------------------------------------------------------------


def _bits(a):
    return np.ascontiguousarray(a).view(np.dtype(f"u{a.dtype.itemsize}"))


def _sparse_batch(rng, shape=(5, 20, 24, 24)):
    g = np.zeros(shape, np.float32)
    flat = g.reshape(shape[0], -1)
    for b in range(1, shape[0]):  # grid 0 stays all zero
        idx = rng.choice(flat.shape[1], rng.integers(1, 120), replace=False)
        flat[b, idx] = rng.normal(size=idx.size).astype(np.float32)
    flat[1, 0] = 3.0  # the very first entry, next to stored padding slots
    flat[2, [5, 6, 7]] = [-0.0, 0.0, 1.5]  # a negative zero next to an exact zero and a value
    flat[3, 9] = np.nan
    flat[3, 10] = -np.inf
    return g


def test_sparse_round_trip_is_bit_exact():
    rng = np.random.default_rng(0)
    g = _sparse_batch(rng)
    s = to_sparse(g)
    assert s.index.dtype == np.int16 and s.values.dtype == np.float32 and s.shape == (20, 24, 24)
    assert s.count[0] == 0 and s.count[2] >= 2
    back = densify(s)
    assert back.shape == g.shape and back.dtype == g.dtype
    np.testing.assert_array_equal(_bits(back), _bits(g))
    assert np.signbit(back[2].reshape(-1)[5]) and not np.signbit(back[2].reshape(-1)[6])
    assert s.nbytes < g.nbytes / 20
    # a fixed width (fragments concatenate), extra leading dims, a single grid, float64
    wide = to_sparse(g, width=200)
    assert wide.index.shape == (5, 200)
    np.testing.assert_array_equal(_bits(densify(wide)), _bits(g))
    tn = g.reshape(1, 5, 20, 24, 24)
    np.testing.assert_array_equal(_bits(densify(to_sparse(tn))), _bits(tn))
    np.testing.assert_array_equal(_bits(densify(to_sparse(g[3]))), _bits(g[3]))
    g64 = g.astype(np.float64)
    np.testing.assert_array_equal(_bits(densify(to_sparse(g64))), _bits(g64))
    with pytest.raises(ValueError, match="width"):
        to_sparse(g, width=3)
    empty = to_sparse(np.zeros((3, 2, 4, 4), np.float32))
    assert empty.index.shape == (3, 0) and not densify(empty).any()
    assert isinstance(s, SparseGrids)


def test_entries_bound_covers_every_step():
    names = ["bipedal", "humanoid", "centipede"]
    bound = entries_bound([load_body(n) for n in names])
    seen = 0
    for name in names:
        for env in _run(JSONWalker(body=name, obs_mode="grid"), 40, 0):
            seen = max(seen, int(to_sparse(env.encode_grid()[0]).count))
    assert 0 < seen <= bound


# -- the environment -----------------------------------------------------------------------------------------


@pytest.mark.filterwarnings("ignore:.*Box observation space")
@pytest.mark.parametrize("obs_mode", ["flat", "grid", "flat+grid"])
def test_check_env_for_every_bundled_body(obs_mode):
    from gymnasium.utils.env_checker import check_env

    for name in bodies.list_bodies():
        check_env(JSONWalker(body=name, obs_mode=obs_mode), skip_render_check=True)


def test_grid_modes_observe_the_same_world():
    acts = np.random.default_rng(0).uniform(-1, 1, (150, 8)).astype(np.float32)
    runs = {}
    for mode in ("flat", "grid", "flat+grid"):
        env = JSONWalker(body="humanoid", obs_mode=mode)
        obs, _ = env.reset(seed=3)
        out = [(obs, 0.0)]
        for a in acts:
            obs, r, term, trunc, _ = env.step(a)
            out.append((obs, r))
            if term:
                break
        runs[mode] = (out, env)
    flat, grid, both = (runs[m][0] for m in ("flat", "grid", "flat+grid"))
    assert len(flat) == len(grid) == len(both)
    n = load_body("humanoid").obs_size
    for (f, r1), (g, r2), (fg, r3) in zip(flat, grid, both):
        assert r1 == r2 == r3
        np.testing.assert_array_equal(fg["flat"], f)
        np.testing.assert_array_equal(g["lidar"], f[n - 10:n])
        np.testing.assert_array_equal(g["body_grid"], fg["body_grid"])
    env = runs["grid"][1]
    np.testing.assert_array_equal(grid[-1][0]["body_grid"], env.encode_grid()[0])
    assert runs["flat"][1]._grid is None  # flat mode builds no grid machinery


def test_grid_mode_switches_bodies_with_padding():
    env = JSONWalker(body="bipedal", obs_mode="grid", pad_obs=200, pad_action=24)
    assert env.observation_space["motor_cells"].shape == (24, 3)
    for name in ["bipedal", "centipede", "dog"]:
        obs, _ = env.reset(seed=1, options={"body": name})
        n = load_body(name).action_size
        assert env.observation_space.contains(obs)
        assert obs["motor_mask"].sum() == n and not obs["motor_cells"][n:].any()
        obs, *_ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and obs["body_grid"][9].sum() >= 1


def test_grid_observation_after_a_physics_blow_up_is_all_zero():
    env = JSONWalker(body="bipedal", obs_mode="grid")
    env.reset(seed=0)
    env.hull.position = (math.nan, math.nan)
    obs, reward, term, _, info = env.step(np.zeros(4, np.float32))
    assert info.get("physics_diverged") and term and reward == -100
    assert not obs["body_grid"].any() and env.observation_space.contains(obs)


def test_env_pickles_with_grid_options():
    import pickle

    env = JSONWalker(body="dog", obs_mode="grid", grid={"width": 16, "height": 16, "extent": 8.0})
    clone = pickle.loads(pickle.dumps(env))
    assert clone.obs_mode == "grid" and clone.grid_spec.shape == (20, 16, 16)
    a, _ = env.reset(seed=2)
    b, _ = clone.reset(seed=2)
    np.testing.assert_array_equal(a["body_grid"], b["body_grid"])
    with pytest.raises(ValueError, match="obs_mode"):
        JSONWalker(obs_mode="pixels")


def test_rgb_frames_show_the_whole_grid_with_a_legend():
    """v3's view keeps the Hull 4 m from the frame's left edge, less than half the 24 x 24 grid's 10.88 m, so its
    rear cells fell off the frame; the overlay's view shifts (and, near the world's start, pads) so every cell
    is inside, the Hull where grid_centre_px says, and a legend names the colours."""
    from jsonwalker.bodies.grid_drawing import LEGEND, MOTOR_COLOR, grid_box
    from jsonwalker.bodies.heuristic import HeuristicPolicy

    plain = JSONWalker(body="bipedal", render_mode="rgb_array")
    shown = JSONWalker(body="bipedal", render_mode="rgb_array", render_grid=True)
    plain.reset(seed=0)
    obs, _ = shown.reset(seed=0)
    policy = HeuristicPolicy(shown.obs_names)
    for steps in (0, 250):   # at the world's start, and walking (v3's view scrolling with the Hull)
        for _ in range(steps):
            obs, *_ = shown.step(policy(obs))
        frame = shown.render()
        assert frame.shape == (400, 600, 3) and frame.dtype == np.uint8
        x, y = shown.hull.position
        v3_hull_px = x * SCALE - (int(600 + max(0.0, shown.scroll) * SCALE) - 600)
        assert v3_hull_px < 12 * CELL_PX   # in v3's own view the grid's rear would be cut off
        left, top, right, bottom = grid_box(shown.grid_spec, shown.grid_centre_px)
        assert 0 <= left and right <= 600 and right - left == pytest.approx(24 * CELL_PX)
        assert 0 <= top and shown.grid_centre_px[1] == pytest.approx(400 - y * SCALE)
        cx, cy = (int(v) for v in shown.grid_centre_px)
        hull = np.all(np.abs(frame[cy - 3:cy + 4, cx - 3:cx + 4].astype(int) - (127, 51, 229)) < 40, axis=-1)
        assert hull.mean() > 0.3   # the Hull is drawn where the overlay centres the grid
        inside = frame[int(top):int(bottom), max(int(left), 0):int(right)].astype(int)
        motor = np.array(MOTOR_COLOR) * 255 * 0.9
        assert (np.abs(inside - motor).max(-1) < 30).sum() > 20   # the motor cells' outlines, inside the grid
        for _, rgb in LEGEND:   # each colour's swatch in the legend, top right, clear of the grid
            swatch = np.all(frame[:, int(right):] == [int(255 * c) for c in rgb], axis=-1)
            assert swatch.sum() >= 80
    assert shown.scroll > 0 and not np.array_equal(frame, plain.render())


def test_a_12_segment_body_counts_all_its_parts():
    """The grid picture's title said "5 reported parts" for a body of 16: both numbers, said as what they are."""
    from jsonwalker.bodies.drawing import part_labels
    from jsonwalker.bodies.grid_drawing import parts_summary

    body = load_body("bipedal-s12-k2")
    assert parts_summary(body) == "16 parts (5 of them reported in the observation), 15 joints (4 reported), 4 motors"
    texts = [text for text, _, _ in part_labels(body)]
    assert texts == ["Hull", "BackThigh", "BackShin", "FrontThigh", "FrontShin", "Segment0..10"]


def test_grid_picture_labels_do_not_overlap():
    """`grid show` of a 12-segment body: every label's drawn box clear of every other's (before, its eleven
    segment names were printed on top of one another)."""
    import matplotlib.pyplot as plt

    from jsonwalker.bodies.grid_drawing import grid_figure

    fig = grid_figure(load_body("bipedal-s12-k2"))
    fig.canvas.draw()
    boxes = [t.get_window_extent() for t in fig.axes[0].texts if t.get_text()]
    plt.close(fig)
    assert len(boxes) == 6 + 2   # the part labels (the segments as one), the motor cells' (two motors each)
    for a, b in itertools.combinations(boxes, 2):
        assert not a.overlaps(b), (a, b)


def test_cli_grid_show_writes_a_picture(tmp_path):
    from jsonwalker.service.cli import main

    out = tmp_path / "grid.png"
    assert main(["grid", "show", "bipedal", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_rest_features_match_the_env_before_it_moves():
    """At rest the hinges read angle 0 (reference angle = angle_B - angle_A), as the env's joints do."""
    from jsonwalker.bodies.walker import JSONWalker

    env = JSONWalker(body="humanoid")
    env.reset(seed=0)
    env._destroy()  # rebuild the body without the reset's first step
    env._generate_terrain(False)
    env._build()
    rest = BodyGrid(env.body).rest_features()
    angles = [j.angle for j, h in zip(env.joints, env.body.hinges) if h.report_state]
    assert len(angles) > 4
    np.testing.assert_allclose(rest[5 * len(env.body.reported_parts)::2], angles, atol=1e-6)


def test_a_grid_whose_table_the_body_could_overrun_is_refused():
    """Cell coordinates are looked up in a table of +-1024 cells; a body whose joints could carry a part
    beyond half of that (here: a grid of 2 mm cells) is an error naming it, not garbage cells."""
    with pytest.raises(ValueError, match=r"body 'bipedal' .* can reach 2\.\d m from its Hull"):
        BodyGrid(load_body("bipedal"), GridSpec(extent=0.05))
    with pytest.raises(ValueError, match="can reach"):
        JSONWalker(body="bipedal", obs_mode="grid", grid={"extent": 0.05})
    centipede = BodyGrid(load_body("centipede"))
    assert centipede.limit > 50 * max(centipede._reach)  # the default grid: room for the bundled bodies many times over
