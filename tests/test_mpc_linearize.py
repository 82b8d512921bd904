"""Linearization along an estimate (eq. 15-17): exact at the estimate, first-order around it.

References: the models' own nonlinear `step`/`output` (finite differences: halving the
perturbation must quarter the linearization error) and `jax.jacfwd` for the KBM's closed form.
"""


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_kbm

from kbjax.models import NM
from kbjax.mpc.linearize import linearize, step_jacobians

HORIZON = 6
linearize_jit = jax.jit(linearize)


def tractor_estimate(seed=0):
    rng = np.random.default_rng(seed)
    z = np.array([1.0, -2.0, 0.3, 0.1, 0.2, 0.6]) + 0.1 * rng.normal(size=(HORIZON + 1, 6))
    u = 0.5 * rng.normal(size=(HORIZON, 2))
    return jnp.asarray(z), jnp.asarray(u)


@pytest.fixture(scope="module")
def nm(tractor):
    return NM(tractor, 0.05)


def _models(nm):
    kbm = random_kbm()
    rng = np.random.default_rng(1)
    z_kbm = jnp.asarray(rng.normal(size=(HORIZON + 1, 5)))
    u_kbm = jnp.asarray(rng.normal(size=(HORIZON, 2)))
    return [(nm, *tractor_estimate()), (kbm, z_kbm, u_kbm)]


def test_exact_at_the_estimate(nm):
    for model, z_hat, u_hat in _models(nm):
        x0 = z_hat[0] + 0.01  # lift is the identity for both models
        lin = linearize_jit(model, x0, z_hat, u_hat)
        f = jax.jit(jax.vmap(model.step))(z_hat[:-1], u_hat)
        np.testing.assert_allclose(z_hat[1:] + lin.c, f, rtol=0, atol=1e-13)
        y = jax.jit(jax.vmap(model.output))(z_hat)
        np.testing.assert_allclose(lin.y_hat, y, rtol=0, atol=1e-14)
        np.testing.assert_allclose(lin.dz0, 0.01 * np.ones(z_hat.shape[1]), atol=1e-15)


def _first_order_errors(fun, jac_apply, x, dx, scales):
    """`max |fun(x + s dx) - fun(x) - s J dx|` for each scale `s`, in one jitted call."""
    err = jax.jit(jax.vmap(lambda s: jnp.max(jnp.abs(fun(x + s * dx) - fun(x) - s * jac_apply(dx)))))
    return [float(e) for e in err(jnp.asarray(scales))]


def test_first_order_accurate(nm):
    """Step and output errors of the linearization shrink 4x when the perturbation halves."""
    rng = np.random.default_rng(2)
    scales = [1e-2, 5e-3, 2.5e-3]
    for model, z_hat, u_hat in _models(nm):
        lin = linearize_jit(model, z_hat[0], z_hat, u_hat)
        C = lin.C if lin.C.ndim == 3 else jnp.broadcast_to(lin.C, (HORIZON + 1, *lin.C.shape))
        for k in (0, HORIZON - 1):
            dz, du = rng.normal(size=z_hat.shape[1]), rng.normal(size=u_hat.shape[1])
            zu = jnp.concatenate([z_hat[k], u_hat[k]])
            n = z_hat.shape[1]
            step = lambda v: model.step(v[:n], v[n:])  # noqa: B023, E731
            jac = lambda d: lin.A[k] @ d[:n] + lin.B[k] @ d[n:]  # noqa: B023, E731
            errs = _first_order_errors(step, jac, zu, jnp.concatenate([dz, du]), scales)
            out = _first_order_errors(model.output, lambda d: C[k] @ d, z_hat[k], jnp.asarray(dz),  # noqa: B023
                                      scales)
            for e in (errs, out):
                if e[0] < 1e-12:  # the map is linear in this direction (the KBM's output)
                    assert max(e) < 1e-12
                    continue
                ratios = np.array(e[:-1]) / np.array(e[1:])
                np.testing.assert_allclose(ratios, 4.0, rtol=0.05)


def test_kbm_closed_form_is_the_jacobian():
    """Eq. (16) for the KBM equals `jax.jacfwd` of its step (the generic path)."""
    kbm = random_kbm(n=6, m=2, seed=3)
    rng = np.random.default_rng(4)
    z_hat = jnp.asarray(rng.normal(size=(HORIZON + 1, 6)))
    u_hat = jnp.asarray(rng.normal(size=(HORIZON, 2)))
    lin = linearize_jit(kbm, z_hat[0], z_hat, u_hat)
    jacobians = jax.jit(jax.vmap(lambda z, u: step_jacobians(kbm, z, u)))(z_hat[:-1], u_hat)
    for k in range(HORIZON):
        (A, B), f = jax.tree.map(lambda a: a[k], jacobians)  # noqa: B023
        np.testing.assert_allclose(f, kbm.step(z_hat[k], u_hat[k]), atol=1e-14)
        np.testing.assert_allclose(lin.A[k], A, rtol=0, atol=1e-14)
        np.testing.assert_allclose(lin.B[k], B, rtol=0, atol=1e-14)
        # and eq. (16) written out once more with numpy
        A16 = kbm.A + sum(u_hat[k, j] * kbm.H[j] for j in range(2))
        B16 = kbm.B + np.stack([kbm.H[j] @ z_hat[k] for j in range(2)], axis=1)
        np.testing.assert_allclose(lin.A[k], A16, atol=1e-14)
        np.testing.assert_allclose(lin.B[k], B16, atol=1e-14)
    np.testing.assert_allclose(lin.C, np.eye(6), atol=0)
