"""Datasets of randomized bodies: generation (determinism, splits, manifest, atomic writes), the bundled
paper dataset, loading, the CLI (generate, list, sheet) and its refusals of bad input."""

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from jsonwalker import bodies
from jsonwalker.bodies import datasets, randomizer
from jsonwalker.bodies.datasets import DEFAULT_SPLITS, SPLITS, generate_dataset, load_dataset, regenerate
from jsonwalker.bodies.walker import JSONWalker

ROOT = Path(__file__).resolve().parents[1]
GRID_HALF_EXTENT_M = 10.88 / 2


def jsonwalker(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "jsonwalker.service.cli", *args], capture_output=True, text=True,
                          cwd=cwd or ROOT, timeout=300)


def tree(path: Path) -> dict[str, bytes]:
    """Every file under `path`, by relative path."""
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    """The paper dataset (default options) generated from seed 7."""
    return generate_dataset(tmp_path_factory.mktemp("gen") / "seed7", 7)


# -- generation ----------------------------------------------------------------------------------------------


def test_same_seed_gives_byte_identical_files_another_seed_other_bodies(paper, tmp_path):
    again = generate_dataset(tmp_path / "again", 7)
    assert tree(again) == tree(paper)
    other = tree(generate_dataset(tmp_path / "other", 8))
    mine = tree(paper)
    assert other.keys() == mine.keys()
    bodies_differ = [f for f in mine if f != "manifest.json" and mine[f] != other[f]]
    assert len(bodies_differ) == 120  # every body is another one
    params7 = [r["params"] for r in json.loads(mine["manifest.json"])["bodies"]]
    params8 = [r["params"] for r in json.loads(other["manifest.json"])["bodies"]]
    assert all(a != b for a, b in zip(params7, params8))


def test_a_body_does_not_depend_on_which_others_are_generated(paper, tmp_path):
    few = generate_dataset(tmp_path / "few", 7, segments=[3, 12], per_count=2, splits={"train": [12], "test": [3]})
    assert (few / "test/bipedal-s03-k1.json").read_bytes() == (paper / "valid/bipedal-s03-k1.json").read_bytes()
    assert (few / "train/bipedal-s12-k0.json").read_bytes() == (paper / "train/bipedal-s12-k0.json").read_bytes()
    assert sorted(tree(few)) == ["manifest.json", "test/bipedal-s03-k0.json", "test/bipedal-s03-k1.json",
                                 "train/bipedal-s12-k0.json", "train/bipedal-s12-k1.json"]


def test_split_by_segment_count_with_the_paper_sizes(paper):
    ds = load_dataset(paper)
    assert (len(ds.train), len(ds.valid), len(ds.test)) == (60, 30, 30)
    for split in SPLITS:
        files = sorted(p.name for p in (paper / split).glob("*.json"))
        assert files == sorted(f"bipedal-s{n:02d}-k{k}.json" for n in DEFAULT_SPLITS[split] for k in range(10))
        for body in ds.split(split):
            n_segments = len(body.parts) - 4  # Hull segment plus the others, and 4 leg parts
            assert n_segments in DEFAULT_SPLITS[split] and body.name.startswith(f"bipedal-s{n_segments:02d}-")
    seen = [r["segments"] for r in ds.manifest["bodies"]]
    assert sorted(set(seen)) == list(range(1, 13)) and all(seen.count(n) == 10 for n in range(1, 13))
    assert not set(DEFAULT_SPLITS["test"]) & (set(DEFAULT_SPLITS["train"]) | set(DEFAULT_SPLITS["valid"]))


def test_manifest_matches_the_files(paper):
    manifest = json.loads((paper / "manifest.json").read_text())
    assert manifest["seed"] == 7 and manifest["family"] == "bipedal" and manifest["tolerance"] == 0.25
    assert manifest["generator_version"] == datasets.GENERATOR_VERSION
    assert manifest["splits"] == {k: list(v) for k, v in DEFAULT_SPLITS.items()}
    assert manifest["sizes"] == {"train": 60, "valid": 30, "test": 30}
    records = manifest["bodies"]
    assert sorted(r["file"] for r in records) == sorted(f for f in tree(paper) if f != "manifest.json")
    for r in records:
        path = paper / r["file"]
        assert hashlib.sha256(path.read_bytes()).hexdigest() == r["sha256"]
        assert r["file"] == f"{r['split']}/{r['name']}.json"
        assert r["name"] == f"bipedal-s{r['segments']:02d}-k{r['index']}"
        body = bodies.load_body(path)
        assert body.name == r["name"] and len(body.parts) == r["segments"] + 4
        assert set(r["params"]) == set(randomizer.BIPEDAL_CANONICAL)
        # the recorded dimensions and leg segment are those of the body in the file
        parts = {p.name: p for p in body.parts}
        segs = sorted((p for p in body.parts if p.name == "Hull" or p.name.startswith("Segment")),
                      key=lambda p: p.position[0])
        assert [p.name for p in segs].index("Hull") == r["hull_segment"]
        xs = [x for p in segs for x, _ in bodies.geometry.transform(body.fixtures[p.fixtures[0]].vertices,
                                                                     p.position, p.angle)]
        assert max(xs) - min(xs) == pytest.approx(r["params"]["hull_width"], abs=1e-4)
        thigh = body.fixtures[parts["BackThigh"].fixtures[0]].vertices
        assert max(y for _, y in thigh) * 2 == pytest.approx(r["params"]["upper_leg_length"], abs=1e-5)
        shin = body.fixtures[parts["FrontShin"].fixtures[0]].vertices
        assert max(x for x, _ in shin) * 2 == pytest.approx(r["params"]["lower_leg_width"], abs=1e-5)


