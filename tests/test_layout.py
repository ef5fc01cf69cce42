"""Plan geometry of a layout (diffsusp.layout) against closed forms, and its plan view (diffsusp.layout_plots):
cylinder positions, group load centres, the support polygon, collinear groups, and the stability angles of a
triangle and a rectangle with the CG inside and outside."""

import math

import numpy as np
import pytest

from diffsusp.core import layout as L
from diffsusp.io import layout_plots as LP
from diffsusp.core.params import CORNERS

AXLES = np.array([2.5, -2.5])  # today's vehicle: wheelbase 5 m, track 2.4 m
TRACK = 2.4


def three_point(n_lines):
    """docs/model.md section 9's 3-point preset (m = N // 2): both sides of lines 1..m, left of m+1..N, right of
    m+1..N, as 0-based cylinder indices."""
    m = n_lines // 2
    return tuple(range(2 * m)), tuple(range(2 * m, 2 * n_lines, 2)), tuple(range(2 * m + 1, 2 * n_lines, 2))


def four_point(n_lines):
    """docs/model.md section 9's 4-point preset: left / right of lines 1..m, left / right of lines m+1..N."""
    m = n_lines // 2
    return (tuple(range(0, 2 * m, 2)), tuple(range(1, 2 * m, 2)), tuple(range(2 * m, 2 * n_lines, 2)),
            tuple(range(2 * m + 1, 2 * n_lines, 2)))


def labels(n_lines):
    return list(CORNERS) if n_lines == 2 else [f"{k + 1}{s}" for k in range(n_lines) for s in "LR"]


def test_cylinder_positions_go_line_by_line_left_first():
    x, y = L.cylinder_positions([3.0, 0.5, -2.0], 2.0)
    np.testing.assert_array_equal(x, [3.0, 3.0, 0.5, 0.5, -2.0, -2.0])
    np.testing.assert_array_equal(y, [1.0, -1.0, 1.0, -1.0, 1.0, -1.0])


def test_three_point_centres_of_todays_vehicle():
    centres = L.group_centres(AXLES, TRACK, three_point(2))
    np.testing.assert_allclose(centres, [[2.5, 0.0], [-2.5, 1.2], [-2.5, -1.2]])


def test_centres_of_six_lines_are_the_mean_of_their_cylinders():
    axles = np.array([5.0, 3.0, 1.0, -1.0, -3.0, -5.0])
    np.testing.assert_allclose(L.group_centres(axles, TRACK, three_point(6)), [[3.0, 0.0], [-3.0, 1.2], [-3.0, -1.2]])
    np.testing.assert_allclose(L.group_centres(axles, TRACK, four_point(6)),
                               [[3.0, 1.2], [3.0, -1.2], [-3.0, 1.2], [-3.0, -1.2]])


def test_a_bad_group_is_refused():
    with pytest.raises(ValueError, match="group 2"):
        L.group_centres(AXLES, TRACK, ((0, 1), (4,), (2, 3)))
    with pytest.raises(ValueError):
        L.group_centres(AXLES, TRACK, ((0, 1, 2, 3), ()))


def test_support_polygon_is_the_counter_clockwise_hull():
    centres = np.array([[1.0, 1.0], [-1.0, -1.0], [0.2, 0.1], [1.0, -1.0], [-1.0, 1.0], [0.0, 1.0]])
    order = L.hull_order(centres)
    poly = L.support_polygon(centres)
    np.testing.assert_array_equal(poly, centres[order])
    assert sorted(order) == [0, 1, 3, 4]  # the inner centre and the one on a side are no vertices
    x, y = poly[:, 0], poly[:, 1]
    assert 0.5 * np.sum(x * np.roll(y, -1) - y * np.roll(x, -1)) == pytest.approx(4.0)  # > 0: counter-clockwise
    # the same hull from any order of the centres
    shuffled = centres[[5, 2, 3, 0, 4, 1]]
    assert {tuple(p) for p in L.support_polygon(shuffled)} == {tuple(p) for p in poly}


