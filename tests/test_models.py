"""Prediction models: KBM against a numpy recursion, LKBM's linearization, NM against
`simulate`, LLNM exact for a linear system and second order accurate away from its point,
jit == eager, vmap == loop."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from kbjax import simulate
from kbjax.lifting import build_lifting
from kbjax.models import KBM, LKBM, LLNM, NM, AbstractLiftedModel, AbstractPredictionModel
from kbjax.systems import LinearSystem

DT = 0.05


@eqx.filter_jit
def predict_jit(model, x0, us):
    return model.predict(x0, us)


@eqx.filter_jit
def predict_batch(model, x0, us):
    """`predict` of a batch `x0: (K, n_x)`, `us: (K, S, m)` -> `(K, S+1, n_y)`."""
    return jax.vmap(model.predict)(x0, us)


@pytest.fixture(scope="module")
def pendulum_kbm(pendulum):
    """A KBM with random (contracting) matrices on the pendulum's rho = 1 lifting."""
    lifting = build_lifting(pendulum, 1, n_samples=300)
    rng = np.random.default_rng(0)
    n = lifting.N
    A = 0.9 * np.linalg.qr(rng.normal(size=(n, n)))[0]
    B = rng.normal(size=(n, 1))
    H = 0.2 * rng.normal(size=(1, n, n)) / np.sqrt(n)
    return KBM(jnp.asarray(A), jnp.asarray(B), jnp.asarray(H), lifting, DT)


def pendulum_cases(pendulum, k=3, steps=12, seed=1):
    """`k` initial states and input sequences, uniform in the state and input boxes."""
    rng = np.random.default_rng(seed)
    (x_low, x_high), (u_low, u_high) = pendulum.state_box(), pendulum.input_bounds
    return rng.uniform(x_low, x_high, (k, 2)), rng.uniform(u_low, u_high, (k, steps, 1))


def kbm_numpy(model, z0, us):
    """`z_{k+1} = A z_k + B u_k + sum_j u_{j,k} H_j z_k` in numpy, from `z0: (N,)`."""
    A, B, H = (np.asarray(a) for a in (model.A, model.B, model.H))
    zs = [np.asarray(z0)]
    for u in us:
        zs.append(A @ zs[-1] + B @ u + np.einsum("j,jnk,k->n", u, H, zs[-1]))
    return np.stack(zs)


def test_kbm_predict_matches_a_numpy_recursion(pendulum, pendulum_kbm):
    x0, us = pendulum_cases(pendulum)
    for x, u in zip(x0, us):
        y = np.asarray(pendulum_kbm.predict(jnp.asarray(x), jnp.asarray(u)))
        z0 = np.asarray(pendulum_kbm.lift(jnp.asarray(x)))
        assert y.shape == (us.shape[1] + 1, pendulum.n_y)
        np.testing.assert_array_equal(y[0], x)  # C = [I, 0] and the outputs lead the lifting
        np.testing.assert_allclose(y, kbm_numpy(pendulum_kbm, z0, u)[:, : pendulum.n_y], rtol=1e-12, atol=1e-12)


def test_lkbm_is_exact_at_the_first_step_and_off_by_the_bilinear_remainder_after(pendulum, pendulum_kbm):
    """Linearized at (z0, u0 = us[0]): step 1 is the KBM's; from the same z1, step 2 differs from
    the KBM by exactly sum_j (u1 - u0)_j H_j (z1 - z0)."""
    x0, us = pendulum_cases(pendulum)
    x, u = jnp.asarray(x0[0]), jnp.asarray(us[0])
    z0 = np.asarray(pendulum_kbm.lift(x))
    kbm = kbm_numpy(pendulum_kbm, z0, us[0])
    lkbm = np.asarray(LKBM(pendulum_kbm, u0="first").predict(x, u))
    np.testing.assert_allclose(lkbm[1], kbm[1, :2], rtol=0, atol=1e-13)
    linear = pendulum_kbm.linearize_at(jnp.asarray(z0), u[0])
    z2_lin = np.asarray(linear.step(jnp.asarray(kbm[1]), u[1]))
    H = np.asarray(pendulum_kbm.H)
    remainder = np.einsum("j,jnk,k->n", us[0][1] - us[0][0], H, kbm[1] - z0)
    np.testing.assert_allclose(kbm[2] - z2_lin, remainder, rtol=1e-10, atol=1e-13)
    assert np.max(np.abs(lkbm[2:] - kbm[2:, :2])) > 1e-6  # it is a different model afterwards


def test_lkbm_equals_kbm_when_H_is_zero(pendulum, pendulum_kbm):
    kbm = eqx.tree_at(lambda m: m.H, pendulum_kbm, jnp.zeros_like(pendulum_kbm.H))
    x0, us = pendulum_cases(pendulum)
    for x, u in zip(x0, us):
        np.testing.assert_allclose(LKBM(kbm).predict(x, u), kbm.predict(x, u), rtol=0, atol=1e-13)


def tractor_outputs(tractor, xs):
    """`h(x)` for states `xs: (..., 6)` -> `(..., 8)`."""
    return np.moveaxis(np.asarray(tractor.output(np.moveaxis(np.asarray(xs), -1, 0))), 0, -1)


def test_nm_equals_simulate_with_nominal_parameters(tractor, tractor_test_set):
    x0, us = tractor_test_set.x[:4, 0], tractor_test_set.u[:4]
    y = predict_batch(NM(tractor, DT), x0, us)
    xs = simulate(tractor, x0, us, None, DT)
    np.testing.assert_allclose(y, tractor_outputs(tractor, xs), rtol=0, atol=1e-12)


