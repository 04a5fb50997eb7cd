"""The bodies shipped inside the package, by name."""

from __future__ import annotations

from pathlib import Path

DATA_DIR = Path(__file__).parent / "data"


def list_bodies() -> list[str]:
    """Names of the bundled bodies, usable wherever a body is expected."""
    return sorted(p.stem for p in DATA_DIR.glob("*.json"))


def bundled_path(name: str) -> Path | None:
    """The file of a bundled body, or None if `name` is not one."""
    path = DATA_DIR / f"{name}.json"
    return path if "/" not in name and "\\" not in name and path.is_file() else None
