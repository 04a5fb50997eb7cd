"""The four bodies published with the paper's original code load and walk in JSONWalker.

They live outside the project (`../shared/reference-bodies/`, old-gym code without a licence) and are
never copied in; without that directory these tests are skipped. Sizes follow the `ReportState` rule:
5 entries per reported part, 2 per reported joint, 10 lidar; a missing `ReportState` means reported.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from jsonwalker.bodies import load_body
from jsonwalker.bodies.walker import JSONWalker

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference-bodies"
if not REFERENCE.is_dir():
    pytest.skip(f"no reference bodies at {REFERENCE}", allow_module_level=True)

NAMES = [
    "BipedalWalker",
    "HumanoidWalker",
    "GeneratedBipedalWalker4segments-3",
    "GeneratedBipedalWalker12segments-0",
]
LEGS_ONLY = {"Hull", "Leg-1", "Lower-1", "Leg1", "Lower1"}  # what the generated walkers report


def _raw(name: str) -> dict:
    return json.loads((REFERENCE / f"{name}.json").read_text(encoding="utf-8"))


def _expected_sizes(raw: dict) -> tuple[int, int]:
    parts = [e for e in raw.values() if e["DataType"] == "DynamicBody" and e.get("ReportState", True)]
    hinges = [e for e in raw.values() if e["DataType"] == "JointMotor"]
    reported = [e for e in hinges if e.get("ReportState", True)]
    return 5 * len(parts) + 2 * len(reported) + 10, sum(bool(e.get("EnableMotor")) for e in hinges)


def test_all_four_are_there():
    assert sorted(p.stem for p in REFERENCE.glob("*.json")) == sorted(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_sizes_follow_report_state(name):
    raw = _raw(name)
    body = load_body(REFERENCE / f"{name}.json")
    assert (body.obs_size, body.action_size) == _expected_sizes(raw)
    assert [p.name for p in body.parts] == [k for k, e in raw.items() if e["DataType"] == "DynamicBody"]
    if name.startswith("Generated"):
        assert {p.name for p in body.reported_parts} == LEGS_ONLY
        assert len(body.parts) > len(LEGS_ONLY)
        assert {h.name for h in body.reported_hinges} == {h.name for h in body.motors}
        assert (body.obs_size, body.action_size) == (5 * 5 + 2 * 4 + 10, 4)
    else:
        assert body.reported_parts == body.parts and body.reported_hinges == body.hinges


@pytest.mark.parametrize("hardcore", [False, True], ids=["normal", "hardcore"])
@pytest.mark.parametrize("name", NAMES)
def test_random_steps(name, hardcore):
    path = REFERENCE / f"{name}.json"
    n_obs, n_act = _expected_sizes(_raw(name))
    env = JSONWalker(body=path, hardcore=hardcore)
    assert env.observation_space.shape == (n_obs,) and env.action_space.shape == (n_act,)
    assert len(env.obs_names) == n_obs
    obs, _ = env.reset(seed=1)
    env.action_space.seed(1)
    for _ in range(200):
        assert obs.shape == (n_obs,) and np.all(np.isfinite(obs)), obs
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert np.isfinite(reward)
        if terminated or truncated:
            obs, _ = env.reset()
    assert np.all(np.isfinite(obs))
    env.close()
