"""Datasets of randomized bodies, split by segment count: generated from a seed, bundled, loaded by name.

    from jsonwalker.bodies import load_dataset
    ds = load_dataset("paper-bipedal")        # a bundled dataset, or the path of a generated folder
    ds.train, ds.valid, ds.test               # lists of validated Body objects
    ds.manifest["bodies"][0]                  # file, split, segments, hull_segment, params, sha256

A dataset is a folder:

    DIR/train/bipedal-s01-k0.json ...         one body per file; the body's name is the file's stem
    DIR/valid/...  DIR/test/...
    DIR/manifest.json                         how it was made (family, seed, tolerance, splits, generator
                                              version) and, per body, its file, split, segment count
                                              (`segments`), index among the bodies of that count (`index`),
                                              the segment the legs attach to (`hull_segment`), every sampled
                                              dimension (`params`) and the file's SHA-256

`load_dataset` reads each body from its `file`, which must lie inside the folder, and refuses one whose bytes
differ from the manifest's SHA-256 (an edited or swapped file). `generate_dataset` makes one. Body (n, k) is drawn from its own generator, `default_rng([seed, n, k])`, so it
does not depend on which other bodies are generated, and the same arguments give byte-identical files.
The folder is written next to its final place and renamed into it, so a failed or interrupted run leaves
no half-written dataset behind.

The bundled `paper-bipedal` (the paper's dataset: 10 bodies per segment count 1..12; train 1, 2, 4, 6,
10, 12; valid 3, 7, 8; test 5, 9, 11) is rebuilt with

    jsonwalker bodies generate --seed 2021 --out bodies/data/datasets/paper-bipedal --force

and a test checks that the shipped files are exactly what that command makes.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from jsonwalker.bodies.body import Body, dumps_body
from jsonwalker.bodies.loader import MAX_BODY_BYTES, load_body, parse_body
from jsonwalker.bodies.randomizer import family as get_family
from jsonwalker.bodies.text import clean, read_regular_file

GENERATOR_VERSION = 1
SPLITS = ("train", "valid", "test")
DEFAULT_SEGMENTS = tuple(range(1, 13))
DEFAULT_SPLITS: dict[str, tuple[int, ...]] = {"train": (1, 2, 4, 6, 10, 12), "valid": (3, 7, 8), "test": (5, 9, 11)}
DATASETS_DIR = Path(__file__).parent / "data" / "datasets"
MANIFEST = "manifest.json"
MAX_MANIFEST_BYTES = 64 << 20   # the paper's 120 bodies take 0.1 MB
MAX_PER_COUNT = 1000            # bodies per segment count


def body_file_name(family: str, n_segments: int, index: int) -> str:
    """`bipedal-s05-k3.json`: family, segment count, index among the bodies of that count."""
    return f"{family}-s{n_segments:02d}-k{index}.json"


def check_options(family: str, segments: Iterable[int], per_count: int, tolerance: float,
                  splits: Mapping[str, Iterable[int]], seed: int) -> tuple[list[int], dict[str, list[int]]]:
    """Validate generator options; the sorted segment counts and the splits restricted to them.

    Every segment count must be in exactly one split, and a split may name only counts in `segments` (a
    count outside would silently make no bodies). Raises ValueError with a message that names the bad option.
    """
    fam = get_family(family)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, not {seed!r}")
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not 0.0 <= tolerance < 1.0:
        raise ValueError(f"tolerance must be in [0, 1) (a fraction of each canonical dimension), not {tolerance!r}")
    if (isinstance(per_count, bool) or not isinstance(per_count, (int, np.integer))
            or not 1 <= per_count <= MAX_PER_COUNT):
        raise ValueError(f"bodies per segment count must be an integer from 1 to {MAX_PER_COUNT}, not {per_count!r}")
    counts = sorted(set(int(n) for n in segments))
    if not counts:
        raise ValueError("no segment counts given")
    for n in [*counts, *(n for s in splits.values() for n in s)]:
        if not 1 <= n <= fam.max_segments:
            raise ValueError(f"segment count {n}: the {family} family takes 1..{fam.max_segments} segments")
    unknown = sorted(set(splits) - set(SPLITS))
    if unknown:
        raise ValueError(f"unknown split {unknown[0]!r} (splits are {', '.join(SPLITS)})")
    owner: dict[int, str] = {}
    for name in SPLITS:
        for n in splits.get(name, ()):
            if n in owner and owner[n] != name:
                raise ValueError(f"segment count {n} is in two splits ({owner[n]} and {name}); "
                                 "each count belongs to one split")
            owner[n] = name
    outside = sorted(n for n in owner if n not in counts)
    if outside:
        raise ValueError(f"segment count {outside[0]} is in the {owner[outside[0]]} split but not in the segment "
                         f"counts ({_ranges(counts)}): add it to --segments or take it out of --{owner[outside[0]]}")
    missing = [n for n in counts if n not in owner]
    if missing:
        many = len(missing) > 1
        raise ValueError(f"segment count{'s' if many else ''} {', '.join(map(str, missing))} "
                         f"{'are' if many else 'is'} in no split: add {'them' if many else 'it'} to --train, "
                         f"--valid or --test (or leave {'them' if many else 'it'} out of --segments)")
    chosen = {name: sorted({n for n in splits.get(name, ()) if n in counts}) for name in SPLITS}
    return counts, chosen


def _ranges(counts: Sequence[int]) -> str:
    """1,2,3,5 -> '1..3,5'."""
    parts, run = [], [counts[0]]
    for n in counts[1:]:
        if n == run[-1] + 1:
            run.append(n)
        else:
            parts.append(run)
            run = [n]
    parts.append(run)
    return ",".join(f"{r[0]}..{r[-1]}" if len(r) > 2 else ",".join(map(str, r)) for r in parts)


def default_splits(segments: Iterable[int]) -> dict[str, list[int]]:
    """The paper's splits restricted to `segments` (what generate uses when no split is given)."""
    chosen = set(int(n) for n in segments)
    return {name: [n for n in ns if n in chosen] for name, ns in DEFAULT_SPLITS.items()}


