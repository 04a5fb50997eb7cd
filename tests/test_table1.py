"""benchmarks/table1.py's own logic on a real MLflow store (the export of a finished row is exercised on a real
service job in test_service_job.py)."""

import importlib.util
from pathlib import Path

import mlflow
import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("table1", ROOT / "benchmarks" / "table1.py")
table1 = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(table1)


def test_a_rows_minutes_count_its_jobs_not_the_hours_between_resumes(mlflow_store):
    """A row trained over several sessions (`--resume`): the minutes in Table 1 are the time its jobs ran,
    from the system-metrics samples, not end - start."""
    client = mlflow.MlflowClient()
    run = client.create_run(client.create_experiment("minutes"))
    t0 = run.info.start_time
    jobs = [(t0, 30), (t0 + 6 * 3600_000, 45)]          # two jobs of 30 and 45 min, six hours apart
    for start, minutes in jobs:
        for k in range(minutes * 6 + 1):                 # a sample every 10 s
            client.log_metric(run.info.run_id, "system/cpu_utilization_percentage", 50.0, timestamp=start + k * 10_000)
    client.set_terminated(run.info.run_id, end_time=jobs[-1][0] + 45 * 60_000)
    run = client.get_run(run.info.run_id)
    assert table1.active_minutes(client, run) == pytest.approx(75.0)
    assert (run.info.end_time - run.info.start_time) / 60000 == pytest.approx(6 * 60 + 45)


def test_a_row_trained_across_stores_joins_its_parts_into_one_curve(tmp_path, monkeypatch, new_store):
    """A row continued on a fresh machine (`--resume FILE.pt`): the first store's part is committed with
    --export-part, the second run's lineage names it, and the row's curve and minutes join both, the first
    cut at the step the second continued from."""
    out = tmp_path / "results"

    def store(name: str) -> mlflow.MlflowClient:
        (tmp_path / name).mkdir()
        uri = new_store(tmp_path / name)
        monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
        mlflow.set_tracking_uri(uri)
        return mlflow.MlflowClient()

    client = store("machine1")
    first = client.create_run(client.create_experiment("table1")).info.run_id
    for step in (100, 200, 300):          # 300: logged after the last stored state (200), lost with the machine
        client.log_metric(first, "return_mean", step / 10, step=step)
    client.log_metric(first, "valid/return_mean", -50.0, step=200)
    client.set_tag(first, "jsonwalker.lineage", first)
    table1.export_part("mlp", first, out)

    client = store("machine2")
    second = client.create_run(client.create_experiment("table1"), tags={
        "jsonwalker.lineage": f"{first},x", "jsonwalker.continued_from": "mlp.pt at 200 env steps"}).info.run_id
    client.set_tag(second, "jsonwalker.lineage", f"{first},{second}")
    for step in (300, 400):
        client.log_metric(second, "return_mean", step / 5, step=step)
    client.log_metric(second, "valid/return_mean", -50.0, step=200)   # the first part's best, validated again
    client.log_metric(second, "valid/return_mean", -20.0, step=400)
    parts = table1.joined_parts(client, "mlp", client.get_run(second), out)
    assert [p["run_id"] for p in parts] == [first, second]
    train = [(s, v) for p in parts for c, s, v in p["curves"] if c == "train"]
    assert train == [(100, 10.0), (200, 20.0), (300, 60.0), (400, 80.0)]      # one curve, 300 from the second
    valid = [(c, s, v) for p in parts for c, s, v in p["curves"] if c != "train"]
    assert [s for _, s, _ in valid] == [200, 400]                             # step 200 once, from the first
    assert [(p["start_step"], p["end_step"]) for p in parts] == [(0, 200), (200, 400)]
    (out / "rows" / "mlp" / "parts" / f"{first}.json").unlink()
    with pytest.raises(SystemExit, match=f"--export-part mlp={first}"):
        table1.joined_parts(client, "mlp", client.get_run(second), out)


