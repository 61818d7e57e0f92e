"""The core checked against its definitions (docs/method.md sections 1-3), not against itself."""

import numpy as np
import pytest

from swarmshape.core.control import reference_velocity
from swarmshape.core.shape import S1, S2, THETA, abstract_shape, coverage_constant, shape_curve, wrap_axis
from swarmshape.core.vehicle import (
    VehicleParams,
    decoupling_inverse,
    decoupling_matrix,
    integrate,
    output,
    saturate,
    state_derivative,
)

RNG = np.random.default_rng(7)
VP = VehicleParams()


def elongated_swarm(n=9, s=(3.0, 1.2), theta=0.4, rng=RNG):
    p = rng.normal(size=(n, 2)) * np.array(s)
    c, sn = np.cos(theta), np.sin(theta)
    return p @ np.array([[c, sn], [-sn, c]]) + np.array([5.0, -2.0])


def numerical_jacobian(f, q, eps=1e-6):
    q = q.ravel()
    cols = []
    for k in range(len(q)):
        dq = np.zeros_like(q)
        dq[k] = eps
        d = f((q + dq).reshape(-1, 2)) - f((q - dq).reshape(-1, 2))
        d[THETA] = wrap_axis(d[THETA])
        cols.append(d / (2 * eps))
    return np.array(cols).T


@pytest.mark.parametrize("seed", range(5))
def test_local_law_is_the_pseudo_inverse_of_the_shape_jacobian(seed):
    rng = np.random.default_rng(seed)
    q = elongated_swarm(n=5 + seed, theta=rng.uniform(-1.5, 1.5), rng=rng)
    a = abstract_shape(q)
    J = numerical_jacobian(abstract_shape, q)
    w = rng.normal(size=5)
    stacked = reference_velocity(q, np.broadcast_to(a, (len(q), 5)), np.broadcast_to(w, (len(q), 5)),
                                 spread_floor=1e-9).ravel()
    np.testing.assert_allclose(stacked, np.linalg.pinv(J) @ w, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(J @ stacked, w, rtol=1e-5, atol=1e-6)


def test_gram_matrix_is_the_diagonal_spec_states():
    q = elongated_swarm(n=7)
    a = abstract_shape(q)
    J = numerical_jacobian(abstract_shape, q)
    n, s1, s2 = len(q), a[S1], a[S2]
    expected = np.diag([1 / n, 1 / n, (s1 + s2) / (n * (s1 - s2) ** 2), 4 * s2 / n, 4 * s1 / n])
    np.testing.assert_allclose(J @ J.T, expected, rtol=1e-5, atol=1e-8)


def test_decoupling_matrix_is_the_derivative_of_the_output():
    for _ in range(20):
        x = np.array([RNG.normal(), RNG.normal(), RNG.uniform(-np.pi, np.pi), RNG.uniform(-1.2, 1.2)])
        eps = 1e-6
        Jh = np.array([(output(x + eps * e, VP) - output(x - eps * e, VP)) / (2 * eps) for e in np.eye(4)]).T
        g = np.array([state_derivative(x, np.array(u), VP) for u in ([1.0, 0.0], [0.0, 1.0])]).T
        np.testing.assert_allclose(decoupling_matrix(x, VP), Jh @ g, atol=1e-7)
        np.testing.assert_allclose(np.linalg.det(decoupling_matrix(x, VP)), VP.lookahead / np.cos(x[3]), rtol=1e-9)
        np.testing.assert_allclose(decoupling_inverse(x, VP) @ decoupling_matrix(x, VP), np.eye(2), atol=1e-9)


def test_tracking_law_makes_the_output_move_as_asked():
    x = np.array([0.0, 0.0, 0.3, 0.2])
    qdot_wanted = np.array([0.7, -0.4])
    u = decoupling_inverse(x, VP) @ qdot_wanted
    dt = 1e-5
    qdot = (output(integrate(x, u, dt, VP), VP) - output(x, VP)) / dt
    np.testing.assert_allclose(qdot, qdot_wanted, rtol=1e-3, atol=1e-4)


def test_saturation_respects_every_limit_and_reports_it():
    x = np.array([[0, 0, 0, 1.19], [0, 0, 0, 0.0]])
    u = np.array([[10.0, 50.0], [1.0, 0.1]])
    out, flag = saturate(u, x, 0.02, VP)
    assert abs(out[0, 0]) <= VP.max_speed and abs(out[0, 1]) <= VP.max_steering_rate
    assert x[0, 3] + out[0, 1] * 0.02 <= VP.max_steering + 1e-12
    assert flag.tolist() == [True, False]
    np.testing.assert_array_equal(out[1], u[1])


def test_shape_is_equivariant_under_translation_rotation_and_permutation():
    q = elongated_swarm(n=11)
    a = abstract_shape(q)
    shifted = abstract_shape(q + np.array([3.0, -7.0]))
    np.testing.assert_allclose(shifted[[2, 3, 4]], a[[2, 3, 4]], atol=1e-12)
    np.testing.assert_allclose(shifted[:2], a[:2] + [3.0, -7.0], atol=1e-12)
    for phi in (0.3, 1.4, 2.9, -2.2):
        R = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
        r = abstract_shape(q @ R.T)
        np.testing.assert_allclose(r[:2], R @ a[:2], atol=1e-10)
        assert abs(wrap_axis(r[THETA] - a[THETA] - phi)) < 1e-10
        np.testing.assert_allclose(r[3:], a[3:], rtol=1e-10)
    np.testing.assert_allclose(abstract_shape(RNG.permutation(q)), a, atol=1e-12)


def test_shape_conventions_major_axis_and_one_over_n():
    q = np.array([[-2.0, 0.0], [2.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    a = abstract_shape(q)
    assert a[THETA] == pytest.approx(0.0)
    assert a[S1] == pytest.approx(8.0 / 4) and a[S2] == pytest.approx(2.0 / 4)
    assert abstract_shape(q[:, ::-1])[THETA] == pytest.approx(np.pi / 2)  # major axis along y
    assert wrap_axis(-np.pi / 2) == pytest.approx(np.pi / 2)


def test_shape_curve_matches_the_paper_circle():
    grid = np.array([[x, y] for x in (0, 2, 4) for y in (0, 2, 4)], dtype=float)
    a = abstract_shape(grid)
    assert a[S1] == pytest.approx(8 / 3) and a[S2] == pytest.approx(8 / 3)  # 1/N: (3 * (4 + 0 + 4)) / 9
    r = np.sqrt(coverage_constant(0.9) * a[S1])
    # 3.504 m. The paper quotes 3.6091 m, which no normaliser gives at p = 0.9 (1/(N-1): 3.717 m);
    # it needs c_p s = 13.03, i.e. p = 0.913 with s = 8/3. README "Errata" records this.
    assert r == pytest.approx(3.5043, abs=1e-3)
    pts = shape_curve(a, p=0.9)
    np.testing.assert_allclose(np.linalg.norm(pts - a[:2], axis=1), r, rtol=1e-9)
    box = shape_curve(np.array([0, 0, 0, 1.0, 1.0]), m=8, n=8)
    assert np.max(np.abs(box)) == pytest.approx(np.sqrt(coverage_constant(0.9)), rel=1e-6)
