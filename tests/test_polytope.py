"""Set operations against closed forms (boxes, scaled boxes, scalar mRPI sets)."""

import numpy as np
import pytest

from apc_codegen.design.invariance import maximal_admissible_set, rakovic_support, rpi_set
from apc_codegen.design.polytope import Polytope

I2 = np.vstack([np.eye(2), -np.eye(2)])


def box_extent(P):
    """(upper, lower) of a polytope's bounding box."""
    h = P.support(I2 if P.dim == 2 else np.vstack([np.eye(P.dim), -np.eye(P.dim)]))
    return h[:P.dim], -h[P.dim:]


def test_box_vertices_and_support():
    P = Polytope.box([-1, -2], [3, 4])
    assert P.n_facets == 4
    assert sorted(map(tuple, np.round(P.vertices, 12))) == [(-1, -2), (-1, 4), (3, -2), (3, 4)]
    np.testing.assert_allclose(P.support([[1, 1], [-1, 0]]), [7, 1])
    np.testing.assert_allclose(P.support_lp([[1, 1], [-1, 0]]), [7, 1])


def test_scaled_box():
    P = Polytope.box([-1, -2], [3, 4]).scaled(0.5)
    hi, lo = box_extent(P)
    np.testing.assert_allclose(hi, [1.5, 2])
    np.testing.assert_allclose(lo, [-0.5, -1])


def test_minkowski_sum_of_boxes_adds_bounds():
    S = Polytope.box([-1, -2], [3, 4]).minkowski_sum(Polytope.box([-0.5, 0], [0.5, 1]))
    hi, lo = box_extent(S)
    np.testing.assert_allclose(hi, [3.5, 5])
    np.testing.assert_allclose(lo, [-1.5, -2])
    assert S.n_facets == 4


def test_pontryagin_difference_of_boxes():
    D = Polytope.box([-5, -5], [4, 4]).pontryagin_difference(Polytope.box([-1, -0.5], [2, 0.5]))
    hi, lo = box_extent(D)
    np.testing.assert_allclose(hi, [2, 3.5])
    np.testing.assert_allclose(lo, [-4, -4.5])


def test_pontryagin_difference_through_a_map():
    # U ⊖ K S with K = 2 I and S the unit box is U shrunk by 2 on every side.
    D = Polytope.box([-6, -6], [8, 8]).pontryagin_difference(Polytope.box([-1, -1], [1, 1]),
                                                            2 * np.eye(2))
    hi, lo = box_extent(D)
    np.testing.assert_allclose(hi, [6, 6])
    np.testing.assert_allclose(lo, [-4, -4])


def test_linear_map_rotation_and_projection():
    P = Polytope.box([-1, -1], [1, 1])
    R = np.array([[0.0, -1.0], [1.0, 0.0]])
    np.testing.assert_allclose(P.linear_map(2 * R).support(I2), [2, 2, 2, 2])
    line = P.linear_map(np.array([[1.0, 1.0]]))  # 1-D image [-2, 2]
    np.testing.assert_allclose(line.support([[1.0], [-1.0]]), [2, 2])


def test_minimal_drops_redundant_rows():
    A = np.vstack([I2, [[1, 1]], [[1, 0]]])
    P = Polytope.from_halfspaces(A, [1, 1, 1, 1, 5, 2]).minimal()
    assert P.n_facets == 4


def test_from_vertices_hull_ignores_interior_points():
    rng = np.random.default_rng(1)
    V = np.vstack([[[-1, -1], [1, -1], [1, 1], [-1, 1]], rng.uniform(-0.9, 0.9, (200, 2))])
    P = Polytope.from_vertices(V)
    assert P.n_facets == 4
    np.testing.assert_allclose(P.support(I2), [1, 1, 1, 1], atol=1e-12)


def test_chebyshev_detects_empty_set():
    assert Polytope.box([-1, -1], [1, 1]).chebyshev()[1] == pytest.approx(1.0)
    empty = Polytope.box([-1, -1], [1, 1]).pontryagin_difference(Polytope.box([-2, 0], [2, 0.1]))
    assert empty.is_empty()


@pytest.mark.parametrize("a", [0.5, 0.9, -0.8, 0.9895])
def test_scalar_mrpi(a):
    # x+ = a x + w, |w| <= 1: the minimal RPI set is [-1/(1-|a|), 1/(1-|a|)].
    W = Polytope.box([-1], [1])
    r = rpi_set(np.array([[a]]), W)
    bound = 1 / (1 - abs(a))
    np.testing.assert_allclose(r.set.support([[1.0], [-1.0]]), [bound, bound], rtol=1e-6)
    assert r.margin >= -1e-9
    h, _ = rakovic_support(np.array([[a]]), W, np.array([[1.0]]), alpha=1e-4)
    assert h[0] == pytest.approx(bound, rel=2e-4)


def test_diagonal_mrpi_is_a_scaled_box():
    # A_L = 0.5 I with a box D_2 has D_L = 2 D_2 exactly (the paper example's D_L).
    W = Polytope.box([-0.05, -0.1], [0.05, 0.1])
    S = rpi_set(0.5 * np.eye(2), W).set
    hi, lo = box_extent(S)
    np.testing.assert_allclose(hi, [0.1, 0.2], rtol=1e-6)
    np.testing.assert_allclose(lo, [-0.1, -0.2], rtol=1e-6)


def test_rpi_set_is_invariant_for_a_rotation():
    th = 0.7
    A = 0.9 * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    r = rpi_set(A, Polytope.box([-1, -1], [1, 1]), facets=24)
    assert r.margin >= -1e-9
    assert 1.0 <= r.excess_over_rakovic < 1.10


def test_maximal_admissible_set_of_a_contraction_is_the_set():
    X = Polytope.box([-1, -1], [1, 1])
    O, k = maximal_admissible_set(0.5 * np.eye(2), X)
    assert k == 1 and O.n_facets == 4


def test_maximal_admissible_set_of_a_rotation_cuts_corners():
    # A 45-degree rotation keeps the unit disc but not the box: O_inf is the octagon.
    c = np.sqrt(0.5)
    O, _ = maximal_admissible_set(np.array([[c, -c], [c, c]]), Polytope.box([-1, -1], [1, 1]))
    assert O.n_facets == 8
    np.testing.assert_allclose(O.support([[c, c]]), [1.0], atol=1e-9)
