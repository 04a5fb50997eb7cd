"""benchmarks/recipe_study.py on real MLflow stores: two runs in two stores, their curves, their config difference."""

import csv
import importlib.util
from pathlib import Path

import mlflow
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("recipe_study", ROOT / "benchmarks" / "recipe_study.py")
study = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(study)


def make_run(store: str, std_grid: bool, returns: dict[int, float]) -> str:
    client = mlflow.MlflowClient(tracking_uri=store)
    run = client.create_run(client.create_experiment("study")).info.run_id
    config = {"env": {"obs_mode": "grid"}, "model": {"name": "convlstm", "channels": [8, 8, 8]},
              "tracking": {"run_name": f"std-grid-{std_grid}"}}
    if not std_grid:   # the baseline's config.yaml has no std_grid entry (written before it existed: the default)
        config["model"]["std_grid"] = False
    client.log_text(run, yaml.safe_dump(config), "config.yaml")
    for step, value in returns.items():
        client.log_metric(run, "return_mean", value, step=step)
        client.log_metric(run, "entropy", 3.0 - step / 1e6, step=step)
    client.log_metric(run, "valid/return_mean", -80.0 if std_grid else -20.0, step=491_520)
    client.set_terminated(run)
    return run


def beside_cells(tmp_path: Path, new_store, reference: str) -> Path:
    """recipe_study of `reference` (LABEL=...) against a run in a new store ("cells", the std grid off), to
    500k env steps every 250k; the study's folder."""
    store = new_store(tmp_path)
    other = make_run(store, False, {8192: -108.0, 245_760: -70.0, 499_712: -40.0})
    out = tmp_path / "study"
    assert study.main([reference, f"cells={other}@{store}", "--out", str(out), "--until", "500000",
                       "--every", "250000"]) == 0
    return out


def test_two_runs_from_two_stores_side_by_side(tmp_path, new_store, monkeypatch, capsys):
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    store_a, store_b = new_store(tmp_path / "a"), new_store(tmp_path / "b")
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store_a)
    monkeypatch.chdir(tmp_path)
    base = make_run(store_a, True, {8192: -110.0, 245_760: -90.0, 499_712: -77.0, 1_000_000: -69.0})
    other = make_run(store_b, False, {8192: -108.0, 245_760: -70.0, 499_712: -40.0, 1_000_000: -5.0})
    out = tmp_path / "study"
    assert study.main([f"grid={base}", f"cells={other}@{store_b}", "--out", str(out), "--until", "500000"]) == 0

    readme = (out / "README.md").read_text()
    assert f"run `{other}` in `{store_b}`: model.std_grid: True -> False" in readme
    assert "tracking.run_name" not in readme and "channels" not in readme
    rows = {line.split(" | ")[0]: line for line in readme.splitlines() if line.startswith("| 2") or
            line.startswith("| 5")}
    # at 250,000: the last values at or before it (245,760); at 500,000: 499,712's, and the validations
    assert rows["| 250,000"] == "| 250,000 | -90.0 | -70.0 | 2.8 | 2.8 | - | - | - | - |"
    assert rows["| 500,000"].startswith("| 500,000 | -77.0 | -40.0 | 2.5 | 2.5 | -80.0 | -20.0 |")
    with open(out / "curves.csv") as f:
        curves = list(csv.DictReader(f))
    returns = [(r["label"], int(r["env_steps"])) for r in curves if r["metric"] == "return_mean"]
    assert returns == [("grid", 8192), ("grid", 245_760), ("grid", 499_712),
                       ("cells", 8192), ("cells", 245_760), ("cells", 499_712)]   # --until cuts 1,000,000
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    assert not (out / "final.csv").exists()   # neither run reached a final evaluation

    results = ("model,split,bodies,solved,solved_fraction,return_mean,return_std,success_rate,episodes_per_body\n"
               "m,multitask,60,51,0.85,256.6,137.2,0.771,100\nm,zero-shot,30,24,0.8,224.2,160.8,0.713,100\n")
    mlflow.MlflowClient(tracking_uri=store_b).log_text(other, results, "results/results.csv")
    assert study.main([f"grid={base}", f"cells={other}@{store_b}", "--out", str(out), "--until", "500000"]) == 0
    with open(out / "final.csv") as f:
        final = [(r["label"], r["split"], r["solved"], r["solved_fraction"]) for r in csv.DictReader(f)]
    assert final == [("cells", "multitask", "51", "0.85"), ("cells", "zero-shot", "24", "0.8")]
    readme = (out / "README.md").read_text()
    assert "| cells | zero-shot | 80.0% (24 of 30) | 224.2 | 71.3% | 100 |" in readme
    (tmp_path / "c").mkdir()
    store_c = new_store(tmp_path / "c")
    bad = make_run(store_c, False, {8192: -108.0})
    mlflow.MlflowClient(tracking_uri=store_c).log_text(bad, "model,split\nm,multitask\n", "results/results.csv")
    with pytest.raises(SystemExit):
        study.main([f"grid={base}", f"bad={bad}@{store_c}", "--out", str(tmp_path / "z")])
    assert "bad: its results.csv has no bodies, solved" in capsys.readouterr().err
    assert not (tmp_path / "z").exists()   # nothing written

    assert study.main([f"grid={base}", f"cells={other}@{store_b}", "--out", str(out), "--until", "2000000"]) == 0
    past_the_end = [line for line in (out / "README.md").read_text().splitlines() if line.startswith("| 1,250,000")]
    assert past_the_end == ["| 1,250,000 | - | - | - | - | - | - | - | - |"]    # the runs end at 1,000,000


