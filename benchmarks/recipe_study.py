"""A recipe change measured on a shorter run: runs' learning curves side by side, with what differs between them.

    python benchmarks/recipe_study.py --out results/table1/studies/convlstm-std --until 1500000 \\
        "std grid (preset)=RUN_A@sqlite:////work/runs/mlflow.db" \\
        "learned std per cell=RUN_B@sqlite:////work/runs/study/mlflow.db"

Each run is LABEL=RUN_ID, optionally @TRACKING_URI (default: MLFLOW_TRACKING_URI), so runs kept in different
stores (a Table 1 row's and a study's) compare directly, or LABEL=ROW_FOLDER, a row exported by
benchmarks/table1.py (`results/table1/rows/mlp`: its committed curves.csv, no entropy, and its preset's
config as in this tree), so a row whose store is gone still serves as a reference, or LABEL=PARTS_FOLDER,
the committed parts of a row still under way (`results/table1/rows/convlstm/parts`, `table1.py --export-part`:
joined as `table1.py --export` joins them, no config), or
LABEL=STUDY_FOLDER#RUN, one run of a committed study (`results/table1/studies/convlstm-one-body#16eb1d3a`: the rows
of its curves.csv whose run id starts with RUN; a study keeps no config, so none is compared). The first run is the
baseline. Writes into --out:
- `curves.csv`: label, run, metric, env_steps, value, up to --until env steps, for the metrics compared
  (training return over the last 100 episodes, policy entropy, validation return and solved fraction);
- `curves.png`: one panel per metric, every run;
- `final.csv`: label, run and the final evaluation's rows (split, bodies solved, mean return...) of each run that
  has one: an MLflow run's `results/results.csv` artifact (a job that reached its budget), a row folder's
  `results.csv`; none when no run has one;
- `README.md`: each run (id, store, the config entries that differ from the baseline's, read from the
  runs' `config.yaml` as `--resume` reads it: an entry the file lacks, written before it existed, has its
  default), a table of the metrics at every --every env steps (the last value logged at or before it;
  "-" past a run's end) and the final evaluations, with the command that wrote it.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import re
import shlex
import sys
import tempfile
from pathlib import Path
from typing import Callable, NamedTuple

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.table1 import CURVES as TABLE1_CURVES  # noqa: E402  (the names a row's curves.csv uses)

METRICS = {"return_mean": "training return", "entropy": "entropy",
           "valid/return_mean": "validation return", "valid/solved_fraction": "validation solved"}


ROW_CURVES = {name: key for key, name in TABLE1_CURVES.items()}   # a row's curves.csv names -> metric keys


class Run(NamedTuple):
    label: str
    run_id: str
    store: str          # a tracking URI, "" for a committed row folder (run_id is then its path), "study"
                        # for one run of a committed study folder (run_id is then FOLDER#RUN), or "parts" for
                        # a row's committed parts (run_id is then the parts folder)


def parse_run(text: str) -> Run:
    """LABEL=RUN_ID[@TRACKING_URI], LABEL=ROW_FOLDER, LABEL=PARTS_FOLDER or LABEL=STUDY_FOLDER#RUN -> Run; a
    ValueError naming the argument otherwise."""
    label, sep, rest = text.partition("=")
    if sep and label and (Path(rest) / "curves.csv").is_file() and (Path(rest) / "meta.json").is_file():
        return Run(label, rest, "")
    if sep and label and Path(rest).is_dir() and Path(rest).name == "parts":
        if not list(Path(rest).glob("*.json")):
            raise ValueError(f"{text!r}: {rest} holds no part files (RUN_ID.json, table1.py --export-part)")
        return Run(label, rest, "parts")
    folder, hash_, prefix = rest.partition("#")
    if sep and label and hash_:
        if not (Path(folder) / "curves.csv").is_file() or not prefix:
            raise ValueError(f"{text!r}: expected LABEL=STUDY_FOLDER#RUN, a folder with a curves.csv and a run id")
        return Run(label, rest, "study")
    run_id, _, store = rest.partition("@")
    if not sep or not label or not run_id:
        raise ValueError(f"{text!r}: expected LABEL=RUN_ID, LABEL=RUN_ID@TRACKING_URI or LABEL=ROW_FOLDER")
    if not re.fullmatch(r"[0-9a-f]+", run_id):
        raise ValueError(f"{text!r}: {run_id!r} is not an MLflow run id (hex digits), nor a row or study folder"
                         " (a label ends at the first '=')")
    store = store or os.environ.get("MLFLOW_TRACKING_URI", "")
    if not store:
        raise ValueError(f"{text!r}: no store: add @TRACKING_URI or set MLFLOW_TRACKING_URI")
    return Run(label, run_id, store)


def read_row(run: Run, until: int) -> tuple[dict[str, object], dict[str, list[tuple[int, float]]], int]:
    """read_run of a committed row folder: its curves.csv, and its config: meta.json's command's preset as in this
    tree, with the first job's `--set` overrides and meta.json's `preset_overrides` (what the row ran with that
    its preset has changed since, e.g. ["algo.epochs=10"])."""
    from jsonwalker.learner.config import flatten, load_config
    from jsonwalker.service.cli import build_parser

    folder = Path(run.run_id)
    try:
        meta = json.loads((folder / "meta.json").read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{run.label}: {folder / 'meta.json'}: not JSON ({e})") from e
    try:  # the first job's command, read by the CLI's own parser
        args = build_parser().parse_args(shlex.split(meta.get("command", "").split(", then ")[0])[1:])
    except (ValueError, SystemExit) as e:
        raise ValueError(f"{run.label}: {folder / 'meta.json'}: its command does not parse ({e})") from e
    if not getattr(args, "config", None):
        raise ValueError(f"{run.label}: {folder / 'meta.json'}: its command names no --config preset")
    preset = ROOT / args.config
    if not preset.is_file():
        raise ValueError(f"{run.label}: {folder / 'meta.json'}: its preset {preset} is not in this tree")
    sets = list(args.set) + list(meta.get("preset_overrides", []))
    try:
        config = flatten(load_config(preset, sets))
    except Exception as e:
        raise ValueError(f"{run.label}: {folder / 'meta.json'}: its overrides {sets}: {e}") from e
    curves, end = _committed_curves(folder / "curves.csv", run.label, "curve, env_steps, value", lambda r: True,
                                    lambda r: ROW_CURVES.get(r.get("curve") or ""), until)
    return config, curves, end


def read_study(run: Run, until: int) -> tuple[None, dict[str, list[tuple[int, float]]], int]:
    """read_run of one run of a committed study folder: the rows of its curves.csv for that run (no config)."""
    folder, _, prefix = run.run_id.partition("#")
    path = Path(folder) / "curves.csv"
    curves, end = _committed_curves(path, run.label, "label, run, metric, env_steps, value",
                                    lambda r: (r.get("run") or "").startswith(prefix), lambda r: r.get("metric"), until)
    if end == 0:
        with open(path, newline="") as f:
            seen = sorted({r.get("run") or "" for r in csv.DictReader(f)})
        raise ValueError(f"{run.label}: no run {prefix} in {path} (it has {', '.join(seen) or 'none'})")
    return None, curves, end


def read_parts(run: Run, until: int) -> tuple[None, dict[str, list[tuple[int, float]]], int]:
    """read_run of a row's committed parts: joined in the order of the steps they started from (no config)."""
    from benchmarks.table1 import join

    parts = []
    for path in sorted(Path(run.run_id).glob("*.json")):
        try:
            record = json.loads(path.read_text())
            record["start_step"] = int(record["start_step"])
            record["curves"] = [(curve, int(step), float(value)) for curve, step, value in record["curves"]]
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{run.label}: {path}: not a part file of table1.py --export-part ({e!r})") from e
        parts.append(record)
    curves: dict[str, list[tuple[int, float]]] = {key: [] for key in METRICS}
    end = 0
    for record in join(sorted(parts, key=lambda p: p["start_step"])):
        for curve, step, value in record["curves"]:
            key = ROW_CURVES.get(curve)
            end = max(end, step)
            if key in curves and step <= until:
                curves[key].append((step, value))
    return None, {k: sorted(c) for k, c in curves.items()}, end


