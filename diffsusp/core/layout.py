"""Plan geometry of a multi-axle layout: cylinder positions, group load centres, the support polygon and its
static stability angles (docs/model.md section 9).

Axes are ISO 8855 seen from above: x forward, y left, from the vehicle's reference point, in m. Cylinders are
numbered 0..2N-1 line by line from the front, left before right: cylinder 2k is the left one of line k+1
(y = +track/2), cylinder 2k+1 the right one (y = -track/2). A hydraulic group is a tuple of cylinder indices.

Plain NumPy: the config layer checks a layout with it before anything is compiled.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import numpy as np


def cylinder_positions(axle_x_m, track_m: float):
    """Plan positions of the 2N cylinders, in cylinder order (left before right on each line).

    axle_x_m: (N,) x of each axle line (m, + forward); track_m: distance between the left and right cylinders
    of a line (m). Returns (x, y), two (2N,) arrays in m, y = +track/2 on the left, -track/2 on the right.
    """
    axle_x = np.asarray(axle_x_m, dtype=float).reshape(-1)
    x = np.repeat(axle_x, 2)
    y = np.tile([0.5 * float(track_m), -0.5 * float(track_m)], axle_x.size)
    return x, y


def group_centres(axle_x_m, track_m: float, groups: Sequence[Sequence[int]]):
    """(G, 2) load centre (x, y) of each group, in m: the mean plan position of its cylinders, since every
    suspension of a group carries the same force (docs/model.md section 9).

    groups: tuples of 0-based cylinder indices (a ValueError for an empty group or an index out of range).
    """
    x, y = cylinder_positions(axle_x_m, track_m)
    centres = np.empty((len(groups), 2))
    for g, members in enumerate(groups):
        idx = np.asarray(tuple(members), dtype=int)
        if idx.size == 0 or idx.min() < 0 or idx.max() >= x.size:
            raise ValueError(f"group {g + 1} {tuple(members)}: needs cylinder indices in 0..{x.size - 1}")
        centres[g] = x[idx].mean(), y[idx].mean()
    return centres


def _cross(o, a, b):
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _size(points) -> float:
    """Largest distance between two of ``points`` (m): the length that makes the collinearity test scale-free."""
    d = points[:, None, :] - points[None, :, :]
    return float(np.sqrt((d ** 2).sum(-1)).max()) if len(points) else 0.0


def hull_order(centres, tol: float = 1e-12):
    """Indices of the ``centres`` (G, 2) on their convex hull, counter-clockwise (x forward, y left, seen from
    above), starting from the rearmost-rightmost one; centres inside the hull or on one of its sides are left
    out, since they do not change the support polygon. Andrew's monotone chain, O(G log G)."""
    pts = np.asarray(centres, dtype=float).reshape(-1, 2)
    order = sorted(range(len(pts)), key=lambda i: (pts[i, 0], pts[i, 1]))
    eps = tol * _size(pts) ** 2  # a cross product this small is rounding: the three points are collinear

    def chain(indices):
        kept = []
        for i in indices:
            while len(kept) >= 2 and _cross(pts[kept[-2]], pts[kept[-1]], pts[i]) <= eps:
                kept.pop()
            kept.append(i)
        return kept

    lower, upper = chain(order), chain(order[::-1])
    return lower[:-1] + upper[:-1]


def _area(polygon) -> float:
    """Signed area (m^2) of a polygon (K, 2): positive when counter-clockwise (shoelace formula)."""
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def collinear(centres, tol: float = 1e-6) -> bool:
    """True when the ``centres`` (G, 2, m) span no area: the area of their convex hull is at most ``tol``
    times the square of their largest distance (fewer than three distinct points count as collinear). Such
    groups cannot hold the platform's two tilts (docs/model.md section 9)."""
    pts = np.asarray(centres, dtype=float).reshape(-1, 2)
    size = _size(pts)
    if len(pts) < 3 or size == 0.0:
        return True
    hull = pts[hull_order(pts)]
    return len(hull) < 3 or _area(hull) <= tol * size ** 2


def support_polygon(centres):
    """The support polygon: the convex hull of the group load centres (G, 2, m), as its (K, 2) vertices in m,
    counter-clockwise seen from above (K <= G: a centre inside the hull is not a vertex). Side k joins
    vertex k and vertex (k + 1) % K. ValueError for fewer than three centres or collinear ones.

    Its vertices are ``centres[hull_order(centres)]``, which says which group each vertex is.
    """
    pts = np.asarray(centres, dtype=float).reshape(-1, 2)
    if len(pts) < 3:
        raise ValueError(f"{len(pts)} groups: a support polygon needs at least three")
    if collinear(pts):
        raise ValueError("the group load centres are collinear: they span no support polygon")
    return pts[hull_order(pts)]