def test_a_run_not_in_its_store_or_a_malformed_argument_is_named(tmp_path, mlflow_store, capsys):
    with pytest.raises(SystemExit):
        study.main(["grid=0123abcd", "--out", str(tmp_path / "x")])
    assert f"grid: no run 0123abcd in {mlflow_store}" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        study.main(["just-a-run-id", "--out", str(tmp_path / "x")])
    assert "'just-a-run-id': expected LABEL=RUN_ID" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # an '=' in the label: the rest is taken for the source
        study.main(["log std <= -0.5=0123abcd", "--out", str(tmp_path / "x")])
    assert "' -0.5=0123abcd' is not an MLflow run id" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_a_committed_row_folder_is_a_reference_run(tmp_path, new_store, capsys):
    """A Table 1 row exported by benchmarks/table1.py (its store gone) compares with a run in a store."""
    row = ROOT / "results" / "table1" / "rows" / "mlp"
    out = beside_cells(tmp_path, new_store, f"mlp row={row}")

    with open(row / "curves.csv") as f:
        train = [(int(r["env_steps"]), float(r["value"])) for r in csv.DictReader(f) if r["curve"] == "train"]
    at_250k = [v for s, v in train if s <= 250_000][-1]
    readme = (out / "README.md").read_text()
    assert f"**mlp row**: the committed row `{row}`" in readme
    assert "model.name: mlp -> convlstm" in readme and "env.obs_mode: flat -> grid" in readme
    line = next(x for x in readme.splitlines() if x.startswith("| 250,000"))
    assert line.startswith(f"| 250,000 | {at_250k:.1f} | -70.0 | - | 2.8 |")   # a row keeps no entropy
    with open(out / "curves.csv") as f:
        labels = {(r["label"], r["metric"]) for r in csv.DictReader(f)}
    assert ("mlp row", "valid/return_mean") in labels and ("mlp row", "entropy") not in labels
    with open(out / "final.csv") as f:   # the row's own final evaluation, its results.csv
        final = {(r["label"], r["split"]): r["solved"] for r in csv.DictReader(f)}
    with open(row / "results.csv") as f:
        assert final == {("mlp row", r["split"]): r["solved"] for r in csv.DictReader(f)}

    bad = tmp_path / "bad-row"
    bad.mkdir()
    (bad / "curves.csv").write_text((row / "curves.csv").read_text())
    (bad / "meta.json").write_text('{"command": "jsonwalker train"}')
    with pytest.raises(SystemExit):
        study.main([f"bad={bad}", "--out", str(tmp_path / "y")])
    assert f"bad: {bad / 'meta.json'}: its command names no --config preset" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()
    (bad / "meta.json").write_text((row / "meta.json").read_text())
    (bad / "curves.csv").write_text("curve,env_steps,value\ntrain,8192,-108.0\ntrain,16384,oops\n")
    with pytest.raises(SystemExit):
        study.main([f"bad={bad}", "--out", str(tmp_path / "y")])
    assert f"bad: {bad / 'curves.csv'} line 3: expected curve, env_steps, value" in capsys.readouterr().err
    (bad / "meta.json").write_text("{not json")
    with pytest.raises(SystemExit):
        study.main([f"bad={bad}", "--out", str(tmp_path / "y")])
    assert f"bad: {bad / 'meta.json'}: not JSON" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()


