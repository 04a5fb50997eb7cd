"""Pictures of bodies at rest (matplotlib): parts in the file's colours, joints marked, names labelled."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from jsonwalker.bodies.body import Body
from jsonwalker.bodies.geometry import circle_outline, transform


def part_outlines(body: Body) -> dict[str, list[list[tuple[float, float]]]]:
    """World-space outlines (pixels) of every part's fixtures, as written in the file."""
    out: dict[str, list[list[tuple[float, float]]]] = {}
    for p in body.parts:
        shapes = []
        for name in p.fixtures:
            f = body.fixtures[name]
            local = circle_outline(f.radius, 32) if f.shape == "circle" else list(f.vertices)
            shapes.append(transform(local, p.position, p.angle))
        out[p.name] = shapes
    return out


def draw_body(ax: Any, body: Body, labels: bool = True, joints: bool = True) -> None:
    """Draw `body` into a matplotlib axes, in pixel coordinates, y up."""
    from matplotlib.patches import Polygon

    outlines = part_outlines(body)
    for p in sorted(body.parts, key=lambda p: -p.depth):  # back (Depth 1) first
        for pts in outlines[p.name]:
            if len(pts) == 2:
                ax.plot(*zip(*pts), color=p.color2, lw=2, zorder=2 - p.depth)
            else:
                ax.add_patch(Polygon(pts, closed=True, facecolor=p.color1, edgecolor=p.color2, lw=1.5,
                                     alpha=0.9 if p.depth == 0 else 0.6, zorder=2 - p.depth))
    if joints:
        parts = {p.name: p for p in body.parts}
        for h in body.hinges:
            a = parts[h.body_a]
            (x, y), = transform([h.anchor_a], a.position, a.angle)
            ax.plot(x, y, "o" if h.enable_motor else "x", ms=5 if h.enable_motor else 4,
                    color="crimson" if h.enable_motor else "gray", zorder=6)
        for w in body.welds:
            a = parts[w.body_a]
            (x, y), = transform([w.anchor_a], a.position, a.angle)
            ax.plot(x, y, "s", ms=4, color="gray", zorder=6)
    ax.set_aspect("equal")
    ax.autoscale_view()
    if labels:
        label_parts(ax, body)


def part_labels(body: Body) -> list[tuple[str, Any, bool]]:
    """(text, part, is_run) to label: one per part, except that a run of 3 or more parts named STEM0, STEM1, ...
    in file order (a randomized body's segments) gets one label, "STEM0..N", at its middle part."""
    import re

    out: list[tuple[str, Any, bool]] = []
    run: list[tuple[str, int, Any]] = []

    def flush() -> None:
        if len(run) >= 3:
            out.append((f"{run[0][0]}{run[0][1]}..{run[-1][1]}", run[len(run) // 2][2], True))
        else:
            out.extend((p.name, p, False) for _, _, p in run)
        run.clear()

    for p in body.parts:
        m = re.fullmatch(r"(.*?)(\d+)", p.name)
        if m and run and (m.group(1), int(m.group(2)), p.depth) == (run[-1][0], run[-1][1] + 1, run[-1][2].depth):
            run.append((m.group(1), int(m.group(2)), p))
            continue
        flush()
        if m:
            run.append((m.group(1), int(m.group(2)), p))
        else:
            out.append((p.name, p, False))
    flush()
    return out


def label_parts(ax: Any, body: Body, fontsize: float = 7.0) -> None:
    """Name the parts (`part_labels`) beside them: front parts (depth 0) to the right, back parts to the left,
    a run of segments above its middle one; each label moved by whole lines until it overlaps no other
    (sizes estimated from the font size, in the axes' current scale: call it once the limits are final)."""
    to_px = ax.figure.dpi / 72.0
    line, gap = 1.3 * fontsize, 28.0  # points
    placed: list[tuple[float, float, float, float]] = []  # label boxes in display pixels
    for text, p, is_run in sorted(part_labels(body), key=lambda item: (not item[2], -item[1].position[1])):
        x, y = ax.transData.transform(p.position)
        width = 0.6 * fontsize * len(text) * to_px
        dx = 0.0 if is_run else gap if p.depth == 0 else -gap
        x0 = x - width / 2 if is_run else x + dx * to_px if dx > 0 else x + dx * to_px - width
        for k in range(41):
            if is_run:
                dy = line * (2 + k)  # above the run, further up while it overlaps
            else:
                dy = line * ((k + 1) // 2) * (-1 if k % 2 else 1)  # 0, -1, +1, -2, +2, ... lines
            box = (x0, y + (dy - line / 2) * to_px, x0 + width, y + (dy + line / 2) * to_px)
            if not any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3] for b in placed):
                break
        placed.append(box)
        ax.annotate(text, p.position, xytext=(dx, dy), textcoords="offset points", fontsize=fontsize,
                    ha="center" if is_run else "left" if dx > 0 else "right", va="center", zorder=8,
                    color="black" if p.report_state else "dimgray",
                    bbox={"facecolor": "white", "alpha": 0.75, "pad": 0.6, "lw": 0},
                    arrowprops={"arrowstyle": "-", "lw": 0.5, "color": "gray"})


def save_body_picture(body: Body, out: str | Path, ground_y: float = 100.0) -> Path:
    """A PNG of the body at rest with its parts labelled; motors are red dots, passive hinges grey crosses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5), dpi=120)
    draw_body(ax, body, labels=False)
    xs = [x for shapes in part_outlines(body).values() for pts in shapes for x, _ in pts]
    ax.axhline(ground_y, color="olivedrab", lw=2, zorder=0)
    ax.set_xlim(min(xs) - 20, max(xs) + 20)
    ax.set_ylim(min(ground_y - 10, ax.get_ylim()[0]), ax.get_ylim()[1] + 10)
    ax.set_title(f"{body.name}: {len(body.parts)} parts, {body.action_size} motors, obs {body.obs_size}",
                 fontsize=9)
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    fig.tight_layout()
    label_parts(ax, body)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
