"""The `jsonwalker` command line, run as a user would (a subprocess)."""

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from jsonwalker import bodies


def jsonwalker(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "jsonwalker.service.cli", *args], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


@pytest.fixture
def good_and_bad(tmp_path):
    good = tmp_path / "good.json"
    good.write_text(bodies.catalog.bundled_path("bipedal").read_text())
    bad = tmp_path / "bad.json"
    raw = json.loads(good.read_text())
    raw["ThighFixture"]["Density"] = -1.0
    bad.write_text(json.dumps(raw))
    return good, bad


def test_validate_reports_each_file_and_exits_1_if_any_is_bad(good_and_bad):
    good, bad = good_and_bad
    ok = jsonwalker("bodies", "validate", str(good))
    assert ok.returncode == 0 and ok.stdout.startswith("ok") and "4 motors" in ok.stdout
    both = jsonwalker("bodies", "validate", str(good), str(bad), str(good))
    lines = both.stdout.strip().splitlines()
    assert both.returncode == 1 and len(lines) == 3
    assert lines[0].startswith("ok") and lines[2].startswith("ok")
    assert lines[1].startswith("error") and str(bad) in lines[1]
    assert "'ThighFixture'" in lines[1] and "'Density'" in lines[1]


def test_list_shows_every_bundled_body():
    out = jsonwalker("bodies", "list")
    assert out.returncode == 0
    for name in bodies.list_bodies():
        assert any(line.split()[0] == name for line in out.stdout.splitlines()[1:] if line.strip())


def test_show_draws_a_picture(tmp_path):
    out = tmp_path / "pics" / "body.png"
    res = jsonwalker("bodies", "show", "bipedal", "--out", str(out))
    assert res.returncode == 0, res.stderr
    img = np.asarray(Image.open(out).convert("RGB"))
    assert img.shape[0] > 300 and img.shape[1] > 300
    hull = np.all(np.abs(img.astype(int) - (127, 51, 229)) < 30, axis=-1)
    assert hull.sum() > 1000, "the hull should be drawn in its file colour"


def test_show_of_a_bad_body_is_an_error_message_not_a_traceback(good_and_bad):
    _, bad = good_and_bad
    res = jsonwalker("bodies", "show", str(bad), "--out", "x.png")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert res.stderr.startswith("jsonwalker: error:") and "Density" in res.stderr


def test_render_writes_an_episode_video(tmp_path):
    out = tmp_path / "ep.gif"
    res = jsonwalker("render", "--body", "bipedal", "--policy", "heuristic", "--steps", "40", "--out", str(out))
    assert res.returncode == 0, res.stderr
    gif = Image.open(out)
    assert gif.n_frames == 41 and gif.size == (600, 400)
    assert "40 steps" in res.stdout


def test_render_grid_overlay_draws_on_the_frames(tmp_path):
    frames = {}
    for name, extra in (("plain", ()), ("grid", ("--grid-overlay",))):
        out = tmp_path / f"{name}.gif"
        res = jsonwalker("render", "--body", "dog", "--policy", "zero", "--steps", "3", "--out", str(out), *extra)
        assert res.returncode == 0, res.stderr
        gif = Image.open(out)
        gif.seek(2)
        frames[name] = np.asarray(gif.convert("RGB"), np.int16)
    from jsonwalker.bodies.grid_drawing import LEGEND

    changed = np.abs(frames["grid"] - frames["plain"]).sum(-1) > 0
    assert 0.001 < changed.mean() < 0.9   # the overlay drawn (the view shifted), the scene still there
    for _, rgb in LEGEND:   # the legend's swatches (GIF colours are quantized: near, not equal)
        near = lambda frame: (np.abs(frame - [int(255 * c) for c in rgb]).max(-1) < 12).sum()  # noqa: E731
        assert near(frames["grid"]) >= 80 > near(frames["plain"])


def test_render_refuses_an_unknown_video_format(tmp_path):
    res = jsonwalker("render", "--out", str(tmp_path / "ep.avi"), "--steps", "5")
    assert res.returncode == 2 and ".gif or .mp4" in res.stderr
    assert not (tmp_path / "ep.avi").exists()
