"""The solvability ceiling of Table 1: can the bodies no row solves be solved at all?

A specialist is the canonical recipe (`configs/table1/canonical-mlp.yaml`: MLP 256-256-128-128 + LSTM 128, PPO
10 x 4 over 8,192 samples, lr 3e-4 linear to zero at the budget) trained on one body alone, then evaluated as
the rows are (100 episodes on the final terrain seeds, solved = mean return > 200). Each specialist is the
same two commands a user would type:

    jsonwalker train --config configs/table1/canonical-mlp.yaml --serial --set env.bodies=BODY.json \
        env.num_envs=32 train.total_steps=STEPS ... --state-file state/BODY.pt --max-minutes M
    jsonwalker train --serial --resume state/BODY.pt --state-file state/BODY.pt --max-minutes M   # until STEPS
    jsonwalker evaluate --model state/BODY.pt --bodies BODY.json --episodes 100 --out evaluations/BODY.csv

    python benchmarks/ceiling.py train [--bodies NAME ...] [--steps 3000000] [--minutes 150]
    python benchmarks/ceiling.py report       # ceiling.md and solved_by_leg_position.png from what is there

`train` works through the bodies in order for at most `--minutes`: a specialist stopped by the clock keeps
its state in `results/table1/ceiling/state/BODY.pt` (commit it) and goes on from there next time, so the
result is that of its env-step budget, however loaded or short the sessions were; a finished one is
evaluated, written to `specialists.csv` (one row per body and budget) and its final state kept in
`state/done/`, from which a larger `--steps` goes on (its linear schedule restarted over the remainder). `report` reads that file and the rows'
`per_body.csv`, of the headline table (`results/table1/`) and of the first budget (`results/table1/budget-6M/`). A
body's leg position is the manifest's `hull_segment / (segments - 1)`: 0 at the hull's rear end, 1 at its
front, 0.5 for a one-segment hull.
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from table1 import LABEL  # noqa: E402  (the rows' names, as Table 1 prints them)

OUT = ROOT / "results" / "table1" / "ceiling"
DATASET = ROOT / "bodies" / "data" / "datasets" / "paper-bipedal"
# three 2-segment train bodies and two other end-heavy bodies that no Table 1 row (6M) solves
DEFAULT_BODIES = ("bipedal-s02-k0", "bipedal-s02-k4", "bipedal-s02-k6", "bipedal-s12-k2", "bipedal-s10-k1")
FIELDS = ("body", "split", "segments", "leg_position", "mean", "std", "solved", "env_steps", "runs", "commit")
NOTES = {("bipedal-s02-k0", 3006464): "its 2M run (the schedule to zero at 2M) continued to 3M, the linear schedule "
                                      "restarted over the last 1M (lr 1e-4 to 0)"}


def manifest() -> dict[str, dict]:
    from jsonwalker.bodies.datasets import read_manifest

    return {r["name"]: r for r in read_manifest(DATASET)["bodies"]}


def leg_position(record: dict) -> float:
    s = int(record["segments"])
    return 0.5 if s == 1 else int(record["hull_segment"]) / (s - 1)


def _rows() -> list[dict]:
    path = OUT / "specialists.csv"
    return list(csv.DictReader(path.open())) if path.exists() else []


def _done() -> dict[str, int]:
    """Each evaluated specialist's largest budget (env steps)."""
    out: dict[str, int] = {}
    for r in _rows():
        out[r["body"]] = max(out.get(r["body"], 0), int(r["env_steps"]))
    return out


def _commit() -> str:
    return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()


def _jsonwalker(*args: str, log: Path) -> int:
    with log.open("a") as f:
        return subprocess.run([str(Path(sys.executable).with_name("jsonwalker")), *args], cwd=ROOT, stdout=f,
                              stderr=subprocess.STDOUT, text=True).returncode


