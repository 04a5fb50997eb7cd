"""The checks behind the CLI's one-line errors, in process: config files and overrides, bodies, models,
and how an exception becomes the stderr line (tests/test_cli_failures.py runs the CLI itself)."""

from __future__ import annotations

import re
import time
import traceback
from pathlib import Path

import pytest

from jsonwalker.learner.config import ConfigError, load_config


def write(tmp_path, text: str | bytes, name: str = "x.yaml"):
    path = tmp_path / name
    path.write_bytes(text.encode("utf-8") if isinstance(text, str) else text)
    return path


# -- config files --------------------------------------------------------------------------------------


def test_invalid_yaml_names_file_line_and_column(tmp_path):
    path = write(tmp_path, "algo:\n  lr: 0.001\n gamma: 0.9\n")
    with pytest.raises(ConfigError, match=r"x\.yaml, line 3, column 2: invalid YAML: .*mapping started on line 1"):
        load_config(path)


@pytest.mark.parametrize("text, key, line", [
    ("algo:\n  lr: 1\n  lr: 2\n", "algo.lr", 3),
    ("algo:\n  lr: 1\nalgo:\n  gamma: 0.9\n", "algo", 3),
    ("model:\n  hidden: [{a: 1, a: 2}]\n", "model.hidden[0].a", 2),
    ("algo: {lr: 1, lr: 2}\n", "algo.lr", 1),
])
def test_duplicate_keys_are_refused(tmp_path, text, key, line):
    with pytest.raises(ConfigError, match=rf"x\.yaml, line {line}, .*duplicate key '{re.escape(key)}'"):
        load_config(write(tmp_path, text))


def test_anchors_and_merge_keys_are_not_duplicates(tmp_path):
    aliased = "model:\n  hidden: &h [32, 32]\n  channels: *h\n"
    assert load_config(write(tmp_path, aliased)).model.channels == [32, 32]
    merged = "algo:\n  <<: {lr: 0.1, gamma: 0.9}\n  lr: 0.002\n"
    cfg = load_config(write(tmp_path, merged))
    assert (cfg.algo.lr, cfg.algo.gamma) == (0.002, 0.9)


def _alias_bomb(levels: int = 9) -> str:
    """A "billion laughs" config: each anchor a list of ten aliases of the one before (10**levels values)."""
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lines += [f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 10)}]" for i in range(1, levels + 1)]
    return "\n".join(lines)


def test_a_yaml_alias_bomb_is_refused_at_once(tmp_path):
    """1.7 KB that expands to 10**9 strings: refused before anything walks or prints it (it took 7 GB after 90 s
    when an error message quoted it)."""
    text = "model:\n  hidden:\n    " + _alias_bomb().replace("\n", "\n    ") + "\n"
    assert len(text) < 2000
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match=r"x\.yaml, line \d+, column \d+: invalid YAML: the document expands "
                                          r"to more than 100,000 values \(YAML aliases") as err:
        load_config(write(tmp_path, text))
    assert time.perf_counter() - t0 < 5 and len(str(err.value)) < 300
    with pytest.raises(ConfigError, match="expands to more than 100,000 values"):
        load_config(None, ["model.hidden={" + _alias_bomb(6).replace("\n", ", ") + "}"])
    with pytest.raises(ConfigError, match="refers to a node that contains it"):
        load_config(write(tmp_path, "model:\n  hidden: &h [1, *h]\n"))
    aliased = "model:\n  hidden: &h [32, 32]\n  channels: *h\n"   # a few aliases are fine
    assert load_config(write(tmp_path, aliased)).model.channels == [32, 32]


def test_a_huge_value_in_an_error_is_shown_bounded(tmp_path):
    big = "x" * 500_000
    with pytest.raises(ConfigError, match=r"'algo\.lr': expected float, got 'xxx") as err:
        load_config(write(tmp_path, f"algo:\n  lr: {big}\n"))
    assert len(str(err.value)) < 300
    nested = "[" * 50 + "1" + "]" * 50
    with pytest.raises(ConfigError, match=r"'model\.hidden'\[0\]: expected int, got \[\[\[\[\.\.\.\]\]\]\]") as err:
        load_config(None, [f"model.hidden=[{nested}]"])
    assert len(str(err.value)) < 300
    with pytest.raises(ConfigError, match=r"'algo\.' must be a mapping, got \[123456789, ") as err:
        load_config(write(tmp_path, f"algo: [{', '.join(['123456789'] * 20_000)}]\n"))
    assert len(str(err.value)) < 300


