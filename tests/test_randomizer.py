"""Body families of the randomizer: determinism, paper dimensions, structure, placement, and that they run."""

import json
import math

import numpy as np
import pytest
from gymnasium.envs.box2d.bipedal_walker import SCALE

from jsonwalker import bodies
from jsonwalker.bodies.geometry import transform
from jsonwalker.bodies.loader import MAX_REACH_PX, parse_body
from jsonwalker.bodies.randomizer import (
    BIPEDAL_CANONICAL,
    CENTIPEDE_CANONICAL,
    CLEARANCE_PX,
    FAMILIES,
    GROUND_Y_PX,
    X_RANGE_PX,
    bipedal,
    centipede,
    family,
)
from jsonwalker.bodies.walker import JSONWalker

CANONICAL = json.loads(bodies.catalog.bundled_path("bipedal").read_text())
GRID_HALF_EXTENT_M = 10.88 / 2


def make(fam, n, seed=0, k=0, tolerance=0.25):
    entries, params = FAMILIES[fam].make(np.random.default_rng([seed, n, k]), n, tolerance)
    return parse_body(entries, f"{fam}-{n}-{k}", name=f"{fam}-{n}-{k}"), entries, params


def world_points(body):
    parts = {p.name: p for p in body.parts}
    return [pt for p in body.parts for f in p.fixtures
            for pt in transform(body.fixtures[f].vertices, p.position, p.angle)], parts


def box_size(body, fixture):
    xs = [x for x, _ in body.fixtures[fixture].vertices]
    ys = [y for _, y in body.fixtures[fixture].vertices]
    return max(xs) - min(xs), max(ys) - min(ys)


def hull_chain(body):
    """Segments from back to front, following the passive hinges (A is the back one)."""
    nxt = {h.body_a: h.body_b for h in body.hinges if not h.enable_motor}
    first = ({h.body_a for h in body.hinges if not h.enable_motor}
             - {h.body_b for h in body.hinges if not h.enable_motor}) or {"Hull"}
    chain = [first.pop()]
    while chain[-1] in nxt:
        chain.append(nxt[chain[-1]])
    return chain


@pytest.mark.parametrize("fam", sorted(FAMILIES))
def test_same_generator_state_gives_the_same_body_and_another_gives_another(fam):
    a = FAMILIES[fam].make(np.random.default_rng([3, 5, 1]), 5, 0.25)
    b = FAMILIES[fam].make(np.random.default_rng([3, 5, 1]), 5, 0.25)
    c = FAMILIES[fam].make(np.random.default_rng([4, 5, 1]), 5, 0.25)
    assert json.dumps(a) == json.dumps(b)
    assert a[1] != c[1] and json.dumps(a[0]) != json.dumps(c[0])


def test_no_global_random_state_is_used_or_disturbed():
    np.random.seed(0)
    before = np.random.get_state()[1].copy()
    first = bipedal(np.random.default_rng(1), 3)
    np.random.seed(12345)  # a different global state must not change the body
    assert bipedal(np.random.default_rng(1), 3) == first
    np.random.seed(0)
    bipedal(np.random.default_rng(1), 3)
    assert (np.random.get_state()[1] == before).all()


def test_zero_tolerance_bipedal_with_one_segment_is_the_canonical_walker():
    body, entries, params = make("bipedal", 1, tolerance=0.0)
    assert {k: v for k, v in params.items() if k != "hull_segment"} == BIPEDAL_CANONICAL
    assert params["hull_segment"] == 0
    hull = sorted(body.fixtures["HullFixture"].vertices)
    # BipedalWalker's hull (x -30..34, y -8..9) scaled to 64 x 16 and centred: flat top, then the nose
    expected = sorted([(-32, -8), (32, -8), (32, 8 - 16 * 8 / 17), (4, 8), (-32, 8)])
    np.testing.assert_allclose(hull, expected, atol=1e-6)
    assert box_size(body, "ThighFixture") == pytest.approx((8, 34))
    assert box_size(body, "ShinFixture") == pytest.approx((6.4, 34))
    canonical = bodies.load_body("bipedal")
    assert [p.name for p in body.parts] == [p.name for p in canonical.parts]
    for ours, theirs in zip(body.hinges, canonical.hinges):
        for field in ("name", "body_a", "body_b", "enable_motor", "enable_limit", "lower_angle", "upper_angle",
                      "max_motor_torque", "motor_speed", "speed", "depth", "report_state"):
            assert getattr(ours, field) == getattr(theirs, field), (ours.name, field)
    for ours, theirs in zip(body.parts, canonical.parts):
        assert (ours.angle, ours.depth, ours.color1, ours.can_touch_ground, ours.report_state) == \
               (theirs.angle, theirs.depth, theirs.color1, theirs.can_touch_ground, theirs.report_state)
    assert body.hull.initial_force_scale == 5
    assert (body.obs_size, body.action_size) == (canonical.obs_size, canonical.action_size)


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 12])
def test_bipedal_structure(n):
    for k in range(4):
        body, entries, params = make("bipedal", n, seed=11, k=k)
        segments = hull_chain(body)
        assert len(segments) == n and len(body.parts) == n + 4
        assert segments.index("Hull") == params["hull_segment"]
        assert [m.name for m in body.motors] == ["BackHip", "BackKnee", "FrontHip", "FrontKnee"]  # v3 order
        assert {m.body_a for m in body.motors if m.name.endswith("Hip")} == {"Hull"}
        passive = [h for h in body.hinges if not h.enable_motor]
        assert len(passive) == n - 1
        for h in passive:
            assert h.enable_limit and (h.lower_angle, h.upper_angle) == (-0.5, 0.2) and not h.report_state
        for p in body.parts:
            if p.name in segments and p.name != "Hull":
                assert not p.report_state and not p.can_touch_ground
        assert [p.name for p in body.reported_parts] == ["Hull", "BackThigh", "BackShin", "FrontThigh", "FrontShin"]
        assert body.obs_size == 43 and body.action_size == 4  # one flat input size for the whole family