def train_one(name: str, steps: int, minutes: float) -> dict | None:
    """Train the specialist for at most `minutes` toward `steps` env steps (from its state file when there is
    one; a specialist finished at a smaller budget goes on from its final state, its linear learning-rate
    schedule restarted over the new remainder); its row once it has `steps` env steps and is evaluated, else
    None (the state file holds where it is)."""
    from jsonwalker.learner.checkpoint import load_checkpoint

    record = manifest()[name]
    body = DATASET / record["file"]
    state, done = OUT / "state" / f"{name}.pt", OUT / "state" / "done" / f"{name}.pt"
    log = OUT / "logs" / f"{name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    if not state.exists() and done.exists():
        state.parent.mkdir(parents=True, exist_ok=True)
        done.replace(state)
    common = ["--serial", "--state-file", str(state), "--max-minutes", f"{minutes:.1f}"]
    if state.exists():
        code = _jsonwalker("train", "--resume", str(state), *common, "--set", f"train.total_steps={steps}", log=log)
    else:
        code = _jsonwalker("train", "--config", str(ROOT / "configs/table1/canonical-mlp.yaml"), *common, "--set",
                           f"env.bodies={body.relative_to(ROOT)}", "env.num_envs=32", f"train.total_steps={steps}",
                           "train.checkpoint_every=1000000", "tracking.experiment=table1-ceiling",
                           f"tracking.run_name=specialist-{name}", 'tracking.register_as=""', log=log)
    if code not in (0, 130) or not state.exists():
        raise SystemExit(f"specialist {name}: training failed (exit {code}), see {log}")
    ckpt = load_checkpoint(state)
    if int(ckpt["step"]) < steps:
        print(f"{name}: {int(ckpt['step']):,} of {steps:,} env steps; goes on from {state.relative_to(ROOT)} "
              "next time", flush=True)
        return None
    out = OUT / "evaluations" / f"{name}-{int(ckpt['step'])}.csv"
    out.parent.mkdir(parents=True, exist_ok=True)
    if _jsonwalker("evaluate", "--model", str(state), "--bodies", str(body), "--episodes", "100", "--out", str(out),
                   log=log):
        raise SystemExit(f"specialist {name}: evaluation failed, see {log}")
    result = next(csv.DictReader(out.open()))
    row = {"body": name, "split": record["split"], "segments": record["segments"],
           "leg_position": f"{leg_position(record):.3f}", "mean": f"{float(result['mean']):.1f}",
           "std": f"{float(result['std']):.1f}", "solved": str(float(result["mean"]) > 200),
           "env_steps": int(ckpt["step"]), "runs": " ".join(ckpt.get("lineage", [])), "commit": _commit()}
    done.parent.mkdir(parents=True, exist_ok=True)
    state.replace(done)                     # kept (a few MB): a larger budget goes on from it
    return row


def train(names: list[str], steps: int, minutes: float) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / "specialists.csv"
    deadline = time.monotonic() + 60 * minutes
    for name in names:
        if _done().get(name, 0) >= steps:
            continue
        left = (deadline - time.monotonic()) / 60
        if left < 2:
            print(f"time's up: {name} and those after it go on next time")
            return
        row = train_one(name, steps, left)
        if row is None:
            return
        new = not path.exists()
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, FIELDS)
            if new:
                w.writeheader()
            w.writerow(row)
        print(f"{name}: mean {row['mean']} over 100 episodes after {row['env_steps']:,} env steps, "
              f"solved {row['solved']}", flush=True)