def test_llnm_is_exact_for_a_linear_system():
    """For dx/dt = A x + B u the linearization is the system: LLNM is its exact zero-order-hold
    discretization (scipy's expm of [[A, B], [0, 0]] dt), from any linearization point."""
    rng = np.random.default_rng(4)
    A, B = rng.normal(size=(3, 3)), rng.normal(size=(3, 2))
    system = LinearSystem(A, B)
    E = scipy.linalg.expm(np.block([[A, B], [np.zeros((2, 5))]]) * DT)
    Ad, Bd = E[:3, :3], E[:3, 3:]
    x0, us = rng.normal(size=3), rng.uniform(-1, 1, (15, 2))
    xs = [x0]
    for u in us:
        xs.append(Ad @ xs[-1] + Bd @ u)
    llnm = LLNM(NM(system, DT))
    y = np.asarray(llnm.predict(jnp.asarray(x0), jnp.asarray(us)))
    np.testing.assert_allclose(y, np.stack(xs), rtol=1e-12, atol=1e-12)
    # jit == eager and vmap == loop for LLNM here, where its eager expm is paid for anyway
    other = rng.normal(size=3)
    batched = np.asarray(predict_batch(llnm, np.stack([x0, other]), np.stack([us, us[::-1]])))
    np.testing.assert_allclose(batched[0], y, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(batched[1], llnm.predict(jnp.asarray(other), jnp.asarray(us[::-1])),
                               rtol=1e-13, atol=1e-13)


def test_llnm_is_second_order_accurate_away_from_its_linearization_point(tractor, tractor_test_set):
    """x0 with speed eps v and inputs eps w: the state stays O(eps) from (x0, u0), so the
    linearization's error is O(eps^2): halving eps divides it by 4. Truth: RK4 at dt / 8."""
    steps, fine = 5, 8  # steps * fine = the test set's 40 steps: `simulate` compiles once
    base, w = tractor_test_set.x[0, 0], tractor_test_set.u[0, :steps] / 2
    eps = np.array([0.4, 0.2, 0.1, 0.05])
    x0 = np.tile(base, (len(eps), 1))
    x0[:, 5] = 0.8 * eps
    us = eps[:, None, None] * w
    llnm = predict_batch(LLNM(NM(tractor, DT)), x0, us)
    xs = simulate(tractor, x0, np.repeat(us, fine, axis=1), None, DT / fine)[:, ::fine]
    err = np.max(np.abs(np.asarray(llnm) - tractor_outputs(tractor, xs)), axis=(1, 2))
    ratios = err[:-1] / err[1:]
    assert np.all((ratios > 3.5) & (ratios < 4.5)), (err, ratios)
    assert err[0] > 1e-6  # the model is not exact: the test can tell


@pytest.mark.parametrize("kind", ["kbm", "lkbm", "nm"])
def test_jit_equals_eager_and_vmap_equals_loop(kind, pendulum, pendulum_kbm):
    """(LLNM: in `test_llnm_is_exact_for_a_linear_system`.)"""
    model = {"kbm": pendulum_kbm, "lkbm": LKBM(pendulum_kbm), "nm": NM(pendulum, DT)}[kind]
    x0, us = pendulum_cases(pendulum)
    loop = np.stack([np.asarray(model.predict(jnp.asarray(x), jnp.asarray(u))) for x, u in zip(x0, us)])
    jit_loop = np.stack([np.asarray(predict_jit(model, x, u)) for x, u in zip(x0, us)])
    batched = np.asarray(predict_batch(model, x0, us))
    assert loop.shape == (len(x0), us.shape[1] + 1, pendulum.n_y)
    np.testing.assert_allclose(jit_loop, loop, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(batched, loop, rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(loop[:, 0], x0)


def test_lkbm_default_linearizes_at_zero_input(pendulum, pendulum_kbm):
    """The default LKBM is z+ = A z + (B + [H_j z0]) u: the KBM linearized at (z0, u0 = 0)."""
    x0, us = pendulum_cases(pendulum)
    x, u = jnp.asarray(x0[0]), jnp.asarray(us[0])
    z0 = pendulum_kbm.lift(x)
    expected = pendulum_kbm.linearize_at(z0, jnp.zeros_like(u[0])).predict(x, u)
    np.testing.assert_allclose(LKBM(pendulum_kbm).predict(x, u), expected, rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="u0"):
        LKBM(pendulum_kbm, u0="last")


def test_a_model_missing_part_of_its_interface_fails_at_construction_naming_it():
    class NoOutput(AbstractLiftedModel):
        system: object = None

        def lift(self, x):
            return x

        def step(self, z, u):
            return z

    class NoSystem(AbstractPredictionModel):
        def predict_unchecked(self, x0, us):
            return x0

    with pytest.raises(TypeError, match="abstract method output"):
        NoOutput()
    with pytest.raises(TypeError, match="system"):
        NoSystem()


def test_only_the_lifted_models_can_be_lifted_and_only_a_kbm_runs_in_float32(pendulum, pendulum_kbm):
    nm = NM(pendulum, DT)
    lifted = [pendulum_kbm, nm, pendulum_kbm.linearize_at(jnp.zeros(pendulum_kbm.A.shape[0]), jnp.zeros(1))]
    predicting = [LKBM(pendulum_kbm), LLNM(nm)]
    assert all(isinstance(m, AbstractLiftedModel) for m in lifted)
    assert not any(isinstance(m, AbstractLiftedModel) or hasattr(m, "lift") for m in predicting)
    assert [m.supports_float32 for m in lifted + predicting] == [True, False, False, False, False]
