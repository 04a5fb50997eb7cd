"""Bodies by the names the tools print: a bundled dataset's body by name, `DATASET:NAME` when two share one."""

import json
import shutil

import pytest

from jsonwalker.bodies import catalog, load_body, load_dataset
from jsonwalker.bodies.loader import BodyError
from jsonwalker.learner.envs import resolve_bodies
from jsonwalker.service.cli import main


def test_a_bundled_datasets_body_loads_by_its_name():
    test = {b.name: b for b in load_dataset("paper-bipedal").test}
    body = load_body("bipedal-s11-k1")
    assert body.name == "bipedal-s11-k1" and body.to_dict() == test["bipedal-s11-k1"].to_dict()
    assert [b.name for b in resolve_bodies("paper-bipedal:bipedal-s11-k1, bipedal-s05-k0")] == [
        "bipedal-s11-k1", "bipedal-s05-k0"]
    with pytest.raises(BodyError, match="not a body of a bundled dataset"):
        load_body("bipedal-s99-k0")
    with pytest.raises(ValueError, match="unknown split 'trian'"):
        resolve_bodies("paper-bipedal:trian")


def test_a_name_two_datasets_share_must_be_qualified(tmp_path, monkeypatch):
    source = catalog.DATASETS_DIR / "paper-bipedal"
    records = json.loads((source / "manifest.json").read_text())["bodies"]
    record = next(r for r in records if r["name"] == "bipedal-s02-k0")
    for name in ("set-a", "set-b"):
        (tmp_path / name / "train").mkdir(parents=True)
        shutil.copy(source / record["file"], tmp_path / name / record["file"])
        (tmp_path / name / "manifest.json").write_text(json.dumps({"bodies": [record]}))
    monkeypatch.setattr(catalog, "DATASETS_DIR", tmp_path)
    catalog._dataset_bodies.cache_clear()
    try:
        with pytest.raises(BodyError, match="in the datasets set-a and set-b: name it as set-a:bipedal-s02-k0 or "
                                            "set-b:bipedal-s02-k0"):
            load_body("bipedal-s02-k0")
        assert catalog.bundled_path("set-b:bipedal-s02-k0") == (tmp_path / "set-b" / record["file"]).resolve()
    finally:
        catalog._dataset_bodies.cache_clear()


def test_the_cli_takes_the_names_it_prints(tmp_path, capsys):
    assert main(["bodies", "show", "bipedal-s12-k7", "--out", str(tmp_path / "b.png")]) == 0
    assert main(["render", "--body", "paper-bipedal:train", "--steps", "3", "--out", str(tmp_path / "r.gif")]) == 0
    assert "body bipedal-s01-k0 (the first of 60 in paper-bipedal:train)" in capsys.readouterr().out