def test_second_family_and_other_options(tmp_path):
    out = generate_dataset(tmp_path / "c", 3, family="centipede", segments=range(2, 6), per_count=2,
                           tolerance=0.1, splits={"train": [2, 4], "valid": [3], "test": [5]})
    ds = load_dataset(out)
    assert [len(ds.split(s)) for s in SPLITS] == [4, 2, 2]
    assert [b.action_size for b in ds.train] == [8, 8, 16, 16]
    assert ds.manifest["family"] == "centipede" and ds.test[0].name == "centipede-s05-k0"
    for r in ds.records():
        for name, canonical in randomizer.CENTIPEDE_CANONICAL.items():
            assert abs(r["params"][name] / canonical - 1) <= 0.1 + 1e-4


def test_regenerate_from_a_manifest(paper, tmp_path):
    manifest = json.loads((paper / "manifest.json").read_text())
    assert tree(regenerate(manifest, tmp_path / "re")) == tree(paper)


def test_a_failed_run_leaves_nothing_behind_and_keeps_the_old_dataset(paper, tmp_path, monkeypatch):
    real = randomizer.FAMILIES["bipedal"]
    calls = []

    def flaky(rng, n, tolerance):
        calls.append(n)
        if len(calls) == 50:
            raise RuntimeError("disk full")
        return real.make(rng, n, tolerance)

    monkeypatch.setitem(randomizer.FAMILIES, "bipedal", randomizer.Family(flaky, real.max_segments, real.summary))
    with pytest.raises(RuntimeError, match="disk full"):
        generate_dataset(tmp_path / "new", 7)
    assert list(tmp_path.iterdir()) == []  # no dataset, no temporary folder
    old = generate_dataset(tmp_path / "old", 7, segments=[1], splits={"train": [1]}, per_count=1)
    before = tree(old)
    calls.clear()
    with pytest.raises(RuntimeError, match="disk full"):
        generate_dataset(old, 7, force=True)
    assert tree(old) == before and [p.name for p in tmp_path.iterdir()] == ["old"]


def test_refuses_a_non_empty_folder_unless_forced(tmp_path):
    out = tmp_path / "ds"
    out.mkdir()  # an empty folder is fine
    generate_dataset(out, 1, segments=[1], splits={"train": [1]}, per_count=1)
    with pytest.raises(ValueError, match="not empty.*--force"):
        generate_dataset(out, 2, segments=[1], splits={"train": [1]}, per_count=1)
    assert json.loads((out / "manifest.json").read_text())["seed"] == 1
    generate_dataset(out, 2, segments=[2], splits={"valid": [2]}, per_count=1, force=True)
    assert sorted(tree(out)) == ["manifest.json", "valid/bipedal-s02-k0.json"]  # replaced, not merged
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


SMALL = {"segments": [1], "splits": {"train": [1]}, "per_count": 1}


