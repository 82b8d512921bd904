"""Vectorizable float64 `sincos`, `arctan` and `tan` written in plain arithmetic.

XLA on CPU lowers `jnp.sin`, `jnp.cos`, `jnp.tan` and `jnp.arctan` to scalar libm calls that
do not vectorize (about 10-18 ns per element here), and they dominate the cost of the
tractor-trailer's RK4. These versions use Cody-Waite range reduction and the Cephes minimax
polynomials, so XLA fuses and vectorizes them with the surrounding arithmetic (about 3 ns for
sin and cos together). They agree with numpy to a couple of ulp (see `tests/test_fastmath.py`)
and differentiable with the exact derivative rules (custom JVPs: d sin = cos, d arctan =
1/(1+x^2), ...), so nested derivatives, as in the lifting, stay as small as with `jnp.sin`.
"""

import math

import jax
import jax.numpy as jnp
from jax.typing import ArrayLike

__all__ = ["sincos", "arctan", "sin", "cos", "tan"]

# Cephes sin.c coefficients (|r| <= pi/4).
_SIN = (
    1.58962301576546568060e-10, -2.50507477628578072866e-8, 2.75573136213857245213e-6,
    -1.98412698295895385996e-4, 8.33333333332211858878e-3, -1.66666666666666307295e-1,
)
_COS = (
    -1.13585365213876817300e-11, 2.08757008419747316778e-9, -2.75573141792967388112e-7,
    2.48015872888517045348e-5, -1.38888888888730564116e-3, 4.16666666666665929218e-2,
)
# pi/2 split into three parts whose products with the quadrant count are exact.
_PIO2 = (1.57079625129699707031e0, 7.54978941586159635335e-8, 5.39030285815811905290e-15)
# Cephes atan.c coefficients.
_ATAN_P = (
    -8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
    -1.228866684490136173410e2, -6.485021904942025371773e1,
)
_ATAN_Q = (
    2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
    4.853903996359136964868e2, 1.945506571482613964425e2,
)
_T3P8 = 2.41421356237309504880  # tan(3 pi / 8)
_MOREBITS = 6.123233995736765886130e-17  # pi/2 - float64(pi/2)


def _horner(z, coeffs, leading_one=False):
    acc = jnp.ones_like(z) if leading_one else coeffs[0]
    for c in coeffs if leading_one else coeffs[1:]:
        acc = acc * z + c
    return acc


@jax.custom_jvp
def sincos(x: ArrayLike) -> tuple[jax.Array, jax.Array]:
    """`(sin(x), cos(x))` of a float64 array, for |x| up to about 1e8."""
    x = jnp.asarray(x, jnp.float64)
    quadrant = jnp.round(x * (2.0 / math.pi))
    r = x - quadrant * _PIO2[0] - quadrant * _PIO2[1] - quadrant * _PIO2[2]
    z = r * r
    s = r + r * z * _horner(z, _SIN)
    c = 1.0 - 0.5 * z + z * z * _horner(z, _COS)
    q = quadrant.astype(jnp.int64) & 3
    sin = jnp.where(q == 0, s, jnp.where(q == 1, c, jnp.where(q == 2, -s, -c)))
    cos = jnp.where(q == 0, c, jnp.where(q == 1, -s, jnp.where(q == 2, -c, s)))
    return sin, cos


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * t, -s * t)


@jax.custom_jvp
def arctan(x: ArrayLike) -> jax.Array:
    """`arctan(x)` of a float64 array."""
    x = jnp.asarray(x, jnp.float64)
    # A sign that is never 0 (unlike jnp.sign), so the derivative at x = 0 is 1, not 0.
    sign = jnp.where(x < 0, -1.0, 1.0)
    a = sign * x
    big, mid = a > _T3P8, a > 0.66
    # One division for the three branches (-1/a, (a-1)/(a+1), a/1); its denominator is >= 1
    # everywhere, so no branch has infinite values or tangents.
    numerator = jnp.where(big, -1.0, jnp.where(mid, a - 1.0, a))
    denominator = jnp.where(big, a, jnp.where(mid, a + 1.0, 1.0))
    reduced = numerator / denominator
    offset = jnp.where(big, math.pi / 2 + _MOREBITS, jnp.where(mid, math.pi / 4 + 0.5 * _MOREBITS, 0.0))
    z = reduced * reduced
    t = reduced + reduced * z * _horner(z, _ATAN_P) / _horner(z, _ATAN_Q, leading_one=True)
    return sign * (offset + t)


@arctan.defjvp
def _arctan_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    return arctan(x), t / (1.0 + x * x)


def sin(x: ArrayLike) -> jax.Array:
    return sincos(x)[0]


def cos(x: ArrayLike) -> jax.Array:
    return sincos(x)[1]


@jax.custom_jvp
def tan(x: ArrayLike) -> jax.Array:
    """`tan(x)` as sin/cos; infinite where cos(x) is zero, like `jnp.tan`."""
    s, c = sincos(x)
    return s / c


@tan.defjvp
def _tan_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    y = tan(x)
    return y, t * (1.0 + y * y)