def _committed_curves(path: Path, label: str, columns: str, keep: Callable[[dict], bool],
                      metric: Callable[[dict], str | None], until: int
                      ) -> tuple[dict[str, list[tuple[int, float]]], int]:
    """The curves of a committed curves.csv: its rows that `keep` accepts, under `metric(row)` (rows of other
    metrics skipped), up to `until`; and the last env step of the kept rows. A bad row is an error naming it."""
    curves: dict[str, list[tuple[int, float]]] = {key: [] for key in METRICS}
    end = 0
    with open(path, newline="") as f:
        for line, r in enumerate(csv.DictReader(f), start=2):
            if not keep(r):
                continue
            try:
                step, value = int(r["env_steps"]), float(r["value"])
            except (KeyError, TypeError, ValueError) as e:
                raise ValueError(f"{label}: {path} line {line}: expected {columns} ({e!r})") from e
            end = max(end, step)
            key = metric(r)
            if key in curves and step <= until:
                curves[key].append((step, value))
    return {k: sorted(c) for k, c in curves.items()}, end


def read_run(run: Run, until: int) -> tuple[dict[str, object], dict[str, list[tuple[int, float]]], int]:
    """(flattened config.yaml, {metric: [(env_steps, value)]} up to `until`, the run's last step) of one run."""
    if not run.store:
        return read_row(run, until)
    if run.store == "study":
        return read_study(run, until)
    if run.store == "parts":
        return read_parts(run, until)
    import mlflow

    from jsonwalker.learner.config import config_from_dict, flatten
    from jsonwalker.learner.tracking import metric_history

    client = mlflow.MlflowClient(tracking_uri=run.store)
    try:
        client.get_run(run.run_id)
    except mlflow.exceptions.MlflowException as e:
        raise ValueError(f"{run.label}: no run {run.run_id} in {run.store}") from e
    with tempfile.TemporaryDirectory() as tmp:
        local = mlflow.artifacts.download_artifacts(run_id=run.run_id, artifact_path="config.yaml", dst_path=tmp,
                                                    tracking_uri=run.store)
        config = flatten(config_from_dict(yaml.safe_load(Path(local).read_text()), f"{run.label}: config.yaml"))
    curves, end = {}, 0
    for key in METRICS:
        history = sorted((m.step, m.value) for m in metric_history(client, run.run_id, key))  # either name
        curves[key] = [(s, v) for s, v in history if s <= until]
        end = max([end] + [s for s, _ in history[-1:]])
    return config, curves, end