def report() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    records = manifest()
    per_body = [dict(r, model=(r["model"], budget)) for budget, path in TABLES if path.is_file()
                for r in csv.DictReader(path.open())]
    specialists = _rows()
    models = [(m, b) for b, _ in TABLES for m in LABEL if any(r["model"] == (m, b) for r in per_body)]
    bins = [(0.0, 0.0001), (0.0001, 0.2), (0.2, 0.6001), (0.6001, 0.9999), (0.9999, 1.0)]
    names = ["0 (rear end)", "(0, 0.2)", "[0.2, 0.6]", "(0.6, 1)", "1 (front end)"]
    fig, ax = plt.subplots(figsize=(8, 4.2))
    width = 0.8 / len(models)
    for i, m in enumerate(models):
        fr, counts = [], []
        for lo, hi in bins:
            rows = [r for r in per_body if r["model"] == m and lo <= leg_position(records[r["body"]]) <= hi
                    and int(records[r["body"]]["segments"]) > 1]
            fr.append(np.mean([r["solved"] == "True" for r in rows]) if rows else np.nan)
            counts.append(len(rows))
        ax.bar(np.arange(len(bins)) + (i - (len(models) - 1) / 2) * width, fr, width, label=_label(m),
               hatch="//" if m[1] != TABLES[0][0] else None)
    largest = _done()
    tally = Counter((next(j for j, (lo, hi) in enumerate(bins) if lo <= float(s["leg_position"]) <= hi),
                     s["solved"] == "True") for s in specialists if int(s["env_steps"]) == largest[s["body"]])
    for (x, solved), n in tally.items():
        y = 1.04 if solved else -0.04
        ax.scatter(x, y, marker="*", s=140, color="black", zorder=5)
        ax.annotate(f"{n}", (x, y), xytext=(7, -4), textcoords="offset points", fontsize=8)
    ax.scatter([], [], marker="*", s=140, color="black", label="specialists (top: solved, bottom: not;\n"
                                                              "the number beside: how many)")
    ax.set_xticks(range(len(bins)), [f"{n}\n{c} bodies" for n, c in zip(names, counts)])
    ax.set_xlabel("legs' position on the hull (hull_segment / (segments - 1)); hulls of 2+ segments")
    ax.set_ylabel("fraction of bodies solved (train + test)")
    ax.set_ylim(-0.1, 1.1)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("Table 1 rows against where the legs sit (hatched: the first budget, 6M)", fontsize=10)
    fig.tight_layout()
    fig.savefig(OUT / "solved_by_leg_position.png", dpi=120)
    lines = ["# The ceiling: specialists on bodies no row solves", "",
             "Made by `python benchmarks/ceiling.py report` from `specialists.csv` (written by `ceiling.py train`)"
             " and the rows' `per_body.csv` (`../per_body.csv`: the headline table; `../budget-6M/per_body.csv`).", "",
             "| body | split | segments | leg position | specialist mean (100 ep.) | solved | env steps | "
             + " | ".join(_label(m) for m in models) + " |",
             "|" + "---|" * (7 + len(models))]
    for s in specialists:
        row_means = [next((f"{float(r['mean']):.0f}" for r in per_body if r["model"] == m and r["body"] == s["body"]),
                          "") for m in models]
        lines.append(f"| {s['body']} | {s['split']} | {s['segments']} | {float(s['leg_position']):.2f} | {s['mean']} | "
                     f"{'yes' if s['solved'] == 'True' else 'no'} | {int(s['env_steps']):,} | "
                     + " | ".join(row_means) + " |")
    notes = [f"- {b}, {n:,} env steps: {text}." for (b, n), text in NOTES.items()
             if any(r["body"] == b and int(r["env_steps"]) == n for r in specialists)]
    lines += ["", f"The rows' columns: their champions' mean return (100 episodes) on the body; {TABLES[0][0]}: the "
              "headline table's rows, 6M: the first budget's.", *notes]
    (OUT / "ceiling.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {OUT / 'ceiling.md'} and {OUT / 'solved_by_leg_position.png'}")


TABLES = [("12M", ROOT / "results/table1/per_body.csv"), ("6M", ROOT / "results/table1/budget-6M/per_body.csv")]


def _label(model: tuple[str, str]) -> str:
    return f"{LABEL[model[0]]}, {model[1]}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train and evaluate the specialists not yet in specialists.csv")
    t.add_argument("--bodies", nargs="+", default=list(DEFAULT_BODIES), metavar="NAME")
    t.add_argument("--steps", type=int, default=3_000_000, help="env steps per specialist (the lr schedule's end)")
    t.add_argument("--minutes", type=float, default=150.0, help="wall-clock bound of this call (the states stay)")
    sub.add_parser("report", help="ceiling.md and solved_by_leg_position.png")
    args = p.parse_args()
    if args.cmd == "train":
        train(args.bodies, args.steps, args.minutes)
    report()


if __name__ == "__main__":
    main()