def test_non_utf8_missing_and_folder_are_named(tmp_path):
    with pytest.raises(ConfigError, match=r"latin\.yaml: not UTF-8 text \(byte 0xe9"):
        load_config(write(tmp_path, "algo:\n  name: café\n".encode("latin-1"), "latin.yaml"))
    with pytest.raises(ConfigError, match=r"nosuch\.yaml: no such config file"):
        load_config(tmp_path / "nosuch.yaml")
    with pytest.raises(ConfigError, match="a folder, not a config file"):
        load_config(tmp_path)


def test_utf8_with_bom_and_empty_file_load(tmp_path):
    assert load_config(write(tmp_path, "\ufeffalgo:\n  lr: 0.002\n")).algo.lr == 0.002
    assert load_config(write(tmp_path, "")).algo.lr == load_config(None).algo.lr


@pytest.mark.parametrize("override, message", [
    ("algo.lr", r"override 'algo\.lr': use KEY=VALUE"),
    ("algo.lr=", r"override 'algo\.lr=': no value for algo\.lr"),
    ("algo.lr=  ", r"no value for algo\.lr"),
    ("algo.lr=[1,", r"override 'algo\.lr=\[1,': invalid YAML"),
    ("algo.lr.x=1", r"override 'algo\.lr\.x=1': 'algo\.lr' is a setting \(float\), not a section"),
    ("algo.lr_rate=1", r"override 'algo\.lr_rate=1': unknown key 'algo\.lr_rate'"),
    ("nope.x=1", r"unknown key 'nope'"),
    ("algo..lr=1", r"the key must be a dotted name"),
    ("=1", r"the key must be a dotted name"),
    ("model.hidden={a: 1, a: 2}", r"override 'model\.hidden=\{a: 1, a: 2\}': duplicate key 'a'"),
])
def test_bad_overrides_name_the_override(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(None, [override])


def test_override_into_a_scalar_section_of_the_file(tmp_path):
    with pytest.raises(ConfigError, match=r"x\.yaml: 'algo' must be a mapping"):
        load_config(write(tmp_path, "algo: 3\n"), ["algo.lr=0.1"])


def test_good_overrides_still_apply():
    cfg = load_config(None, ["algo.lr=1e-4", "model.hidden=[32, 32]", 'tracking.register_as=""',
                             "algo={lr: 0.002}", "train.checkpoint_every=0"])
    assert (cfg.algo.lr, cfg.model.hidden, cfg.tracking.register_as) == (0.002, [32, 32], "")
    assert cfg.train.checkpoint_every == 0


@pytest.mark.parametrize("override, message", [
    ("train.total_steps=0", r"train\.total_steps must be > 0, not 0"),
    ("train.total_steps=-5", r"train\.total_steps must be > 0"),
    ("algo.lr=0", r"algo\.lr must be a finite number > 0"),
    ("algo.lr=-1e-3", r"algo\.lr must be a finite number > 0"),
    ("algo.lr=.nan", r"algo\.lr must be a finite number > 0, not nan"),
    ("algo.lr=.inf", r"algo\.lr must be a finite number > 0, not inf"),
    ("env.max_episode_steps=0", r"env\.max_episode_steps must be > 0"),
    ("eval.num_envs=0", r"eval\.num_envs must be an integer from 1 to 1,024, not 0"),
    ("eval.num_envs=5000", r"eval\.num_envs must be an integer from 1 to 1,024, not 5000"),
    ("train.checkpoint_every=-1", r"train\.checkpoint_every must be >= 0"),
    ("train.resume_point_minutes=-1", r"train\.resume_point_minutes must be >= 0"),
    ("train.resume_point_minutes=.nan", r"train\.resume_point_minutes must be >= 0 .*not nan"),
    ("tracking.video_every_minutes=-1", r"tracking\.video_every_minutes must be >= 0"),
    ("tracking.video_steps=0", r"tracking\.video_bodies and tracking\.video_steps must be >= 1"),
])
def test_value_checks_name_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(None, [override])


def test_cuda_without_cuda_is_a_clear_error(monkeypatch):
    import torch

    from jsonwalker.learner.learner import pick_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="train.device is cuda, but torch finds no CUDA device"):
        pick_device("cuda")
    assert pick_device("auto").type == "cpu" and pick_device("cpu").type == "cpu"