def test_gather_says_whether_each_rows_validation_curve_is_flat_over_its_last_third(tmp_path):
    """The committed 6M MLP row gathered into another results folder: the validation solved fraction at two
    thirds of the run (the last validation at or before 4.0M of 6.0M env steps) and at its end, and its figure."""
    import shutil

    shutil.copytree(ROOT / "results" / "table1" / "rows" / "mlp", tmp_path / "rows" / "mlp")
    (tmp_path / "ceiling").mkdir()
    (tmp_path / "ceiling" / "specialists.csv").write_text(
        "body,split,segments,leg_position,mean,std,solved,env_steps,runs,commit\n"
        "bipedal-s02-k0,train,2,1.000,93.4,36.5,False,2007040,a,x\n"
        "bipedal-s02-k0,train,2,1.000,246.3,60.1,True,3006464,a b,y\n"
        "bipedal-s10-k1,train,10,0.111,-101.0,3.0,False,3006464,c,z\n")
    curve = [(s, v) for s, v in table1.curves(tmp_path / "rows" / "mlp")["valid_solved"]]
    end = curve[-1][0]
    at_two_thirds = [v for s, v in curve if s <= 2 * end / 3][-1]
    assert table1.last_third(curve) == (at_two_thirds, curve[-1][1])
    table1.gather(tmp_path)
    text = (tmp_path / "table1.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| MLP (+LSTM) | ") and "points" in line)
    assert row == (f"| MLP (+LSTM) | {100 * at_two_thirds:.1f}% | {100 * curve[-1][1]:.1f}% "
                   f"| {100 * (curve[-1][1] - at_two_thirds):+.1f} points |")
    assert (tmp_path / "valid_solved.png").stat().st_size > 10_000
    assert "1 of 2 solved so far" in text                      # the ceiling: each body at its largest budget
    assert "| bipedal-s02-k0 | 2 | 1.00 | 246.3 | yes | 3,006,464 |" in text and "| 93.4 |" not in text
    assert "| bipedal-s10-k1 | 10 | 0.11 | -101.0 | no | 3,006,464 |" in text
    assert table1.last_third([]) is None


def test_gather_lists_each_lever_study_beside_the_row_at_the_same_env_steps(tmp_path):
    """A lever study's committed curves.csv (the row first, as recipe_study.py writes it): table1.md gives the
    study's validation at its last validation and the row's last value at or before that step."""
    import shutil

    shutil.copytree(ROOT / "results" / "table1" / "rows" / "mlp", tmp_path / "rows" / "mlp")
    study = tmp_path / "studies" / "mlp-prioritized"
    study.mkdir(parents=True)
    rows = ["label,run,metric,env_steps,value"]
    for step, row_solved, lever_solved in ((1000, 0.1, 0.0), (2000, 0.3, 0.2), (3000, 0.5, None)):
        rows += [f"the row,rows/mlp,valid/solved_fraction,{step},{row_solved}",
                 f"the row,rows/mlp,valid/return_mean,{step},{100 * row_solved}"]
        if lever_solved is not None:
            rows += [f"lever,abc,valid/solved_fraction,{step},{lever_solved}",
                     f"lever,abc,valid/return_mean,{step},{100 * lever_solved - 5}"]
    (study / "curves.csv").write_text("\n".join(rows) + "\n")
    table1.gather(tmp_path)
    text = (tmp_path / "table1.md").read_text()
    line = next(x for x in text.splitlines() if "`studies/mlp-prioritized`" in x)
    assert line == ("| MLP (+LSTM) | body sampling toward bodies not walking yet (`env.body_sampling: prioritized`) "
                    "| 6M | 2,000 | 20.0% / 15.0 | 30.0% / 30.0 | - | - | `studies/mlp-prioritized` |")
    assert "mlp-per-body-advantages" not in text          # a study not committed is not listed
    (study / "final.csv").write_text(   # the study ran to its budget: both final evaluations, as recipe_study writes
        "label,run,split,bodies,solved,solved_fraction,return_mean,success_rate,episodes_per_body\n"
        "the row,rows/mlp,multitask,60,51,0.85,256.6,0.77,100\nthe row,rows/mlp,zero-shot,30,23,0.7667,224.2,0.71,100\n"
        "lever,abc,multitask,60,52,0.8667,263.0,0.81,100\nlever,abc,zero-shot,30,24,0.8,237.4,0.76,100\n")
    table1.gather(tmp_path)
    line = next(x for x in (tmp_path / "table1.md").read_text().splitlines() if "`studies/mlp-prioritized`" in x)
    assert line.endswith("| 20.0% / 15.0 | 30.0% / 30.0 | 86.7% / 80.0% | 85.0% / 76.7% | `studies/mlp-prioritized` |")


def test_a_lever_study_without_validation_is_an_error_naming_its_file(tmp_path):
    study = tmp_path / "studies" / "mlp-prioritized"
    study.mkdir(parents=True)
    (study / "curves.csv").write_text("label,run,metric,env_steps,value\nthe row,rows/mlp,return_mean,10,1.0\n"
                                      "lever,abc,return_mean,10,2.0\n")
    with pytest.raises(SystemExit, match=r"mlp-prioritized/curves.csv: no validation of 'lever'"):
        table1.lever_lines(tmp_path)