FINAL = ("split", "bodies", "solved", "solved_fraction", "return_mean", "success_rate", "episodes_per_body")


def read_final(run: Run) -> list[dict[str, str]]:
    """The run's final evaluation (results.csv rows: one per split), [] when it has none."""
    if run.store in ("study", "parts"):
        return []
    if not run.store:
        path = Path(run.run_id) / "results.csv"
        text = path.read_text() if path.is_file() else ""
    else:
        import mlflow

        with tempfile.TemporaryDirectory() as tmp:
            try:
                local = mlflow.artifacts.download_artifacts(run_id=run.run_id, artifact_path="results/results.csv",
                                                            dst_path=tmp, tracking_uri=run.store)
            except (mlflow.exceptions.MlflowException, OSError):
                return []
            text = Path(local).read_text()
    rows = list(csv.DictReader(text.splitlines()))
    missing = [k for k in FINAL if rows and k not in rows[0]]
    if missing:
        raise ValueError(f"{run.label}: its results.csv has no {', '.join(missing)} column")
    return rows


def differences(base: dict[str, object], other: dict[str, object]) -> list[str]:
    """`key: base -> other` for each config entry that differs (the run's names under tracking. left out)."""
    keys = sorted(set(base) | set(other))
    return [f"{k}: {base.get(k)} -> {other.get(k)}" for k in keys
            if not k.startswith("tracking.") and base.get(k) != other.get(k)]


def value_at(curve: list[tuple[int, float]], step: int, end: int) -> float | None:
    """The last value logged at or before `step`; None before the first and past the run's `end`."""
    before = [v for s, v in curve if s <= step]
    return before[-1] if before and step <= end else None