def generate_dataset(out: str | os.PathLike[str], seed: int, *, family: str = "bipedal",
                     segments: Iterable[int] = DEFAULT_SEGMENTS, per_count: int = 10, tolerance: float = 0.25,
                     splits: Mapping[str, Iterable[int]] | None = None, force: bool = False,
                     progress: Callable[[Iterable[Any], int], Iterable[Any]] | None = None) -> Path:
    """Write a dataset to the folder `out` (see the module docstring); returns its absolute path.

    `out` must not exist or be empty, unless `force`, which replaces it if it is a dataset written here
    (`check_replaceable`): never the working directory or a folder above it, never one holding anything
    else. `progress(iterable, total)` may wrap the loop over bodies (e.g. a progress bar). Raises ValueError
    for bad options.
    """
    segments = list(segments)
    counts, chosen = check_options(family, segments, per_count, tolerance,
                                   default_splits(segments) if splits is None else splits, seed)
    given, out = Path(out), Path(out).resolve()
    if out.parent == out:
        raise ValueError(f"{given}: a dataset needs a folder of its own, not the file system's root")
    if out.exists() and not out.is_dir():
        raise ValueError(f"{given} exists and is not a folder")
    if out.is_dir():
        check_not_working_directory(out, given)
        if any(out.iterdir()):
            if not force:
                raise ValueError(f"{given} is not empty; pass --force to replace it")
            check_replaceable(out, given)
    out.parent.mkdir(parents=True, exist_ok=True)
    make = get_family(family).make
    split_of = {n: name for name, ns in chosen.items() for n in ns}
    jobs = [(n, k) for n in counts for k in range(per_count)]

    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    try:
        for name in SPLITS:
            (tmp / name).mkdir()
        records = []
        for n, k in (progress(jobs, len(jobs)) if progress else jobs):
            entries, params = make(np.random.default_rng([int(seed), n, k]), n, float(tolerance))
            rel = f"{split_of[n]}/{body_file_name(family, n, k)}"
            parse_body(entries, rel)  # a generator bug, not the user's: fail loudly before writing anything
            data = dumps_body(entries).encode("utf-8")
            (tmp / rel).write_bytes(data)  # bytes: the same "\n" line ends on every platform
            records.append({"name": Path(rel).stem, "file": rel, "split": split_of[n], "segments": n, "index": k,
                            "hull_segment": params["hull_segment"],
                            "params": {p: v for p, v in params.items() if p != "hull_segment"},
                            "sha256": hashlib.sha256(data).hexdigest()})
        manifest = {
            "generator": "bodies.randomizer",
            "generator_version": GENERATOR_VERSION,
            "family": family,
            "seed": int(seed),
            "segments": counts,
            "per_count": int(per_count),
            "tolerance": float(tolerance),
            "splits": chosen,
            "sizes": {name: sum(r["split"] == name for r in records) for name in SPLITS},
            "bodies": records,
        }
        (tmp / MANIFEST).write_bytes(_dumps_manifest(manifest).encode("utf-8"))
        _move_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def check_not_working_directory(out: Path, given: str | os.PathLike[str]) -> None:
    """Refuse (ValueError) a dataset folder that is the working directory or above it: it would be replaced."""
    cwd = Path.cwd().resolve()
    if out == cwd or out in cwd.parents:
        where = "the working directory" if out == cwd else "a folder above the working directory"
        raise ValueError(f"{given}: is {where}; a dataset needs a folder of its own (the old one is replaced)")


