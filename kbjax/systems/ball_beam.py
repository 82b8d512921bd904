"""A ball and beam: a ball rolling on a beam that a motor at its centre tilts.

A ball of mass `M`, radius `R` and inertia `J_b` rolls without slipping on a beam of inertia `J`
about its pivot; `r` is the ball's position along the beam from the pivot and `theta` the beam's
angle from the horizontal (positive `theta` lifts the positive end, so the ball rolls back),
`tau` the motor's torque on the beam. The model is that of Hauser, Sastry & Kokotovic,
"Nonlinear control via approximate input-output linearization: the ball and beam example"
(IEEE TAC 37(3), 1992), whose Lagrangian counts the ball's spin as `J_b (rdot / R)^2 / 2` plus
`J_b thetadot^2 / 2` (the cross term `J_b rdot thetadot / R` of the spin `rdot / R + thetadot`
left out, as there: it would put `theta''` into the ball's equation),

    L = (M + J_b / R^2) rdot^2 / 2 + (M r^2 + J + J_b) thetadot^2 / 2 - M G r sin(theta),

the Lagrange equations (generalized force `tau` on `theta`) are

    (J_b / R^2 + M) r''           = M r thetadot^2 - M G sin(theta),
    (M r^2 + J + J_b) theta''     = tau - 2 M r rdot thetadot - M G r cos(theta),

with Hauser's parameters `M = 0.05 kg`, `R = 0.01 m`, `J = 0.02 kg m^2` and `G = 9.81 m/s^2`.
The ball is solid: `J_b = 2/5 M R^2` (`2e-6 kg m^2` at Hauser's mass) follows its mass, so
`r'' = 5/7 (r thetadot^2 - G sin(theta))` does not depend on `M`, and holding the ball at rest
at `r` takes the torque `tau = M G r` at `theta = 0`, which does. State
`x = [r, theta, rdot, thetadot]` (m, rad, m/s, rad/s), input `u = [tau]` (N m), output `y = x`.
Unknown parameters: the ball's mass `ball_mass` (kg) and the beam's inertia `beam_inertia`
(kg m^2); the training plants' balls are 5-15 % heavier and their beams 5-15 % more inert.
The beam's length and the torque bound are our choice: 1 m, `|r| <= 0.5 m`, and
`|tau| <= 0.5 N m`, twice the torque that holds a ball at its end.
"""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from .base import ControlAffineSystem, LinearConstraints

__all__ = ["BallBeam", "BallBeamParams"]


class BallBeamParams(eqx.Module):
    """`ball_mass` (kg) and `beam_inertia` (kg m^2); scalars or `(K,)` batches."""

    ball_mass: float = 0.05
    beam_inertia: float = 0.02


class BallBeam(ControlAffineSystem):
    """Ball and beam with a torque on the beam (module docstring); SI units."""

    ball_radius: float = 0.01
    gravity: float = 9.81
    torque_max: float = 0.5
    track_half_length: float = 0.5  # output constraint |r| <= this; data sets: r ~ U[-it, it]
    theta_range: float = 0.2  # data sets: theta ~ U[-r, r]
    velocity_max: float = 0.3  # data sets: rdot, thetadot ~ U[-v, v]

    name: ClassVar[str] = "ball_beam"
    state_names: ClassVar[tuple[str, ...]] = ("r", "theta", "rdot", "thetadot")
    input_names: ClassVar[tuple[str, ...]] = ("tau",)
    output_names: ClassVar[tuple[str, ...]] = ("r", "theta", "rdot", "thetadot")
    param_names: ClassVar[tuple[str, ...]] = ("ball_mass", "beam_inertia")

    def ball_inertia(self, params: BallBeamParams) -> ArrayLike:
        """`J_b = 2/5 M R^2` (kg m^2) of the solid ball."""
        return 0.4 * params.ball_mass * self.ball_radius**2

    def _inv_beam_inertia(self, r, params):
        """`1 / (M r^2 + J + J_b)`: the beam's and ball's inertia about the pivot."""
        return 1.0 / (params.ball_mass * r**2 + params.beam_inertia + self.ball_inertia(params))

    def drift(self, x: ArrayLike, params: BallBeamParams) -> jax.Array:
        r, theta, rdot, thetadot = x[0], x[1], x[2], x[3]
        mass, gravity = params.ball_mass, self.gravity
        rolling_mass = mass + self.ball_inertia(params) / self.ball_radius**2
        return jnp.stack([
            rdot,
            thetadot,
            mass * (r * thetadot**2 - gravity * jnp.sin(theta)) / rolling_mass,
            -mass * r * (2.0 * rdot * thetadot + gravity * jnp.cos(theta)) * self._inv_beam_inertia(r, params),
        ])

    def input_matrix(self, x: ArrayLike, params: BallBeamParams) -> jax.Array:
        inv_inertia = self._inv_beam_inertia(x[0], params)
        zero = jnp.zeros_like(inv_inertia)
        return jnp.stack([zero, zero, zero, inv_inertia])[:, None]

    def make_params(self, ball_mass: ArrayLike = 0.05, beam_inertia: ArrayLike = 0.02) -> BallBeamParams:
        return BallBeamParams(ball_mass=ball_mass, beam_inertia=beam_inertia)

    def param_bounds(self) -> dict[str, tuple[float, float]]:
        return {"ball_mass": (0.0, 100.0), "beam_inertia": (0.0, 100.0)}

    def training_param_ranges(self) -> dict[str, tuple[float, float]]:
        return {"ball_mass": (0.0525, 0.0575), "beam_inertia": (0.021, 0.023)}

    def mpc_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """The weights of its study (`kbjax.studies.systems`, whose module docstring says why),
        `(Q: (4,), R: (1,))`."""
        return np.array((10.0, 1.0, 1.0, 0.1)), np.array((1e-3,))

    @property
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array([-self.torque_max]), np.array([self.torque_max])

    @property
    def output_constraints(self) -> LinearConstraints:
        G = np.array([[1.0, 0.0, 0.0, 0.0]])
        bound = np.array([self.track_half_length])
        return LinearConstraints(G, -bound, bound, ("r",))

    def state_box(self) -> tuple[np.ndarray, np.ndarray]:
        v = self.velocity_max
        high = np.array([self.track_half_length, self.theta_range, v, v])
        return -high, high
