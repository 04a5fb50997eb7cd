"""This tree beside another commit's code: a temporary git worktree, and worker programs that import that tree.

    with trees(ROOT, "9e6ed53") as found:        # {"9e6ed53": Path(worktree), "this tree": ROOT}
        run_worker(found["9e6ed53"], WORKER, job)

A worker is Python source that reads its job from `sys.argv[1]` (JSON), prints one JSON line last, and gets
the project's modules with `M("learner.evaluate")`: `run_worker` runs it in a fresh interpreter on the tree's
own code, whichever import name the tree has (`jsonwalker.*` since the one import name, the bare folders
`learner`, `bodies` before it), so the installed editable package (which maps `jsonwalker.*` to this
checkout) never stands in for the tree being measured.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Iterable, Iterator

BOOT = r"""
import importlib, os, sys
TREE = sys.argv[2]
sys.path.insert(0, TREE)
PREFIX = ""                              # a tree from before the one import name: the bare folder names
if os.path.isfile(os.path.join(TREE, "jsonwalker", "__init__.py")):
    import jsonwalker
    jsonwalker.__path__.insert(0, TREE)  # jsonwalker.learner -> TREE/learner, ahead of the installed mapping
    PREFIX = "jsonwalker."


def M(name):                             # the tree's module "learner.evaluate", under the tree's import name
    return importlib.import_module(PREFIX + name)
"""


def run_worker(tree: Path, worker: str, job: dict) -> dict:
    """Run `worker` with `tree`'s code: `job` as JSON in its sys.argv[1]; its last stdout line, JSON, returned."""
    out = subprocess.run([sys.executable, "-c", BOOT + worker, json.dumps(job), str(tree)], cwd=tree, capture_output=True,
                         text=True)
    if out.returncode:
        raise SystemExit(f"worker in {tree} failed: {out.stderr.strip()[-1200:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


@contextlib.contextmanager
def trees(root: Path, against: str | None) -> Iterator[dict[str, Path]]:
    """{"COMMIT": its temporary worktree, "this tree": root} (only this tree without `against`)."""
    if not against:
        yield {"this tree": root}
        return
    tmp = Path(tempfile.mkdtemp(prefix="jw-against-"))
    subprocess.run(["git", "worktree", "add", "--detach", str(tmp / "tree"), against], cwd=root, check=True,
                   capture_output=True)
    try:
        yield {against: tmp / "tree", "this tree": root}
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(tmp / "tree")], cwd=root, capture_output=True)


def alternating(names: Iterable[str], rounds: int) -> Iterator[str]:
    """Each candidate once per round, in A B, B A order: a machine getting faster or slower favours none."""
    names = list(names)
    for r in range(rounds):
        yield from names[::-1] if r % 2 else names
