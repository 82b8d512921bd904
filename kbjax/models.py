"""Predictive models with one interface: `lift`, `step`, `output`, `rollout`, `predict`.

- `KBM`: the identified Koopman bilinear model `z+ = A z + B u + sum_j u_j H_j z`, `y = C z`
  with `C = [I, 0]` (eq. 8).
- `LKBM`: the bilinear model linearized once at `(z_0, u_0)` (Bruder et al.):
  `z+ = A_hat z + B_hat u + c` with `A_hat = A + sum_j u0_j H_j`, `B_hat = B + [H_j z0]`,
  `c = -sum_j u0_j H_j z0` (eq. 15-16 with the estimate frozen at the first step).
- `NM`: the nominal nonlinear model (mu = kappa = 1), one RK4 step per sample.
- `LLNM`: the nominal model linearized at `(x_0, u_0)` and discretized exactly (zero-order
  hold, matrix exponential of the affine continuous-time linearization); `y = h(x)`.

Choice of `u_0`. LKBM linearizes at `u_0 = 0` by default, Bruder et al.'s form
`z+ = A z + (B + [H_j z_0]) u`: with inputs that change every step, the first input predicts
the later ones worse than 0 does (open-loop study, 1000 random sequences: e_x0y0 17.1e-4 m
at `u_0 = 0` against 33.7e-4 m at `u_0 = us[0]`); `LKBM(kbm, u0="first")` uses `us[0]`.
LLNM linearizes at `u_0 = us[0]`; for a system with a constant input matrix g (the
tractor-trailer) the result does not depend on `u_0`, since the dynamics are affine in u.

All methods work on one sample (`x: (n_x,)`, `z: (N,)`, `u: (m,)`); callers `vmap`.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from .simulate import rk4_step
from .validation import check_positive


class PredictionModel(eqx.Module):
    """Interface: `lift(x) -> z`, `step(z, u) -> z+`, `output(z) -> y`; `rollout`, `predict`."""

    def lift(self, x):
        raise NotImplementedError

    def step(self, z, u):
        raise NotImplementedError

    def output(self, z):
        raise NotImplementedError

    def rollout(self, z0, us):
        """Lifted states `(S+1, N)` from `z0: (N,)` under `us: (S, m)`, one `lax.scan`."""

        def body(z, u):
            z_next = self.step(z, u)
            return z_next, z_next

        _, zs = jax.lax.scan(body, z0, us)
        return jnp.concatenate([z0[None], zs])

    def predict(self, x0, us):
        """Predicted outputs `(S+1, n_y)` from the state `x0: (n_x,)` under `us: (S, m)`."""
        return jax.vmap(self.output)(self.rollout(self.lift(x0), us))


class KBM(PredictionModel):
    """Koopman bilinear model. `A: (N, N)`, `B: (N, m)`, `H: (m, N, N)`; `lifting` maps x to z."""

    A: jax.Array
    B: jax.Array
    H: jax.Array
    lifting: object = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    @property
    def n_y(self):
        return self.lifting.system.n_y

    def lift(self, x):
        return self.lifting.lift(x)

    def step(self, z, u):
        return self.A @ z + self.B @ u + jnp.einsum("j,jnk,k->n", u, self.H, z)

    def output(self, z):
        return z[: self.n_y]

    def linearize_at(self, z0, u0):
        """The LKBM of this model at `(z0, u0)`."""
        A_hat = self.A + jnp.einsum("j,jnk->nk", u0, self.H)
        B_hat = self.B + jnp.einsum("jnk,k->nj", self.H, z0)
        c = -jnp.einsum("j,jnk,k->n", u0, self.H, z0)
        return AffineModel(A_hat, B_hat, c, self)


class AffineModel(PredictionModel):
    """`z+ = A z + B u + c` with the lifting and output of `base` (a linearized model)."""

    A: jax.Array
    B: jax.Array
    c: jax.Array
    base: PredictionModel

    def lift(self, x):
        return self.base.lift(x)

    def step(self, z, u):
        return self.A @ z + self.B @ u + self.c

    def output(self, z):
        return self.base.output(z)


class LKBM(PredictionModel):
    """KBM linearized once at `(lift(x0), u0)` of each prediction; `u0` is `"zero"` (default)
    or `"first"` (the first input of the sequence)."""

    kbm: KBM
    u0: str = eqx.field(static=True, default="zero")

    def __check_init__(self):
        if self.u0 not in ("zero", "first"):
            raise ValueError(f"u0 must be 'zero' or 'first', got {self.u0!r}")

    def predict(self, x0, us):
        z0 = self.kbm.lift(x0)
        u0 = jnp.zeros_like(us[0]) if self.u0 == "zero" else us[0]
        model = self.kbm.linearize_at(z0, u0)
        return jax.vmap(model.output)(model.rollout(z0, us))  # `model.predict` would lift x0 again


class NM(PredictionModel):
    """Nominal nonlinear model: RK4 of `system` with parameters `params` (nominal if None)."""

    system: object = eqx.field(static=True)
    params: object
    dt: float = eqx.field(static=True)

    def __init__(self, system, dt, params=None):
        self.system = system
        # Arrays, not Python floats: `eqx.filter_jit` would make float leaves static, and every
        # parameter value would compile its own program.
        params = system.nominal_params() if params is None else params
        self.params = jax.tree.map(lambda p: jnp.asarray(p, jnp.float64), params)
        self.dt = check_positive("dt", dt)

    def lift(self, x):
        return x

    def step(self, z, u):
        return rk4_step(self.system, z, u, self.params, self.dt)

    def output(self, z):
        return self.system.output(z)


class LLNM(PredictionModel):
    """The nominal model linearized at `(x0, us[0])` and discretized exactly over `dt`."""

    nm: NM

    def predict(self, x0, us):
        system, params, dt = self.nm.system, self.nm.params, self.nm.dt
        u0 = us[0]
        F = lambda x, u: system.dynamics(x, u, params)  # noqa: E731
        Ac, Bc = jax.jacfwd(F, argnums=(0, 1))(x0, u0)
        n, m = Ac.shape[0], Bc.shape[1]
        # d/dt [x; u; 1] = [[Ac, Bc, F0 - Ac x0 - Bc u0]; 0; 0] [x; u; 1] with u held constant.
        M = jnp.zeros((n + m + 1, n + m + 1))
        M = M.at[:n, :n].set(Ac).at[:n, n : n + m].set(Bc)
        M = M.at[:n, -1].set(F(x0, u0) - Ac @ x0 - Bc @ u0)
        E = jsl.expm(M * dt)
        lin = AffineModel(E[:n, :n], E[:n, n : n + m], E[:n, -1], self.nm)
        return lin.predict(x0, us)