# -- bodies --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("source", [[1, 2, 3], None, 3, b"bipedal"])
def test_load_body_of_another_type_is_a_body_error(source):
    from jsonwalker.bodies import BodyError, load_body

    with pytest.raises(BodyError, match=f"<{type(source).__name__}>: a body is a bundled name"):
        load_body(source)


def test_unknown_split_names_the_splits():
    from jsonwalker.bodies import BodyError
    from jsonwalker.learner.envs import resolve_bodies

    with pytest.raises(ValueError, match=r"paper-bipedal:tests: unknown split 'tests' .*train, valid, test, all"):
        resolve_bodies("paper-bipedal:tests")
    with pytest.raises(BodyError, match="not a bundled body"):
        resolve_bodies("nosuch:tests")  # not a dataset: read as a body name
    with pytest.raises(BodyError):
        resolve_bodies([1])


# -- models --------------------------------------------------------------------------------------------


def test_models_that_are_not_checkpoints(tmp_path):
    import torch

    from jsonwalker.learner.checkpoint import resolve_checkpoint

    with pytest.raises(ValueError, match=r"no such file, run or model: runs/x\.pt"):
        resolve_checkpoint("runs/x.pt")
    with pytest.raises(ValueError, match="a folder, not a checkpoint file"):
        resolve_checkpoint(str(tmp_path))
    with pytest.raises(ValueError, match="no model given"):
        resolve_checkpoint("")
    cases = {"empty.pt": b"", "text.pt": b"hello\n", "zip.pt": b"PK\x03\x04rest of a broken zip",
             "pickle.pt": b"\x80\x02garbage"}
    for name, content in cases.items():
        write(tmp_path, content, name)
        with pytest.raises(ValueError, match=rf"{name}: not a jsonwalker checkpoint"):
            resolve_checkpoint(str(tmp_path / name))
    torch.save({"weights": torch.zeros(2)}, tmp_path / "weights.pt")
    with pytest.raises(ValueError, match=r"weights\.pt: not a jsonwalker checkpoint \(it has no format"):
        resolve_checkpoint(str(tmp_path / "weights.pt"))
    torch.save({"format": "jsonwalker-checkpoint/1"}, tmp_path / "partial.pt")
    with pytest.raises(ValueError, match=r"not a complete jsonwalker checkpoint \(no 'config', 'model'\)"):
        resolve_checkpoint(str(tmp_path / "partial.pt"))


# -- the error line --------------------------------------------------------------------------------------


def test_error_line_status_and_type_prefix():
    from jsonwalker.service.cli import error_line

    assert error_line(ConfigError("x.yaml: unknown key 'a'")) == ("jsonwalker: error: x.yaml: unknown key 'a'", 2)
    assert error_line(FileNotFoundError(2, "No such file or directory", "a.png"))[1] == 2
    assert error_line(RuntimeError("first\n  second\n")) == ("jsonwalker: error: RuntimeError: first second", 1)
    assert error_line(AssertionError()) == ("jsonwalker: error: AssertionError", 1)
    assert error_line(KeyError("model")) == ("jsonwalker: error: KeyError: 'model'", 1)
    long_line, _ = error_line(RuntimeError("x" * 5000))
    assert len(long_line) < 1100 and long_line.endswith(" ...")


def test_error_line_drops_embedded_tracebacks():
    from jsonwalker.service.cli import error_line

    try:
        raise ValueError("train.device is cuda, but torch finds no CUDA device here")
    except ValueError:
        tb = traceback.format_exc()
    line, status = error_line(RuntimeError(f"the learner actor died (\x1b[36mray::Learner\x1b[39m (pid=1)\n{tb})"))
    assert status == 1 and "\n" not in line and "Traceback" not in line and 'File "' not in line
    assert "\x1b" not in line and "ray::Learner (pid=1)" in line
    assert line.endswith("ValueError: train.device is cuda, but torch finds no CUDA device here )")


