"""Imports go one way: bodies (numpy) <- learner (torch) <- service (ray)."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _modules(package: str) -> list[str]:
    return sorted(f"{package}.{p.stem}" for p in (ROOT / package).glob("*.py") if p.stem != "__init__")


@pytest.mark.parametrize("package, forbidden", [("bodies", ("torch", "ray", "learner", "service")),
                                                ("learner", ("ray", "service"))])
def test_package_does_not_import_what_it_must_not(package, forbidden):
    code = (f"import sys, importlib\nfor m in {[package] + _modules(package)!r}: importlib.import_module(m)\n"
            f"print(sorted(m for m in sys.modules if m.split('.')[0] in {forbidden!r}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", f"{package} imports {out.stdout.strip()}"