def check_replaceable(out: Path, given: str | os.PathLike[str] | None = None) -> None:
    """Refuse (ValueError) to replace `out` unless it is a dataset this program wrote.

    `--force` deletes the old folder, so it must hold nothing a user could lose: not the working directory or
    a folder above it, and only a manifest.json, the split folders and the body files that manifest lists.
    """
    given = out if given is None else given
    out = Path(out).resolve()
    check_not_working_directory(out, given)
    if not (out / MANIFEST).is_file():
        raise ValueError(f"{given}: not a dataset (no {MANIFEST}); --force replaces only a folder that "
                         "`bodies generate` wrote: remove it yourself or choose another --out")
    try:
        listed = {str(r["file"]) for r in json.loads((out / MANIFEST).read_text(encoding="utf-8"))["bodies"]}
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{out / MANIFEST}: not a readable dataset manifest ({type(exc).__name__}); "
                         f"--force will not replace {given}") from None
    for path in sorted(out.rglob("*")):
        rel = path.relative_to(out).as_posix()
        if rel == MANIFEST or (rel in SPLITS and path.is_dir() and not path.is_symlink()):
            continue
        if rel not in listed or path.is_symlink() or not path.is_file():
            raise ValueError(f"{given}: holds {clean(rel)}, which is not a body of its {MANIFEST}; --force "
                             "replaces only a dataset folder exactly as `bodies generate` wrote it")


def _dumps_manifest(manifest: Mapping[str, Any]) -> str:
    """The manifest as JSON with one line per field and one line per body record (readable, diffable)."""
    lines = [f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in manifest.items() if k != "bodies"]
    records = ",\n".join(f"    {json.dumps(r)}" for r in manifest["bodies"])
    lines.append(f'  "bodies": [\n{records}\n  ]' if records else '  "bodies": []')
    return "{\n" + ",\n".join(lines) + "\n}\n"


def _move_into_place(tmp: Path, out: Path) -> None:
    """Rename the finished folder `tmp` to `out`, replacing what is there (same parent: no copying)."""
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
        os.replace(out, old)  # onto the empty folder just made: a unique name
    try:
        os.replace(tmp, out)
    except BaseException:
        if old is not None:
            os.replace(old, out)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def regenerate(manifest: Mapping[str, Any], out: str | os.PathLike[str], force: bool = False) -> Path:
    """Generate again, into `out`, the dataset a manifest describes (same family, seed and options)."""
    if manifest.get("generator_version") != GENERATOR_VERSION:
        raise ValueError(f"the manifest is from generator version {manifest.get('generator_version')}; this is "
                         f"version {GENERATOR_VERSION}, which may draw other bodies")
    return generate_dataset(out, manifest["seed"], family=manifest["family"], segments=manifest["segments"],
                            per_count=manifest["per_count"], tolerance=manifest["tolerance"],
                            splits=manifest["splits"], force=force)


