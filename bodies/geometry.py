"""Plane geometry for validating shapes before Box2D sees them (Box2D aborts the process on bad polygons)."""

from __future__ import annotations

import math
from typing import Sequence

Vec2 = tuple[float, float]

MAX_POLYGON_VERTICES = 8  # b2_maxPolygonVertices
MIN_VERTEX_GAP_PX = 0.5  # Box2D welds vertices closer than 0.5 * b2_linearSlop (0.0025 m = 0.075 px)
MIN_AREA_PX2 = 1.0


def polygon_problem(vertices: Sequence[Vec2]) -> str | None:
    """Why Box2D would reject or silently reshape this polygon, or None if it is a proper convex polygon.

    Either winding is accepted (Box2D builds the hull counter-clockwise). Concave, self-intersecting,
    collinear and near-duplicate vertices are refused, since Box2D would replace them by their hull.
    """
    n = len(vertices)
    if not 3 <= n <= MAX_POLYGON_VERTICES:
        return f"has {n} vertices; a polygon needs 3 to {MAX_POLYGON_VERTICES}"
    for i in range(n):
        for j in range(i + 1, n):
            if math.dist(vertices[i], vertices[j]) < MIN_VERTEX_GAP_PX:
                return f"vertices {i} and {j} coincide (closer than {MIN_VERTEX_GAP_PX} px)"
    area = signed_area(vertices)
    if abs(area) < MIN_AREA_PX2:
        return f"has area {abs(area):.3g} px^2: degenerate (all vertices on one line?)"
    sign = 1.0 if area > 0 else -1.0
    for i in range(n):
        (ax, ay), (bx, by), (cx, cy) = vertices[i - 1], vertices[i], vertices[(i + 1) % n]
        cross = (bx - ax) * (cy - by) - (by - ay) * (cx - bx)
        edge = math.dist((ax, ay), (bx, by)) * math.dist((bx, by), (cx, cy))
        if abs(cross) <= 1e-9 * edge:
            return f"vertex {i} is collinear with its neighbours"
        if cross * sign < 0:
            return f"is not convex at vertex {i}"
    turning = 0.0
    for i in range(n):
        (ax, ay), (bx, by), (cx, cy) = vertices[i - 1], vertices[i], vertices[(i + 1) % n]
        turning += math.atan2((bx - ax) * (cy - by) - (by - ay) * (cx - bx), (bx - ax) * (cx - bx) + (by - ay) * (cy - by))
    if abs(abs(turning) - 2 * math.pi) > 1e-6:
        return "is self-intersecting (its edges wind around more than once)"
    return None


def signed_area(vertices: Sequence[Vec2]) -> float:
    """Shoelace area, positive for counter-clockwise winding."""
    n = len(vertices)
    return 0.5 * sum(
        vertices[i][0] * vertices[(i + 1) % n][1] - vertices[(i + 1) % n][0] * vertices[i][1] for i in range(n)
    )


def is_centred_box(vertices: Sequence[Vec2]) -> bool:
    """True for the 4 corners of an axis-aligned rectangle centred on the origin, in any order."""
    if len(vertices) != 4:
        return False
    xs = {abs(x) for x, _ in vertices}
    ys = {abs(y) for _, y in vertices}
    corners = {(x, y) for x, y in vertices}
    if len(xs) != 1 or len(ys) != 1:
        return False
    hx, hy = xs.pop(), ys.pop()
    return corners == {(-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)}


def transform(points: Sequence[Vec2], position: Vec2, angle: float) -> list[Vec2]:
    """Body-local points to world (same units as the inputs)."""
    c, s = math.cos(angle), math.sin(angle)
    px, py = position
    return [(px + c * x - s * y, py + s * x + c * y) for x, y in points]


def circle_outline(radius: float, n: int = 8) -> list[Vec2]:
    """Points on a circle, for bounding-box estimates."""
    return [(radius * math.cos(2 * math.pi * k / n), radius * math.sin(2 * math.pi * k / n)) for k in range(n)]
