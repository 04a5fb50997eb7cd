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
        if labels:  # front parts labelled to the right, back parts to the left, so overlapping limbs stay legible
            ax.annotate(p.name, p.position, xytext=(28 if p.depth == 0 else -28, 0), textcoords="offset points",
                        fontsize=7, ha="left" if p.depth == 0 else "right", va="center", zorder=5,
                        color="black" if p.report_state else "dimgray",
                        arrowprops={"arrowstyle": "-", "lw": 0.5, "color": "gray"})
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


def save_body_picture(body: Body, out: str | Path, ground_y: float = 100.0) -> Path:
    """A PNG of the body at rest with its parts labelled; motors are red dots, passive hinges grey crosses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 5), dpi=120)
    draw_body(ax, body)
    xs = [x for shapes in part_outlines(body).values() for pts in shapes for x, _ in pts]
    ax.axhline(ground_y, color="olivedrab", lw=2, zorder=0)
    ax.set_xlim(min(xs) - 20, max(xs) + 20)
    ax.set_ylim(min(ground_y - 10, ax.get_ylim()[0]), ax.get_ylim()[1] + 10)
    ax.set_title(f"{body.name}: {len(body.parts)} parts, {body.action_size} motors, obs {body.obs_size}",
                 fontsize=9)
    ax.set_xlabel("x (px)")
    ax.set_ylabel("y (px)")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