def test_error_line_of_a_ray_actor_death():
    exceptions = pytest.importorskip("ray.exceptions")
    from jsonwalker.service.cli import error_line

    try:
        raise ValueError("train.device is cuda, but torch finds no CUDA device here")
    except ValueError as exc:
        cause, tb = exc, traceback.format_exc()
    task = exceptions.RayTaskError("Learner.__init__", tb, cause, proctitle="ray::Learner.__init__", pid=42,
                                   ip="10.0.0.1", actor_repr="Learner", actor_id="abc")
    line, status = error_line(exceptions.ActorDiedError(task))
    assert status == 1 and line.startswith("jsonwalker: error: ActorDiedError: The actor died")
    assert "Traceback" not in line and line.endswith("ValueError: train.device is cuda, but torch finds no CUDA "
                                                     "device here")


# -- files that never end ------------------------------------------------------------------------------

NEVER_ENDING = """
import os, sys
from jsonwalker.bodies import load_body
from jsonwalker.learner.checkpoint import load_checkpoint
from jsonwalker.learner.config import load_config
for what, load, path in [("body", load_body, sys.argv[1]), ("body", load_body, "/dev/zero"),
                         ("body", load_body, sys.argv[2]), ("config", load_config, sys.argv[1]),
                         ("checkpoint", load_checkpoint, sys.argv[1])]:
    try:
        load(path)
        print(what, "LOADED")
    except ValueError as exc:
        print(what, exc)
"""


def test_a_fifo_a_device_or_a_huge_file_is_refused_unread(tmp_path):
    """A FIFO nobody writes blocked the read forever, /dev/zero read until memory ran out: only regular files
    of a bounded size are read (in a subprocess with a timeout, so a regression fails instead of hanging)."""
    import os
    import subprocess
    import sys

    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    big = tmp_path / "big.json"
    big.write_bytes(b" " * (5 << 20))
    run = subprocess.run([sys.executable, "-c", NEVER_ENDING, str(fifo), str(big)], capture_output=True,
                         text=True, timeout=120, cwd=Path(__file__).resolve().parents[1])
    lines = run.stdout.splitlines()
    assert run.returncode == 0 and len(lines) == 5, run.stdout + run.stderr
    assert lines[0] == f"body {fifo}: a named pipe (FIFO), not a regular file: only regular files are read"
    assert lines[1] == "body /dev/zero: a device, not a regular file: only regular files are read"
    assert lines[2] == f"body {big}: 5,242,880 bytes; a body file may have at most 4,194,304"
    assert lines[3] == f"config {fifo}: a named pipe (FIFO), not a regular file: only regular files are read"
    assert lines[4].startswith(f"checkpoint {fifo}: not a regular file (a FIFO, device or socket)")


# -- checked at once, not after the work (issue 36) ----------------------------------------------------


@pytest.fixture
def zoo_file(tmp_path):
    """`edit(fn)`: a copy of the shipped table1-mlp checkpoint, edited by fn(ckpt), as a .pt file."""
    from jsonwalker.learner import zoo
    from jsonwalker.learner.checkpoint import save_checkpoint

    def edit(fn) -> str:
        ckpt = zoo.checkpoint("table1-mlp")
        fn(ckpt)
        return str(save_checkpoint(ckpt, tmp_path / "model.pt"))

    return edit


def _evaluate_line(capsys, model: str, tmp_path) -> tuple[int, str]:
    from jsonwalker.service.cli import main

    status = main(["evaluate", "--model", model, "--bodies", "bipedal", "--episodes", "1", "--steps", "5",
                   "--out", str(tmp_path / "r.csv")])
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and not (tmp_path / "r.csv").exists(), err
    return status, err


