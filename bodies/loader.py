"""Reading and validating body files: `load_body(source)` -> `Body`, or a `BodyError` naming the fault.

Everything Box2D could choke on is checked here, so that a bad file is an exception with a message
("FILE: entry 'Leg1', field 'Position': ...") rather than an aborted process. The checks:

* the file is a regular file of at most `MAX_BODY_BYTES` (a FIFO or a device is refused unread), and a JSON
  object of named entries (no duplicate entry or field names), each with a known `DataType`;
* required fields are present, every field is known, of the right type, and numbers are finite and within
  +-10,000 px; colours are three numbers in [0, 1];
* `FixtureNames`, `BodyA` and `BodyB` resolve to entries of the right kind; a joint joins two different parts;
* exactly one `DynamicBody` is named `Hull`, and every part is connected to it through joints;
* polygons have 3..8 vertices, are convex, non-degenerate, not self-intersecting; edges have two distinct
  vertices; circles have a radius of at least `MIN_RADIUS_PX`; density is positive (non-negative for edges), friction
  non-negative, restitution in [0, 1]; category bits leave bit 1 (the terrain's) alone;
* `LowerAngle <= UpperAngle`; motors have a positive `Speed` and non-negative `MaxMotorTorque`;
* at least one joint is actuated; every part has some area (not edges only);
* at rest the body lies within `MAX_REACH_PX` of the Hull's origin (so it fits the default body grid) and
  inside the world (x in [0, 2660) px, y in [0, 2000] px).

Joint angles (limits, observation) count from the rest pose as written: each hinge's Box2D reference
angle is `Angle(BodyB) - Angle(BodyA)` in the file, as in BipedalWalker (whose knees therefore start outside
their -1.6..-0.1 limits and snap into them on the first step).

Old files are read as the paper's code wrote them: `ReportState` may be absent (the part reports), a
`Linkage` may give a single world-space `Anchor` instead of two local anchors, and `EdgeShape` fixtures are
real Box2D edges (not polygons).
"""

from __future__ import annotations

import json
import math
import os
from collections import deque
from pathlib import Path
from typing import Any, Callable, Mapping

from jsonwalker.bodies.body import Body, Fixture, Hinge, Part, Weld
from jsonwalker.bodies.geometry import circle_outline, polygon_problem, transform
from jsonwalker.bodies.text import FileReadError, clean, read_regular_file

MAX_BODY_BYTES = 4 << 20  # 4 MiB: a body file is kilobytes; the reads stop there (a FIFO or device is refused)
MAX_ABS_PX = 10_000.0
MAX_REACH_PX = 163.2  # half the default 10.88 m body grid, in pixels
MIN_RADIUS_PX = 0.5  # circles under ~0.4 px spin up until Box2D's solver turns the whole body into NaN
WORLD_X_PX = (0.0, 2660.0)  # the start of the terrain to its finish line
WORLD_Y_PX = (0.0, 2000.0)

DATA_TYPES = ("Fixture", "DynamicBody", "JointMotor", "Linkage")


def _json(value: Any, limit: int = 100) -> str:
    """A value from the file, as JSON (control characters escaped), cut to `limit` characters for a message."""
    text = json.dumps(value)
    return text if len(text) <= limit else f"{text[:limit]}..."


class BodyError(ValueError):
    """A body file is invalid. `source`, `entry` and `field` say where; the message says what."""

    def __init__(self, source: str, message: str, entry: str | None = None, field: str | None = None):
        self.source, self.entry, self.field, self.problem = source, entry, field, message
        where = clean(source)   # names come from the file: control characters would forge terminal lines
        if entry is not None:
            where += f": entry '{clean(entry, 80)}'"
        if field is not None:
            where += f", field '{clean(field, 80)}'"
        super().__init__(f"{where}: {message}")


