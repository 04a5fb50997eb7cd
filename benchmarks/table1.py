"""Table 1 from our own runs: proportion of bodies solved, multitask (60 train bodies) and zero-shot (30 test
bodies with unseen hull segment counts), beside the paper's numbers.

    # a finished row's run (its MLflow store in MLFLOW_TRACKING_URI) -> results/table1/rows/ROW/ + the zoo
    python benchmarks/table1.py --export mlp=RUN_ID
    # gather every committed row folder into results/table1/ (no MLflow needed)
    python benchmarks/table1.py
    # a row trained over machines (`train --state-file` / `--resume FILE.pt`): commit each part's curves
    # before its store is gone; the final --export joins the parts named by the run's lineage
    python benchmarks/table1.py --export-part mlp=RUN_ID

A row folder (`results/table1/rows/ROW/`) holds what the run's `results/` held (results.csv,
per_body.csv: the champion over 100 episodes per body, on the final terrain seeds), `curves.csv` (training
and validation return against env steps) and `meta.json` (run, champion, env steps, minutes the jobs ran,
seed, commit, command; `parts`, one entry per run of a row continued across stores, each part's curves in
`parts/RUN_ID.json`). `--export` also ships the champion in the model zoo (`learner/data/zoo/table1-ROW.pt`, see
learner.zoo). Gathering writes `table1.md`, `table1.csv` (fractions in 0..1 with 95% bootstrap intervals
over bodies), `per_body.csv`, `figure3.png` (training and validation return against env steps, as the
paper's Figure 3), `valid_solved.png` (the validation solved fraction against env steps: a budget is long
enough when it is flat over the run's last third, which table1.md states per row) and `by_segments.png`
(solved fraction per hull segment count, test counts marked); a row beyond the paper (`COMPARE`: the
Transformer) is set beside the grid and flat rows body by body. `--out` gathers another results folder the
same way: the earlier tables kept beside the headline's (`EARLIER`: `results/table1/budget-6M/`, the rows at
the first budget; `results/table1/unclipped-12M/`, at 12M before rewards were clipped;
`results/table1/epochs-10/`, rows made with 10 epochs per update before their preset went to 5), whose rows
table1.md sets beside each headline row.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

OUT = ROOT / "results" / "table1"
ROWS = ("mlp", "flatmlp", "convlstm", "canonical-mlp", "transformer")
PAPER = {"mlp": (0.846, 0.761), "convlstm": (0.899, 0.832), "flatmlp": (0.519, 0.218), "canonical-mlp": (0.393, 0.246)}
# transformer: a row beyond the paper (limb tokens, learner.transformer); no paper numbers
LABEL = {"mlp": "MLP (+LSTM)", "flatmlp": "FlatMLP", "convlstm": "ConvLSTM", "canonical-mlp": "Canonical MLP",
         "transformer": "Transformer (limb tokens)"}
FIELDS = ("model", "multitask", "zero_shot", "multitask_low", "multitask_high", "zero_shot_low", "zero_shot_high",
          "env_steps", "minutes", "seed", "commit")
CURVES = {"return_mean": "train", "valid/return_mean": "valid", "valid/solved_fraction": "valid_solved"}
CHECK = [("paper-bipedal:train", "bipedal-s01-k0"), ("paper-bipedal:train", "bipedal-s06-k3"),
         ("paper-bipedal:test", "bipedal-s05-k0"), ("paper-bipedal:test", "bipedal-s11-k2")]


def bootstrap(solved: np.ndarray, samples: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """95% percentile interval of the solved fraction, resampling bodies with replacement."""
    if solved.size == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = solved[rng.integers(0, solved.size, (samples, solved.size))].mean(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def segments() -> dict[str, int]:
    from jsonwalker import bodies

    return {r["name"]: int(r["segments"]) for r in bodies.load_dataset("paper-bipedal").records()}


# -- export: one finished run -> a committed row folder (and a zoo entry) ----------------------------------


def active_minutes(client, run, idle_s: float = 300.0) -> float:
    """Minutes the run's jobs ran: its system-metrics samples (every 10 s while a job runs) summed over gaps
    under `idle_s`, so the hours between a killed job and its `--resume` do not count; without system metrics
    (a single-job run of an older version), end - start."""
    history = client.get_metric_history(run.info.run_id, "system/cpu_utilization_percentage")
    stamps = sorted(m.timestamp for m in history)
    if len(stamps) < 2:
        return ((run.info.end_time or time.time() * 1000) - run.info.start_time) / 60000
    gaps = np.diff(stamps) / 1000.0
    return float(gaps[gaps < idle_s].sum()) / 60


def _start_step(run) -> int:
    """The env steps a run continued from (`jsonwalker.continued_from`: "FILE at N env steps"), 0 for a first run."""
    text = run.data.tags.get("jsonwalker.continued_from", "")
    return int(text.rsplit(" at ", 1)[1].split()[0]) if " at " in text else 0


def part(client, run_id: str) -> dict:
    """One run of a row: its curves, where it started and ended, the minutes its jobs ran, its commit."""
    from jsonwalker.learner import tracking

    run = client.get_run(run_id)
    start = _start_step(run)
    # a continuation validates the earlier parts' best again at that checkpoint's own step: the earlier part's
    # curve has it already
    curves = [[curve, int(m.step), float(m.value)] for key, curve in CURVES.items()
              for m in sorted(tracking.metric_history(client, run_id, key), key=lambda m: m.step)
              if int(m.step) > start or not start]
    return {"run_id": run_id, "start_step": start,
            "end_step": max((s for c, s, _ in curves if c == "train"), default=0),
            "minutes": round(active_minutes(client, run), 1), "status": run.info.status,
            "commit": run.data.tags.get("mlflow.source.git.commit", ""), "curves": curves}


def export_part(row: str, run_id: str, out_dir: Path = OUT) -> Path:
    """Commit one part of a row trained across stores (`rows/ROW/parts/RUN_ID.json`), finished or not."""
    import mlflow

    from jsonwalker.learner.mlflow_store import setup

    setup()
    path = out_dir / "rows" / row / "parts" / f"{run_id}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    record = part(mlflow.MlflowClient(), run_id)
    path.write_text(json.dumps(record) + "\n")
    print(f"part {run_id} of row '{row}': env steps {record['start_step']:,} to {record['end_step']:,}, "
          f"{record['minutes']} minutes -> {path}")
    return path


def joined_parts(client, row: str, run, out_dir: Path) -> list[dict]:
    """The parts of a row, oldest first, ending with `run`: the runs its `jsonwalker.lineage` tag names, each
    from this store or its committed part file; each part's curves cut at the step its successor continued
    from (what it logged after its last stored state was never trained on)."""
    from mlflow.exceptions import MlflowException

    lineage = [r for r in run.data.tags.get("jsonwalker.lineage", "").split(",") if r] or [run.info.run_id]
    parts = []
    for run_id in lineage:
        file = out_dir / "rows" / row / "parts" / f"{run_id}.json"
        try:
            parts.append(part(client, run_id))
        except MlflowException:
            if not file.is_file():
                raise SystemExit(f"row {row}: part {run_id} of the lineage is neither in this MLflow store nor in "
                                 f"{file}: export it with --export-part {row}={run_id} where its store is") from None
            parts.append(json.loads(file.read_text()))
    return join(parts)


def join(parts: list[dict]) -> list[dict]:
    """Parts of one lineage, oldest first, each cut at the step its successor continued from (what it logged
    after its last stored state was never trained on)."""
    for p, successor in zip(parts, parts[1:]):
        p["curves"] = [c for c in p["curves"] if c[1] <= successor["start_step"]]
        p["end_step"] = min(p["end_step"], successor["start_step"])
    return parts


def export(row: str, run_id: str, command: str, commit: str, zoo: bool = True, out_dir: Path = OUT,
           zoo_dir: Path | None = None, notes: str = "") -> Path:
    import mlflow

    from jsonwalker.learner import zoo as zoo_mod
    from jsonwalker.learner.mlflow_store import setup
    from jsonwalker.learner.stored_checkpoints import checkpoint_from_model_uri

    setup()
    client = mlflow.MlflowClient()
    run = client.get_run(run_id)
    if run.info.status != "FINISHED":
        raise SystemExit(f"run {run_id} is {run.info.status}, not FINISHED: no final evaluation to export")
    out = out_dir / "rows" / row
    out.mkdir(parents=True, exist_ok=True)
    for name in ("results.csv", "per_body.csv", "results.md"):
        local = mlflow.artifacts.download_artifacts(run_id=run_id, artifact_path=f"results/{name}")
        (out / name).write_bytes(Path(local).read_bytes())
    parts = joined_parts(client, row, run, out_dir)
    with (out / "curves.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["curve", "env_steps", "value"])
        for curve in CURVES.values():
            w.writerows(c for p in parts for c in p["curves"] if c[0] == curve)
    params = run.data.params
    # the run's best checkpoint (what its final evaluation judged); jsonwalker.champion_* name it only while it
    # holds the registered model's alias (service.selection), and runs before issue 34 had only those
    champion = run.data.tags.get("jsonwalker.best_model_id") or run.data.tags.get("jsonwalker.champion_model_id", "")
    env_steps = parts[-1]["end_step"]
    meta = {"row": row, "run_id": run_id, "experiment": client.get_experiment(run.info.experiment_id).name,
            "champion_model_id": champion, "env_steps": int(env_steps),
            "total_steps": int(params.get("train.total_steps", 0)),
            "minutes": round(sum(p["minutes"] for p in parts), 1),
            "seed": int(params.get("train.seed", 0)), "env_seed": int(params.get("env.seed", 0)),
            "commit": run.data.tags.get("mlflow.source.git.commit", commit), "command": command, "notes": notes}
    if len(parts) > 1:
        meta["parts"] = [{k: p[k] for k in ("run_id", "start_step", "end_step", "minutes", "commit")} for p in parts]
    if champion:
        ckpt = checkpoint_from_model_uri(f"models:/{champion}")
        meta["champion_step"] = int(ckpt["step"])
    (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    if zoo and champion:
        r = row_results(out)
        final_seed = int(params.get("eval.final_seed", 2_000_000))
        record = {"name": f"table1-{row}", "model": row, "env_steps": meta["env_steps"], "minutes": meta["minutes"],
                  "command": command, "commit": meta["commit"], "source": f"run {run_id}, model {champion}",
                  "results": {k: r[k] for k in FIELDS[1:7]} | {"champion_step": meta.get("champion_step", 0),
                                                               "episodes_per_body": r["episodes"]}}
        item = zoo_mod.export(ckpt, record, [(spec, name, final_seed) for spec, name in CHECK],
                              zoo_dir or zoo_mod.ZOO_DIR)
        print(f"zoo: {item.name} ({item.file}), check returns {[round(c['return'], 1) for c in item.check]}")
    print(f"exported run {run_id} as row '{row}' into {out}")
    return out


# -- gather: the committed row folders -> results/table1/ ---------------------------------------------------


def row_results(folder: Path) -> dict:
    """Solved fractions and intervals of one row folder, and its per-body rows."""
    per_body = list(csv.DictReader((folder / "per_body.csv").open()))
    out: dict = {"per_body": per_body, "episodes": int(per_body[0]["episodes"]) if per_body else 0}
    for split, key in (("multitask", "multitask"), ("zero-shot", "zero_shot")):
        solved = np.array([r["solved"] == "True" for r in per_body if r["split"] == split], float)
        out[key] = float(solved.mean()) if solved.size else float("nan")
        out[f"{key}_low"], out[f"{key}_high"] = bootstrap(solved)
    return out


def gather(out: Path = OUT) -> list[dict]:
    """Write table1.md/.csv, per_body.csv and the figures from out/rows/*/; the table's rows."""
    found = [r for r in ROWS if (out / "rows" / r / "meta.json").is_file()]
    if not found:
        raise SystemExit(f"no row folders under {out / 'rows'}: export a finished run first (--export ROW=RUN_ID)")
    rows, metas, per_body = {}, {}, []
    seg = segments()
    for row in found:
        folder = out / "rows" / row
        rows[row] = row_results(folder)
        metas[row] = json.loads((folder / "meta.json").read_text())
        per_body += [{"model": row, "segments": seg.get(b["body"], ""), **b} for b in rows[row]["per_body"]]
    table = [{"model": row, **{k: rows[row][k] for k in FIELDS[1:7]},
              **{k: metas[row][k] for k in ("env_steps", "minutes", "seed", "commit")}} for row in found]
    with (out / "table1.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(FIELDS))
        w.writeheader()
        w.writerows(table)
    with (out / "per_body.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["model", "segments", "split", "body", "mean", "std", "min", "max",
                                          "episodes", "solved", "success_rate"])
        w.writeheader()
        w.writerows(per_body)
    (out / "table1.md").write_text(markdown(table, metas, out, segment_lines(per_body, found)
                                            + comparison_lines(per_body, found)))
    figure3(out, found)
    valid_solved(out, found)
    by_segments(out, per_body, found)
    return table


def curves(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """A row folder's curves.csv as {curve: [(env steps, value), ...]}."""
    out: dict[str, list[tuple[int, float]]] = {}
    for r in csv.DictReader((folder / "curves.csv").open()):
        out.setdefault(r["curve"], []).append((int(r["env_steps"]), float(r["value"])))
    return out


def last_third(points: list[tuple[int, float]]) -> tuple[float, float] | None:
    """The value at two thirds of the run's env steps (the last one logged at or before) and at its end."""
    if not points:
        return None
    end = points[-1][0]
    before = [v for s, v in points if s <= 2 * end / 3]
    return (before[-1] if before else points[0][1]), points[-1][1]


def ceiling_lines(out: Path) -> list[str]:
    """The ceiling (benchmarks/ceiling.py's `ceiling/specialists.csv`): each specialist at its largest budget."""
    path = out / "ceiling" / "specialists.csv"
    if not path.is_file():
        return []
    best: dict[str, dict] = {}
    for r in csv.DictReader(path.open()):
        if r["body"] not in best or int(r["env_steps"]) > int(best[r["body"]]["env_steps"]):
            best[r["body"]] = r
    solved = sum(r["solved"] == "True" for r in best.values())
    lines = ["", f"The ceiling (`ceiling/ceiling.md`): a specialist (the canonical recipe on one body) on bodies "
                 f"no row solves; {solved} of {len(best)} solved so far:", "",
             "| body | segments | leg position | specialist mean (100 episodes) | solved | env steps |", "|---|---|---|---|---|---|"]
    for r in best.values():
        lines.append(f"| {r['body']} | {r['segments']} | {float(r['leg_position']):.2f} | {float(r['mean']):.1f} "
                     f"| {'yes' if r['solved'] == 'True' else 'no'} | {int(r['env_steps']):,} |")
    return lines


def solved_by_segment(per_body: list[dict], found: list[str]
                      ) -> tuple[list[int], set[int], dict[str, dict[int, list[bool]]]]:
    """The hull segment counts, those of the test bodies, and per row and count whether each body is solved
    (what by_segments.png draws and table1.md counts)."""
    known = [b for b in per_body if b["segments"] != ""]
    counts = sorted({int(b["segments"]) for b in known})
    test_counts = {int(b["segments"]) for b in known if b["split"] == "zero-shot"}
    solved = {row: {c: [b["solved"] == "True" for b in known if b["model"] == row and int(b["segments"]) == c]
                    for c in counts} for row in found}
    return counts, test_counts, solved


def segment_lines(per_body: list[dict], found: list[str]) -> list[str]:
    """Bodies solved per hull segment count and row (the numbers of by_segments.png), test counts marked."""
    counts, test_counts, solved = solved_by_segment(per_body, found)
    lines = ["", "Bodies solved per hull segment count (`by_segments.png`; test counts never trained on):", "",
             "| segments | split | " + " | ".join(LABEL[r] for r in found) + " |", "|---|---|" + "---|" * len(found)]
    for c in counts:
        cells = [f"{sum(solved[row][c])} / {len(solved[row][c])}" if solved[row][c] else "-" for row in found]
        lines.append(f"| {c} | {'test' if c in test_counts else 'train'} | " + " | ".join(cells) + " |")
    return lines


# rows beyond the paper, each set beside the rows it is measured against (issue 33: tokens against grids and flat)
COMPARE = {"transformer": ("convlstm", "mlp", "flatmlp", "canonical-mlp")}


def comparison_lines(per_body: list[dict], found: list[str], margin: int = 2) -> list[str]:
    """Each row of COMPARE beside the rows it is measured against, body by body (the same bodies and episodes):
    the differences of the solved fractions, the bodies only one of the two solves, and the hull segment counts
    where the two differ by `margin` or more bodies."""
    solved = {(b["model"], b["split"], b["body"]): b["solved"] == "True" for b in per_body}
    counts, _, by_count = solved_by_segment(per_body, found)
    lines = []
    for row, others in COMPARE.items():
        if row not in found:
            continue
        table = []
        for other in (o for o in others if o in found):
            cells = []
            for split in ("multitask", "zero-shot"):
                bodies = [(s, b) for m, s, b in solved if m == row and s == split and (other, s, b) in solved]
                only = sum(solved[(row, s, b)] and not solved[(other, s, b)] for s, b in bodies)
                only_other = sum(solved[(other, s, b)] and not solved[(row, s, b)] for s, b in bodies)
                # the difference of the solved fractions is that of the bodies only one of the two solves
                cells.append(f"{100 * (only - only_other) / max(1, len(bodies)):+.1f} points ({only} / {only_other})")
            apart = [f"{c}: {sum(by_count[row][c])} vs {sum(by_count[other][c])}" for c in counts
                     if by_count[row][c] and by_count[other][c]
                     and abs(sum(by_count[row][c]) - sum(by_count[other][c])) >= margin]
            table.append(f"| {LABEL[other]} | {cells[0]} | {cells[1]} | {', '.join(apart) or 'none'} |")
        if table:
            lines += ["", f"{LABEL[row]} beside each row, body by body: its solved fraction minus the other's (in "
                          f"brackets: bodies only it solves / only the other solves), and the hull segment counts "
                          f"where the two differ by {margin} or more of the 10 bodies:", "",
                      "| against | multitask | zero-shot | segment counts apart (solved, it vs the other) |",
                      "|---|---|---|---|", *table]
    return lines


# the rows of earlier tables, each gathered with --out in a folder of its own and kept beside the headline's
EARLIER = {"budget-6M": "the first budget, 6M env steps", "unclipped-12M": "12M env steps, rewards unclipped",
           "epochs-10": "12M env steps, 10 epochs per update (the preset's until issue 37's recipe studies)"}


def earlier_lines(table: list[dict], out: Path) -> list[str]:
    """Each model's rows in the earlier tables (`EARLIER/table1.csv`, where they exist) beside this table's."""
    earlier = {name: {r["model"]: r for r in csv.DictReader((out / name / "table1.csv").open())}
               for name in EARLIER if (out / name / "table1.csv").is_file()}
    if not earlier:
        return []
    now = {r["model"]: r for r in table}

    def cell(r: dict | None, key: str) -> str:
        return "-" if r is None else f"{100 * float(r[key]):.1f}%"

    lines = ["", "Each row beside its runs in the earlier tables (`FOLDER/table1.md`; the same preset but for what the "
                 'table names; "-": not trained for this table yet), multitask / zero-shot solved:', "",
             "| model | table | env steps | multitask | zero-shot |", "|---|---|---|---|---|"]
    for model in (m for m in ROWS if m in now or any(m in rows for rows in earlier.values())):
        tables = [(f"`{name}`: {EARLIER[name]}", rows.get(model)) for name, rows in earlier.items()
                  if model in rows] + [("this table", now.get(model))]
        for label, r in tables:
            steps = "-" if r is None else f"{int(r['env_steps']):,}"
            lines.append(f"| {LABEL[model]} | {label} | {steps} | {cell(r, 'multitask')} | {cell(r, 'zero_shot')} |")
    return lines


# issue 32's levers: studies/NAME (benchmarks/recipe_study.py, the row first) -> (row, the change)
# (the row's budget whose schedule the study ran on and whose run it is set beside)
LEVERS = {"mlp-per-body-advantages": ("mlp", "advantages standardised per body (`algo.per_body_advantages`)", "6M"),
          "mlp-prioritized": ("mlp", "body sampling toward bodies not walking yet (`env.body_sampling: prioritized`)",
                              "6M"),
          "mlp-reward-clip": ("mlp", "rewards clipped to [-1, 1] (`algo.reward_clip: 1`, the paper's A2C; kept: every "
                                       "row's recipe since but the ConvLSTM's, the row beside it is `unclipped-12M`'s)", "12M"),
          "convlstm-reward-clip": ("convlstm", "rewards clipped to [-1, 1] (the MLP's lever; not kept: this row's preset "
                                               "stays unclipped; the row beside it is `budget-6M`'s, unclipped, on a 6M "
                                               "schedule)", "12M"),
          "convlstm-clip-ent0": ("convlstm", "rewards clipped and no entropy bonus (`algo.ent_coef: 0`; the row beside it "
                                             "is the clipped run of convlstm-reward-clip)", "12M"),
          "convlstm-12M-step-size": ("convlstm", "lr 1e-3 instead of 2e-3 on the 12M schedule (kept: with 2e-3 the "
                                                 "run beside it collapsed after 1.5M; 2e-3 with `algo.target_kl: 0.02`: "
                                                 "0.0% / -63.7)", "12M"),
          "mlp-5-epochs": ("mlp", "5 epochs per update instead of 10 (`algo.epochs: 5`, issue 37's speed lever: half the "
                                  "update's arithmetic; the preset's since, this run is the row above; the row beside it "
                                  "is `epochs-10`'s)", "12M"),
          "mlp-5-epochs-seed-1": ("mlp", "5 epochs, a second seed (`env.seed: 1`, `train.seed: 1`; 77 minutes on free "
                                         "cores, the final evaluation included; beside `epochs-10`'s row)", "12M"),
          "transformer-5-epochs": ("transformer", "5 epochs per update instead of 10 (not kept: behind the row from 1M "
                                                  "to 10M, and at the final evaluation; 137 minutes)", "12M"),
          "canonical-mlp-5-epochs": ("canonical-mlp", "5 epochs per update instead of 10 (not kept: its validation "
                                                      "never above 3% solved, the row's 20% at 2M; 72 minutes, the row 73)", "12M")}


def lever_lines(out: Path) -> list[str]:
    """What was tried to close the gap: each lever study's validation at its run's end beside the row's at the
    same env steps (the last value logged at or before), from the study's committed curves.csv, and where the
    study ran to its budget both final evaluations (multitask / zero-shot solved, its final.csv)."""
    rows = []
    for name, (row, change, budget) in LEVERS.items():
        path = out / "studies" / name / "curves.csv"
        if not path.is_file():
            continue
        series: dict[tuple[str, str], list[tuple[int, float]]] = {}
        for r in csv.DictReader(path.open()):
            series.setdefault((r["label"], r["metric"]), []).append((int(r["env_steps"]), float(r["value"])))
        base, lever = list(dict.fromkeys(label for label, _ in series))[:2]
        validated = series.get((lever, "valid/solved_fraction"))
        if not validated:
            raise SystemExit(f"{path}: no validation of '{lever}' (valid/solved_fraction) to set beside the row")
        end = max(s for s, _ in validated)

        def at(label: str, metric: str) -> float | None:
            before = [v for s, v in sorted(series.get((label, metric), [])) if s <= end]
            return before[-1] if before else None

        final: dict[str, dict[str, float]] = {}
        if (path.parent / "final.csv").is_file():
            for r in csv.DictReader((path.parent / "final.csv").open()):
                final.setdefault(r["label"], {})[r["split"]] = float(r["solved_fraction"])

        def solved(label: str) -> str:
            f = final.get(label, {})
            return f"{100 * f['multitask']:.1f}% / {100 * f['zero-shot']:.1f}%" if len(f) == 2 else "-"

        rows.append(f"| {LABEL[row]} | {change} | {budget} | {end:,} | {100 * at(lever, 'valid/solved_fraction'):.1f}% / "
                    f"{at(lever, 'valid/return_mean'):.1f} | {100 * at(base, 'valid/solved_fraction'):.1f}% / "
                    f"{at(base, 'valid/return_mean'):.1f} | {solved(lever)} | {solved(base)} | `studies/{name}` |")
    if not rows:
        return []
    return ["", "Levers tried to close the gap (one study run each, through the service on the row's preset and "
                "the schedule of the budget named, beside the row's run at that budget; `studies/README.md`): "
                "validation solved / return at the study's end and the row's at the same env steps, and the final "
                "evaluations (multitask / zero-shot solved) of the studies that reached their budget:", "",
            "| row | change | budget | env steps | validation (the change) | validation (the row) | final evaluation "
            "(the change) | final evaluation (the row) | study |",
            "|---|---|---|---|---|---|---|---|---|", *rows]


def markdown(table: list[dict], metas: dict, out: Path = OUT, by_segment: list[str] = ()) -> str:
    def pct(r: dict, key: str) -> str:
        return f"{100 * r[key]:.1f}% [{100 * r[key + '_low']:.0f}, {100 * r[key + '_high']:.0f}]"

    lines = ["# Table 1, reproduced", "",
             "Proportion of bodies solved (mean return over 100 episodes per body > 200), multitask on the 60 "
             "`paper-bipedal` train bodies and zero-shot on its 30 test bodies (hull segment counts 5, 9, 11, "
             "never trained on). Ours: the champion of validation on the 30 valid bodies, evaluated on terrain "
             "seeds of its own; 95% bootstrap intervals over bodies in brackets. Made by "
             "`python benchmarks/table1.py` from `rows/*/`.", "",
             "| model | multitask (ours) | zero-shot (ours) | multitask (paper) | zero-shot (paper) | env steps | minutes (2 cores) |",
             "|---|---|---|---|---|---|---|"]
    for r in table:
        paper = [f"{100 * x:.1f}%" for x in PAPER.get(r["model"], ())] or ["-", "-"]
        lines.append(f"| {LABEL[r['model']]} | {pct(r, 'multitask')} | {pct(r, 'zero_shot')} | {paper[0]} "
                     f"| {paper[1]} | {r['env_steps']:,} | {r['minutes']:.0f} |")
    lines += ["", "Is the budget long enough? The validation solved fraction (30 valid bodies x the preset's "
              "`service.valid_episodes`) at two thirds of the run and at its end (`valid_solved.png`):", "",
              "| model | valid solved at 2/3 of the run | at the end | change over the last third |", "|---|---|---|---|"]
    for r in table:
        third = last_third(curves(out / "rows" / r["model"]).get("valid_solved", []))
        if third:
            lines.append(f"| {LABEL[r['model']]} | {100 * third[0]:.1f}% | {100 * third[1]:.1f}% "
                         f"| {100 * (third[1] - third[0]):+.1f} points |")
    lines += list(by_segment)
    lines += earlier_lines(table, out)
    lines += ceiling_lines(out)
    lines += lever_lines(out)
    missing = [m for m in ROWS if m not in metas]
    if missing:
        lines += ["", "Not trained yet: " + ", ".join(LABEL[m] for m in missing) + "."]
    lines += ["", "| row | command | commit | MLflow run | champion (step) |", "|---|---|---|---|---|"]
    for row, m in metas.items():
        lines.append(f"| {row} | `{m['command']}` | {m['commit'][:10]} | {m['run_id']} | {m.get('champion_step', '-')} |")
    for row, m in metas.items():
        if m.get("notes"):
            lines += ["", f"{LABEL[row]}: {m['notes']}"]
    return "\n".join(lines) + "\n"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def figure3(out: Path, found: list[str]) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), dpi=110, sharey=True)
    for i, row in enumerate(found):
        row_curves = curves(out / "rows" / row)
        for ax, curve in zip(axes, ("train", "valid")):
            pts = np.array(row_curves.get(curve, []))
            if pts.size:
                y = pts[:, 1]
                if curve == "train" and len(y) > 20:  # a moving mean over 20 updates
                    y = np.convolve(y, np.ones(20) / 20, mode="valid")
                    pts = pts[19:]
                ax.plot(pts[:, 0] / 1e6, y, color=f"C{i}", label=LABEL[row], marker="o" if curve == "valid" else None,
                        markersize=3)
    for ax, title in zip(axes, ("training return (train bodies, moving mean of 20 updates)",
                                "validation return (30 valid bodies)")):
        ax.axhline(200, color="k", linestyle="--", linewidth=0.8)
        ax.set_xlabel("env steps (millions)")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean episode return")
    axes[1].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "figure3.png")
    plt.close(fig)


def valid_solved(out: Path, found: list[str]) -> None:
    """The validation solved fraction of every row against env steps, the last third of each run shaded; the
    same row in the earlier tables (`EARLIER`: `budget-6M/rows/ROW` dashed, `unclipped-12M/rows/ROW` dotted,
    `epochs-10/rows/ROW` dash-dotted)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.8), dpi=110)
    for i, row in enumerate(found):
        pts = np.array(curves(out / "rows" / row).get("valid_solved", []))
        if pts.size:
            ax.plot(pts[:, 0] / 1e6, pts[:, 1], color=f"C{i}", marker="o", markersize=3, label=LABEL[row])
            end = pts[-1, 0] / 1e6
            ax.axvspan(2 * end / 3, end, color=f"C{i}", alpha=0.06, zorder=0)
        for name, style in zip(EARLIER, ("--", ":", "-.")):
            folder = out / name / "rows" / row
            if (folder / "curves.csv").is_file() and (pts := np.array(curves(folder).get("valid_solved", []))).size:
                ax.plot(pts[:, 0] / 1e6, pts[:, 1], color=f"C{i}", linestyle=style, linewidth=0.9, alpha=0.7,
                        label=f"{LABEL[row]}, {EARLIER[name]}")
    ax.set_xlabel("env steps (millions)")
    ax.set_ylabel("valid bodies solved (fraction)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("validation solved fraction (30 valid bodies); shaded: each run's last third", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(out / "valid_solved.png")
    plt.close(fig)


def by_segments(out: Path, per_body: list[dict], found: list[str]) -> None:
    plt = _plt()
    counts, test_counts, solved = solved_by_segment(per_body, found)
    fig, ax = plt.subplots(figsize=(8, 3.6), dpi=110)
    width = 0.8 / max(1, len(found))
    for i, row in enumerate(found):
        frac = [np.mean(solved[row][c]) if solved[row][c] else np.nan for c in counts]
        ax.bar(np.arange(len(counts)) + (i - (len(found) - 1) / 2) * width, frac, width, color=f"C{i}", label=LABEL[row])
    for j, c in enumerate(counts):
        if c in test_counts:
            ax.axvspan(j - 0.45, j + 0.45, color="0.85", zorder=0)
    ax.set_xticks(range(len(counts)), [f"{c}\n{'test' if c in test_counts else 'train'}" for c in counts])
    ax.set_xlabel("hull segments (grey: test counts, never trained on)")
    ax.set_ylabel("bodies solved (fraction)")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("solved fraction per hull segment count (10 bodies each)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "by_segments.png")
    plt.close(fig)


def _row_run(option: str, item: str) -> tuple[str, str]:
    """ROW=RUN_ID as (row, run id); SystemExit naming `option` and the rows when it is not one."""
    row, _, run_id = item.partition("=")
    if row not in ROWS or not run_id:
        raise SystemExit(f"{option} {item}: use ROW=RUN_ID with ROW one of {', '.join(ROWS)}")
    return row, run_id


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--export", nargs="*", default=[], metavar="ROW=RUN_ID", help=f"rows: {', '.join(ROWS)}")
    p.add_argument("--export-part", nargs="*", default=[], metavar="ROW=RUN_ID",
                   help="commit one part of a row trained across stores (its curves and minutes), finished or not")
    p.add_argument("--command", default="", help="the command that made the run (default: the row's preset)")
    p.add_argument("--commit", default="unknown", help="the commit that made the run, if the run has no git tag")
    p.add_argument("--no-zoo", action="store_true", help="do not ship the champion in the model zoo")
    p.add_argument("--notes", default="", help="how the run went (resumes, changes), kept in meta.json and the table")
    p.add_argument("--out", type=Path, default=OUT, help=f"results folder (default {OUT.relative_to(ROOT)})")
    args = p.parse_args(argv)
    for row, run_id in (_row_run("--export-part", item) for item in args.export_part):
        export_part(row, run_id, args.out)
    if args.export_part and not args.export:
        return 0
    for row, run_id in (_row_run("--export", item) for item in args.export):
        export(row, run_id, args.command or f"jsonwalker train --config configs/table1/{row}.yaml", args.commit,
               zoo=not args.no_zoo, out_dir=args.out, notes=args.notes)
    gather(args.out)
    print((args.out / "table1.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