def test_an_edited_or_diverged_checkpoint_is_refused_by_name(zoo_file, capsys, tmp_path):
    """Each before: a traceback (RuntimeError from load_state_dict), or NaN weights scored as a policy."""
    def nan(ckpt):
        ckpt["model"][next(iter(ckpt["model"]))].view(-1)[0] = float("nan")

    def spec(ckpt):
        ckpt["model_spec"]["obs_dim"] += 3

    def config(ckpt):
        ckpt["config"]["model"]["hidden"] = [64, 0]

    def inf(ckpt):
        name = [k for k, v in ckpt["model"].items() if v.is_floating_point()][-1]
        ckpt["model"][name].view(-1)[-1] = float("inf")

    for edit, message in ((nan, r"model\.pt: weights '[^']+' hold NaN or infinite values"),
                          (inf, r"model\.pt: weights '[^']+' hold NaN or infinite values"),
                          (spec, r"model\.pt: its weights do not fit its config and model_spec \(was one edited\?\)"),
                          (config, r"model\.pt: config: model\.hidden must be a list of .* not \[64, 0\]")):
        status, err = _evaluate_line(capsys, zoo_file(edit), tmp_path)
        assert status == 2 and re.search(message, err), (edit.__name__, err)


def test_mlflow_names_are_checked_before_the_run_is_created(mlflow_store):
    """A '/' in tracking.register_as or a reserved alias (v1, latest) failed when the first model was
    registered: after the training budget, with the run already made."""
    import mlflow

    from jsonwalker.learner.serial import train_serial
    from jsonwalker.service.driver import Driver

    cfg = load_config(None, ["tracking.register_as=team/walker", "train.total_steps=64", "env.num_envs=2",
                             "algo.fragment_length=8", "model.hidden=[16]", "model.lstm=0"])
    with pytest.raises(ValueError, match=r"tracking\.register_as 'team/walker': MLflow refuses it: Invalid model "
                                         r"name 'team/walker'\. Names cannot contain '/' or ':'"):
        train_serial(cfg, log=lambda m: None)
    for alias, why in (("v1", "Version alias name 'v1' is reserved"), ("Latest", "'latest' alias name"),
                       ("best model", "Invalid alias name")):
        cfg = load_config(None, [f"service.champion_alias={alias}", "model.hidden=[16]", "model.lstm=0"])
        with pytest.raises(ValueError, match=rf"service\.champion_alias '{alias}': MLflow refuses it: {why}"):
            Driver(cfg, progress=False)._prepare()
    assert mlflow.search_experiments(filter_string="name != 'Default'") == []
    assert mlflow.MlflowClient().search_runs(["0"]) == []


def test_a_manifest_keeps_to_its_folder_and_its_files_hashes(tmp_path):
    import json

    from jsonwalker.bodies.datasets import generate_dataset, load_dataset

    ds = generate_dataset(tmp_path / "ds", 1, segments=[1, 2], splits={"train": [1], "test": [2]}, per_count=1)
    manifest = json.loads((ds / "manifest.json").read_text())
    (tmp_path / "outside.json").write_bytes((ds / manifest["bodies"][0]["file"]).read_bytes())
    for bad, message in (("../outside.json", r"body 0 \(\.\./outside\.json\): 'file' must be a path inside the"),
                         (str(tmp_path / "outside.json"), r"'file' must be a path inside the dataset folder")):
        edited = json.loads(json.dumps(manifest))
        edited["bodies"][0]["file"] = bad
        (ds / "manifest.json").write_text(json.dumps(edited))
        with pytest.raises(ValueError, match=message):
            load_dataset(ds)
    (ds / "manifest.json").write_text(json.dumps(manifest))
    body = ds / manifest["bodies"][1]["file"]
    body.write_text(body.read_text().replace('"Density": ', '"Density": 1', 1))   # still a valid body
    with pytest.raises(ValueError, match=r"body 1 \(test/bipedal-s02-k0\.json\): the file's SHA-256 is not the "
                                         r"manifest's 'sha256'"):
        load_dataset(ds)
    assert len(load_dataset(ds, splits=["train"]).train) == 1         # the intact split still loads


def test_names_from_a_body_file_are_printed_escaped(tmp_path, capsys):
    """An entry name with ESC and CR printed by `bodies validate` forged a terminal line (here a fake 'ok')."""
    from jsonwalker.service.cli import main

    bad = tmp_path / "b.json"
    bad.write_text('{"Hull\\u001b[1A\\u001b[2K\\rok    fine.json": {"DataType": "Nope"}}')
    assert main(["bodies", "validate", str(bad)]) == 1
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\r" not in out and out.count("\n") == 1
    assert "entry 'Hull\\x1b[1A\\x1b[2K\\rok    fine.json'" in out
