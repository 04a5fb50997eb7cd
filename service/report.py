"""The end-of-job results table, after the paper's Table 1: proportion of bodies solved, multitask / zero-shot.

    paths = write_report("out/", "mlp", {"multitask": train_result, "zero-shot": test_result})
    # out/results.md   summary table + per-body table (markdown)
    # out/results.csv  the summary rows;  out/per_body.csv  one row per (split, body)
    # out/per_body.png bar plot of each body's mean return (+- std), the solved line at 200

A body is solved when its mean return over the evaluation episodes exceeds 200 (`learner.evaluate.SOLVED`);
the success rate counts episodes with return >= 300. "multitask" is the selected model on the training
bodies, "zero-shot" on held-out test bodies (either may be missing: a config without test bodies).
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Mapping

from learner.evaluate import SOLVED, SUCCESS, EvalResult

SUMMARY_FIELDS = ("model", "split", "bodies", "solved", "solved_fraction", "return_mean", "return_std",
                  "success_rate", "episodes_per_body")
BODY_FIELDS = ("split", "body", "mean", "std", "min", "max", "episodes", "solved", "success_rate")


def summary_rows(model: str, results: Mapping[str, EvalResult]) -> list[dict[str, object]]:
    rows = []
    for split, r in results.items():
        per = list(r.per_body.values())
        rows.append({"model": model, "split": split, "bodies": len(per), "solved": sum(v["solved"] for v in per),
                     "solved_fraction": r.solved_fraction, "return_mean": r.mean,
                     "return_std": r.summary()["eval/return_std"],
                     "success_rate": sum(v["success_rate"] for v in per) / max(1, len(per)),
                     "episodes_per_body": per[0]["episodes"] if per else 0})
    return rows


def body_rows(results: Mapping[str, EvalResult]) -> list[dict[str, object]]:
    return [{"split": split, "body": name, **{k: stats[k] for k in BODY_FIELDS[2:]}}
            for split, r in results.items() for name, stats in r.per_body.items()]


def markdown(model: str, results: Mapping[str, EvalResult]) -> str:
    rows = {r["split"]: r for r in summary_rows(model, results)}

    def cell(split: str) -> str:
        r = rows.get(split)
        return "-" if r is None else f"{100 * r['solved_fraction']:.1f}% ({r['solved']}/{r['bodies']})"

    lines = [f"# Results: {model}", "",
             f"Proportion of bodies solved (mean return over the episodes > {SOLVED:g}), as in the paper's Table 1.", "",
             "| model | multitask | zero-shot |", "|---|---|---|",
             f"| {model} | {cell('multitask')} | {cell('zero-shot')} |", "",
             "| split | bodies | solved | mean return | std | success rate (>= %g) | episodes per body |" % SUCCESS,
             "|---|---|---|---|---|---|---|"]
    for r in rows.values():
        lines.append(f"| {r['split']} | {r['bodies']} | {r['solved']} | {r['return_mean']:.1f} | {r['return_std']:.1f} "
                     f"| {100 * r['success_rate']:.1f}% | {r['episodes_per_body']} |")
    lines += ["", "## Per body", "", "| split | body | mean | std | min | max | solved | success rate |",
              "|---|---|---|---|---|---|---|---|"]
    for b in body_rows(results):
        lines.append(f"| {b['split']} | {b['body']} | {b['mean']:.1f} | {b['std']:.1f} | {b['min']:.1f} | "
                     f"{b['max']:.1f} | {'yes' if b['solved'] else 'no'} | {100 * b['success_rate']:.0f}% |")
    return "\n".join(lines) + "\n"


def _csv(path: Path, fieldnames: tuple[str, ...], rows: list[dict[str, object]]) -> Path:
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fieldnames))
        w.writeheader()
        w.writerows(rows)
    return path


def bar_plot(results: Mapping[str, EvalResult], path: Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = body_rows(results)
    colors = {split: f"C{i}" for i, split in enumerate(results)}
    fig, ax = plt.subplots(figsize=(max(6.0, 0.22 * len(rows) + 2), 4), dpi=100)
    x = range(len(rows))
    ax.bar(x, [r["mean"] for r in rows], yerr=[r["std"] for r in rows], color=[colors[r["split"]] for r in rows],
           capsize=1.5, error_kw={"linewidth": 0.6})
    ax.axhline(SOLVED, color="k", linestyle="--", linewidth=0.8, label=f"solved ({SOLVED:g})")
    ax.set_xticks(list(x), [r["body"] for r in rows], rotation=90, fontsize=6)
    ax.set_ylabel("mean return")
    for split, c in colors.items():
        ax.bar([], [], color=c, label=split)
    ax.legend(fontsize=7, loc="best")
    ax.set_title(title or "return per body", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_report(out: str | Path, model: str, results: Mapping[str, EvalResult]) -> dict[str, Path]:
    """results.md, results.csv, per_body.csv and per_body.png in `out`; their paths by name."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md = out / "results.md"
    md.write_text(markdown(model, results))
    return {"results.md": md,
            "results.csv": _csv(out / "results.csv", SUMMARY_FIELDS, summary_rows(model, results)),
            "per_body.csv": _csv(out / "per_body.csv", BODY_FIELDS, body_rows(results)),
            "per_body.png": bar_plot(results, out / "per_body.png", f"{model}: mean return per body")}
