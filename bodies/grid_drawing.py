"""Pictures of the body-space and motor-space grids: a PNG for people (matplotlib), an overlay for frames (numpy).

    save_grid_picture(load_body("dog"), "grid.png")         # `jsonwalker grid show dog --out grid.png`
    env = JSONWalker(body="dog", render_mode="rgb_array", render_grid=True); env.reset(); env.render()

The picture draws the body with the grid laid over it (occupied cells shaded by depth group, motors marked
in the motor grid's cells) and every channel as a small heat map, oriented like the array: row 0 at the
top, columns growing with world x, so each heat map shows the body upright.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from jsonwalker.bodies.body import Body
from jsonwalker.bodies.grid import CHANNELS, SCALE, GridSpec
from jsonwalker.bodies.grid_layout import BodyGrid

DEPTH_COLORS = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05))  # depth group 0 (front) blue, 1 (back) orange
MOTOR_COLOR = (0.84, 0.15, 0.16)
LEGEND = (("occupied cell, depth group 0 (front parts)", DEPTH_COLORS[0]),
          ("occupied cell, depth group 1 (back parts)", DEPTH_COLORS[1]),
          ("motor cell (output grid, one per motor)", MOTOR_COLOR))


# -- overlay on environment frames ---------------------------------------------------------------------------


def overlay_grid(frame: np.ndarray, spec: GridSpec, grid: np.ndarray, motor_cells: np.ndarray,
                 centre_px: tuple[float, float], px_per_m: float = SCALE) -> np.ndarray:
    """`frame` (H x W x 3 uint8) with the grid drawn over it: thin lines, occupied body-space cells tinted by
    depth group (front blue, back orange), motor cells (rows of (depth, row, col)) outlined in red.
    `centre_px` is the Hull's origin in frame pixels (column, row from the top); the frame's y axis points
    down."""
    out = frame.astype(np.float32)
    rows_px, cols_px = frame.shape[:2]
    cx, cy = centre_px
    # Body-space cell of every pixel column and row (pixel centres), -1 outside the grid.
    u = ((np.arange(cols_px) + 0.5 - cx) / px_per_m) / spec.cell + spec.width / 2
    v = spec.height / 2 - ((cy - (np.arange(rows_px) + 0.5)) / px_per_m) / spec.cell
    col = np.where((u >= 0) & (u < spec.width), np.floor(u), -1).astype(np.intp)
    row = np.where((v >= 0) & (v < spec.height), np.floor(v), -1).astype(np.intp)
    inside = (row[:, None] >= 0) & (col[None, :] >= 0)

    lines = np.zeros_like(inside)
    lines[:, 1:] |= (col[1:] != col[:-1])[None, :]
    lines[1:, :] |= (row[1:] != row[:-1])[:, None]
    _blend(out, lines & (inside | np.roll(inside, 1, 0) | np.roll(inside, 1, 1)), (40, 40, 40), 0.3)

    for d, channel in enumerate(spec.occupancy_channels):  # occupied cells, tinted by depth group
        lit = inside & (grid[channel] > 0)[row[:, None].clip(0), col[None, :].clip(0)]
        _blend(out, lit, tuple(int(255 * x) for x in DEPTH_COLORS[d % 2]), 0.5)

    # Motor cells, outlined: the points whose nearest output centre is that cell, a square of S input cells.
    scale, offset = spec.motor_centre
    for _, r, c in np.asarray(motor_cells).reshape(-1, 3):
        u0, v0 = scale * c + offset - scale / 2, scale * r + offset - scale / 2
        bu, bv = (u >= u0) & (u < u0 + scale), (v >= v0) & (v < v0 + scale)
        box = bv[:, None] & bu[None, :]
        edge = box & ~(np.roll(box, 1, 0) & np.roll(box, -1, 0) & np.roll(box, 1, 1) & np.roll(box, -1, 1))
        _blend(out, edge, tuple(int(255 * x) for x in MOTOR_COLOR), 0.9)
    return out.round().clip(0, 255).astype(np.uint8)


def grid_box(spec: GridSpec, centre_px: tuple[float, float], px_per_m: float = SCALE) -> tuple[float, float, float,
                                                                                                float]:
    """The grid's outline in frame pixels, (left, top, right, bottom), for a Hull origin at `centre_px` (as
    overlay_grid takes it); cell (row, col) spans `left + col * cell` to `left + (col + 1) * cell` across."""
    cx, cy = centre_px
    half_w, half_h = spec.width * spec.cell * px_per_m / 2, spec.height * spec.cell * px_per_m / 2
    return cx - half_w, cy - half_h, cx + half_w, cy + half_h


def draw_legend(frame: np.ndarray) -> np.ndarray:
    """`frame` with the overlay's legend (a swatch and a line per colour) in its top-right corner, below the
    16-pixel caption band that `learner.render.caption` may draw."""
    from PIL import Image, ImageDraw

    im = Image.fromarray(np.ascontiguousarray(frame))
    draw = ImageDraw.Draw(im, "RGBA")
    width = max(int(draw.textlength(text)) for text, _ in LEGEND) + 24
    x0, y0, line = im.width - width - 4, 20, 13
    draw.rectangle([x0, y0, im.width - 4, y0 + line * len(LEGEND) + 6], fill=(255, 255, 255, 200),
                   outline=(40, 40, 40, 255))
    for k, (text, rgb) in enumerate(LEGEND):
        y = y0 + 4 + k * line
        colour = tuple(int(255 * c) for c in rgb)
        draw.rectangle([x0 + 5, y + 1, x0 + 14, y + 10], fill=colour)
        draw.text((x0 + 19, y), text, fill=(0, 0, 0))
    return np.asarray(im)


def _blend(img: np.ndarray, mask: np.ndarray, rgb: tuple[int, int, int], alpha: float) -> None:
    img[mask] = img[mask] * (1 - alpha) + np.array(rgb, np.float32) * alpha


# -- the picture ---------------------------------------------------------------------------------------------


def posed_body(body: Body, parts: list[Any]) -> Body:
    """`body` with every part moved to the pose of the Box2D body in `parts` (same order), for drawing."""
    moved = tuple(dataclasses.replace(p, position=(b.position.x * SCALE, b.position.y * SCALE), angle=b.angle)
                  for p, b in zip(body.parts, parts))
    return dataclasses.replace(body, parts=moved)


def grid_state(body: Body, spec: GridSpec, steps: int = 0, seed: int = 0) -> tuple[Body, BodyGrid, np.ndarray,
                                                                                      np.ndarray, np.ndarray]:
    """(body as posed, layout, pose vector, grid, motor cells): at rest as the file places it when `steps`
    is 0, else after that many steps of seeded random actions in JSONWalker."""
    layout = BodyGrid(body, spec)
    if steps <= 0:
        q = layout.rest_poses()
        grid, motors = layout.encode(q, layout.rest_features())
        return body, layout, q, grid, motors
    from jsonwalker.bodies.walker import JSONWalker

    env = JSONWalker(body=body, grid=spec, render_grid=True)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            break
    q = layout.read([env.parts[i] for i in layout.angle_parts])
    grid, motors = layout.encode(q, env._obs)
    return posed_body(body, env.parts), layout, q, grid, motors


def parts_summary(body: Body) -> str:
    """How many parts, joints and motors `body` has, and how many of the parts and joints the flat observation
    reports (`ReportState`): what the grid picture's title says."""
    parts, joints = len(body.parts), len(body.hinges)
    return (f"{parts} parts ({len(body.reported_parts)} of them reported in the observation), {joints} joints "
            f"({len(body.reported_hinges)} reported), {len(body.motors)} motors")