# -- loading -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Dataset:
    """A loaded dataset: the bodies of each split, in manifest order, and the manifest itself."""

    name: str
    path: Path
    manifest: Mapping[str, Any] = field(repr=False)
    train: list[Body] = field(repr=False)
    valid: list[Body] = field(repr=False)
    test: list[Body] = field(repr=False)

    def split(self, name: str) -> list[Body]:
        if name not in SPLITS:
            raise ValueError(f"unknown split {name!r} (splits are {', '.join(SPLITS)})")
        return getattr(self, name)

    @property
    def splits(self) -> dict[str, list[Body]]:
        return {name: getattr(self, name) for name in SPLITS}

    def records(self, split: str | None = None) -> list[Mapping[str, Any]]:
        """The manifest's entries (one per body), of one split or all."""
        return [r for r in self.manifest["bodies"] if split is None or r["split"] == split]

    def __repr__(self) -> str:
        sizes = ", ".join(f"{s} {len(getattr(self, s))}" for s in SPLITS)
        return f"Dataset({self.name!r}, {self.manifest.get('family')}, {sizes})"


def list_datasets() -> list[str]:
    """Names of the datasets shipped inside the package, usable with `load_dataset`."""
    if not DATASETS_DIR.is_dir():
        return []
    return sorted(p.name for p in DATASETS_DIR.iterdir() if (p / MANIFEST).is_file())


def dataset_path(name_or_dir: str | os.PathLike[str]) -> Path:
    """The folder of a bundled dataset (by name) or of a dataset folder; ValueError if it is neither."""
    text = os.fspath(name_or_dir)
    bundled = DATASETS_DIR / text
    if "/" not in text and os.sep not in text and (bundled / MANIFEST).is_file():
        return bundled
    path = Path(text)
    if not (path / MANIFEST).is_file():
        what = "no such folder" if not path.exists() else f"the folder has no {MANIFEST}"
        known = ", ".join(list_datasets()) or "none"
        raise ValueError(f"dataset {text!r}: not a bundled dataset ({known}), and {what}")
    return path


def read_manifest(name_or_dir: str | os.PathLike[str]) -> dict[str, Any]:
    path = dataset_path(name_or_dir)
    try:
        manifest = json.loads(read_regular_file(path / MANIFEST, MAX_MANIFEST_BYTES, "manifest").decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path / MANIFEST}: cannot read the manifest: {exc}") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("bodies"), list):
        raise ValueError(f"{path / MANIFEST}: not a dataset manifest (no 'bodies' list)")
    return manifest


def load_dataset(name_or_dir: str | os.PathLike[str], splits: Sequence[str] = SPLITS) -> Dataset:
    """The dataset named (bundled, see `list_datasets`) or in the folder given, its bodies loaded and validated.

    `splits` limits which splits are loaded (the others are empty lists). Raises ValueError (a `BodyError`
    for a bad body file) naming what is wrong.
    """
    path = dataset_path(name_or_dir)
    manifest = read_manifest(path)
    for s in splits:
        if s not in SPLITS:
            raise ValueError(f"unknown split {s!r} (splits are {', '.join(SPLITS)})")
    loaded: dict[str, list[Body]] = {s: [] for s in SPLITS}
    for i, record in enumerate(manifest["bodies"]):
        if not isinstance(record, dict) or record.get("split") not in SPLITS or not isinstance(record.get("file"), str):
            raise ValueError(f"{path / MANIFEST}: body {i} needs a 'file' and a 'split' ({', '.join(SPLITS)})")
        if record["split"] in splits:
            loaded[record["split"]].append(_load_record(path, i, record))
    return Dataset(name=path.name, path=path, manifest=manifest, **loaded)


def _load_record(path: Path, i: int, record: Mapping[str, Any]) -> Body:
    """Body `i` of a manifest: its `file` inside the dataset folder (no absolute path, `..` or link out of it),
    and its bytes those the manifest's `sha256` records (a changed or swapped file is refused, not trained on)."""
    rel = record["file"]
    where = f"{path / MANIFEST}: body {i} ({clean(rel, 120)})"
    root = path.resolve()
    target = (path / rel).resolve()
    if Path(rel).is_absolute() or ".." in Path(rel).parts or root not in target.parents:
        raise ValueError(f"{where}: 'file' must be a path inside the dataset folder {path}")
    digest = record.get("sha256")
    if digest is not None:
        try:
            data = read_regular_file(target, MAX_BODY_BYTES, "body file")
        except OSError as exc:
            raise ValueError(f"{where}: {exc}") from None
        if hashlib.sha256(data).hexdigest() != digest:
            raise ValueError(f"{where}: the file's SHA-256 is not the manifest's 'sha256' (the file was changed "
                             "after the dataset was made); regenerate the dataset or restore the file")
    return load_body(path / rel)
