"""Predictive models, declared by two abstract interfaces.

- `AbstractPredictionModel`: predicts outputs from a state and an input sequence (`predict`);
  LKBM and LLNM are only this (their linearization point depends on the whole prediction).
- `AbstractLiftedModel`: lifted, stepped and read out (`lift`, `step`, `output`, `rollout`), the
  kind a controller iterates on; KBM, NM and AffineModel. What the controllers do differently by
  model (a closed-form linearization, float32 arithmetic, a cheaper product per stage) is a
  method of the model, with a generic default here.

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
the later ones worse than 0 does (the open-loop study measures both); `LKBM(kbm, u0="first")`
uses `us[0]`.
LLNM linearizes at `u_0 = us[0]`; for a system with a constant input matrix g (the
tractor-trailer) the result does not depend on `u_0`, since the dynamics are affine in u.

All methods work on one sample (`x: (n_x,)`, `z: (N,)`, `u: (m,)`); callers `vmap`.

Checked predictions. `predict` called on arrays (not traced by `jit`/`vmap`) checks them like
`kbjax.openloop.predict_batch` does for a batch (`check_prediction_inputs`, `check_predictions`):
`x0` and `us` must be real, finite and of the model's sizes (`InvalidInputError` otherwise), an
initial state or an input outside an identified model's training domain (`kbjax.mpc.domain`:
the ranges its identification data spanned, `KBM.data_domain`, or when those are unknown the
state domain and input box its system declares) gives an `OutOfDomainWarning`,
and a prediction that is not finite is an `InvalidInputError`. Traced, `predict` is the bare
computation.
"""

import abc
import dataclasses
import warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax.typing import ArrayLike

from .errors import InvalidInputError
from .simulate import rk4_step
from .systems.base import ControlAffineSystem, LinearConstraints
from .validation import as_real_array, check_finite, check_positive, first_nonfinite

__all__ = ["AbstractPredictionModel", "AbstractLiftedModel", "DataDomain", "KBM", "AffineModel", "LKBM", "NM", "LLNM",
           "step_jacobians", "check_prediction_inputs", "check_predictions"]


class AbstractPredictionModel(eqx.Module):
    """A model that predicts: `predict(x0: (n_x,), us: (S, m)) -> (S+1, n_y)`.

    **Subclasses provide:** `system` (the `ControlAffineSystem` it predicts) and
    `predict_unchecked(x0, us)` (the traceable computation). `identified_model()` is the
    identified `KBM` the predictions rest on (None for a nominal model); `supports_float32`
    whether a controller may run its arithmetic in float32 (`kbjax.mpc.precision`).
    """

    system: eqx.AbstractVar[object]

    @abc.abstractmethod
    def predict_unchecked(self, x0: jax.Array, us: jax.Array) -> jax.Array:
        """`predict` without the checks (traceable): outputs `(S+1, n_y)`."""

    def identified_model(self) -> "KBM | None":
        """The identified `KBM` the predictions rest on (its training domain applies), or None
        for a nominal model."""
        return None

    @property
    def supports_float32(self) -> bool:
        return False

    def predict(self, x0: jax.Array, us: jax.Array) -> jax.Array:
        """Predicted outputs `(S+1, n_y)` from the state `x0: (n_x,)` under `us: (S, m)`, checked
        unless traced (module docstring)."""
        if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves((self, x0, us))):
            return self.predict_unchecked(x0, us)
        x0, us = as_real_array("x0", x0), as_real_array("us", us)
        if x0.ndim != 1 or us.ndim != 2:
            raise InvalidInputError(f"x0 must be (n_x,) and us (S, m), got {x0.shape} and {us.shape}")
        x0, us = check_prediction_inputs(self, x0[None], us[None])
        y = self.predict_unchecked(jnp.asarray(x0[0]), jnp.asarray(us[0]))
        check_predictions(np.asarray(y)[None])
        return y


def step_jacobians(model: "AbstractLiftedModel", z: jax.Array,
                   u: jax.Array) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
    """`((df/dz: (N, N), df/du: (N, m)), f: (N,))`: the Jacobians of `model.step` at one
    `(z: (N,), u: (m,))` by `jax.jacfwd`, and the step itself from the same pass."""
    return jax.jacfwd(lambda z, u: _twice(model.step(z, u)), argnums=(0, 1), has_aux=True)(z, u)


def _twice(y):
    return y, y