_SHORT = {"angle": "angle", "angular_velocity": "ang. velocity", "vx": "vx", "vy": "vy", "contact": "contact",
          "joint_angle_a": "joint angle @A", "joint_speed_a": "joint speed @A", "joint_angle_b": "joint angle @B",
          "joint_speed_b": "joint speed @B", "occupancy": "occupancy (count)"}


def _window(occupied: np.ndarray, spec: GridSpec, margin: int = 2) -> tuple[int, int, int, int]:
    """A square window of cells (r0, r1, c0, c1; inclusive) around the occupied ones, inside the grid."""
    rc = np.argwhere(occupied)
    (r0, c0), (r1, c1) = rc.min(0) - margin, rc.max(0) + margin
    side = max(r1 - r0, c1 - c0)
    r0, c0 = (r0 + r1 - side) // 2, (c0 + c1 - side) // 2
    r0, c0 = min(max(r0, 0), max(spec.height - 1 - side, 0)), min(max(c0, 0), max(spec.width - 1 - side, 0))
    return r0, min(r0 + side, spec.height - 1), c0, min(c0 + side, spec.width - 1)


def save_grid_picture(body: Body, out: str | Path, spec: GridSpec | None = None, steps: int = 0,
                      seed: int = 0) -> Path:
    """A PNG: the body with the grid over it (left), every channel as a heat map and the motor grid (right)."""
    import matplotlib.pyplot as plt

    fig = grid_figure(body, spec, steps, seed)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)
    return out


