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

Checked predictions. `predict` called on arrays (not traced by `jit`/`vmap`) checks them like
`kbjax.openloop.predict_batch` does for a batch (`check_prediction_inputs`, `check_predictions`):
`x0` and `us` must be real, finite and of the model's sizes (`InvalidInputError` otherwise), an
initial state or an input outside an identified model's training domain (the state domain of
`kbjax.mpc.domain`, the input box its data set was drawn from) gives an `OutOfDomainWarning`,
and a prediction that is not finite is an `InvalidInputError`. Traced, `predict` is the bare
computation.
"""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from .errors import InvalidInputError
from .simulate import rk4_step
from .systems.base import LinearConstraints
from .validation import as_real_array, check_finite, check_positive, first_nonfinite


class PredictionModel(eqx.Module):
    """Interface: `lift(x) -> z`, `step(z, u) -> z+`, `output(z) -> y`; `rollout`, `predict`;
    `system` (the system it predicts) and `identified_model()`."""

    def identified_model(self):
        """The identified `KBM` the predictions rest on (its training domain applies), or None
        for a nominal model."""
        return None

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
        """Predicted outputs `(S+1, n_y)` from the state `x0: (n_x,)` under `us: (S, m)`, checked
        unless traced (module docstring)."""
        if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves((self, x0, us))):
            return self._predict(x0, us)
        x0, us = as_real_array("x0", x0), as_real_array("us", us)
        if x0.ndim != 1 or us.ndim != 2:
            raise InvalidInputError(f"x0 must be (n_x,) and us (S, m), got {x0.shape} and {us.shape}")
        x0, us = check_prediction_inputs(self, x0[None], us[None])
        y = self._predict(jnp.asarray(x0[0]), jnp.asarray(us[0]))
        check_predictions(np.asarray(y)[None])
        return y

    def _predict(self, x0, us):
        """`predict` without the checks (traceable)."""
        return jax.vmap(self.output)(self.rollout(self.lift(x0), us))


class KBM(PredictionModel):
    """Koopman bilinear model. `A: (N, N)`, `B: (N, m)`, `H: (m, N, N)`; `lifting` maps x to z."""

    A: jax.Array
    B: jax.Array
    H: jax.Array
    lifting: object = eqx.field(static=True)
    dt: float = eqx.field(static=True)

    @property
    def system(self):
        return self.lifting.system

    @property
    def n_y(self):
        return self.lifting.system.n_y

    def identified_model(self):
        return self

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

    @property
    def system(self):
        return self.base.system

    def identified_model(self):
        return self.base.identified_model()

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

    @property
    def system(self):
        return self.kbm.system

    def identified_model(self):
        return self.kbm

    def _predict(self, x0, us):
        z0 = self.kbm.lift(x0)
        u0 = jnp.zeros_like(us[0]) if self.u0 == "zero" else us[0]
        model = self.kbm.linearize_at(z0, u0)
        return jax.vmap(model.output)(model.rollout(z0, us))  # `model._predict` would lift x0 again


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

    @property
    def system(self):
        return self.nm.system

    def _predict(self, x0, us):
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
        return lin._predict(x0, us)


def check_prediction_inputs(model, x0, us):
    """`x0: (M, n_x)` and `us: (M, S, m)` as float64 arrays, checked for `model` (a
    `PredictionModel`; module docstring): `InvalidInputError` if they are not real, finite or
    of its sizes (M, S >= 1), an `OutOfDomainWarning` if an initial state or an input is
    outside the training domain of its identified model."""
    x0, us = as_real_array("x0", x0), as_real_array("us", us)
    if x0.ndim != 2 or us.ndim != 3 or us.shape[0] != x0.shape[0] or us.shape[1] < 1:
        raise InvalidInputError(f"x0 must be (M, n_x) and us (M, S >= 1, m), got {x0.shape} and {us.shape}")
    n_x, m = model.system.n_x, model.system.n_u
    if x0.shape[1] != n_x or us.shape[2] != m:
        raise InvalidInputError(f"x0 {x0.shape} and us {us.shape} do not fit the model (n_x = {n_x}, m = {m})")
    check_finite("x0", x0, ("trajectory", "component"))
    check_finite("us", us, ("trajectory", "step", "component"))
    kbm = model.identified_model()
    if kbm is not None:
        _warn_outside_training(type(model).__name__, kbm, x0, us)
    return x0, us


def _warn_outside_training(name, kbm, x0, us):
    """The `OutOfDomainWarning` of `check_prediction_inputs`, once per call: the first initial
    state of `x0: (M, n_x)` outside `kbm`'s state domain, or the first input of `us: (M, S, m)`
    outside its input box, by more than the controllers' `MARGIN` (`kbjax.mpc.domain`)."""
    from .mpc.domain import OutOfDomainWarning, outside_test, training_domain  # mpc imports models

    system = kbm.system
    u_min, u_max = (np.asarray(b, np.float64) for b in system.input_bounds)
    inputs = LinearConstraints(np.eye(system.n_u), u_min, u_max, tuple(system.input_names))
    # Inputs inside the box itself (the usual case) cannot be outside it by the margin: only
    # a batch with some outside the box is tested input by input.
    in_box = not (np.any(us < u_min) or np.any(us > u_max))
    for what, domain, samples in (("initial state", training_domain(kbm), x0),
                                  ("input", None if in_box else inputs, us.reshape(-1, system.n_u))):
        outside = outside_test(domain)
        i = next((i for i, x in enumerate(samples) if outside(x)), None)
        if i is None:
            continue
        g = domain.G @ samples[i]
        row = int(np.argmax(np.maximum(domain.lower - g, g - domain.upper)))
        steps = us.shape[1]
        where = f"trajectory {i}" if what == "initial state" else f"trajectory {i // steps}, step {i % steps}"
        warnings.warn(f"{name}.predict: the {what} of {where} is outside the model's training domain "
                      f"({domain.names[row]} = {g[row]:.4g}, trained on [{domain.lower[row]:.4g}, "
                      f"{domain.upper[row]:.4g}]); its predictions are extrapolated", OutOfDomainWarning,
                      stacklevel=4)
        return


def check_predictions(y):
    """Raise `InvalidInputError` if the predictions `y: (M, S+1, n_y)` hold NaN/inf, naming the
    first trajectory and step."""
    where = first_nonfinite(y)
    if where is not None:
        raise InvalidInputError(f"the prediction of trajectory {where[0]} is not finite from step {where[1]} on: "
                                "its initial state or inputs are too far from what the model can predict")
