"""The abstract shape ``a = (mu_x, mu_y, theta, s2, s1)`` of a set of points (docs/method.md section 2).

``theta`` is the angle of the major axis (an axis, not a direction: defined
modulo pi, wrapped to (-pi/2, pi/2]); ``s1 >= s2`` are the variances along the
major and minor axes, with one normaliser 1/N everywhere.
"""

from __future__ import annotations

import math

import numpy as np

MU_X, MU_Y, THETA, S2, S1 = range(5)
SHAPE_NAMES = ("mu_x", "mu_y", "theta", "s2", "s1")


def stack_last(*cols) -> np.ndarray:
    """``np.stack(cols, axis=-1)`` for columns of one shape (or scalars, broadcast to the first's): the same
    values at a third of the cost, which matters on the 2- to 9-element arrays the controller works on."""
    out = np.empty(np.shape(cols[0]) + (len(cols),))
    for i, c in enumerate(cols):
        out[..., i] = c
    return out


def wrap_axis(angle: np.ndarray | float) -> np.ndarray:
    """Wrap an orientation of an axis into (-pi/2, pi/2]."""
    a = np.asarray(angle, dtype=float)
    w = np.mod(a + np.pi / 2, np.pi) - np.pi / 2
    return np.where(w == -np.pi / 2, np.pi / 2, w)


def wrap_axis_float(a: float) -> float:
    """:func:`wrap_axis` of one float, without numpy (the same operations, the same bits)."""
    w = (a + math.pi / 2) % math.pi - math.pi / 2
    return math.pi / 2 if w == -math.pi / 2 else w


def shape_error(target: np.ndarray, actual: np.ndarray) -> np.ndarray:
    """``target - actual`` with the orientation entry wrapped modulo pi."""
    e = np.asarray(target, dtype=float) - np.asarray(actual, dtype=float)
    e[..., THETA] = wrap_axis(e[..., THETA])
    return e


def rotation(theta: np.ndarray | float) -> np.ndarray:
    """``R(theta) = [e1 e2]``, shape (..., 2, 2)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], axis=-1), np.stack([s, c], axis=-1)], axis=-2)


def abstract_shape(q: np.ndarray) -> np.ndarray:
    """``Phi(q)`` for points ``q`` of shape (..., N, 2); returns (..., 5)."""
    q = np.asarray(q, dtype=float)
    mu = q.mean(axis=-2)
    d = q - mu[..., None, :]
    sxx = np.mean(d[..., 0] ** 2, axis=-1)
    syy = np.mean(d[..., 1] ** 2, axis=-1)
    sxy = np.mean(d[..., 0] * d[..., 1], axis=-1)
    theta = wrap_axis(0.5 * np.arctan2(2 * sxy, sxx - syy))
    c, s = np.cos(theta), np.sin(theta)
    # variances along e1 = (c, s) and e2 = (-s, c): closed forms of (1/N) sum p_x^2, p_y^2
    s1 = c * c * sxx + 2 * c * s * sxy + s * s * syy
    s2 = s * s * sxx - 2 * c * s * sxy + c * c * syy
    return stack_last(mu[..., 0], mu[..., 1], theta, s2, s1)


def coverage_constant(p: float) -> float:
    """``c_p = -2 ln(1 - p)``: the ellipse of semi-axes sqrt(c_p s) holds a fraction p of a Gaussian."""
    if not 0 < p < 1:
        raise ValueError(f"coverage p must be in (0, 1), got {p}")
    return -2.0 * np.log(1.0 - p)


def shape_curve(a: np.ndarray, p: float = 0.9, m: float = 2.0, n: float = 2.0, points: int = 181) -> np.ndarray:
    """Points of the superellipse ``|p_x/s_l|^m + |p_y/s_w|^n = 1`` of shape ``a``; (points, 2)."""
    if m < 2 or n < 2:
        raise ValueError("superellipse exponents m, n must be >= 2")
    cp = coverage_constant(p)
    sl = np.sqrt(cp * max(a[S1], 0.0))
    sw = np.sqrt(cp * max(a[S2], 0.0))
    t = np.linspace(0, 2 * np.pi, points)
    ct, st = np.cos(t), np.sin(t)
    px = sl * np.sign(ct) * np.abs(ct) ** (2.0 / m)
    py = sw * np.sign(st) * np.abs(st) ** (2.0 / n)
    R = rotation(a[THETA])
    return np.stack([px, py], axis=-1) @ R.T + np.array([a[MU_X], a[MU_Y]])
