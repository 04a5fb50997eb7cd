"""The docs: the site builds in strict mode (a broken link, anchor or snippet fails), README.md stays short
and its relative links point at files that exist."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path
from urllib.parse import unquote

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
MAX_README_LINES = 180

# [text](target) and ![alt](target), target up to the first space or ')'; reference-style links are not used
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def _relative_links(text: str) -> list[str]:
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # code blocks hold no links
    return [t for t in LINK.findall(text) if not re.match(r"^[a-z][a-z0-9+.-]*:|^#|^/", t)]


def test_readme_is_short():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= MAX_README_LINES, f"README.md has {len(lines)} lines, at most {MAX_README_LINES}"


def test_readme_relative_links_exist():
    links = _relative_links(README.read_text(encoding="utf-8"))
    assert links, "README.md links into the docs"
    missing = [t for t in links if not (ROOT / unquote(t.split("#", 1)[0])).exists()]
    assert not missing, f"README.md links to files that do not exist: {missing}"


def test_readme_shows_a_trained_walker_early():
    head = "\n".join(README.read_text(encoding="utf-8").splitlines()[:40])
    assert "render --model zoo:" in head


def test_readme_table1_is_the_committed_one():
    """README's Table 1 is results/table1/table1.md's first table, row for row (a re-export updates both)."""
    table, lines = [], (ROOT / "results" / "table1" / "table1.md").read_text(encoding="utf-8").splitlines()
    for line in lines:
        if line.startswith("|"):
            table.append(line)
        elif table:
            break
    assert table and "\n".join(table) in README.read_text(encoding="utf-8")


@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None, reason="mkdocs is not installed (pip install -e '.[docs]')")
def test_docs_build_strict(tmp_path):
    site = tmp_path / "site"
    done = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"mkdocs build --strict failed:\n{done.stdout}\n{done.stderr}"
    for page in ("index.html", "results/index.html", "performance/index.html", "reliability/index.html"):
        assert (site / page).is_file(), page
    for figure in sorted(ROOT.glob("results/**/*.png")):  # served by docs/hooks/results_files.py
        assert (site / figure.relative_to(ROOT)).is_file(), figure
    results = (site / "results" / "index.html").read_text(encoding="utf-8")
    assert "table1/figure3.png" in results and "MLP (+LSTM)" in results  # the figure and the included table
