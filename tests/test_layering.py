"""Imports go one way: bodies (numpy) <- learner (torch) <- service (ray), all under the one name `jsonwalker`."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _modules(folder: str) -> list[str]:
    return sorted(f"jsonwalker.{folder}.{p.stem}" for p in (ROOT / folder).glob("*.py") if p.stem != "__init__")


def _imported(modules: list[str], cwd: Path) -> list[str]:
    """What importing `modules` in a fresh interpreter (in `cwd`) loads, as top-level names and jsonwalker's folders."""
    code = (f"import sys, importlib\nfor m in {modules!r}: importlib.import_module(m)\n"
            "print(sorted({m.split('.')[0] if not m.startswith('jsonwalker.') else '.'.join(m.split('.')[:2]) "
            "for m in sys.modules}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, timeout=120)
    assert out.returncode == 0, out.stderr
    return eval(out.stdout)


@pytest.mark.parametrize("folder, forbidden", [("bodies", {"torch", "ray", "jsonwalker.learner", "jsonwalker.service"}),
                                               ("learner", {"ray", "jsonwalker.service"})])
def test_package_does_not_import_what_it_must_not(folder, forbidden, tmp_path):
    loaded = _imported([f"jsonwalker.{folder}"] + _modules(folder), tmp_path)
    assert not forbidden & set(loaded), f"jsonwalker.{folder} imports {sorted(forbidden & set(loaded))}"


def test_one_import_name_and_a_light_top_level(tmp_path):
    """Installed as jsonwalker.* only (a user's own service.py or learner.py shadows nothing), and
    `import jsonwalker` loads neither torch, Box2D nor ray."""
    loaded = _imported(["jsonwalker"], tmp_path)
    assert "jsonwalker" in loaded and not {"torch", "Box2D", "ray", "mlflow"} & set(loaded)
    for name in ("bodies", "learner", "service", "tests"):
        out = subprocess.run([sys.executable, "-c", f"import {name}"], capture_output=True, text=True, cwd=tmp_path,
                             timeout=60)
        assert out.returncode != 0 and "No module named" in out.stderr, f"{name} is importable outside the repo"