class _Entry:
    """One entry of a body file, read field by field with type checks that raise BodyError."""

    def __init__(self, source: str, name: str, raw: Any, known: set[str]):
        self.source, self.name = source, name
        if not isinstance(raw, dict):
            raise BodyError(source, f"must be a JSON object, not {type(raw).__name__}", name)
        unknown = sorted(set(raw) - known - {"DataType"})
        if unknown:
            raise BodyError(source, f"unknown field (known fields: {', '.join(sorted(known))})", name, unknown[0])
        self.raw = raw

    def error(self, field: str, message: str) -> BodyError:
        return BodyError(self.source, message, self.name, field)

    def has(self, field: str) -> bool:
        return field in self.raw

    def _get(self, field: str, default: Any) -> Any:
        if field not in self.raw:
            if default is _REQUIRED:
                raise self.error(field, "is required")
            return default
        return self.raw[field]

    def number(self, field: str, default: Any = None, *, check: Callable[[float], str | None] | None = None) -> float:
        value = self._get(field, _REQUIRED if default is None else default)
        value = self._as_number(field, value)
        if check is not None and (problem := check(value)):
            raise self.error(field, f"is {value!r}: {problem}")
        return value

    def _as_number(self, field: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(field, f"must be a number, not {_json(value)}")
        try:
            value = float(value)
        except OverflowError:  # JSON integers may be arbitrarily large
            raise self.error(field, f"is an integer too large for a float: beyond the sane bound of "
                                    f"+-{MAX_ABS_PX:g}") from None
        if not math.isfinite(value):
            raise self.error(field, f"must be finite, not {value}")
        if abs(value) > MAX_ABS_PX:
            raise self.error(field, f"is {value:g}: beyond the sane bound of +-{MAX_ABS_PX:g}")
        return value

    def integer(self, field: str, default: int, lo: int, hi: int) -> int:
        value = self._get(field, default)
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise self.error(field, f"must be an integer in {lo}..{hi}, not {_json(value)}")
        return value

    def boolean(self, field: str, default: Any = None) -> bool:
        value = self._get(field, _REQUIRED if default is None else default)
        if isinstance(value, int) and not isinstance(value, bool) and value in (0, 1):
            value = bool(value)
        if not isinstance(value, bool):
            raise self.error(field, f"must be true or false, not {_json(value)}")
        return value

    def string(self, field: str) -> str:
        value = self._get(field, _REQUIRED)
        if not isinstance(value, str):
            raise self.error(field, f"must be a string (an entry name), not {_json(value)}")
        return value

    def vec2(self, field: str, default: Any = None) -> tuple[float, float]:
        value = self._get(field, _REQUIRED if default is None else default)
        if not isinstance(value, (list, tuple)) or len(value) != 2:
            raise self.error(field, f"must be a pair [x, y], not {_json(value)}")
        return (self._as_number(field, value[0]), self._as_number(field, value[1]))

    def color(self, field: str, default: tuple[float, float, float]) -> tuple[float, float, float]:
        value = self._get(field, default)
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            raise self.error(field, f"must be [r, g, b] with components in [0, 1], not {_json(value)}")
        rgb = tuple(self._as_number(field, c) for c in value)
        if not all(0.0 <= c <= 1.0 for c in rgb):
            raise self.error(field, f"components must be in [0, 1], not {_json(value)}")
        return rgb  # type: ignore[return-value]


_REQUIRED = object()


def _finite(x: int | float) -> bool:
    """`math.isfinite`, also for the arbitrarily large integers JSON allows (which overflow `float()`)."""
    return isinstance(x, int) or math.isfinite(x)


def _positive(v: float) -> str | None:
    return None if v > 0 else "must be positive"


def _non_negative(v: float) -> str | None:
    return None if v >= 0 else "must not be negative"


def _unit(v: float) -> str | None:
    return None if 0 <= v <= 1 else "must be in [0, 1]"


_FIXTURE_FIELDS = {"FixtureShape", "Friction", "Density", "Restitution", "CategoryBits", "MaskBits"}
_PART_FIELDS = {
    "Position", "Angle", "FixtureNames", "Color1", "Color2", "CanTouchGround",
    "InitialForceScale", "Depth", "ReportState",
}
_HINGE_FIELDS = {
    "BodyA", "BodyB", "LocalAnchorA", "LocalAnchorB", "EnableMotor", "EnableLimit", "LowerAngle",
    "UpperAngle", "MaxMotorTorque", "MotorSpeed", "Speed", "Depth", "ReportState",
}
_WELD_FIELDS = {
    "BodyA", "BodyB", "LocalAnchorA", "LocalAnchorB", "Anchor", "ReferenceAngle", "FrequencyHz",
    "DampingRatio", "Depth",
}


def _read_fixture(e: _Entry) -> Fixture:
    shape = e._get("FixtureShape", _REQUIRED)
    if not isinstance(shape, dict):
        raise e.error("FixtureShape", "must be an object with a 'Type'")
    kind = shape.get("Type")
    density_check = _positive
    if kind == "CircleShape":
        radius = shape.get("Radius")
        if isinstance(radius, bool) or not isinstance(radius, (int, float)) or not _finite(radius):
            raise e.error("FixtureShape.Radius", f"must be a finite number, not {_json(radius)}")
        if not MIN_RADIUS_PX <= radius <= MAX_REACH_PX:
            raise e.error("FixtureShape.Radius", f"is {radius}: must be in [{MIN_RADIUS_PX}, {MAX_REACH_PX}] px")
        kwargs: dict[str, Any] = {"shape": "circle", "radius": float(radius)}
    elif kind in ("PolygonShape", "EdgeShape"):
        raw = shape.get("Vertices")
        if not isinstance(raw, list):
            raise e.error("FixtureShape.Vertices", f"must be a list of [x, y] pairs, not {_json(raw)}")
        verts = []
        for i, v in enumerate(raw):
            if not (isinstance(v, list) and len(v) == 2 and all(
                    isinstance(c, (int, float)) and not isinstance(c, bool) for c in v)):
                raise e.error(f"FixtureShape.Vertices[{i}]", f"must be a pair of numbers, not {_json(v)}")
            if not all(_finite(c) and abs(c) <= MAX_REACH_PX for c in v):
                raise e.error(f"FixtureShape.Vertices[{i}]", f"is {v}: coordinates must be finite and within "
                                                              f"+-{MAX_REACH_PX} px of the part's origin")
            verts.append((float(v[0]), float(v[1])))
        if kind == "PolygonShape":
            if problem := polygon_problem(verts):
                raise e.error("FixtureShape.Vertices", f"polygon {problem}")
            kwargs = {"shape": "polygon", "vertices": tuple(verts)}
        else:
            if len(verts) != 2 or math.dist(*verts) < 0.5:
                raise e.error("FixtureShape.Vertices", "an EdgeShape needs exactly two distinct vertices")
            kwargs = {"shape": "edge", "vertices": tuple(verts)}
            density_check = _non_negative
    else:
        raise e.error("FixtureShape.Type", f"unknown shape type {_json(kind)} "
                                           "(PolygonShape, CircleShape or EdgeShape)")
    allowed = {"Type", "Radius"} if kind == "CircleShape" else {"Type", "Vertices"}
    unknown = set(shape) - allowed
    if unknown:
        raise e.error(f"FixtureShape.{sorted(unknown)[0]}",
                      f"unknown field for a {kind} (its fields: {', '.join(sorted(allowed))})")
    category = e.integer("CategoryBits", 0x0020, 0, 0xFFFF)
    if category & 0x0001:
        raise e.error("CategoryBits", f"is {category}: bit 1 is the terrain's category (lidar and contacts "
                                      "would take this part for ground)")
    return Fixture(
        name=e.name,
        friction=e.number("Friction", 0.2, check=_non_negative),
        density=e.number("Density", check=density_check),
        restitution=e.number("Restitution", 0.0, check=_unit),
        category_bits=category,
        mask_bits=e.integer("MaskBits", 0x0001, 0, 0xFFFF),
        **kwargs,
    )


def _read_part(e: _Entry, fixtures: Mapping[str, Fixture]) -> Part:
    names = e._get("FixtureNames", _REQUIRED)
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise e.error("FixtureNames", f"must be a non-empty list of fixture names, not {_json(names)}")
    for n in names:
        if n not in fixtures:
            raise e.error("FixtureNames", f"'{n}' is not a Fixture entry of this file")
    if all(fixtures[n].shape == "edge" for n in names):
        raise e.error("FixtureNames", "only EdgeShapes: the part has no area, so no mass")
    part = Part(
        name=e.name,
        position=e.vec2("Position"),
        angle=e.number("Angle", 0.0),
        fixtures=tuple(names),
        color1=e.color("Color1", (0.5, 0.4, 0.9)),
        color2=e.color("Color2", (0.3, 0.3, 0.5)),
        can_touch_ground=e.boolean("CanTouchGround", True),
        initial_force_scale=e.number("InitialForceScale", 0.0, check=_non_negative),
        depth=e.integer("Depth", 0, 0, 1),
        report_state=e.boolean("ReportState", True),
    )
    return part


def _read_hinge(e: _Entry) -> Hinge:
    motor = e.boolean("EnableMotor", False)
    limit = e.boolean("EnableLimit", False)
    lower = e.number("LowerAngle", None if limit else 0.0)
    upper = e.number("UpperAngle", None if limit else 0.0)
    if limit and lower > upper:
        raise e.error("UpperAngle", f"is {upper}, below LowerAngle {lower}: limits reversed")
    return Hinge(
        name=e.name,
        body_a=e.string("BodyA"),
        body_b=e.string("BodyB"),
        anchor_a=e.vec2("LocalAnchorA"),
        anchor_b=e.vec2("LocalAnchorB"),
        enable_motor=motor,
        enable_limit=limit,
        lower_angle=lower,
        upper_angle=upper,
        max_motor_torque=e.number("MaxMotorTorque", None if motor else 0.0, check=_non_negative),
        motor_speed=e.number("MotorSpeed", 0.0),
        speed=e.number("Speed", None if motor else 1.0, check=_positive),
        depth=e.integer("Depth", 0, 0, 1),
        report_state=e.boolean("ReportState", True),
    )


def _read_weld(e: _Entry, parts: Mapping[str, Part]) -> Weld:
    a_name, b_name = e.string("BodyA"), e.string("BodyB")
    for field, n in (("BodyA", a_name), ("BodyB", b_name)):
        if n not in parts:
            raise e.error(field, f"'{n}' is not a DynamicBody entry of this file")
    a, b = parts[a_name], parts[b_name]
    if e.has("Anchor"):
        if e.has("LocalAnchorA") or e.has("LocalAnchorB"):
            raise e.error("Anchor", "give either Anchor (world point) or LocalAnchorA and LocalAnchorB, not both")
        ax, ay = e.vec2("Anchor")
        anchor_a = _to_local((ax, ay), a)
        anchor_b = _to_local((ax, ay), b)
    else:
        anchor_a, anchor_b = e.vec2("LocalAnchorA"), e.vec2("LocalAnchorB")
    return Weld(
        name=e.name,
        body_a=a_name,
        body_b=b_name,
        anchor_a=anchor_a,
        anchor_b=anchor_b,
        reference_angle=e.number("ReferenceAngle", b.angle - a.angle),
        frequency_hz=e.number("FrequencyHz", 0.0, check=_non_negative),
        damping_ratio=e.number("DampingRatio", 0.0, check=_non_negative),
    )


def _to_local(point: tuple[float, float], part: Part) -> tuple[float, float]:
    dx, dy = point[0] - part.position[0], point[1] - part.position[1]
    c, s = math.cos(part.angle), math.sin(part.angle)
    return (c * dx + s * dy, -s * dx + c * dy)


class _Object(dict):
    """A decoded JSON object that remembers the first key it saw twice (json keeps only the last value)."""

    duplicate: str | None = None


def _keep_duplicates(pairs: list[tuple[str, Any]]) -> _Object:
    obj = _Object()
    for k, v in pairs:
        if k in obj and obj.duplicate is None:
            obj.duplicate = k
        obj[k] = v
    return obj


def _duplicate_field(value: Any, prefix: str = "") -> str | None:
    """The first repeated key in the objects nested in `value`, dotted like 'FixtureShape.Type'."""
    if not isinstance(value, _Object):
        return None
    if value.duplicate is not None:
        return prefix + value.duplicate
    return next((d for k, v in value.items() if (d := _duplicate_field(v, f"{prefix}{k}."))), None)


def parse_body(raw: Any, source: str, name: str = "body") -> Body:
    """Validate a decoded body file (a dict) and build the `Body`."""
    if not isinstance(raw, dict):
        raise BodyError(source, f"a body file must be a JSON object of named entries, not {type(raw).__name__}")
    if not raw:
        raise BodyError(source, "the file has no entries")
    kinds: dict[str, str] = {}
    for key, entry in raw.items():
        if not isinstance(entry, dict):
            raise BodyError(source, f"must be a JSON object, not {type(entry).__name__}", key)
        kind = entry.get("DataType")
        if kind not in DATA_TYPES:
            raise BodyError(source, f"unknown DataType {_json(kind)} (one of {', '.join(DATA_TYPES)})",
                            key, "DataType")
        kinds[key] = kind

    fixtures = {k: _read_fixture(_Entry(source, k, raw[k], _FIXTURE_FIELDS)) for k in raw if kinds[k] == "Fixture"}
    parts = {k: _read_part(_Entry(source, k, raw[k], _PART_FIELDS), fixtures)
             for k in raw if kinds[k] == "DynamicBody"}
    hinges = [_read_hinge(_Entry(source, k, raw[k], _HINGE_FIELDS)) for k in raw if kinds[k] == "JointMotor"]
    welds = [_read_weld(_Entry(source, k, raw[k], _WELD_FIELDS), parts) for k in raw if kinds[k] == "Linkage"]

    if "Hull" not in parts:
        what = f"'Hull' is a {kinds['Hull']} entry" if "Hull" in kinds else "no DynamicBody is named 'Hull'"
        raise BodyError(source, f"{what}; the body needs exactly one DynamicBody called Hull")
    for joint in (*hinges, *welds):
        for field, n in (("BodyA", joint.body_a), ("BodyB", joint.body_b)):
            if n not in parts:
                raise BodyError(source, f"'{n}' is not a DynamicBody entry of this file", joint.name, field)
        if joint.body_a == joint.body_b:
            raise BodyError(source, f"joins '{joint.body_a}' to itself", joint.name, "BodyB")
    if not any(h.enable_motor for h in hinges):
        raise BodyError(source, "no JointMotor has EnableMotor true: the body has nothing to act with")

    _check_connected(source, parts, [*hinges, *welds])
    _check_extent(source, parts, fixtures)
    return Body(name=name, source=source, fixtures=fixtures, parts=tuple(parts.values()), hinges=tuple(hinges),
                welds=tuple(welds), entry_order=tuple(k for k in raw if kinds[k] != "Fixture"))


def _check_connected(source: str, parts: Mapping[str, Part], joints: list[Hinge | Weld]) -> None:
    neighbours: dict[str, set[str]] = {p: set() for p in parts}
    for j in joints:
        neighbours[j.body_a].add(j.body_b)
        neighbours[j.body_b].add(j.body_a)
    reached, todo = {"Hull"}, deque(["Hull"])
    while todo:
        for n in neighbours[todo.popleft()] - reached:
            reached.add(n)
            todo.append(n)
    for p in parts:
        if p not in reached:
            raise BodyError(source, "is not connected to the Hull by any chain of joints", p)


def _check_extent(source: str, parts: Mapping[str, Part], fixtures: Mapping[str, Fixture]) -> None:
    hx, hy = parts["Hull"].position
    for p in parts.values():
        for fname in p.fixtures:
            f = fixtures[fname]
            local = list(f.vertices) if f.shape != "circle" else circle_outline(f.radius)
            for x, y in transform(local, p.position, p.angle):
                reach = max(abs(x - hx), abs(y - hy))
                if reach > MAX_REACH_PX:
                    raise BodyError(source, f"reaches {reach:.0f} px from the Hull's origin at rest; at most "
                                            f"{MAX_REACH_PX} px fit the default body grid", p.name, "Position")
                if not (WORLD_X_PX[0] <= x < WORLD_X_PX[1] and WORLD_Y_PX[0] <= y <= WORLD_Y_PX[1]):
                    raise BodyError(source, f"fixture '{fname}' lies at ({x:.0f}, {y:.0f}) px, outside the world "
                                            f"(x in [0, {WORLD_X_PX[1]:g}), y in [0, {WORLD_Y_PX[1]:g}])",
                                    p.name, "Position")


def load_body(source: "str | os.PathLike[str] | Mapping[str, Any] | Body") -> Body:
    """A validated `Body` from a bundled name (see `bodies.list_bodies()`), a JSON file path, or a dict.

    Raises `BodyError` (a ValueError) naming the file, entry and field at fault, also for a source of another type.
    """
    from jsonwalker.bodies.catalog import bundled_path

    if isinstance(source, Body):
        return source
    if isinstance(source, Mapping):
        return parse_body(dict(source), "<dict>")
    if not isinstance(source, (str, os.PathLike)):
        raise BodyError(f"<{type(source).__name__}>", "a body is a bundled name, a JSON file path, a dict or a Body, "
                                                    f"not {type(source).__name__} {source!r:.60}")
    label = clean(str(source))
    try:
        path = bundled_path(str(source)) or Path(source)
    except ValueError as exc:  # a name two bundled datasets share
        raise BodyError(label, str(exc)) from None
    try:
        text = read_regular_file(path, MAX_BODY_BYTES, "body file").decode("utf-8")
    except FileReadError as exc:
        if str(exc) == "no such file":
            from jsonwalker.bodies.catalog import list_bodies

            raise BodyError(label, f"no such file, not a bundled body ({', '.join(list_bodies())}) and not a body of "
                                   "a bundled dataset (names as `jsonwalker bodies sheet DATASET` shows them, e.g. "
                                   "bipedal-s01-k0)") from None
        raise BodyError(label, str(exc)) from None
    except UnicodeDecodeError as exc:
        raise BodyError(label, f"cannot read: {exc}") from None
    try:
        raw = json.loads(text, object_pairs_hook=_keep_duplicates)
    except json.JSONDecodeError as exc:
        raise BodyError(label, f"invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from None
    except (ValueError, RecursionError) as exc:  # an integer of over 4300 digits; nesting too deep
        raise BodyError(label, f"invalid JSON: {exc}") from None
    if isinstance(raw, _Object):
        if raw.duplicate is not None:
            raise BodyError(label, "appears twice in the file (entry names must be unique)", raw.duplicate)
        for key, entry in raw.items():
            if field := _duplicate_field(entry):
                raise BodyError(label, "appears twice in this entry (field names must be unique)", key, field)
    return parse_body(raw, label, name=path.stem)
