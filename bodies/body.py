"""The validated, immutable robot body that `bodies.load_body` returns.

Units are the file's: positions, vertices and radii in pixels (Box2D metres = pixels / SCALE), angles in
radians. Order matters and is the file's key order: it fixes the order of parts and joints in the flat
observation and of actuated joints in the action vector.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType
from typing import Any, Mapping, Sequence

Vec2 = tuple[float, float]
RGB = tuple[float, float, float]


@dataclass(frozen=True)
class Fixture:
    """A shape with material. `shape` is "polygon", "circle" or "edge" (old files)."""

    name: str
    shape: str
    vertices: tuple[Vec2, ...] = ()
    radius: float = 0.0
    friction: float = 0.2
    density: float = 1.0
    restitution: float = 0.0
    category_bits: int = 0x0020
    mask_bits: int = 0x0001


@dataclass(frozen=True)
class Part:
    """A `DynamicBody` entry: one rigid part of the robot."""

    name: str
    position: Vec2
    angle: float
    fixtures: tuple[str, ...]
    color1: RGB = (0.5, 0.4, 0.9)
    color2: RGB = (0.3, 0.3, 0.5)
    can_touch_ground: bool = True
    initial_force_scale: float = 0.0
    depth: int = 0
    report_state: bool = True


@dataclass(frozen=True)
class Hinge:
    """A `JointMotor` entry: a revolute joint, actuated when `enable_motor` is true."""

    name: str
    body_a: str
    body_b: str
    anchor_a: Vec2
    anchor_b: Vec2
    enable_motor: bool
    enable_limit: bool = False
    lower_angle: float = 0.0
    upper_angle: float = 0.0
    max_motor_torque: float = 0.0
    motor_speed: float = 0.0
    speed: float = 1.0
    depth: int = 0
    report_state: bool = True


@dataclass(frozen=True)
class Weld:
    """A `Linkage` entry: a weld joint keeping two parts at their file-given relative pose."""

    name: str
    body_a: str
    body_b: str
    anchor_a: Vec2
    anchor_b: Vec2
    reference_angle: float = 0.0
    frequency_hz: float = 0.0
    damping_ratio: float = 0.0


@dataclass(frozen=True)
class Body:
    """A whole robot. Build it with `bodies.load_body`, which validates; never construct it by hand."""

    name: str
    source: str
    fixtures: Mapping[str, Fixture]
    parts: tuple[Part, ...]
    hinges: tuple[Hinge, ...]
    welds: tuple[Weld, ...]
    entry_order: tuple[str, ...] = field(default=(), repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "fixtures", MappingProxyType(dict(self.fixtures)))

    def __reduce__(self):  # MappingProxyType does not pickle; Ray and EzPickle need bodies to
        return (Body, (self.name, self.source, dict(self.fixtures), self.parts, self.hinges, self.welds,
                       self.entry_order))

    @property
    def hull(self) -> Part:
        return self.part("Hull")

    def part(self, name: str) -> Part:
        for p in self.parts:
            if p.name == name:
                return p
        raise KeyError(name)

    @cached_property  # bodies are immutable; environments ask every step
    def motors(self) -> tuple[Hinge, ...]:
        """Actuated joints, in action order."""
        return tuple(h for h in self.hinges if h.enable_motor)

    @cached_property  # bodies are immutable; environments ask every step
    def reported_parts(self) -> tuple[Part, ...]:
        return tuple(p for p in self.parts if p.report_state)

    @cached_property  # bodies are immutable; environments ask every step
    def reported_hinges(self) -> tuple[Hinge, ...]:
        return tuple(h for h in self.hinges if h.report_state)

    @cached_property  # bodies are immutable; environments ask every step
    def obs_size(self) -> int:
        """Length of the flat observation: 5 per reported part, 2 per reported joint, 10 lidar."""
        return 5 * len(self.reported_parts) + 2 * len(self.reported_hinges) + 10

    @cached_property  # bodies are immutable; environments ask every step
    def action_size(self) -> int:
        return len(self.motors)

    def to_dict(self) -> dict[str, Any]:
        """The body in the JSON file format (fixtures, then entries in their original order)."""
        entries: dict[str, Any] = {}
        for f in self.fixtures.values():
            entries[f.name] = _fixture_dict(f)
        by_name: dict[str, Any] = {p.name: _part_dict(p) for p in self.parts}
        by_name.update({h.name: _hinge_dict(h) for h in self.hinges})
        by_name.update({w.name: _weld_dict(w) for w in self.welds})
        order = [n for n in self.entry_order if n in by_name] or list(by_name)
        for name in order:
            entries[name] = by_name[name]
        return entries


def _fixture_dict(f: Fixture) -> dict[str, Any]:
    if f.shape == "circle":
        shape: dict[str, Any] = {"Type": "CircleShape", "Radius": f.radius}
    else:
        kind = "PolygonShape" if f.shape == "polygon" else "EdgeShape"
        shape = {"Type": kind, "Vertices": [list(v) for v in f.vertices]}
    return {
        "DataType": "Fixture",
        "FixtureShape": shape,
        "Friction": f.friction,
        "Density": f.density,
        "Restitution": f.restitution,
        "CategoryBits": f.category_bits,
        "MaskBits": f.mask_bits,
    }


def _part_dict(p: Part) -> dict[str, Any]:
    return {
        "DataType": "DynamicBody",
        "Position": list(p.position),
        "Angle": p.angle,
        "FixtureNames": list(p.fixtures),
        "Color1": list(p.color1),
        "Color2": list(p.color2),
        "CanTouchGround": p.can_touch_ground,
        "InitialForceScale": p.initial_force_scale,
        "Depth": p.depth,
        "ReportState": p.report_state,
    }


def _hinge_dict(h: Hinge) -> dict[str, Any]:
    return {
        "DataType": "JointMotor",
        "BodyA": h.body_a,
        "BodyB": h.body_b,
        "LocalAnchorA": list(h.anchor_a),
        "LocalAnchorB": list(h.anchor_b),
        "EnableMotor": h.enable_motor,
        "EnableLimit": h.enable_limit,
        "LowerAngle": h.lower_angle,
        "UpperAngle": h.upper_angle,
        "MaxMotorTorque": h.max_motor_torque,
        "MotorSpeed": h.motor_speed,
        "Speed": h.speed,
        "Depth": h.depth,
        "ReportState": h.report_state,
    }


def _weld_dict(w: Weld) -> dict[str, Any]:
    return {
        "DataType": "Linkage",
        "BodyA": w.body_a,
        "BodyB": w.body_b,
        "LocalAnchorA": list(w.anchor_a),
        "LocalAnchorB": list(w.anchor_b),
        "ReferenceAngle": w.reference_angle,
        "FrequencyHz": w.frequency_hz,
        "DampingRatio": w.damping_ratio,
    }


def dumps_body(entries: Mapping[str, Any]) -> str:
    """A body file's text: one entry per block, one field per line, lists inline. Deterministic."""
    import json

    blocks = []
    for name, entry in entries.items():
        fields = ",\n".join(f"    {json.dumps(k)}: {json.dumps(v)}" for k, v in entry.items())
        blocks.append(f"  {json.dumps(name)}: {{\n{fields}\n  }}")
    return "{\n" + ",\n".join(blocks) + "\n}\n"


def unique_names(bodies: "Sequence[Body]") -> list[str]:
    """A key per body, unique within `bodies`, for per-body tables and dicts: the body's name where no other
    body has it, else its source (the file path: two folders' `walker.json`), numbered if even that repeats.
    Keying by name alone let one body's row silently replace another's."""
    count: dict[str, int] = {}
    for b in bodies:
        count[b.name] = count.get(b.name, 0) + 1
    keys, seen = [], set()
    for b in bodies:
        key = b.name if count[b.name] == 1 else (b.source or b.name)
        base, k = key, 2
        while key in seen:
            key, k = f"{base}#{k}", k + 1
        seen.add(key)
        keys.append(key)
    return keys
