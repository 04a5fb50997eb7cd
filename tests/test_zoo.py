"""The shipped model zoo: every champion loads with no MLflow store and no body files, replays its recorded
episodes bit for bit, and works through `jsonwalker evaluate / render --model zoo:NAME` and `zoo list`."""

import csv
import json

import pytest
import torch

from jsonwalker.learner import zoo
from jsonwalker.service.cli import main

ENTRIES = [e.name for e in zoo.entries()]
TABLE1 = zoo.ZOO_DIR.parents[2] / "results" / "table1"


def test_the_table1_champions_are_shipped():
    """Each champion's numbers are its row's, in the headline table or, for a row not yet retrained for it, in
    an earlier table's (results/table1/budget-6M, unclipped-12M), at the entry's env steps (the headline's row
    first where two tables have a model at the same env steps)."""
    assert "table1-mlp" in ENTRIES
    rows: dict = {}
    for table in (TABLE1 / "table1.csv", TABLE1 / "budget-6M" / "table1.csv", TABLE1 / "unclipped-12M" / "table1.csv"):
        for r in csv.DictReader(open(table)) if table.is_file() else []:
            rows.setdefault((r["model"], int(r["env_steps"])), r)
    headline = {r["model"]: int(r["env_steps"]) for r in csv.DictReader(open(TABLE1 / "table1.csv"))}
    for name in ENTRIES:
        e = zoo.entry(name)
        assert (zoo.ZOO_DIR / e.file).stat().st_size < 5e6
        assert e.model not in headline or e.env_steps == headline[e.model], (name, "not the headline row's champion")
        key = (e.model, e.env_steps)
        assert key in rows and float(rows[key]["multitask"]) == pytest.approx(e.results["multitask"])
        assert float(rows[key]["zero_shot"]) == pytest.approx(e.results["zero_shot"])
        assert e.command.startswith("jsonwalker train --config configs/table1/") and e.commit


@pytest.mark.parametrize("name", ENTRIES)
def test_zoo_model_replays_its_recorded_episodes(name):
    checks = zoo.verify(name)
    assert len(checks) >= 4
    for recorded, now in checks:
        assert now == recorded["return"], (name, recorded)


def test_rerecord_stores_the_returns_of_the_code_as_it_is(tmp_path):
    """A changed arithmetic re-records the check (all its episodes: they run side by side, so batched
    together); the rest of the record is left as it was."""
    import shutil

    record = json.loads((zoo.ZOO_DIR / zoo.INDEX).read_text())["table1-convlstm"]
    returns = [c["return"] for c in record["check"]]
    record["check"][0]["return"] += 1.0
    (tmp_path / zoo.INDEX).write_text(json.dumps({"table1-convlstm": record}))
    shutil.copy(zoo.ZOO_DIR / record["file"], tmp_path)
    assert zoo.rerecord("table1-convlstm", tmp_path) == [(returns[0] + 1.0, returns[0]), *zip(returns[1:], returns[1:])]
    again = json.loads((tmp_path / zoo.INDEX).read_text())["table1-convlstm"]
    record["check"][0]["return"] = returns[0]
    assert again == record


@pytest.mark.parametrize("name", ENTRIES[:1])
def test_zoo_models_through_the_cli(name, tmp_path, monkeypatch, capsys):
    """No MLflow store in reach (a tracking URI that cannot exist), body files given by path."""
    from jsonwalker.bodies.datasets import dataset_path

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'nowhere' / 'x.db'}")
    monkeypatch.chdir(tmp_path)
    e = zoo.entry(name)
    files = [str(dataset_path(c["bodies"].split(":")[0]) / c["bodies"].split(":")[1] / f"{c['body']}.json")
             for c in e.check]
    seeds = {c["seed"] for c in e.check}
    assert len(seeds) == 1
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main(["evaluate", "--model", f"zoo:{name}", "--bodies", ",".join(files), "--episodes", "1",
                     "--seed", str(seeds.pop()), "--envs", str(e.check_envs), "--out", "eval.json"]) == 0
    finally:
        torch.set_num_threads(threads)
    got = [ep["return"] for ep in json.loads((tmp_path / "eval.json").read_text())["episodes"]]
    assert got == [c["return"] for c in e.check]
    assert main(["render", "--model", f"zoo:{name}", "--body", files[0], "--steps", "30", "--out", "walk.gif"]) == 0
    assert (tmp_path / "walk.gif").stat().st_size > 1000
    capsys.readouterr()
    assert main(["zoo", "list"]) == 0
    listing = capsys.readouterr().out
    assert name in listing and f"{100 * e.results['multitask']:.1f}%" in listing and e.command in listing


def test_unknown_zoo_name_is_a_clear_error(capsys):
    assert main(["evaluate", "--model", "zoo:nope", "--bodies", "bipedal", "--episodes", "1"]) == 2
    assert "zoo:nope: no such zoo model" in capsys.readouterr().err
