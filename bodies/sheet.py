"""Contact sheets: every body of a dataset split in one picture, as the paper's Figure 2.

    jsonwalker bodies sheet paper-bipedal --split test --out sheet.png

One row per segment count, one column per body of that count; each picture is titled with the segment
count and the body's index, shows the start pad as a ground line, and all share one scale and one window
(the bodies stand where they start an episode), so sizes compare at a glance. Motors are red dots, passive
hinges grey crosses, the Hull is the dark purple segment. A folder of body files without a manifest gives a
sheet of all of them, titled by name.
"""

from __future__ import annotations

import os
import textwrap
from pathlib import Path
from typing import Any

from jsonwalker.bodies.body import Body
from jsonwalker.bodies.drawing import draw_body, part_outlines
from jsonwalker.bodies.randomizer import GROUND_Y_PX

CELL_INCHES = 1.45
LEGEND = ("dark purple: the Hull", "light purple: the other segments", "red dots: motors",
          "grey crosses: passive hinges", "green: the start pad")


def _cells(source: str | os.PathLike[str], split: str) -> tuple[str, list[list[tuple[str, Body]]]]:
    """The sheet's title and its rows of (label, body)."""
    from jsonwalker.bodies.datasets import MANIFEST, load_dataset
    from jsonwalker.bodies.loader import load_body

    path = Path(source)
    if path.is_dir() and not (path / MANIFEST).exists():
        files = sorted(path.glob("*.json"))
        if not files:
            raise ValueError(f"{path}: no {MANIFEST} and no body files (*.json) in the folder")
        bodies = [load_body(f) for f in files]
        per_row = min(len(bodies), 8)
        cells = [(b.name, b) for b in bodies]
        return f"{path.name}: {len(bodies)} bodies", [cells[i:i + per_row] for i in range(0, len(cells), per_row)]

    ds = load_dataset(source, splits=(split,))
    bodies = ds.split(split)
    records = ds.records(split)
    if not bodies:
        raise ValueError(f"dataset {ds.name}: the {split} split is empty")
    rows: dict[int, list[tuple[str, Body]]] = {}
    for record, body in zip(records, bodies):
        n, k = record.get("segments"), record.get("index")
        label = f"n={n} #{k}" if n is not None else body.name
        rows.setdefault(n if n is not None else 0, []).append((label, body))
    counts = ", ".join(str(n) for n in sorted(rows))
    title = (f"{ds.name} ({ds.manifest.get('family', '?')}, seed {ds.manifest.get('seed', '?')}): "
             f"{split} split, {len(bodies)} bodies, segment counts {counts}")
    return title, [rows[n] for n in sorted(rows)]


def save_sheet(source: str | os.PathLike[str], out: str | os.PathLike[str], split: str = "train",
               dpi: int = 110) -> Path:
    """Draw every body of `split` of the dataset `source` (a bundled name or a folder) into the PNG `out`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    title, rows = _cells(source, split)
    xs, ys = [], []
    for row in rows:
        for _, body in row:
            for shapes in part_outlines(body).values():
                for pts in shapes:
                    xs += [x for x, _ in pts]
                    ys += [y for _, y in pts]
    pad = 6.0
    xlim = (min(xs) - pad, max(xs) + pad)
    ylim = (min(GROUND_Y_PX, min(ys)) - 3 * pad, max(ys) + pad)
    aspect = (ylim[1] - ylim[0]) / (xlim[1] - xlim[0])
    n_rows, n_cols = len(rows), max(len(r) for r in rows)
    cell_w, cell_h = CELL_INCHES, CELL_INCHES * aspect + 0.22  # room for each cell's title
    title_lines = textwrap.wrap(title, width=max(30, int(n_cols * cell_w * 13)))  # characters that fit
    legend = _wrap_items(LEGEND, width=max(30, int(n_cols * cell_w * 16)))
    header = 0.1 + 0.17 * len(title_lines) + 0.11 * len(legend) + 0.2  # inches above the first row's titles
    height = n_rows * cell_h + header
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(n_cols * cell_w, height), dpi=dpi, squeeze=False)
    for r, row in enumerate(rows):
        for c in range(n_cols):
            ax: Any = axes[r][c]
            ax.set_axis_off()
            if c >= len(row):
                continue
            label, body = row[c]
            ax.axhspan(ylim[0], GROUND_Y_PX, color="#e8eedc", lw=0, zorder=0)
            ax.axhline(GROUND_Y_PX, color="olivedrab", lw=1.2, zorder=1)
            draw_body(ax, body, labels=False, joints=False)
            _mark_joints(ax, body)
            ax.set_xlim(*xlim)
            ax.set_ylim(*ylim)
            ax.set_title(label, fontsize=7, pad=2)
    fig.suptitle("\n".join(title_lines), fontsize=9, y=1 - 0.06 / height, va="top")
    fig.text(0.5, 1 - (0.1 + 0.17 * len(title_lines)) / height, "\n".join(legend), ha="center", va="top",
             fontsize=6.5, color="dimgray", linespacing=1.1)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=1 - header / height,
                        wspace=0.04, hspace=0.25)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def _wrap_items(items: tuple[str, ...], width: int) -> list[str]:
    """Items joined by wide gaps, on as many lines of at most `width` characters as needed."""
    lines: list[str] = []
    for item in items:
        if lines and len(lines[-1]) + 3 + len(item) <= width:
            lines[-1] += "   " + item
        else:
            lines.append(item)
    return lines


def _mark_joints(ax: Any, body: Body) -> None:
    """Small joint markers (draw_body's are sized for one big picture): motors red, passive hinges grey."""
    from jsonwalker.bodies.geometry import transform

    parts = {p.name: p for p in body.parts}
    for motor in (False, True):
        pts = [transform([h.anchor_a], parts[h.body_a].position, parts[h.body_a].angle)[0]
               for h in body.hinges if h.enable_motor == motor]
        if pts:
            ax.plot(*zip(*pts), "o" if motor else "x", ms=1.6 if motor else 1.8, mew=0.5,
                    color="crimson" if motor else "dimgray", zorder=6, ls="none")

