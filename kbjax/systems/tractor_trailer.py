"""The tractor-trailer of the paper, eq. (1)-(4) and Table I.

State `x = [x0, y0, theta0, theta1, tan(phi), v]`, input `u = [omega, a]` (rate of tan(phi),
acceleration), output `y = [x0, y0, theta0, theta1, tan(phi), v, x1, y1]` with the trailer
position from eq. (2). Unknown parameters: longitudinal slip `mu` and side slip `kappa`
(nominal `mu = kappa = 1`).
"""

import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .. import fastmath
from .base import ControlAffineSystem, LinearConstraints

__all__ = ["PAPER_Q", "PAPER_R", "TractorTrailer", "TractorTrailerParams"]

# The paper's tuning (section V-B) for the output [x0, y0, theta0, theta1, tan_phi, v, x1, y1]
# and the input [omega, a]: the tractor-trailer's `mpc_weights`.
PAPER_Q = (10.0, 10.0, 1.0, 1.0, 0.0, 0.0, 10.0, 10.0)
PAPER_R = (0.01, 1.0)


class TractorTrailerParams(eqx.Module):
    """Slip parameters: `mu` (longitudinal) and `kappa` (side); scalars or `(K,)` batches."""

    mu: float = 1.0
    kappa: float = 1.0


class TractorTrailer(ControlAffineSystem):
    """Tractor-trailer with slip, eq. (1); lengths in m, angles in rad, Table I defaults."""

    l0: float = 3.6
    lH: float = 1.0
    l1: float = 6.0
    phi_max: float = 0.6
    v_max: float = 1.0
    a_max: float = 2.0
    omega_max: float = 2.0
    jackknife_max: float = math.pi / 3
    position_range: float = 10.0  # initial positions of data sets: uniform in [-r, r]^2

    name: ClassVar[str] = "tractor_trailer"
    state_names: ClassVar[tuple[str, ...]] = ("x0", "y0", "theta0", "theta1", "tan_phi", "v")
    input_names: ClassVar[tuple[str, ...]] = ("omega", "a")
    output_names: ClassVar[tuple[str, ...]] = (
        "x0", "y0", "theta0", "theta1", "tan_phi", "v", "x1", "y1",
    )
    param_names: ClassVar[tuple[str, ...]] = ("mu", "kappa")

    def drift(self, x: ArrayLike, params: TractorTrailerParams) -> jax.Array:
        _, _, th0, th1, tan_phi, v = x
        mu, kappa = params.mu, params.kappa
        # tan(kappa phi) from the state tan(phi). For a concrete kappa = 1 (the nominal model,
        # as in the lifting) it is tan(phi) exactly: skipping tan(arctan(.)) keeps the nested
        # derivatives of the lifting exact and their compiled graphs small.
        nominal_kappa = isinstance(kappa, int | float) and kappa == 1.0
        tan_kphi = tan_phi if nominal_kappa else fastmath.tan(kappa * fastmath.arctan(tan_phi))
        sin0, cos0 = fastmath.sincos(th0)
        sin_d, cos_d = fastmath.sincos(th0 - th1)
        zero = jnp.zeros_like(v)
        mv = mu * v
        # Multiplications by reciprocals of the constant lengths: a division does not vectorize
        # as cheaply, and the RK4 evaluates these rows 4 times per step.
        inv_l0, inv_l1, ratio = 1.0 / self.l0, 1.0 / self.l1, self.lH / self.l0
        return jnp.stack([
            mv * cos0,
            mv * sin0,
            mv * tan_kphi * inv_l0,
            mv * (sin_d - tan_kphi * cos_d * ratio) * inv_l1,
            zero,
            zero,
        ])

    def input_matrix(self, x: ArrayLike, params: TractorTrailerParams) -> np.ndarray:
        g = np.zeros((6, 2))
        g[4, 0] = g[5, 1] = 1.0
        return g

    def output(self, x: ArrayLike) -> jax.Array:
        x0, y0, th0, th1 = x[0], x[1], x[2], x[3]
        sin0, cos0 = fastmath.sincos(th0)
        sin1, cos1 = fastmath.sincos(th1)
        x1 = x0 - self.lH * cos0 - self.l1 * cos1
        y1 = y0 - self.lH * sin0 - self.l1 * sin1
        return jnp.concatenate([x, jnp.stack([x1, y1])], axis=0)

    def make_params(self, mu: ArrayLike = 1.0, kappa: ArrayLike = 1.0) -> TractorTrailerParams:
        return TractorTrailerParams(mu=mu, kappa=kappa)

    def param_bounds(self) -> dict[str, tuple[float, float]]:
        return {"mu": (0.0, 2.0), "kappa": (0.0, 2.0)}

    def training_param_ranges(self) -> dict[str, tuple[float, float]]:
        return {"mu": (0.97, 0.99), "kappa": (0.94, 0.94)}

    def mpc_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """The paper's weights, `(PAPER_Q: (8,), PAPER_R: (2,))`."""
        return np.array(PAPER_Q), np.array(PAPER_R)

    @property
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        u_max = np.array([self.omega_max, self.a_max])
        return -u_max, u_max

    @property
    def output_constraints(self) -> LinearConstraints:
        tan_max, jk = math.tan(self.phi_max), self.jackknife_max
        G = np.zeros((3, 8))
        G[0, 4] = 1.0  # tan(phi)
        G[1, 5] = 1.0  # v
        G[2, 2], G[2, 3] = 1.0, -1.0  # jack-knife angle theta0 - theta1
        bound = np.array([tan_max, self.v_max, jk])
        return LinearConstraints(G, -bound, bound, ("tan_phi", "v", "jackknife"))

    def state_box(self) -> tuple[np.ndarray, np.ndarray]:
        r, tan_max = self.position_range, math.tan(self.phi_max)
        low = np.array([-r, -r, -math.pi, -math.pi - self.jackknife_max, -tan_max, -self.v_max])
        return low, -low

    def state_from_unit(self, r: ArrayLike) -> jax.Array:
        """Uniform position, heading, jack-knife angle, tan(phi) and speed inside Table I.

        theta0 ~ U[-pi, pi] and the jack-knife angle theta0 - theta1 ~ U[-jk_max, jk_max]
        independently, so theta1 = theta0 - (theta0 - theta1).
        """
        r_pos, tan_max, jk = self.position_range, math.tan(self.phi_max), self.jackknife_max
        low = jnp.array([-r_pos, -r_pos, -math.pi, -jk, -tan_max, -self.v_max])
        s = low - 2.0 * low * r
        return s.at[3].set(s[2] - s[3])