def test_collinear_centres_are_detected():
    assert L.collinear([[2.5, 1.2], [0.0, 1.2], [-2.5, 1.2]])
    assert L.collinear([[1.0, 0.0], [2.0, 1.0], [3.0, 2.0 + 1e-9]])
    assert L.collinear([[0.0, 0.0], [1.0, 1.0]])  # fewer than three
    assert L.collinear([[1.0, 1.0]] * 3)  # all one point
    assert not L.collinear(L.group_centres(AXLES, TRACK, three_point(2)))
    # left and right of all lines: two centres on the centre line, no polygon
    sides = ((0, 2), (1, 3))
    assert L.collinear(L.group_centres(AXLES, TRACK, sides))
    with pytest.raises(ValueError, match="collinear"):
        L.support_polygon([[2.5, 1.2], [0.0, 1.2], [-2.5, 1.2]])
    with pytest.raises(ValueError, match="three"):
        L.support_polygon(L.group_centres(AXLES, TRACK, sides))


def test_three_point_stability_by_hand():
    """Triangle (2.5, 0), (-2.5, 1.2), (-2.5, -1.2), CG at the origin 1.5 m up: the rear side is 2.5 m away;
    each diagonal, along (5, +-1.2) from a rear corner, is |5 * 1.2 - 1.2 * 2.5| / sqrt(5^2 + 1.2^2) = 3 / 5.142
    m away. The weakest sides are the diagonals: the vehicle tips sideways over them."""
    st = L.layout_stability(AXLES, TRACK, three_point(2), (0.0, 0.0), 1.5)
    diagonal = 3.0 / math.hypot(5.0, 1.2)
    by_side = {frozenset(map(int, s)): (d, a) for s, d, a in zip(st.sides, st.distance_m, st.angle_deg)}
    assert by_side.keys() == {frozenset({0, 1}), frozenset({0, 2}), frozenset({1, 2})}
    assert by_side[frozenset({1, 2})][0] == pytest.approx(2.5)  # the rear side: between the two rear groups
    assert by_side[frozenset({1, 2})][1] == pytest.approx(math.degrees(math.atan(2.5 / 1.5)))
    for left_or_right in ({0, 1}, {0, 2}):
        d, a = by_side[frozenset(left_or_right)]
        assert d == pytest.approx(diagonal)
        assert a == pytest.approx(math.degrees(math.atan(diagonal / 1.5)))
    assert st.min_distance_m == pytest.approx(diagonal)
    assert st.min_angle_deg == pytest.approx(math.degrees(math.atan(diagonal / 1.5)))
    assert st.direction in ("left", "right")
    # the outward normal of the diagonal to the left group (1) points left and a little forward
    k = [i for i, s in enumerate(st.sides) if set(map(int, s)) == {0, 1}][0]
    np.testing.assert_allclose(st.outward_xy[k], np.array([1.2, 5.0]) / math.hypot(5.0, 1.2))
    assert L.direction_name(st.azimuth_deg[k]) == "left"


def test_four_point_rectangle_with_an_offset_cg():
    """Groups on the four corners of 5 m x 2.4 m; the CG at (0.5, 0.2) is 2.0 m from the front, 3.0 m from
    the rear, 1.0 m from the left and 1.4 m from the right side; it tips left first."""
    st = L.layout_stability(AXLES, TRACK, four_point(2), (0.5, 0.2), 2.0)
    by_side = {frozenset(map(int, s)): d for s, d in zip(st.sides, st.distance_m)}
    assert by_side == pytest.approx({frozenset({0, 1}): 2.0, frozenset({2, 3}): 3.0, frozenset({0, 2}): 1.0,
                                     frozenset({1, 3}): 1.4})
    np.testing.assert_allclose(st.angle_deg, np.degrees(np.arctan(st.distance_m / 2.0)))
    assert st.min_distance_m == pytest.approx(1.0)
    assert st.direction == "left"
    assert set(map(int, st.sides[st.weakest])) == {0, 2}
    np.testing.assert_allclose(st.outward_xy[st.weakest], [0.0, 1.0], atol=1e-15)