class AbstractLiftedModel(AbstractPredictionModel):
    """A model with a lifted state: `lift(x: (n_x,)) -> z: (N,)`, `step(z, u: (m,)) -> z+`,
    `output(z) -> y: (n_y,)`; `rollout` and `predict` follow from them.

    The methods a controller calls along an estimate `z_hat: (N_p+1, N)`, `u_hat: (N_p, m)`
    (`kbjax.mpc.linearize`) have generic defaults (`jax.jacfwd`) that a model with
    structure overrides: `linearize_dynamics`, `linearize_output`, `stage_product`.
    """

    @abc.abstractmethod
    def lift(self, x: jax.Array) -> jax.Array:
        """The lifted state `z: (N,)` of `x: (n_x,)`."""

    @abc.abstractmethod
    def step(self, z: jax.Array, u: jax.Array) -> jax.Array:
        """The lifted state after one sample from `z: (N,)` under `u: (m,)`."""

    @abc.abstractmethod
    def output(self, z: jax.Array) -> jax.Array:
        """The output `y: (n_y,)` of `z: (N,)`."""

    def rollout(self, z0: jax.Array, us: jax.Array) -> jax.Array:
        """Lifted states `(S+1, N)` from `z0: (N,)` under `us: (S, m)`, one `lax.scan`."""

        def body(z, u):
            z_next = self.step(z, u)
            return z_next, z_next

        _, zs = jax.lax.scan(body, z0, us)
        return jnp.concatenate([z0[None], zs])

    def predict_unchecked(self, x0: jax.Array, us: jax.Array) -> jax.Array:
        return jax.vmap(self.output)(self.rollout(self.lift(x0), us))

    def linearize_dynamics(self, z_hat: jax.Array, u_hat: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """The stage Jacobians and defects along the estimate: `(A: (N_p, N, N), B: (N_p, N, m),
        c: (N_p, N))` with `c_k = step(z_hat_k, u_hat_k) - z_hat_{k+1}` (eq. 15)."""
        (A, B), f = jax.vmap(lambda z, u: step_jacobians(self, z, u))(z_hat[:-1], u_hat)
        return A, B, f - z_hat[1:]

    def linearize_output(self, z_hat: jax.Array) -> tuple[jax.Array, jax.Array, bool]:
        """`(C, y_hat: (N_p+1, n_y), leading_output)`: the output Jacobians `C: (N_p+1, n_y, N)`
        at the estimate (or `(n_y, N)` for a linear output map), its outputs, and whether
        `C = [I, 0]` (the output is the first `n_y` lifted coordinates)."""
        C, y_hat = jax.vmap(jax.jacfwd(lambda z: _twice(self.output(z)), has_aux=True))(z_hat)
        return C, y_hat, False

    def stage_product(self, lin: Any, u_hat: jax.Array) -> Callable[[int, jax.Array], jax.Array]:
        """`f(k, M) = A_k M` for the stage `k` of the linearization `lin` (`kbjax.mpc.linearize.
        Linearization`) along `u_hat: (N_p, m)` and `M: (N, w)`."""
        return lambda k, M: lin.A[k] @ M


@dataclasses.dataclass(frozen=True)
class DataDomain:
    """What the data a `KBM` was identified from spanned: `lower <= G @ x <= upper` over the
    states of its used pairs, on the rows `G: (n_d, n_x)` (named `names`) of the domain its system
    declares (`kbjax.mpc.domain`: a symmetry of the lifting stays unbounded), and
    `u_lower <= u <= u_upper` (`(m,)`) over their inputs. Tuples of floats, so that a `KBM`
    holding one stays hashable; `to_json` / `from_json` for a checkpoint."""

    G: tuple[tuple[float, ...], ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    names: tuple[str, ...]
    u_lower: tuple[float, ...]
    u_upper: tuple[float, ...]

    def states(self) -> LinearConstraints | None:
        """The state rows as `LinearConstraints` (`None` if there are none)."""
        if not self.G:
            return None
        return LinearConstraints(np.array(self.G), np.array(self.lower), np.array(self.upper), self.names)

    def inputs(self, names: tuple[str, ...]) -> LinearConstraints:
        """The input ranges as `LinearConstraints` on `u`, rows named `names`."""
        m = len(self.u_lower)
        return LinearConstraints(np.eye(m), np.array(self.u_lower), np.array(self.u_upper), tuple(names))

    def to_json(self) -> dict[str, Any]:
        return {k: [list(r) for r in v] if k == "G" else list(v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_json(cls, record: Any, n_x: int, m: int) -> "DataDomain":
        """The `DataDomain` of `to_json`'s `record`, checked to have `n_x` state columns and `m`
        inputs; `InvalidInputError` otherwise."""
        try:
            G = tuple(tuple(float(v) for v in row) for row in record["G"])
            fields = {k: tuple(float(v) for v in record[k]) for k in ("lower", "upper", "u_lower", "u_upper")}
            names = tuple(str(n) for n in record["names"])
        except (KeyError, TypeError, ValueError) as err:
            raise InvalidInputError(f"data domain {record!r:.200} is not a record of DataDomain ({err})") from None
        n_d = len(G)
        if not (all(len(r) == n_x for r in G) and len(names) == n_d and len(fields["lower"]) == n_d
                and len(fields["upper"]) == n_d and len(fields["u_lower"]) == m and len(fields["u_upper"]) == m):
            raise InvalidInputError(f"data domain {record!r:.200} does not have {n_x} state columns and {m} inputs")
        return cls(G, fields["lower"], fields["upper"], names, fields["u_lower"], fields["u_upper"])


class KBM(AbstractLiftedModel):
    """Koopman bilinear model. `A: (N, N)`, `B: (N, m)`, `H: (m, N, N)`; `lifting` maps x to z.
    `data_domain`: what its identification data spanned (`DataDomain`; `None` if unknown, then
    the domain its system declares stands in: `kbjax.mpc.domain.training_domain`)."""

    A: jax.Array
    B: jax.Array
    H: jax.Array
    lifting: object = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    data_domain: DataDomain | None = eqx.field(static=True, default=None)

    @property
    def system(self) -> ControlAffineSystem:
        return self.lifting.system

    @property
    def n_y(self) -> int:
        return self.lifting.system.n_y

    def identified_model(self) -> "KBM":
        return self

    @property
    def supports_float32(self) -> bool:
        return True

    def lift(self, x: jax.Array) -> jax.Array:
        return self.lifting.lift(x)

    def step(self, z: jax.Array, u: jax.Array) -> jax.Array:
        return self.A @ z + self.B @ u + jnp.einsum("j,jnk,k->n", u, self.H, z)

    def output(self, z: jax.Array) -> jax.Array:
        return z[: self.n_y]

    def linearize_dynamics(self, z_hat: jax.Array, u_hat: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Eq. (16) for every stage at once: `jacfwd` would push N basis tangents through `A @ z`
        (N^3 work per stage). `A_k` is a multiply-add over the few inputs (one fused loop, not a
        product with an inner dimension of m)."""
        m = u_hat.shape[1]
        z = z_hat[:-1]
        A = self.A + sum(u_hat[:, j, None, None] * self.H[j] for j in range(m))
        Hz = jnp.einsum("jnk,tk->tnj", self.H, z)  # [H_1 z_k, ..., H_m z_k]
        c = (jnp.einsum("nk,tk->tn", self.A, z) + u_hat @ self.B.T + jnp.einsum("tj,tnj->tn", u_hat, Hz)
             - z_hat[1:])
        return A, self.B + Hz, c

    def linearize_output(self, z_hat: jax.Array) -> tuple[jax.Array, jax.Array, bool]:
        return jnp.eye(self.n_y, z_hat.shape[1]), z_hat[:, : self.n_y], True

    def stage_product(self, lin: Any, u_hat: jax.Array) -> Callable[[int, jax.Array], jax.Array]:
        """`A_k M = A M + sum_j u_hat[k, j] H_j M` without forming `A_k`: one product with the
        stacked `[A; H_1; ..; H_m]`, the same for every sample of a batch (under `vmap`, one
        product for the whole batch), and `m` scalings (not an `einsum` over `j`: its batched
        contraction of length `m` is slow)."""
        G = jnp.concatenate([self.A[None], self.H])
        m = self.H.shape[0]

        def product(k, M):
            GM = jnp.einsum("jnk,kw->jnw", G, M)
            return GM[0] + sum(u_hat[k, j] * GM[1 + j] for j in range(m))

        return product

    def linearize_at(self, z0: jax.Array, u0: jax.Array) -> "AffineModel":
        """The LKBM of this model at `(z0, u0)`."""
        A_hat = self.A + jnp.einsum("j,jnk->nk", u0, self.H)
        B_hat = self.B + jnp.einsum("jnk,k->nj", self.H, z0)
        c = -jnp.einsum("j,jnk,k->n", u0, self.H, z0)
        return AffineModel(A_hat, B_hat, c, self)


class AffineModel(AbstractLiftedModel):
    """`z+ = A z + B u + c` with the lifting and output of `base` (a linearized model)."""

    A: jax.Array
    B: jax.Array
    c: jax.Array
    base: AbstractLiftedModel

    @property
    def system(self) -> ControlAffineSystem:
        return self.base.system

    def identified_model(self) -> "KBM | None":
        return self.base.identified_model()

    def lift(self, x: jax.Array) -> jax.Array:
        return self.base.lift(x)

    def step(self, z: jax.Array, u: jax.Array) -> jax.Array:
        return self.A @ z + self.B @ u + self.c

    def output(self, z: jax.Array) -> jax.Array:
        return self.base.output(z)


class LKBM(AbstractPredictionModel):
    """KBM linearized once at `(lift(x0), u0)` of each prediction; `u0` is `"zero"` (default)
    or `"first"` (the first input of the sequence)."""

    kbm: KBM
    u0: str = eqx.field(static=True, default="zero")

    def __check_init__(self):
        if self.u0 not in ("zero", "first"):
            raise ValueError(f"u0 must be 'zero' or 'first', got {self.u0!r}")

    @property
    def system(self) -> ControlAffineSystem:
        return self.kbm.system

    def identified_model(self) -> KBM:
        return self.kbm

    def predict_unchecked(self, x0: jax.Array, us: jax.Array) -> jax.Array:
        z0 = self.kbm.lift(x0)
        u0 = jnp.zeros_like(us[0]) if self.u0 == "zero" else us[0]
        model = self.kbm.linearize_at(z0, u0)
        return jax.vmap(model.output)(model.rollout(z0, us))  # `model.predict_unchecked` would lift x0 again


class NM(AbstractLiftedModel):
    """Nominal nonlinear model: RK4 of `system` with parameters `params` (nominal if None)."""

    system: object = eqx.field(static=True)
    params: object
    dt: float = eqx.field(static=True)

    def __init__(self, system: ControlAffineSystem, dt: float, params: Any = None):
        self.system = system
        # Arrays, not Python floats: `eqx.filter_jit` would make float leaves static, and every
        # parameter value would compile its own program.
        params = system.nominal_params() if params is None else params
        self.params = jax.tree.map(lambda p: jnp.asarray(p, jnp.float64), params)
        self.dt = check_positive("dt", dt)

    def lift(self, x: jax.Array) -> jax.Array:
        return x

    def step(self, z: jax.Array, u: jax.Array) -> jax.Array:
        return rk4_step(self.system, z, u, self.params, self.dt)

    def output(self, z: jax.Array) -> jax.Array:
        return self.system.output(z)


class LLNM(AbstractPredictionModel):
    """The nominal model linearized at `(x0, us[0])` and discretized exactly over `dt`."""

    nm: NM

    @property
    def system(self) -> ControlAffineSystem:
        return self.nm.system

    def predict_unchecked(self, x0: jax.Array, us: jax.Array) -> jax.Array:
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
        return lin.predict_unchecked(x0, us)


def check_prediction_inputs(model: AbstractPredictionModel, x0: ArrayLike,
                            us: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """`x0: (M, n_x)` and `us: (M, S, m)` as float64 arrays, checked for `model` (a
    `AbstractPredictionModel`; module docstring): `InvalidInputError` if they are not real, finite or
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
    outside its input range (its data's, `KBM.data_domain`, else its system's input box), by more
    than the controllers' `MARGIN` (`kbjax.mpc.domain`)."""
    from .mpc.domain import OutOfDomainWarning, outside_test, training_domain  # mpc imports models

    system = kbm.system
    if kbm.data_domain is None:
        u_min, u_max = (np.asarray(b, np.float64) for b in system.input_bounds)
        inputs = LinearConstraints(np.eye(system.n_u), u_min, u_max, tuple(system.input_names))
    else:
        inputs = kbm.data_domain.inputs(tuple(system.input_names))
        u_min, u_max = inputs.lower, inputs.upper
    # Inputs inside the box itself (the usual case) cannot be outside it by the margin: only
    # a batch with some outside the box is tested input by input.
    in_box = not (np.any(us < u_min) or np.any(us > u_max))
    source = "its system's declared" if kbm.data_domain is None else "its identification data's"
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
        warnings.warn(f"{name}.predict: the {what} of {where} is outside the model's training domain, "
                      f"{source} ({domain.names[row]} = {g[row]:.4g}, trained on [{domain.lower[row]:.4g}, "
                      f"{domain.upper[row]:.4g}]); its predictions are extrapolated", OutOfDomainWarning,
                      stacklevel=4)
        return


def check_predictions(y: ArrayLike) -> None:

    """Raise `InvalidInputError` if the predictions `y: (M, S+1, n_y)` hold NaN/inf, naming the
    first trajectory and step."""
    where = first_nonfinite(y)
    if where is not None:
        raise InvalidInputError(f"the prediction of trajectory {where[0]} is not finite from step {where[1]} on: "
                                "its initial state or inputs are too far from what the model can predict")
