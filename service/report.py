"""The end-of-job results table, after the paper's Table 1: proportion of bodies solved, multitask / zero-shot.

    paths = write_report("out/", "mlp", {"multitask": train_result, "zero-shot": test_result},
                         checkpoint="models:/m-... (step 5,406,720, validation return 91.7)",
                         curves={"training": [(steps, return), ...], "validation": [(steps, return), ...]})
    # out/results.md   which checkpoint, summary table + per-body table (markdown)
    # out/results.csv  the summary rows;  out/per_body.csv  one row per (split, body)
    # out/per_body.png each body's mean return by hull segment count, one colour per split, solved line at 200
    # out/learning_curve.png  training and validation return against env steps (with `curves`)

A body is solved when its mean return over the evaluation episodes exceeds 200 (`learner.evaluate.SOLVED`);
the success rate counts episodes with return >= 300. "multitask" is the selected model on the training
bodies, "zero-shot" on held-out test bodies (either may be missing: a config without test bodies).
"""

from __future__ import annotations

import csv
import re
from pathlib import Path
from typing import Mapping

from jsonwalker.learner.evaluate import SOLVED, SUCCESS, EvalResult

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


def markdown(model: str, results: Mapping[str, EvalResult], checkpoint: str = "") -> str:
    rows = {r["split"]: r for r in summary_rows(model, results)}

    def cell(split: str) -> str:
        r = rows.get(split)
        return "-" if r is None else f"{100 * r['solved_fraction']:.1f}% ({r['solved']}/{r['bodies']})"

    lines = [f"# Results: {model}", ""] + ([f"Evaluated checkpoint: {checkpoint}.", ""] if checkpoint else []) + [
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


def segments(body: str) -> int | None:
    """The hull segment count in a dataset body's name (bipedal-s05-k2 -> 5), None for other names."""
    m = re.search(r"-s(\d+)-k\d+$", body)
    return int(m.group(1)) if m else None


def bar_plot(results: Mapping[str, EvalResult], path: Path, title: str = "") -> Path:
    """Each body's mean return as a dot, grouped by hull segment count (x), one colour per split; bodies whose
    names carry no segment count are grouped by name. About 900 px wide whatever the body count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    rows = body_rows(results)
    groups = sorted({segments(r["body"]) for r in rows} - {None})
    named = sorted({r["body"] for r in rows if segments(r["body"]) is None})
    labels = [str(g) for g in groups] + named
    slot = {**{g: i for i, g in enumerate(groups)}, **{n: len(groups) + i for i, n in enumerate(named)}}
    colors = {split: f"C{i}" for i, split in enumerate(results)}
    fig, ax = plt.subplots(figsize=(9, 4), dpi=100)
    offsets = {split: (i - (len(results) - 1) / 2) * 0.3 for i, split in enumerate(results)}
    for split in results:
        mine = [r for r in rows if r["split"] == split]
        for j, r in enumerate(mine):
            key = segments(r["body"])
            x = slot[key if key is not None else r["body"]] + offsets[split] + ((j * 0.618) % 1 - 0.5) * 0.2
            ax.errorbar(x, r["mean"], yerr=r["std"], fmt="o", color=colors[split], markersize=4, linewidth=0.6,
                        alpha=0.85, markeredgecolor="white" if r["solved"] else colors[split])
    ax.axhline(SOLVED, color="k", linestyle="--", linewidth=0.8)
    ax.set_xticks(range(len(labels)), labels, fontsize=8)
    ax.set_xlabel("hull segments" if groups else "body")
    ax.set_ylabel("mean return (+- std)")
    handles = [Line2D([], [], marker="o", linestyle="", color=c,
                      label=f"{split} ({sum(r['solved'] for r in rows if r['split'] == split)}/"
                            f"{sum(r['split'] == split for r in rows)} solved)") for split, c in colors.items()]
    handles.append(Line2D([], [], color="k", linestyle="--", label=f"solved (> {SOLVED:g})"))
    ax.legend(handles=handles, fontsize=8, loc="best")
    ax.set_title(title or "return per body", fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def learning_curve(curves: Mapping[str, list[tuple[int, float]]], path: Path, title: str = "") -> Path:
    """Training and validation return against env steps on one axis (curves: name -> [(env steps, return)]),
    the y range fitted to the data (the solved line at 200 drawn only when the data come near it, else named
    in the legend), the legend outside the plot, to its right."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4), dpi=100)
    ys_all: list[float] = []
    for i, (name, points) in enumerate(curves.items()):
        points = [(x, y) for x, y in points if y is not None]
        if points:
            xs, ys = zip(*points)
            ys_all += ys
            ax.plot(xs, ys, "-o" if name == "validation" else "-", color=f"C{i}", markersize=3, linewidth=1,
                    label=f"{name} ({'checkpoints' if name == 'validation' else 'last 100 episodes'})")
    if ys_all:
        low, high = min(ys_all), max(ys_all)
        pad = max(0.08 * (high - low), 1.0)
        near = low - pad <= SOLVED <= high + 4 * pad
        ax.set_ylim(low - pad, max(high, SOLVED if near else high) + pad)
    else:
        near = True
    if near:
        ax.axhline(SOLVED, color="k", linestyle="--", linewidth=0.8, label=f"solved (> {SOLVED:g})")
    else:
        ax.plot([], [], " ", label=f"solved: > {SOLVED:g} (off the axis)")
    ax.set_xlabel("env steps")
    ax.set_ylabel("mean return")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    ax.grid(alpha=0.3)
    ax.set_title(title or "learning curve", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_report(out: str | Path, model: str, results: Mapping[str, EvalResult], checkpoint: str = "",
                 curves: Mapping[str, list[tuple[int, float]]] | None = None) -> dict[str, Path]:
    """results.md, results.csv, per_body.csv, per_body.png (and learning_curve.png with `curves`) in `out`;
    their paths by name."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md = out / "results.md"
    md.write_text(markdown(model, results, checkpoint))
    paths = {"results.md": md,
             "results.csv": _csv(out / "results.csv", SUMMARY_FIELDS, summary_rows(model, results)),
             "per_body.csv": _csv(out / "per_body.csv", BODY_FIELDS, body_rows(results)),
             "per_body.png": bar_plot(results, out / "per_body.png", f"{model}: mean return per body")}
    if curves:
        paths["learning_curve.png"] = learning_curve(curves, out / "learning_curve.png", f"{model}: learning curve")
    return paths
