"""`kbjax.fastmath` against numpy's libm (values, in ulp) and the exact derivatives."""

import math

import jax
import numpy as np
import pytest

from kbjax import fastmath

T3P8 = math.tan(3 * math.pi / 8)
# The points where the arctan reduction switches branch, with their float neighbours.
ATAN_SPECIAL = np.array(
    [0.0, -0.0, 1.0, -1.0, 5e-324, 1e-300, 1e-8, 1e300, -1e300, 1e15]
    + [s * np.nextafter(b, t) for b in (0.66, T3P8) for t in (0.0, 10.0) for s in (1, -1)]
    + [s * b for b in (0.66, T3P8) for s in (1, -1)]
)
TRIG_SPECIAL = np.array(
    [0.0, -0.0, 1.0, -1.0, 1e-300, 1e-8, math.pi / 4, 0.66, T3P8, 1e3, 1e5, -1e6, 12345678.9, 1e8]
)


def ulp_error(got, want):
    """Largest |got - want| in units of the last place of `want` (spacing of at least tiny)."""
    got, want = np.asarray(got), np.asarray(want)
    assert got.dtype == np.float64
    unit = np.spacing(np.maximum(np.abs(want), np.finfo(float).tiny))
    return float(np.max(np.abs(got - want) / unit))


def wide(rng, n=20_000):
    """Samples of every magnitude: uniform on several ranges plus log-uniform with both signs."""
    parts = [rng.uniform(-r, r, n) for r in (1.0, 10.0, 1e3, 1e6)]
    parts.append(rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(-12, 8, n))
    return np.concatenate(parts)


@pytest.fixture(scope="module")
def xs():
    return wide(np.random.default_rng(0))


def test_sincos_matches_numpy(xs):
    x = np.concatenate([xs, TRIG_SPECIAL])
    s, c = jax.jit(fastmath.sincos)(x)
    assert ulp_error(s, np.sin(x)) <= 3
    assert ulp_error(c, np.cos(x)) <= 3
    assert ulp_error(jax.jit(fastmath.sin)(x), np.sin(x)) <= 3
    assert ulp_error(jax.jit(fastmath.cos)(x), np.cos(x)) <= 3


def test_sincos_exact_at_zero():
    s, c = jax.jit(fastmath.sincos)(np.array([0.0, -0.0]))
    np.testing.assert_array_equal(s, [0.0, 0.0])
    np.testing.assert_array_equal(c, [1.0, 1.0])


def test_sincos_near_multiples_of_half_pi():
    # There sin or cos is ~1e-16 and the three-part pi/2 of the reduction leaves an absolute
    # error of about |x| 1e-31 (7 ulp of sin(float(pi)), more further out): 1e-14 of the
    # rounding error already in x, so harmless, but not "a few ulp" of the tiny result.
    k = np.unique(np.round(10.0 ** np.linspace(0, 7.8, 400)))
    x = np.concatenate([k, -k]) * (math.pi / 2)
    s, c = jax.jit(fastmath.sincos)(x)
    err = np.maximum(np.abs(s - np.sin(x)), np.abs(c - np.cos(x)))
    assert np.max(err / np.abs(x)) <= 1e-30


def test_tan_matches_numpy(xs):
    # Away from its zeros and poles (see above) tan is well conditioned.
    x = np.concatenate([xs, TRIG_SPECIAL])
    x = x[np.abs(np.sin(2 * x)) > 1e-6]
    assert ulp_error(jax.jit(fastmath.tan)(x), np.tan(x)) <= 4


def test_tan_near_pole_is_huge_not_nan():
    t = jax.jit(fastmath.tan)(np.array([math.pi / 2, -math.pi / 2]))
    np.testing.assert_allclose(t, np.tan([math.pi / 2, -math.pi / 2]), rtol=1e-6)


def test_arctan_matches_numpy(xs):
    x = np.concatenate([xs, ATAN_SPECIAL, 10.0 ** np.linspace(-5, 300, 500)])
    got = jax.jit(fastmath.arctan)(x)
    assert ulp_error(got, np.arctan(x)) <= 2
    at_inf = jax.jit(fastmath.arctan)(np.array([np.inf, -np.inf]))
    np.testing.assert_array_equal(at_inf, [math.pi / 2, -math.pi / 2])


def test_arctan_is_odd_and_continuous_at_branch_points():
    arctan = jax.jit(fastmath.arctan)
    x = ATAN_SPECIAL
    np.testing.assert_array_equal(arctan(-x), -np.asarray(arctan(x)))
    for b in (0.66, T3P8):
        around = np.array([np.nextafter(b, 0.0), b, np.nextafter(b, 10.0)])
        left, at, right = np.asarray(arctan(around))
        assert left <= at <= right
        assert right - left <= 4 * np.spacing(at)


@pytest.mark.parametrize(
    "f, df",
    [
        (fastmath.sin, np.cos),
        (fastmath.cos, lambda x: -np.sin(x)),
        (fastmath.tan, lambda x: 1.0 / np.cos(x) ** 2),
        (fastmath.arctan, lambda x: 1.0 / (1.0 + x * x)),
    ],
    ids=["sin", "cos", "tan", "arctan"],
)
def test_grad_matches_exact_derivative(f, df):
    rng = np.random.default_rng(1)
    x = np.concatenate([[0.0, -0.0, 1.0, -1.0, 0.5, -2.0], rng.uniform(-1.4, 1.4, 2000)])
    if f is fastmath.arctan:
        finite = ATAN_SPECIAL[np.abs(ATAN_SPECIAL) < 1e100]  # 1 + x^2 overflows beyond
        x = np.concatenate([x, finite, rng.uniform(-50, 50, 2000)])
    else:
        x = np.concatenate([x, rng.uniform(-100, 100, 2000)])
        x = x[np.abs(np.cos(x)) > 1e-3]
    got = jax.jit(jax.vmap(jax.grad(f)))(x)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, df(x), rtol=1e-13, atol=1e-15)


def test_grad_at_zero_is_exact():
    names = ("sin", "cos", "tan", "arctan")
    at0 = {name: float(jax.jit(jax.grad(getattr(fastmath, name)))(0.0)) for name in names}
    assert at0 == {"sin": 1.0, "cos": 0.0, "tan": 1.0, "arctan": 1.0}


def test_forward_and_reverse_mode_agree():
    x = np.array([-3.0, -0.7, 0.0, 0.66, 1.0, T3P8, 7.0])
    _, tangent = jax.jit(lambda x: jax.jvp(fastmath.arctan, (x,), (jax.numpy.ones_like(x),)))(x)
    np.testing.assert_allclose(tangent, jax.jit(jax.vmap(jax.grad(fastmath.arctan)))(x), rtol=1e-15)
