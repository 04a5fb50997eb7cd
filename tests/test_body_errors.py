"""Bad body files: every one must be a `BodyError` naming the file, entry and field, never a crash.

The corpus is `tests/data/broken/*.json`, each a small variation of a valid two-legged body, and
`expected.json` gives for each file the `entry` and `field` the error must name (null for file-level
faults) and a substring of its message. All files are loaded in one child process, because a body that
slipped past validation could make Box2D abort the whole interpreter; the child also builds and steps the
env for any file that loads, so such an abort shows up as a failed child rather than a dead test run.

Also here: the other ways `load_body` reports a bad source, and the old-file features the loader must keep
reading (a `Linkage` with a single world `Anchor`, `EdgeShape` fixtures, files without `ReportState`).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from Box2D import b2EdgeShape, b2WeldJoint
from gymnasium.envs.box2d.bipedal_walker import SCALE

from jsonwalker.bodies import BodyError, load_body
from jsonwalker.bodies.geometry import transform
from jsonwalker.bodies.walker import JSONWalker

ROOT = Path(__file__).resolve().parents[1]
BROKEN = Path(__file__).resolve().parent / "data" / "broken"
MANIFEST = json.loads((BROKEN / "expected.json").read_text(encoding="utf-8"))
CASES = sorted(MANIFEST)
MARK = "BODY-RESULT "

# Loads every file given on the command line and prints one MARK-prefixed JSON line per file.
CHILD = r"""
import json, sys
import numpy as np
from jsonwalker import bodies
from jsonwalker.bodies import BodyError

MARK = "BODY-RESULT "
for path in sys.argv[1:]:
    out = {"file": path}
    try:
        bodies.load_body(path)
        out["outcome"] = "loaded"
    except BodyError as exc:
        out.update(outcome="BodyError", value_error=isinstance(exc, ValueError), source=exc.source,
                   entry=exc.entry, field=exc.field, message=str(exc))
    except Exception as exc:
        out.update(outcome=type(exc).__name__, message=str(exc)[:2000])
    if out["outcome"] == "loaded":
        try:
            from jsonwalker.bodies.walker import JSONWalker

            env = JSONWalker(body=path)
            env.reset(seed=0)
            env.action_space.seed(0)
            for _ in range(100):
                obs, _, terminated, _, _ = env.step(env.action_space.sample())
                if terminated:
                    env.reset()
            out["env"] = "ran, finite" if np.all(np.isfinite(obs)) else "ran, non-finite observation"
        except Exception as exc:
            out["env"] = f"{type(exc).__name__}: {exc}"
    print(MARK + json.dumps(out), flush=True)