def test_one_run_of_a_committed_study_is_a_reference_run(tmp_path, new_store, capsys):
    """A run kept only in a committed study's curves.csv (its store gone) compares with a run in a store."""
    folder = ROOT / "results" / "table1" / "studies" / "convlstm-one-body"
    out = beside_cells(tmp_path, new_store, f"one body={folder}#16eb1d3a")

    with open(folder / "curves.csv") as f:
        kept = [(int(r["env_steps"]), float(r["value"])) for r in csv.DictReader(f)
                if r["run"].startswith("16eb1d3a") and r["metric"] == "return_mean"]
    at_250k = [v for s, v in kept if s <= 250_000][-1]
    readme = (out / "README.md").read_text()
    assert f"**one body**: run `16eb1d3a` of the committed study `{folder}`" in readme
    assert "config not compared" in readme
    line = next(x for x in readme.splitlines() if x.startswith("| 250,000"))
    assert line.startswith(f"| 250,000 | {at_250k:.1f} | -70.0 |")
    with open(out / "curves.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["label"] == "one body" and r["metric"] == "return_mean"]
    assert [(int(r["env_steps"]), float(r["value"])) for r in rows] == [(s, v) for s, v in kept if s <= 500_000]

    with pytest.raises(SystemExit):
        study.main([f"x={folder}#0000", "--out", str(tmp_path / "y")])
    assert f"x: no run 0000 in {folder / 'curves.csv'} (it has " in capsys.readouterr().err
    with pytest.raises(SystemExit):
        study.main([f"x={tmp_path}#16eb1d3a", "--out", str(tmp_path / "y")])
    assert "expected LABEL=STUDY_FOLDER#RUN" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()


def test_a_rows_committed_parts_are_joined_into_one_reference_run(tmp_path, new_store, capsys):
    """The parts of a row still under way (table1.py --export-part files) join in the order they started, each
    cut where its successor continued (what it logged after its last stored state was never trained on)."""
    import json

    parts = tmp_path / "rows" / "convlstm" / "parts"
    parts.mkdir(parents=True)
    first = {"run_id": "ffff", "start_step": 0, "end_step": 300_000, "minutes": 1.0, "status": "KILLED",
             "commit": "", "curves": [["train", 100_000, -100.0], ["train", 250_000, -90.0],
                                      ["train", 300_000, -55.0], ["valid", 245_760, -95.0]]}
    second = {"run_id": "aaaa", "start_step": 250_000, "end_step": 500_000, "minutes": 1.0, "status": "FINISHED",
              "commit": "", "curves": [["train", 258_192, -88.0], ["train", 499_712, -80.0],
                                       ["valid", 491_520, -85.0], ["valid_solved", 491_520, 0.0]]}
    (parts / "ffff.json").write_text(json.dumps(first))
    (parts / "aaaa.json").write_text(json.dumps(second))   # sorts first by name, started second
    out = beside_cells(tmp_path, new_store, f"row={parts}")
    with open(out / "curves.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["label"] == "row"]
    train = [(int(r["env_steps"]), float(r["value"])) for r in rows if r["metric"] == "return_mean"]
    assert train == [(100_000, -100.0), (250_000, -90.0), (258_192, -88.0), (499_712, -80.0)]   # 300k cut
    assert [(int(r["env_steps"]), float(r["value"])) for r in rows if r["metric"] == "valid/return_mean"] == \
        [(245_760, -95.0), (491_520, -85.0)]
    readme = (out / "README.md").read_text()
    assert f"**row**: the committed parts of a row under way, `{parts}` (aaaa, ffff; joined by start step)" in readme
    assert next(x for x in readme.splitlines() if x.startswith("| 250,000")).startswith("| 250,000 | -90.0 | -70.0 |")

    (parts / "bbbb.json").write_text('{"run_id": "bbbb", "curves": []}')
    with pytest.raises(SystemExit):
        study.main([f"row={parts}", "--out", str(tmp_path / "y")])
    assert f"row: {parts / 'bbbb.json'}: not a part file of table1.py --export-part" in capsys.readouterr().err
    empty = tmp_path / "empty" / "parts"
    empty.mkdir(parents=True)
    with pytest.raises(SystemExit):
        study.main([f"row={empty}", "--out", str(tmp_path / "y")])
    assert f"{empty} holds no part files" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()


def test_a_row_folder_is_read_with_the_settings_it_ran_with(tmp_path):
    """A row's config is its preset in this tree with the first job's --set overrides and meta.json's
    `preset_overrides` (settings its preset has changed since); a command that does not parse names its file."""
    import json
    import shutil

    row = tmp_path / "mlp"
    shutil.copytree(ROOT / "results" / "table1" / "epochs-10" / "rows" / "mlp", row)
    config, curves, end = study.read_row(study.Run("ten", str(row), ""), 1_000_000)
    assert config["algo.epochs"] == 10 and config["algo.reward_clip"] == 1.0
    assert config["tracking.run_name"] == "mlp-12M-reward-clip" and end == 12_001_280
    meta = json.loads((row / "meta.json").read_text())
    del meta["preset_overrides"]
    (row / "meta.json").write_text(json.dumps(meta))
    preset = yaml.safe_load((ROOT / "configs" / "table1" / "mlp.yaml").read_text())["algo"]["epochs"]
    assert study.read_row(study.Run("ten", str(row), ""), 1_000_000)[0]["algo.epochs"] == preset
    meta["preset_overrides"] = ["algo.epoch=10"]
    (row / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"meta.json: its overrides .*algo.epoch"):
        study.read_row(study.Run("ten", str(row), ""), 1_000_000)
    meta["command"] = "jsonwalker train --config configs/table1/mlp.yaml --set tracking.run_name=it's"
    (row / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"ten: .*meta.json: its command does not parse"):
        study.read_row(study.Run("ten", str(row), ""), 1_000_000)