def test_force_replaces_only_a_folder_this_program_made(tmp_path):
    """--force deletes the old folder: never one that is no dataset, nor a dataset with a user's file in it."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("years of work")
    with pytest.raises(ValueError, match=r"mine: not a dataset \(no manifest\.json\); --force replaces only"):
        generate_dataset(mine, 1, force=True, **SMALL)
    assert tree(mine) == {"thesis.tex": b"years of work"}
    ds = generate_dataset(tmp_path / "ds", 1, **SMALL)
    (ds / "train" / "notes.txt").write_text("mine")
    (ds / "extra").mkdir()
    before = tree(ds)
    with pytest.raises(ValueError, match=r"ds: holds extra, which is not a body of its manifest\.json"):
        generate_dataset(ds, 2, force=True, **SMALL)
    assert tree(ds) == before
    (ds / "extra").rmdir()
    with pytest.raises(ValueError, match=r"holds train/notes\.txt, which is not a body"):
        generate_dataset(ds, 2, force=True, **SMALL)
    assert tree(ds) == before
    (ds / "train" / "notes.txt").unlink()
    generate_dataset(ds, 2, force=True, **SMALL)  # exactly what generate wrote: replaced
    assert json.loads((ds / "manifest.json").read_text())["seed"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "mine"]


def test_force_never_replaces_the_working_directory_or_a_folder_above_it(tmp_path, monkeypatch):
    ds = generate_dataset(tmp_path / "ds", 1, **SMALL)
    before = tree(ds)
    monkeypatch.chdir(ds)
    with pytest.raises(ValueError, match=r"is the working directory; a dataset needs a folder of its own"):
        generate_dataset(".", 2, force=True, **SMALL)
    monkeypatch.chdir(ds / "train")
    with pytest.raises(ValueError, match=r"is a folder above the working directory"):
        generate_dataset("..", 2, force=True, **SMALL)
    assert tree(ds) == before and (tmp_path / "ds").is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_cli_force_on_a_users_folder_is_one_line_and_deletes_nothing(tmp_path):
    (tmp_path / "keep.txt").write_text("keep")
    run = jsonwalker("bodies", "generate", "--out", ".", "--seed", "1", "--force", cwd=tmp_path)
    assert run.returncode == 2 and run.stderr.count("\n") == 1, run.stderr
    assert run.stderr.startswith("jsonwalker: error: .: is the working directory")
    assert tree(tmp_path) == {"keep.txt": b"keep"}


@pytest.mark.parametrize("kwargs, message", [
    ({"tolerance": -0.1}, r"tolerance must be in \[0, 1\)"),
    ({"tolerance": 1.0}, r"tolerance must be in \[0, 1\)"),
    ({"segments": [0, 1]}, "segment count 0"),
    ({"splits": {"train": [1, 2, 3], "valid": [3], "test": range(4, 13)}}, "segment count 3 is in two splits"),
    ({"segments": range(1, 14)}, "segment count 13 is in no split"),
    ({"family": "hexapod"}, "unknown body family 'hexapod'"),
    ({"per_count": 0}, "bodies per segment count"),
    ({"splits": {"training": [1]}}, "unknown split 'training'"),
])
def test_bad_options_are_value_errors_before_anything_is_written(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        generate_dataset(tmp_path / "ds", 1, **kwargs)
    assert list(tmp_path.iterdir()) == []


# -- the bundled dataset ---------------------------------------------------------------------------------------


def test_bundled_dataset_is_what_the_generator_makes_from_its_recorded_seed(tmp_path):
    bundled = datasets.dataset_path("paper-bipedal")
    manifest = json.loads((bundled / "manifest.json").read_text())
    assert manifest["family"] == "bipedal" and manifest["segments"] == list(range(1, 13))
    assert manifest["per_count"] == 10 and manifest["tolerance"] == 0.25
    assert manifest["splits"] == {k: list(v) for k, v in DEFAULT_SPLITS.items()}
    assert tree(regenerate(manifest, tmp_path / "paper-bipedal")) == tree(bundled)


def test_bundled_dataset_loads_by_name_and_is_listed():
    assert "paper-bipedal" in bodies.list_datasets()
    ds = bodies.load_dataset("paper-bipedal")
    assert ds.name == "paper-bipedal" and ds.path.is_relative_to(Path(bodies.__file__).parent)
    assert [len(ds.split(s)) for s in SPLITS] == [60, 30, 30]
    assert ds.splits["valid"] is ds.valid
    assert all(b.obs_size == 43 and b.action_size == 4 for b in ds.train + ds.valid + ds.test)
    assert not any(name.startswith("bipedal-s") for name in bodies.list_bodies())  # not bundled bodies
    only_test = bodies.load_dataset("paper-bipedal", splits=["test"])
    assert (len(only_test.train), len(only_test.test)) == (0, 30)


def test_every_bundled_body_runs_and_fits_the_default_grid_after_reset():
    ds = bodies.load_dataset("paper-bipedal")
    env = JSONWalker(body=ds.train[0])  # all bipedal bodies share the observation and action sizes
    rng = np.random.default_rng(0)
    for i, body in enumerate(ds.train + ds.valid + ds.test):
        env.reset(seed=i, options={"body": body})
        hx, hy = env.hull.position
        points = [tuple(p.position) for p in env.parts]
        points += [tuple(a) for j in env.joints for a in (j.anchorA, j.anchorB)]
        reach = max(max(abs(x - hx), abs(y - hy)) for x, y in points)
        assert reach <= GRID_HALF_EXTENT_M, f"{body.name} reaches {reach:.2f} m from the Hull after reset"
        assert max(math.dist(tuple(j.anchorA), tuple(j.anchorB)) for j in env.joints) < 1e-3  # metres
        for _ in range(10):
            obs, reward, terminated, _, _ = env.step(rng.uniform(-1, 1, 4))
            assert np.isfinite(obs).all() and np.isfinite(reward)
            if terminated:
                break
    env.close()


def test_load_dataset_errors(tmp_path):
    with pytest.raises(ValueError, match="'no-such-set': not a bundled dataset \\(paper-bipedal"):
        load_dataset("no-such-set")
    with pytest.raises(ValueError, match="has no manifest.json"):
        load_dataset(tmp_path)
    with pytest.raises(ValueError, match="unknown split"):
        load_dataset("paper-bipedal", splits=["training"])


# -- the command line ------------------------------------------------------------------------------------------


def test_cli_generate_is_deterministic_and_matches_the_library(tmp_path):
    args = ["--seed", "5", "--segments", "1..3", "--per-count", "2", "--train", "1,2", "--valid", "3", "--test", ""]
    run = jsonwalker("bodies", "generate", "--out", str(tmp_path / "a"), *args)
    assert run.returncode == 0, run.stderr
    assert "6 bipedal bodies (train 4, valid 2, test 0), seed 5" in run.stdout
    lib = generate_dataset(tmp_path / "b", 5, segments=[1, 2, 3], per_count=2,
                           splits={"train": [1, 2], "valid": [3], "test": []})
    assert tree(tmp_path / "a") == tree(lib)
    refused = jsonwalker("bodies", "generate", "--out", str(tmp_path / "a"), *args)
    assert refused.returncode == 2 and "not empty; pass --force" in refused.stderr
    forced = jsonwalker("bodies", "generate", "--out", str(tmp_path / "a"), *args, "--force",
                        "--family", "centipede")
    assert forced.returncode == 0, forced.stderr
    assert json.loads((tmp_path / "a/manifest.json").read_text())["family"] == "centipede"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b"]


@pytest.mark.parametrize("args, message", [
    (["--tolerance", "-0.5"], "tolerance must be in [0, 1)"),
    (["--tolerance", "1"], "tolerance must be in [0, 1)"),
    (["--segments", "0..12"], "segment count 0"),
    (["--valid", "3,4,7,8"], "segment count 4 is in two splits (train and valid)"),
    (["--family", "octopus"], "unknown body family 'octopus' (known: bipedal, centipede)"),
    (["--segments", "1..x"], "--segments '1..x': expected segment counts"),
    (["--seed", "-3"], "seed must be a non-negative integer"),
])
def test_cli_bad_options_exit_2_with_a_message_and_write_nothing(tmp_path, args, message):
    run = jsonwalker("bodies", "generate", "--out", str(tmp_path / "ds"), "--seed", "1", *args)
    assert run.returncode == 2
    assert run.stderr.startswith("jsonwalker: error: ") and message in run.stderr, run.stderr
    assert "Traceback" not in run.stderr and list(tmp_path.iterdir()) == []


def test_cli_list_shows_the_bundled_dataset():
    run = jsonwalker("bodies", "list")
    assert run.returncode == 0, run.stderr
    line = next(ln for ln in run.stdout.splitlines() if ln.startswith("paper-bipedal"))
    assert line.split()[1:6] == ["bipedal", str(json.loads(
        (datasets.dataset_path("paper-bipedal") / "manifest.json").read_text())["seed"]), "60", "30", "30"]


def test_cli_sheet_draws_every_body_of_a_split(tmp_path):
    run = jsonwalker("bodies", "sheet", "paper-bipedal", "--split", "test", "--out", str(tmp_path / "s.png"))
    assert run.returncode == 0, run.stderr
    image = np.asarray(Image.open(tmp_path / "s.png").convert("RGB"))
    assert image.shape[1] > 1000 and image.shape[0] > 250  # 3 rows of 10 pictures
    assert (image < 250).any(axis=2).mean() > 0.05  # not blank
    missing = jsonwalker("bodies", "sheet", str(tmp_path), "--out", str(tmp_path / "t.png"))
    assert missing.returncode == 2 and "no manifest.json and no body files" in missing.stderr


def test_sheet_of_a_folder_of_body_files(tmp_path):
    from jsonwalker.bodies.sheet import save_sheet

    (tmp_path / "bipedal.json").write_text(bodies.catalog.bundled_path("bipedal").read_text())
    entries, _ = randomizer.centipede(np.random.default_rng(0), 4)
    (tmp_path / "centipede4.json").write_text(bodies.body.dumps_body(entries))
    out = save_sheet(tmp_path, tmp_path / "sheet.png")
    assert Image.open(out).size[0] > 100
