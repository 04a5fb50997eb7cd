"""Randomized bodies: families of walkers whose dimensions are drawn around a canonical size.

A family is a plain function `make(rng, n_segments, tolerance) -> (entries, params)`: `rng` is a
`numpy.random.Generator` (the only source of randomness: no global random state), `n_segments` the number
of body segments, `tolerance` the relative spread of every sampled dimension (each is drawn uniformly in
`canonical * [1 - tolerance, 1 + tolerance]`). `entries` is the body in the file format (a dict, ready for
`bodies.body.dumps_body` or `bodies.load_body`); `params` records every sampled dimension (pixels) and the
index of the segment that became the `Hull` (segments are counted from the back, index 0).

`FAMILIES` names them:

* `bipedal` (paper appendix A): the canonical BipedalWalker hull shape, 64 x 16 px, cut into n equal
  segments joined by passive, limited hinges (-0.5..0.2 rad; neither actuated nor reported); a pair of
  two-part legs (upper 8 x 34, lower 6.4 x 34 px) under one randomly chosen segment, which becomes the
  `Hull`. Key order is bipedal.json's (Hull, back leg, front leg: the same 43-number observation and the
  same 4 motors in v3 order for every n), then the other segments and the flexible joints.
* `centipede`: a long body of n segments (14 x 10 px each) on a spine of passive, limited hinges, each
  segment carrying a pair of two-part legs (upper 3 x 16, lower 2.4 x 16 px): 2n legs, 4n motors. The
  middle segment is the `Hull`; everything is reported.

Every part starts exactly where its joints put it (world anchor points coincide, so Box2D does not snap the
body together on the first step), the lowest point `CLEARANCE_PX` above the start pad and the whole body on
the pad, within `X_RANGE_PX`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from jsonwalker.bodies.body import Vec2
from jsonwalker.bodies.geometry import transform

GROUND_Y_PX = 100.0  # the start pad: BipedalWalker's TERRAIN_HEIGHT (VIEWPORT_H / SCALE / 4 m) in pixels
CLEARANCE_PX = 8.0  # the canonical walker's feet start this far above the pad
HULL_X_PX = 140.0  # where the Hull starts (v3: TERRAIN_STARTPAD * TERRAIN_STEP / 2)
X_RANGE_PX = (20.0, 270.0)  # the flat start pad, with a margin
DIGITS = 6  # positions and vertices are rounded to 1e-6 px, so files are the same on every platform

Entries = dict[str, Any]
Params = dict[str, Any]

# The canonical BipedalWalker hull, x -30..34 and y -8..9 px: flat on top for its back 36/64, then sloping
# down to the nose, which is 8/17 of the height lower. Randomized hulls keep this profile, scaled.
_NOSE_START = 36.0 / 64.0
_NOSE_DROP = 8.0 / 17.0

_HULL_COLORS = ([0.498, 0.2, 0.898], [0.298, 0.298, 0.498])
_SEGMENT_COLORS = ([0.62, 0.5, 0.92], [0.298, 0.298, 0.498])
_BACK_LEG_COLORS = ([0.698, 0.3961, 0.5961], [0.498, 0.298, 0.3961])
_FRONT_LEG_COLORS = ([0.502, 0.2, 0.4], [0.302, 0.102, 0.2])


def _draw(rng: np.random.Generator, canonical: dict[str, float], tolerance: float) -> dict[str, float]:
    """Each canonical dimension times uniform(1 - tol, 1 + tol), rounded to 0.001 px; drawn in key order."""
    return {k: round(float(v * rng.uniform(1.0 - tolerance, 1.0 + tolerance)), 3) for k, v in canonical.items()}


def _check_args(n_segments: int, tolerance: float, max_segments: int, family: str) -> None:
    if isinstance(n_segments, bool) or not isinstance(n_segments, (int, np.integer)) \
            or not 1 <= n_segments <= max_segments:
        raise ValueError(f"{family}: segment count must be an integer in 1..{max_segments}, not {n_segments!r}")
    if not 0.0 <= tolerance < 1.0:
        raise ValueError(f"{family}: tolerance must be in [0, 1), not {tolerance!r}")


# -- building blocks (Hull-relative pixels, angles in radians) ----------------------------------------------


def _fixture(vertices: list[Vec2], density: float, friction: float) -> dict[str, Any]:
    return {
        "DataType": "Fixture",
        "FixtureShape": {"Type": "PolygonShape", "Vertices": [list(v) for v in vertices]},
        "Friction": friction,
        "Density": density,
        "Restitution": 0.0,
        "CategoryBits": 32,
        "MaskBits": 1,
    }


def _box(width: float, height: float) -> list[Vec2]:
    hx, hy = width / 2, height / 2
    return [(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)]


def _part(position: Vec2, angle: float, fixture: str, colors: tuple[list[float], list[float]], *,
          can_touch_ground: bool, depth: int, report: bool, push: float = 0.0) -> dict[str, Any]:
    entry = {
        "DataType": "DynamicBody",
        "Position": list(position),
        "Angle": angle,
        "FixtureNames": [fixture],
        "Color1": list(colors[0]),
        "Color2": list(colors[1]),
        "CanTouchGround": can_touch_ground,
        "InitialForceScale": push,
        "Depth": depth,
        "ReportState": report,
    }
    return entry


def _hinge(a: str, b: str, anchor_a: Vec2, anchor_b: Vec2, *, motor: bool, lower: float, upper: float,
           torque: float, motor_speed: float, speed: float, depth: int, report: bool) -> dict[str, Any]:
    return {
        "DataType": "JointMotor",
        "BodyA": a,
        "BodyB": b,
        "LocalAnchorA": list(anchor_a),
        "LocalAnchorB": list(anchor_b),
        "EnableMotor": motor,
        "EnableLimit": True,
        "LowerAngle": lower,
        "UpperAngle": upper,
        "MaxMotorTorque": torque,
        "MotorSpeed": motor_speed,
        "Speed": speed,
        "Depth": depth,
        "ReportState": report,
    }


def _passive(a: str, b: str, anchor_a: Vec2, anchor_b: Vec2, lower: float, upper: float,
             report: bool) -> dict[str, Any]:
    return _hinge(a, b, anchor_a, anchor_b, motor=False, lower=lower, upper=upper, torque=0.0, motor_speed=0.0,
                  speed=1.0, depth=0, report=report)


def _hang(anchor: Vec2, angle: float, anchor_local: Vec2) -> Vec2:
    """The position of a part at `angle` whose local point `anchor_local` lies on the world point `anchor`."""
    (dx, dy), = transform([anchor_local], (0.0, 0.0), angle)
    return (anchor[0] - dx, anchor[1] - dy)


def _leg(entries: Entries, prefix: str, parent: str, parent_pos: Vec2, hip_local: Vec2, angle: float,
         upper: tuple[float, float], lower: tuple[float, float], fixtures: tuple[str, str], *, depth: int,
         colors: tuple[list[float], list[float]], hip: dict[str, float], knee: dict[str, float],
         hip_motor_speed: float) -> None:
    """A two-part leg hanging at `angle` from `hip_local` (on an unrotated `parent`): thigh, hip, shin, knee."""
    hip_world = (parent_pos[0] + hip_local[0], parent_pos[1] + hip_local[1])
    (_, ul), (_, ll) = upper, lower
    thigh = _hang(hip_world, angle, (0.0, ul / 2))
    (knee_world,) = transform([(0.0, -ul / 2)], thigh, angle)
    shin = _hang(knee_world, angle, (0.0, ll / 2))
    entries[f"{prefix}Thigh"] = _part(thigh, angle, fixtures[0], colors, can_touch_ground=True, depth=depth,
                                      report=True)
    entries[f"{prefix}Hip"] = _hinge(parent, f"{prefix}Thigh", hip_local, (0.0, ul / 2), motor=True,
                                     motor_speed=hip_motor_speed, depth=depth, report=True, **hip)
    entries[f"{prefix}Shin"] = _part(shin, angle, fixtures[1], colors, can_touch_ground=True, depth=depth,
                                     report=True)
    entries[f"{prefix}Knee"] = _hinge(f"{prefix}Thigh", f"{prefix}Shin", (0.0, -ul / 2), (0.0, ll / 2),
                                      motor=True, motor_speed=1.0, depth=depth, report=True, **knee)


def _place(entries: Entries) -> Entries:
    """Translate the body (built around the Hull at the origin) onto the start pad; round the numbers.

    The lowest fixture point ends `CLEARANCE_PX` above the pad, the Hull at x = `HULL_X_PX` unless that
    would put part of the body off `X_RANGE_PX`, in which case the body is shifted just enough.
    """
    points = []
    for e in entries.values():
        if e["DataType"] == "DynamicBody":
            for fixture in e["FixtureNames"]:
                verts = entries[fixture]["FixtureShape"]["Vertices"]
                points += transform([tuple(v) for v in verts], tuple(e["Position"]), e["Angle"])
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    dx = HULL_X_PX
    dx += max(0.0, X_RANGE_PX[0] - (min(xs) + dx)) - max(0.0, max(xs) + dx - X_RANGE_PX[1])
    if min(xs) + dx < X_RANGE_PX[0]:
        raise ValueError(f"body is {max(xs) - min(xs):.0f} px long: it does not fit the start pad "
                         f"({X_RANGE_PX[1] - X_RANGE_PX[0]:g} px)")
    dy = GROUND_Y_PX + CLEARANCE_PX - min(ys)
    for e in entries.values():
        if e["DataType"] == "DynamicBody":
            x, y = e["Position"]
            e["Position"] = [_r(x + dx), _r(y + dy)]
        elif e["DataType"] == "JointMotor":
            e["LocalAnchorA"] = [_r(c) for c in e["LocalAnchorA"]]
            e["LocalAnchorB"] = [_r(c) for c in e["LocalAnchorB"]]
        elif e["DataType"] == "Fixture":
            e["FixtureShape"]["Vertices"] = [[_r(c) for c in v] for v in e["FixtureShape"]["Vertices"]]
    return entries


def _r(x: float) -> float:
    return round(float(x), DIGITS) + 0.0  # + 0.0: no "-0.0" in files


# -- bipedal -------------------------------------------------------------------------------------------------

BIPEDAL_CANONICAL = {
    "hull_width": 64.0,
    "hull_height": 16.0,
    "upper_leg_width": 8.0,
    "upper_leg_length": 34.0,
    "lower_leg_width": 6.4,
    "lower_leg_length": 34.0,
}
BIPEDAL_FLEX_LIMITS = (-0.5, 0.2)
BIPEDAL_MAX_SEGMENTS = 24
_HIP = {"lower": -0.8, "upper": 1.1, "torque": 80.0, "speed": 4.0}
_KNEE = {"lower": -1.6, "upper": -0.1, "torque": 80.0, "speed": 6.0}
_LEG_ANGLE = 0.05


def hull_segment_outlines(width: float, height: float, n: int) -> list[list[Vec2]]:
    """The canonical hull profile scaled to width x height, cut into n equal slices; each slice's vertices
    (counter-clockwise) relative to the centre of its bounding box (the segment's origin), back to front."""
    w = width / n
    bottom, top = -height / 2, height / 2

    def top_at(x: float) -> float:  # x from the back end
        u = x / width
        return top if u <= _NOSE_START else top - _NOSE_DROP * height * (u - _NOSE_START) / (1 - _NOSE_START)

    outlines = []
    for i in range(n):
        x0, x1, cx = i * w, (i + 1) * w, (i + 0.5) * w
        verts = [(-w / 2, bottom), (w / 2, bottom), (w / 2, top_at(x1))]
        xb = _NOSE_START * width
        if x0 + 0.5 < xb < x1 - 0.5:  # the bend of the profile, unless it is too close to an edge
            verts.append((xb - cx, top))
        verts.append((-w / 2, top_at(x0)))
        outlines.append(verts)
    return outlines


def bipedal(rng: np.random.Generator, n_segments: int, tolerance: float = 0.25) -> tuple[Entries, Params]:
    """A BipedalWalker with its hull cut into `n_segments` flexible segments and the legs under a random one.

    Draws, in this order: hull width and height, upper leg width and length, lower leg width and length,
    then the index of the segment the legs attach to (uniform over the n segments).
    """
    _check_args(n_segments, tolerance, BIPEDAL_MAX_SEGMENTS, "bipedal")
    n = int(n_segments)
    dims = _draw(rng, BIPEDAL_CANONICAL, tolerance)
    hull_index = int(rng.integers(n))
    W, H = dims["hull_width"], dims["hull_height"]
    w = W / n
    names = ["Hull" if i == hull_index else f"Segment{i}" for i in range(n)]
    outlines = hull_segment_outlines(W, H, n)
    centres = [((i - hull_index) * w, 0.0) for i in range(n)]

    entries: Entries = {}
    for i, name in enumerate(names):
        entries[f"{name}Fixture"] = _fixture(outlines[i], density=5.0, friction=0.1)
    upper = (dims["upper_leg_width"], dims["upper_leg_length"])
    lower = (dims["lower_leg_width"], dims["lower_leg_length"])
    entries["ThighFixture"] = _fixture(_box(*upper), density=1.0, friction=0.2)
    entries["ShinFixture"] = _fixture(_box(*lower), density=1.0, friction=0.2)

    entries["Hull"] = _part((0.0, 0.0), 0.0, "HullFixture", _HULL_COLORS, can_touch_ground=False, depth=0,
                            report=True, push=5.0)
    for prefix, angle, depth, colors, hip_speed in (("Back", -_LEG_ANGLE, 1, _BACK_LEG_COLORS, -1.0),
                                                    ("Front", _LEG_ANGLE, 0, _FRONT_LEG_COLORS, 1.0)):
        _leg(entries, prefix, "Hull", (0.0, 0.0), (0.0, -H / 2), angle, upper, lower,
             ("ThighFixture", "ShinFixture"), depth=depth, colors=colors, hip=_HIP, knee=_KNEE,
             hip_motor_speed=hip_speed)
    for i, name in enumerate(names):
        if name != "Hull":
            entries[name] = _part(centres[i], 0.0, f"{name}Fixture", _SEGMENT_COLORS, can_touch_ground=False,
                                  depth=0, report=False)
    for i in range(n - 1):  # anchored at the midpoint of the edge the two segments share
        mid = (-H / 2 + outlines[i][2][1]) / 2  # outlines[i][2]: the top of segment i's front edge
        entries[f"Flex{i}"] = _passive(names[i], names[i + 1], (w / 2, mid), (-w / 2, mid),
                                       *BIPEDAL_FLEX_LIMITS, report=False)
    params: Params = {**dims, "hull_segment": hull_index}
    return _place(entries), params


# -- centipede -----------------------------------------------------------------------------------------------

CENTIPEDE_CANONICAL = {
    "segment_length": 14.0,
    "segment_height": 10.0,
    "upper_leg_width": 3.0,
    "upper_leg_length": 16.0,
    "lower_leg_width": 2.4,
    "lower_leg_length": 16.0,
}
CENTIPEDE_SPINE_LIMITS = (-0.25, 0.25)
CENTIPEDE_MAX_SEGMENTS = 12  # 12 segments at +25% are 210 px: the longest that fits the start pad
_C_HIP = {"lower": -0.8, "upper": 0.8, "torque": 40.0, "speed": 4.0}
_C_KNEE = {"lower": -1.2, "upper": 0.2, "torque": 40.0, "speed": 6.0}
_C_LEG_ANGLE = 0.15


def centipede(rng: np.random.Generator, n_segments: int, tolerance: float = 0.25) -> tuple[Entries, Params]:
    """A long body of `n_segments` segments on a flexible spine, with a pair of two-part legs on each.

    Draws, in this order: segment length and height, upper leg width and length, lower leg width and
    length (shared by all segments and legs). The Hull is the middle segment (index n // 2).
    """
    _check_args(n_segments, tolerance, CENTIPEDE_MAX_SEGMENTS, "centipede")
    n = int(n_segments)
    dims = _draw(rng, CENTIPEDE_CANONICAL, tolerance)
    hull_index = n // 2
    L, H = dims["segment_length"], dims["segment_height"]
    upper = (dims["upper_leg_width"], dims["upper_leg_length"])
    lower = (dims["lower_leg_width"], dims["lower_leg_length"])
    names = ["Hull" if i == hull_index else f"Segment{i}" for i in range(n)]

    entries: Entries = {
        "SegmentFixture": _fixture(_box(L, H), density=5.0, friction=0.1),
        "ThighFixture": _fixture(_box(*upper), density=1.0, friction=0.2),
        "ShinFixture": _fixture(_box(*lower), density=1.0, friction=0.2),
    }
    for i, name in enumerate(names):
        centre = ((i - hull_index) * L, 0.0)
        hull = name == "Hull"
        entries[name] = _part(centre, 0.0, "SegmentFixture", _HULL_COLORS if hull else _SEGMENT_COLORS,
                              can_touch_ground=False, depth=0, report=True, push=5.0 if hull else 0.0)
        if i > 0:
            entries[f"Spine{i - 1}"] = _passive(names[i - 1], name, (L / 2, 0.0), (-L / 2, 0.0),
                                                *CENTIPEDE_SPINE_LIMITS, report=True)
        for side, angle, depth, colors, hip_speed in (("Back", -_C_LEG_ANGLE, 1, _BACK_LEG_COLORS, -1.0),
                                                      ("Front", _C_LEG_ANGLE, 0, _FRONT_LEG_COLORS, 1.0)):
            _leg(entries, f"Leg{i}{side}", name, centre, (0.0, -H / 2), angle, upper, lower,
                 ("ThighFixture", "ShinFixture"), depth=depth, colors=colors, hip=_C_HIP, knee=_C_KNEE,
                 hip_motor_speed=hip_speed)
    params: Params = {**dims, "hull_segment": hull_index}
    return _place(entries), params


# -- registry ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Family:
    """A body family: its generator function, the largest segment count it supports, and a summary."""

    make: Callable[[np.random.Generator, int, float], tuple[Entries, Params]]
    max_segments: int
    summary: str


FAMILIES: dict[str, Family] = {
    "bipedal": Family(bipedal, BIPEDAL_MAX_SEGMENTS,
                      "BipedalWalker with a segmented, flexible hull; legs under a random segment"),
    "centipede": Family(centipede, CENTIPEDE_MAX_SEGMENTS,
                        "long flexible body, a pair of two-part legs on every segment"),
}


def family(name: str) -> Family:
    """The family called `name`, or a ValueError listing the known ones."""
    try:
        return FAMILIES[name]
    except KeyError:
        raise ValueError(f"unknown body family {name!r} (known: {', '.join(sorted(FAMILIES))})") from None