"""


@pytest.fixture(scope="module")
def child_run():
    """Run the child once over the whole corpus: (return code, stderr, {file name: result})."""
    paths = [str(BROKEN / name) for name in CASES]
    env = {**os.environ, "PYGAME_HIDE_SUPPORT_PROMPT": "1", "SDL_VIDEODRIVER": "dummy",
           "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    proc = subprocess.run([sys.executable, "-c", CHILD, *paths], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)
    results = {}
    for line in proc.stdout.splitlines():
        if line.startswith(MARK):
            record = json.loads(line[len(MARK):])
            results[Path(record["file"]).name] = record
    return proc.returncode, proc.stderr, results


def test_corpus_matches_manifest():
    files = {p.name for p in BROKEN.glob("*.json")} - {"expected.json"}
    assert files == set(MANIFEST), "every corpus file needs a manifest entry and vice versa"
    assert len(files) >= 24
    for name, expected in MANIFEST.items():
        assert set(expected) == {"entry", "field", "message"}, name
        assert expected["message"], name


def test_child_exits_cleanly(child_run):
    returncode, stderr, results = child_run
    assert returncode == 0, (f"the child died (return code {returncode}; negative = killed by a signal):\n"
                             f"{stderr[-3000:]}")
    assert set(results) == set(CASES)


@pytest.mark.parametrize("name", CASES, ids=CASES)
def test_broken_body(child_run, name):
    returncode, stderr, results = child_run
    assert name in results, (f"no result for {name}: the child stopped before it (return code {returncode})\n"
                             f"{stderr[-3000:]}")
    got, expected = results[name], MANIFEST[name]
    path = str(BROKEN / name)
    assert got["outcome"] == "BodyError", f"{name}: expected a BodyError, got {got}"
    assert got["value_error"]
    assert got["source"] == path
    assert got["message"].startswith(path + ":"), got["message"]
    assert (got["entry"], got["field"]) == (expected["entry"], expected["field"]), got["message"]
    assert expected["message"] in got["message"]


# --- load_body's other sources ------------------------------------------------------------------------


def test_missing_file_is_named(tmp_path):
    path = tmp_path / "no-such-body.json"
    with pytest.raises(BodyError) as info:
        load_body(path)
    exc = info.value
    assert exc.source == str(path) and str(exc).startswith(str(path) + ":")
    assert (exc.entry, exc.field) == (None, None)
    assert "no such file" in str(exc)


def test_unknown_bundled_name_is_named():
    with pytest.raises(BodyError) as info:
        load_body("no_such_body")
    exc = info.value
    assert exc.source == "no_such_body" and str(exc).startswith("no_such_body:")
    assert "not a bundled body" in str(exc)
    assert "bipedal" in str(exc)  # the message lists the bundled names


def _biped() -> dict:
    """A valid two-legged body as a dict (the corpus's base body)."""

    def fixture(vertices, density=1.0):
        return {"DataType": "Fixture", "FixtureShape": {"Type": "PolygonShape", "Vertices": vertices},
                "Friction": 0.2, "Density": density, "Restitution": 0.0, "CategoryBits": 32, "MaskBits": 1}

    def part(y, angle, fixture_name, depth, **extra):
        return {"DataType": "DynamicBody", "Position": [140.0, y], "Angle": angle, "FixtureNames": [fixture_name],
                "Color1": [0.7, 0.4, 0.6], "Color2": [0.5, 0.3, 0.4], "CanTouchGround": True, "Depth": depth,
                "ReportState": True, **extra}

    def hinge(a, b, anchor_a, lower, upper, speed, depth):
        return {"DataType": "JointMotor", "BodyA": a, "BodyB": b, "LocalAnchorA": anchor_a, "LocalAnchorB": [0, 17],
                "EnableMotor": True, "EnableLimit": True, "LowerAngle": lower, "UpperAngle": upper,
                "MaxMotorTorque": 80, "MotorSpeed": 0.0, "Speed": speed, "Depth": depth, "ReportState": True}

    body = {
        "HullFixture": fixture([[-30, 9], [6, 9], [34, 1], [34, -8], [-30, -8]], density=5.0),
        "ThighFixture": fixture([[-4, -17], [4, -17], [4, 17], [-4, 17]]),
        "ShinFixture": fixture([[-3.2, -17], [3.2, -17], [3.2, 17], [-3.2, 17]]),
        "Hull": part(168.0, 0.0, "HullFixture", 0, InitialForceScale=5),
    }
    body["Hull"]["CanTouchGround"] = False
    for side, sign, depth in (("Left", -1, 1), ("Right", 1, 0)):
        body[f"{side}Thigh"] = part(159.0, 0.05 * sign, "ThighFixture", depth)
        body[f"{side}Hip"] = hinge("Hull", f"{side}Thigh", [0, -8], -0.8, 1.1, 4, depth)
        body[f"{side}Shin"] = part(125.0, 0.05 * sign, "ShinFixture", depth)
        body[f"{side}Knee"] = hinge(f"{side}Thigh", f"{side}Shin", [0, -17], -1.6, -0.1, 6, depth)
    return body


def _run(env: JSONWalker, steps: int = 100) -> np.ndarray:
    obs, _ = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape
    env.action_space.seed(0)
    for _ in range(steps):
        obs, _, terminated, _, _ = env.step(env.action_space.sample())
        assert obs.shape == env.observation_space.shape and np.all(np.isfinite(obs))
        if terminated:
            env.reset()
    return obs


def test_dict_source():
    body = load_body(_biped())
    assert body.source == "<dict>"
    assert [p.name for p in body.parts] == ["Hull", "LeftThigh", "LeftShin", "RightThigh", "RightShin"]
    assert (body.obs_size, body.action_size) == (5 * 5 + 2 * 4 + 10, 4)

    broken = _biped()
    broken["ShinFixture"]["Density"] = -1
    with pytest.raises(BodyError) as info:
        load_body(broken)
    exc = info.value
    assert exc.source == "<dict>" and str(exc).startswith("<dict>: ")
    assert (exc.entry, exc.field) == ("ShinFixture", "Density")


# --- old-file features --------------------------------------------------------------------------------


def test_linkage_with_world_anchor_welds():
    raw = _biped()
    raw["HeadFixture"] = {"DataType": "Fixture", "FixtureShape": {"Type": "CircleShape", "Radius": 6},
                          "Friction": 0.2, "Density": 1.0, "Restitution": 0.0, "CategoryBits": 32, "MaskBits": 1}
    raw["Head"] = {"DataType": "DynamicBody", "Position": [150.0, 186.0], "Angle": 0.3, "FixtureNames": ["HeadFixture"],
                   "Color1": [0.5, 0.5, 0.5], "Color2": [0.3, 0.3, 0.3], "CanTouchGround": False, "Depth": 0}
    anchor = [147.0, 178.0]
    raw["Neck"] = {"DataType": "Linkage", "BodyA": "Head", "BodyB": "Hull", "Anchor": anchor, "FrequencyHz": 0}
    body = load_body(raw)

    (weld,) = body.welds
    head, hull = body.part("Head"), body.hull
    for local, p in ((weld.anchor_a, head), (weld.anchor_b, hull)):
        x, y = transform([local], p.position, p.angle)[0]
        assert math.isclose(x, anchor[0], abs_tol=1e-9) and math.isclose(y, anchor[1], abs_tol=1e-9)
    assert math.isclose(weld.reference_angle, hull.angle - head.angle)
    assert not math.isclose(weld.anchor_a[0], anchor[0] - head.position[0])  # the head's rotation was undone

    env = JSONWalker(body=raw)
    env.reset(seed=0)
    (joint,) = [j for j in env.world.joints if isinstance(j, b2WeldJoint)]
    # Box2D's two world anchors agree at the start (reset has taken one step, in which the knee limits
    # already shoved the body by a few pixels, as in v3)
    assert np.allclose(tuple(joint.anchorA), tuple(joint.anchorB), atol=1e-3)
    assert np.allclose(tuple(joint.anchorA), (anchor[0] / SCALE, anchor[1] / SCALE), atol=0.2)
    _run(env)  # resets first: the world's joints are rebuilt, the old `joint` points at freed memory
    (joint,) = [j for j in env.world.joints if isinstance(j, b2WeldJoint)]
    head_b2 = env.parts[[p.name for p in body.parts].index("Head")]
    assert np.allclose(tuple(joint.anchorA), tuple(joint.anchorB), atol=0.02)  # still welded
    assert math.isclose(head_b2.angle - env.hull.angle, 0.3, abs_tol=0.05)


def test_edge_fixtures_beside_a_polygon():
    raw = _biped()
    raw["HullTopEdge"] = {"DataType": "Fixture", "FixtureShape": {"Type": "EdgeShape", "Vertices": [[-30, 9], [6, 9]]},
                          "Friction": 0.2, "Density": 0.0, "Restitution": 0.0, "CategoryBits": 32, "MaskBits": 1}
    raw["SoleEdge"] = {"DataType": "Fixture", "Friction": 0.8, "Density": 1.0,
                       "FixtureShape": {"Type": "EdgeShape", "Vertices": [[-3.2, -17], [3.2, -17]]}}
    raw["Hull"]["FixtureNames"].append("HullTopEdge")
    for side in ("Left", "Right"):
        raw[f"{side}Shin"]["FixtureNames"].append("SoleEdge")
    body = load_body(raw)
    assert body.fixtures["HullTopEdge"].shape == "edge" and body.fixtures["SoleEdge"].shape == "edge"

    env = JSONWalker(body=raw)
    env.reset(seed=0)
    shapes = [type(f.shape) for f in env.hull.fixtures]
    assert b2EdgeShape in shapes and len(shapes) == 2  # a real edge, not a polygon
    _run(env)


def test_no_report_state_fields_reports_everything():
    raw = _biped()
    for entry in raw.values():
        entry.pop("ReportState", None)
    assert not any("ReportState" in e for e in raw.values())
    body = load_body(raw)
    n = 5 * len(body.parts) + 2 * len(body.hinges) + 10
    assert body.obs_size == n == 43
    env = JSONWalker(body=raw)
    assert env.observation_space.shape == (n,) and len(env.unwrapped.obs_names) == n
    assert _run(env, 20).shape == (n,)


def test_report_state_false_drops_a_part_and_a_joint():
    full = JSONWalker(body=_biped()).unwrapped.obs_names
    raw = _biped()
    raw["LeftShin"]["ReportState"] = False
    env = JSONWalker(body=raw)
    names = env.unwrapped.obs_names
    dropped = [f"LeftShin.{k}" for k in ("angle", "angular_velocity", "vx", "vy", "contact")]
    assert set(dropped) <= set(full)
    assert names == [n for n in full if n not in dropped]
    assert env.observation_space.shape == (len(full) - 5,)
    _run(env, 20)

    raw["RightKnee"]["ReportState"] = False
    names = JSONWalker(body=raw).unwrapped.obs_names
    assert len(names) == len(full) - 7 and "RightKnee.angle" not in names and "RightKnee.speed" not in names
    assert load_body(raw).action_size == 4  # not reported is still actuated