def test_gather_sets_each_row_beside_its_rows_in_the_earlier_tables(tmp_path):
    """The earlier tables (budget-6M/table1.csv, unclipped-12M/table1.csv) beside the headline's: a model in
    several shows each, one not yet retrained shows "-" for this table, a model in none is left out."""
    import shutil

    shutil.copytree(ROOT / "results" / "table1" / "rows" / "mlp", tmp_path / "rows" / "mlp")
    fields = ",".join(table1.FIELDS)
    for name, body in (("budget-6M", "mlp,0.65,0.4667,0.53,0.77,0.3,0.63,6004736,132,0,93778c7\n"
                                     "convlstm,0.5167,0.3333,0.38,0.65,0.17,0.5,6004736,152,0,302e157\n"),
                       ("unclipped-12M", "mlp,0.6167,0.3667,0.5,0.73,0.2,0.53,12001280,107,0,af3fdd7\n")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "table1.csv").write_text(f"{fields}\n{body}")
    table = table1.gather(tmp_path)
    text = (tmp_path / "table1.md").read_text()
    mlp = table[0]
    lines = [line for line in text.splitlines() if line.startswith("| MLP (+LSTM) | ")]
    first = lines.index("| MLP (+LSTM) | `budget-6M`: the first budget, 6M env steps | 6,004,736 | 65.0% | 46.7% |")
    assert lines[first + 1] == "| MLP (+LSTM) | `unclipped-12M`: 12M env steps, rewards unclipped | 12,001,280 | 61.7% | 36.7% |"
    assert lines[first + 2] == (f"| MLP (+LSTM) | this table | {mlp['env_steps']:,} | {100 * mlp['multitask']:.1f}% "
                                f"| {100 * mlp['zero_shot']:.1f}% |")
    assert "| ConvLSTM | `budget-6M`: the first budget, 6M env steps | 6,004,736 | 51.7% | 33.3% |" in text
    assert "| ConvLSTM | this table | - | - | - |" in text
    assert "| FlatMLP | " not in text


def test_gather_counts_the_bodies_solved_per_segment_count(tmp_path):
    """table1.md's per-segment table: each row's solved bodies out of those with that hull segment count, from
    its per_body.csv (the numbers by_segments.png draws)."""
    import csv
    import shutil

    shutil.copytree(ROOT / "results" / "table1" / "rows" / "mlp", tmp_path / "rows" / "mlp")
    table1.gather(tmp_path)
    seg = table1.segments()
    per_body = list(csv.DictReader((tmp_path / "rows" / "mlp" / "per_body.csv").open()))
    five = [b["solved"] == "True" for b in per_body if seg[b["body"]] == 5]
    assert len(five) == 10 and all(b["split"] == "zero-shot" for b in per_body if seg[b["body"]] == 5)
    text = (tmp_path / "table1.md").read_text()
    assert f"| 5 | test | {sum(five)} / 10 |" in text
    assert "| 1 | train | " in text


def test_gather_sets_the_transformer_beside_the_grid_and_flat_rows_body_by_body(tmp_path):
    """table1.md's comparison of the Transformer row with each other row on the same bodies: the difference of
    the solved fractions, the bodies only one of the two solves, the segment counts where they differ by 2+."""
    import csv
    import shutil

    rows = tmp_path / "rows"
    shutil.copytree(ROOT / "results" / "table1" / "rows" / "mlp", rows / "mlp")
    shutil.copytree(ROOT / "results" / "table1" / "rows" / "flatmlp", rows / "transformer")
    table1.gather(tmp_path)
    seg = table1.segments()

    def solved(folder: str) -> dict:
        per_body = csv.DictReader((rows / folder / "per_body.csv").open())
        return {(b["split"], b["body"]): b["solved"] == "True" for b in per_body}

    tokens, mlp = solved("transformer"), solved("mlp")
    cells = []
    for split in ("multitask", "zero-shot"):
        keys = [k for k in tokens if k[0] == split]
        diff = 100 * (sum(tokens[k] for k in keys) - sum(mlp[k] for k in keys)) / len(keys)
        only = sum(tokens[k] and not mlp[k] for k in keys)
        only_mlp = sum(mlp[k] and not tokens[k] for k in keys)
        cells.append(f"{diff:+.1f} points ({only} / {only_mlp})")
    apart = []
    for c in sorted({seg[b] for _, b in tokens}):
        a = sum(v for (_, b), v in tokens.items() if seg[b] == c)
        m = sum(v for (_, b), v in mlp.items() if seg[b] == c)
        if abs(a - m) >= 2:
            apart.append(f"{c}: {a} vs {m}")
    assert apart, "the two committed rows differ by 2+ bodies at some segment count"
    text = (tmp_path / "table1.md").read_text()
    assert "Transformer (limb tokens) beside each row, body by body" in text
    assert f"| MLP (+LSTM) | {cells[0]} | {cells[1]} | {', '.join(apart)} |" in text
    assert "| ConvLSTM |" not in text.split("beside each row, body by body")[1].split("\n\n")[1]