def write_study(runs: list[Run], out: Path, until: int, every: int, command: str) -> Path:
    read = [read_run(r, until) for r in runs]
    finals = [(run, read_final(run)) for run in runs]   # all read before anything is written
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "curves.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["label", "run", "metric", "env_steps", "value"])
        for run, (_, curves, _) in zip(runs, read):
            for key, curve in curves.items():
                w.writerows([run.label, run.run_id, key, s, v] for s, v in curve)
    plot(runs, [c for _, c, _ in read], out / "curves.png")
    lines = [f"# Recipe study: {' vs '.join(r.label for r in runs)}", "", f"Written by `{command}`.", ""]
    for k, (run, (config, _, _)) in enumerate(zip(runs, read)):
        if k == 0:
            what = "baseline"
        elif config is None or read[0][0] is None:
            what = "config not compared (a committed study or part keeps none: its README says how it ran)"
        else:
            what = "; ".join(differences(read[0][0], config)) or "the same config"
        if not run.store:
            where = (f"the committed row `{run.run_id}` (its curves.csv; config: its preset as in this tree with the "
                     "settings meta.json says it ran with)")
        elif run.store == "study":
            folder, _, prefix = run.run_id.partition("#")
            where = f"run `{prefix}` of the committed study `{folder}` (its curves.csv)"
        elif run.store == "parts":
            names = ", ".join(p.stem[:8] for p in sorted(Path(run.run_id).glob("*.json")))
            where = f"the committed parts of a row under way, `{run.run_id}` ({names}; joined by start step)"
        else:
            where = f"run `{run.run_id}` in `{run.store}`"
        lines.append(f"- **{run.label}**: {where}: {what}")
    steps = list(range(every, until + 1, every))
    lines += ["", "| env steps | " + " | ".join(f"{r.label}: {METRICS[m]}" for m in METRICS for r in runs) + " |",
              "|---" * (1 + len(METRICS) * len(runs)) + "|"]
    for s in steps:
        cells = []
        for m in METRICS:
            for _, curves, end in read:
                v = value_at(curves[m], s, end)
                cells.append("-" if v is None else f"{v:.3g}" if m.endswith("fraction") else f"{v:.1f}")
        lines.append(f"| {s:,} | " + " | ".join(cells) + " |")
    (out / "final.csv").unlink(missing_ok=True)
    if any(rows for _, rows in finals):
        with open(out / "final.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["label", "run", *FINAL])
            for run, rows in finals:
                w.writerows([run.label, run.run_id, *(r[k] for k in FINAL)] for r in rows)
        lines += ["", "Final evaluation (the champion, `final.csv`):", "",
                  "| run | split | solved | mean return | success rate (>= 300) | episodes per body |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {run.label} | {r['split']} | {100 * float(r['solved_fraction']):.1f}% ({r['solved']} of "
                  f"{r['bodies']}) | {float(r['return_mean']):.1f} | {100 * float(r['success_rate']):.1f}% | "
                  f"{r['episodes_per_body']} |" for run, rows in finals for r in rows]
    (out / "README.md").write_text("\n".join(lines) + "\n")
    return out


def plot(runs: list[Run], curves: list[dict[str, list[tuple[int, float]]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(3.4 * len(METRICS), 3.2))
    for ax, (key, title) in zip(axes, METRICS.items()):
        for k, (run, c) in enumerate(zip(runs, curves)):
            ax.plot([s / 1e6 for s, _ in c[key]], [v for _, v in c[key]], "o-" if key.startswith("valid")
                    else "-", ms=3, lw=1, color=f"C{k}", label=run.label)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("env steps (millions)", fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", metavar="LABEL=RUN_ID[@TRACKING_URI]|ROW_FOLDER|STUDY_FOLDER#RUN",
                        help="the first is the baseline")
    parser.add_argument("--out", required=True, type=Path, help="folder for curves.csv, curves.png, README.md")
    parser.add_argument("--until", type=int, default=1_500_000, help="env steps compared (default 1,500,000)")
    parser.add_argument("--every", type=int, default=250_000, help="table rows every this many env steps")
    args = parser.parse_args(argv)
    try:
        runs = [parse_run(r) for r in args.runs]
        command = "python benchmarks/recipe_study.py " + shlex.join(argv if argv is not None else sys.argv[1:])
        out = write_study(runs, args.out, args.until, args.every, command)
    except ValueError as e:
        parser.error(str(e))
    print(f"wrote {out}/README.md, curves.csv, curves.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