class Stability(NamedTuple):
    """Static stability of the CG over a support polygon, one entry per side (side k: vertex k to k + 1).

    distance_m: (K,) distance of the CG's plan position from the line of each side (the tipping axis), m,
        positive inside the polygon; angle_deg: (K,) the tilt atan(d / h) at which the CG's vertical passes
        over that side, degrees (negative when the CG is already outside);
    sides: (K, 2) the two groups (0-based, the ``vertex_groups`` given) each side joins;
    outward_xy: (K, 2) unit outward normal of each side: the direction the vehicle tips over it;
    azimuth_deg: (K,) that direction's angle from x forward towards y left (0 front, 90 left, +-180 rear);
    weakest: index of the side with the smallest angle; min_angle_deg, min_distance_m: its values;
    direction: a word for its tipping direction ("front", "front-left", "left", ...).
    """

    distance_m: np.ndarray
    angle_deg: np.ndarray
    sides: np.ndarray
    outward_xy: np.ndarray
    azimuth_deg: np.ndarray
    weakest: int
    min_angle_deg: float
    min_distance_m: float
    direction: str


_DIRECTIONS = ("front", "front-left", "left", "rear-left", "rear", "rear-right", "right", "front-right")


def direction_name(azimuth_deg: float) -> str:
    """The nearest of eight plan directions to ``azimuth_deg`` (degrees from x forward towards y left)."""
    return _DIRECTIONS[int(round(float(azimuth_deg) / 45.0)) % 8]


def stability_angles(polygon, cg_xy, cg_z_m: float, vertex_groups=None) -> Stability:
    """Distances and static stability angles of the CG over each side of a support polygon.

    polygon: (K, 2) vertices in m, counter-clockwise (as :func:`support_polygon` gives them); cg_xy: the CG's
    plan position (x, y) in m; cg_z_m: its height above the support plane (m, > 0); vertex_groups: (K,) the
    group each vertex is (``hull_order(centres)``), so that ``sides`` names groups; default 0..K-1 (vertices).

    For side k from P to Q with unit inward normal n (left of P -> Q), d = n . (cg - P) and the tilt about
    the side at which the CG's vertical reaches it is atan(d / h): the static tip-over angle of a rigid
    body on point supports. Returns a :class:`Stability`.
    """
    poly = np.asarray(polygon, dtype=float).reshape(-1, 2)
    if len(poly) < 3 or _area(poly) <= 0.0:
        raise ValueError("the support polygon needs three or more counter-clockwise vertices")
    if not cg_z_m > 0.0:
        raise ValueError(f"cg_z_m = {cg_z_m}: the CG height must be positive")
    cg = np.asarray(cg_xy, dtype=float).reshape(2)
    edge = np.roll(poly, -1, axis=0) - poly
    inward = np.stack([-edge[:, 1], edge[:, 0]], axis=1) / np.linalg.norm(edge, axis=1)[:, None]
    distance = ((cg - poly) * inward).sum(axis=1)
    angle = np.degrees(np.arctan2(distance, float(cg_z_m)))
    outward = -inward
    azimuth = np.degrees(np.arctan2(outward[:, 1], outward[:, 0]))
    names = np.arange(len(poly)) if vertex_groups is None else np.asarray(vertex_groups, dtype=int)
    sides = np.stack([names, np.roll(names, -1)], axis=1)
    k = int(np.argmin(angle))
    return Stability(distance, angle, sides, outward, azimuth, k, float(angle[k]), float(distance[k]),
                     direction_name(azimuth[k]))


def inner_polygon(polygon, offset_m: float):
    """The points of a counter-clockwise convex polygon at least ``offset_m`` inside every side: the polygon
    clipped by each side moved inwards (the region where a stability angle stays above atan(offset / h)),
    (K', 2) vertices, counter-clockwise; empty (0, 2) where no such point is."""
    poly = np.asarray(polygon, dtype=float).reshape(-1, 2)
    region = poly.copy()
    for k in range(len(poly)):
        a, edge = poly[k], poly[(k + 1) % len(poly)] - poly[k]
        inward = np.array([-edge[1], edge[0]]) / np.linalg.norm(edge)
        depth = (region - a) @ inward - offset_m  # >= 0: inside this side's offset half-plane
        out = []
        for i in range(len(region)):  # Sutherland-Hodgman against one half-plane
            j = (i + 1) % len(region)
            if depth[i] >= 0:
                out.append(region[i])
            if (depth[i] >= 0) != (depth[j] >= 0):
                out.append(region[i] + depth[i] / (depth[i] - depth[j]) * (region[j] - region[i]))
        region = np.asarray(out, dtype=float).reshape(-1, 2)
        if len(region) == 0:
            break
    return region


def layout_stability(axle_x_m, track_m: float, groups, cg_xy, cg_z_m: float) -> Stability:
    """:func:`stability_angles` of a layout (axle lines in m, groups of cylinder indices), its sides named by
    0-based group index."""
    centres = group_centres(axle_x_m, track_m, groups)
    order = hull_order(centres)
    return stability_angles(support_polygon(centres), cg_xy, cg_z_m, vertex_groups=order)