def grid_figure(body: Body, spec: GridSpec | None = None, steps: int = 0, seed: int = 0) -> Any:
    """save_grid_picture's matplotlib Figure (the body-space axes first)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from jsonwalker.bodies.drawing import draw_body, label_parts

    spec = GridSpec.of(spec)
    posed, layout, q, grid, motors = grid_state(body, spec, steps, seed)
    motors = motors[: layout.n_motors]
    hull = posed.parts[layout.pose_parts[0]]
    hx, hy = hull.position
    cell_px = spec.cell * SCALE
    left, top = hx - spec.width / 2 * cell_px, hy + spec.height / 2 * cell_px  # pixel coordinates, y up
    occ = grid[list(spec.occupancy_channels)]
    r0, r1, c0, c1 = _window(occ.sum(0) > 0, spec)
    depths, per = spec.depths, len(CHANNELS)
    half = (per + 1) // 2

    fig = plt.figure(figsize=(16, 4.2 * depths + 2.6), dpi=100)
    outer = fig.add_gridspec(1, 2, width_ratios=[1.0, 1.55], wspace=0.08)

    # Left: the body, the grid, occupied cells by depth group, motors in their motor-grid cells.
    ax = fig.add_subplot(outer[0])
    ax.set_anchor("N")
    draw_body(ax, posed, labels=False, joints=True)
    for c in range(spec.width + 1):
        ax.plot([left + c * cell_px] * 2, [top, top - spec.height * cell_px], color="0.7", lw=0.5, zorder=0)
    for r in range(spec.height + 1):
        ax.plot([left, left + spec.width * cell_px], [top - r * cell_px] * 2, color="0.7", lw=0.5, zorder=0)
    for d in range(depths):
        for r, c in zip(*np.nonzero(occ[d])):
            ax.add_patch(Rectangle((left + c * cell_px, top - (r + 1) * cell_px), cell_px, cell_px,
                                   facecolor=(*DEPTH_COLORS[d % 2], 0.2), edgecolor=DEPTH_COLORS[d % 2], lw=1.2,
                                   zorder=3 + d * 0.1))
    scale, offset = spec.motor_centre
    in_cell: dict[tuple[int, int], list[str]] = {}  # motors of both depth groups that share a cell: one label
    for i, (d, r, c) in enumerate(motors):
        in_cell.setdefault((r, c), []).append(f"m{i}")
    for (r, c), names in in_cell.items():
        x0 = left + (scale * c + offset - scale / 2) * cell_px
        y0 = top - (scale * r + offset + scale / 2) * cell_px
        ax.add_patch(Rectangle((x0, y0), scale * cell_px, scale * cell_px, fill=False, ls="--", lw=1.1,
                               edgecolor=MOTOR_COLOR, zorder=7))
        ax.text(x0 + 1.5, y0 + scale * cell_px - 1.5, ",".join(names), fontsize=6.5, color=MOTOR_COLOR, ha="left",
                va="top", zorder=8, bbox={"facecolor": "white", "alpha": 0.7, "pad": 0.5, "lw": 0})
    ax.plot(hx, hy, "+", color="black", ms=12, mew=1.5, zorder=9)
    ax.set_xlim(left + c0 * cell_px, left + (c1 + 1) * cell_px)
    ax.set_ylim(top - (r1 + 1) * cell_px, top - r0 * cell_px)
    ax.set_xticks([left + (c + 0.5) * cell_px for c in range(c0, c1 + 1)], [str(c) for c in range(c0, c1 + 1)])
    ax.set_yticks([top - (r + 0.5) * cell_px for r in range(r0, r1 + 1)], [str(r) for r in range(r0, r1 + 1)])
    if steps <= 0:
        ax.apply_aspect()  # the axes' final box: label_parts places the labels in its scale
        label_parts(ax, posed)
    ax.tick_params(labelsize=7, length=0)
    ax.set_xlabel("col (x grows to the right)", fontsize=8)
    ax.set_ylabel("row (0 at the top)", fontsize=8)
    ax.set_title("body space: occupied cells shaded by depth group (blue 0 = front, orange 1 = back);\n"
                 "motors (red dots) framed by their motor-grid cell (dashed, m = action index); + Hull origin",
                 fontsize=8.5)

    # Right: channels (two rows per depth group), then the motor grid.
    right = outer[1].subgridspec(2 * depths + 1, half, hspace=0.45, wspace=0.12,
                                 height_ratios=[1] * (2 * depths) + [1.15])
    extent = (c0 - 0.5, c1 + 0.5, r1 + 0.5, r0 - 0.5)
    window = (slice(r0, r1 + 1), slice(c0, c1 + 1))
    for d in range(depths):
        for k, name in enumerate(CHANNELS):
            a = fig.add_subplot(right[2 * d + k // half, k % half])
            channel = d * per + k
            img = grid[channel][window]
            if name == "occupancy":
                a.imshow(img, cmap="Greys", vmin=0, vmax=max(1.0, float(img.max())), extent=extent,
                         interpolation="nearest")
                label = f"max {img.max():g}"
            else:
                lim = float(np.abs(img).max())
                a.imshow(img, cmap="RdBu_r", vmin=-(lim or 1.0), vmax=lim or 1.0, extent=extent,
                         interpolation="nearest")
                label = f"|max| {lim:.3g}" if lim else "all 0"
            a.set_xticks([])
            a.set_yticks([])
            for spine in a.spines.values():
                spine.set_edgecolor(DEPTH_COLORS[d % 2])
            a.set_title(f"{channel}: {_SHORT[name]}\n{label}", fontsize=7, pad=2)
            if k % half == 0:
                a.set_ylabel(f"depth {d}", fontsize=8, color=DEPTH_COLORS[d % 2])
    q_, mh, mw = spec.motor_shape
    mwindow = (slice(max(r0 - 1, 0), min(r1 + 1, mh)), slice(max(c0 - 1, 0), min(c1 + 1, mw)))
    mextent = (mwindow[1].start - 0.5, mwindow[1].stop - 0.5, mwindow[0].stop - 0.5, mwindow[0].start - 0.5)
    for d in range(depths):
        a = fig.add_subplot(right[2 * depths, d])
        m = np.zeros((mh, mw))
        for d_, r, c in motors:
            m[r, c] += d_ == d
        a.imshow(m[mwindow], cmap="Reds", vmin=0, vmax=2, extent=mextent, interpolation="nearest")
        labels: dict[tuple[int, int], list[str]] = {}
        for i, (d_, r, c) in enumerate(motors):
            if d_ == d:
                labels.setdefault((r, c), []).append(f"m{i}")
        for (r, c), names in labels.items():
            a.text(c, r, ",".join(names), fontsize=6, ha="center", va="center")
        a.set_xticks([])
        a.set_yticks([])
        a.set_title(f"motor grid, depth {d}", fontsize=7, pad=2)
    note = fig.add_subplot(right[2 * depths, depths:])
    note.axis("off")
    rest = "; at rest: as the file places the parts" if steps <= 0 else ""
    note.text(0, 0.5, f"grid {spec.channels} x {spec.height} x {spec.width}, cell {spec.cell:.4f} m, "
                      f"centred on the Hull{rest};\narray [channel, row, col]: row 0 at the top, col along +x; "
                      f"parts beyond an edge clamp to it.\nSeveral writers of a cell: their mean, "
                      f"with the count in occupancy.\nmotor grid {q_} x {mh} x {mw}: output cell j "
                      f"centred at input u = {spec.motor_centre[0]:g} j + {spec.motor_centre[1]:g}.\n"
                      f"Windows: rows {r0}..{r1}, cols {c0}..{c1} of the grid.",
              fontsize=7.5, va="center", ha="left")

    state = "at rest" if steps <= 0 else f"after {steps} random steps (seed {seed})"
    fig.suptitle(f"{body.name} {state}: {parts_summary(body)}", fontsize=11, y=0.995)
    return fig