def test_a_cg_outside_gives_a_negative_distance_and_angle():
    poly = L.support_polygon(L.group_centres(AXLES, TRACK, four_point(2)))
    st = L.stability_angles(poly, (3.0, 0.0), 1.5)
    assert st.min_distance_m == pytest.approx(-0.5)
    assert st.min_angle_deg == pytest.approx(math.degrees(math.atan(-0.5 / 1.5)))
    assert st.direction == "front"
    assert (st.distance_m > 0).sum() == 3


def test_stability_needs_a_polygon_and_a_positive_height():
    poly = L.support_polygon(L.group_centres(AXLES, TRACK, three_point(2)))
    with pytest.raises(ValueError, match="height"):
        L.stability_angles(poly, (0.0, 0.0), 0.0)
    with pytest.raises(ValueError, match="counter-clockwise"):
        L.stability_angles(poly[::-1], (0.0, 0.0), 1.5)


@pytest.mark.parametrize("n_lines", [2, 6, 12])
@pytest.mark.parametrize("preset", [three_point, four_point])
def test_plan_view_draws(tmp_path, n_lines, preset):
    axles = np.linspace(0.75 * (n_lines - 1) + 1.0, -0.75 * (n_lines - 1) - 1.0, n_lines)
    fig = LP.plan_view(axles, TRACK, preset(n_lines), (0.3, 0.1), labels(n_lines), cg_z_m=1.5)
    path = tmp_path / f"plan_{n_lines}.png"
    fig.savefig(path, dpi=60)
    assert path.stat().st_size > 1000
    texts = {t.get_text() for t in fig.axes[0].texts}
    assert set(labels(n_lines)) <= texts
    assert sum(t.endswith(" m") and "°" in t for t in texts) == len(preset(n_lines))  # one note per side


def test_plan_view_without_a_polygon_or_height_and_with_the_cg_outside(tmp_path):
    fig = LP.plan_view(AXLES, TRACK, ((0, 2), (1, 3)), (0.0, 0.0), labels(2))
    fig.savefig(tmp_path / "plan.png", dpi=60)
    assert "no support polygon" in fig.axes[0].get_title(loc="left")
    with pytest.raises(ValueError, match="labels"):
        LP.plan_view(AXLES, TRACK, three_point(2), (0.0, 0.0), labels(2)[:3])
    fig = LP.plan_view(AXLES, TRACK, four_point(2), (3.0, 0.0), labels(2), cg_z_m=1.5)
    assert fig.axes[0].get_title(loc="left").endswith("CG OUTSIDE the support polygon: smallest stability angle "
                                                      "-18.4° towards the front (CG height 1.5 m)")


def test_the_inner_polygon_is_every_side_moved_inwards():
    """A 2 m square moved in by 0.25 m is the 1.5 m square; a triangle by more than its inradius is empty; each
    vertex of an inner polygon is at least the offset inside every side (at the limit angle)."""
    square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    inner = L.inner_polygon(square, 0.25)
    np.testing.assert_allclose(np.sort(np.abs(inner), axis=0), np.full((4, 2), 0.75), atol=1e-12)
    tri = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])  # inradius (3 + 4 - 5) / 2 = 1
    assert len(L.inner_polygon(tri, 1.01)) == 0
    inner = L.inner_polygon(tri, 0.5)
    for v in inner:
        assert L.stability_angles(tri, v, 1.0).min_distance_m == pytest.approx(0.5, abs=1e-12) or \
            L.stability_angles(tri, v, 1.0).min_distance_m > 0.5