@pytest.mark.parametrize("n", [1, 4, 12])
def test_bipedal_dimensions_are_within_the_tolerance_and_are_the_recorded_ones(n):
    tol = 0.25
    for k in range(10):
        body, entries, params = make("bipedal", n, seed=5, k=k, tolerance=tol)
        for name, canonical in BIPEDAL_CANONICAL.items():
            assert canonical * (1 - tol) - 1e-3 <= params[name] <= canonical * (1 + tol) + 1e-3, name
        sizes = [box_size(body, f"{s}Fixture") for s in hull_chain(body)]
        assert sum(w for w, _ in sizes) == pytest.approx(params["hull_width"], abs=1e-5)
        assert all(w == pytest.approx(params["hull_width"] / n, abs=1e-5) for w, _ in sizes)  # equal segments
        assert max(h for _, h in sizes) == pytest.approx(params["hull_height"], abs=1e-5)
        assert box_size(body, "ThighFixture") == pytest.approx(
            (params["upper_leg_width"], params["upper_leg_length"]), abs=1e-5)
        assert box_size(body, "ShinFixture") == pytest.approx(
            (params["lower_leg_width"], params["lower_leg_length"]), abs=1e-5)


def test_legs_go_under_every_segment_from_back_to_front():
    chosen = {bipedal(np.random.default_rng([0, 6, k]), 6)[1]["hull_segment"] for k in range(60)}
    assert chosen == set(range(6))


def test_tolerance_spreads_dimensions():
    widths = [bipedal(np.random.default_rng(s), 2, 0.25)[1]["hull_width"] for s in range(200)]
    assert min(widths) < 64 * 0.8 and max(widths) > 64 * 1.2
    narrow = [bipedal(np.random.default_rng(s), 2, 0.05)[1]["hull_width"] for s in range(50)]
    assert all(64 * 0.95 - 1e-3 <= w <= 64 * 1.05 + 1e-3 for w in narrow)


@pytest.mark.parametrize("n", [1, 2, 5, 12])
def test_centipede_structure(n):
    body, entries, params = make("centipede", n, seed=2)
    assert len(hull_chain(body)) == n and params["hull_segment"] == n // 2
    assert body.action_size == 4 * n and len(body.parts) == 5 * n
    for name, canonical in CENTIPEDE_CANONICAL.items():
        assert canonical * 0.75 - 1e-3 <= params[name] <= canonical * 1.25 + 1e-3
    assert body.hull.initial_force_scale == 5


CASES = [(fam, n) for fam in sorted(FAMILIES) for n in range(1, 13)]


@pytest.mark.parametrize("fam, n", CASES)
def test_parts_start_where_their_joints_put_them_on_the_start_pad(fam, n):
    for k in range(3):
        body, _, _ = make(fam, n, seed=1, k=k)
        points, parts = world_points(body)
        for h in (*body.hinges, *body.welds):
            (ax, ay), = transform([h.anchor_a], parts[h.body_a].position, parts[h.body_a].angle)
            (bx, by), = transform([h.anchor_b], parts[h.body_b].position, parts[h.body_b].angle)
            assert math.hypot(ax - bx, ay - by) < 1e-5, (h.name, (ax, ay), (bx, by))  # no first-step snap
        assert min(y for _, y in points) == pytest.approx(GROUND_Y_PX + CLEARANCE_PX, abs=1e-5)
        assert all(X_RANGE_PX[0] - 1e-6 <= x <= X_RANGE_PX[1] + 1e-6 for x, _ in points)
        hx, hy = body.hull.position
        assert max(max(abs(x - hx), abs(y - hy)) for x, y in points) <= MAX_REACH_PX
        if fam == "bipedal":
            assert hx == 140.0


@pytest.mark.parametrize("fam, n", [(f, n) for f in sorted(FAMILIES) for n in (1, 3, 7, 12)])
def test_bodies_run_and_fit_the_default_grid_after_reset(fam, n):
    body, _, _ = make(fam, n, seed=9, k=n)
    env = JSONWalker(body=body)
    obs, _ = env.reset(seed=n)
    hx, hy = env.hull.position
    points = [tuple(p.position) for p in env.parts]
    points += [tuple(a) for j in env.joints for a in (j.anchorA, j.anchorB)]
    reach = max(max(abs(x - hx), abs(y - hy)) for x, y in points)
    assert reach <= GRID_HALF_EXTENT_M, f"{body.name} reaches {reach:.2f} m from the Hull after reset"
    gap = max(math.dist(tuple(j.anchorA), tuple(j.anchorB)) for j in env.joints) * SCALE
    assert gap < 0.01  # px: nothing snapped together on the reset step
    rng = np.random.default_rng(n)
    for _ in range(60):
        obs, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape))
        assert np.isfinite(obs).all() and np.isfinite(reward)
        if terminated:
            break
    env.close()


@pytest.mark.parametrize("fam", sorted(FAMILIES))
def test_bad_arguments_are_value_errors(fam):
    rng = np.random.default_rng(0)
    for n, tol in ((0, 0.25), (-1, 0.25), (FAMILIES[fam].max_segments + 1, 0.25), (2.5, 0.25),
                   (2, -0.01), (2, 1.0), (2, 1.5)):
        with pytest.raises(ValueError):
            FAMILIES[fam].make(rng, n, tol)
    with pytest.raises(ValueError, match="unknown body family 'nope'.*bipedal"):
        family("nope")
    assert family(fam).make in (bipedal, centipede)
