"""`kbjax.relifted.ReliftedKBM`: a KBM that lifts its predicted state again at every step."""

from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CHECKPOINT

from kbjax.checkpoint import load_model
from kbjax.dataset import generate_dataset
from kbjax.errors import InvalidInputError
from kbjax.evaluation import predict_batch
from kbjax.identify import identify
from kbjax.models import AbstractLiftedModel
from kbjax.relifted import ReliftedKBM, state_rows
from kbjax.systems import Pendulum


class ReorderedPendulum(Pendulum):
    """The pendulum with its outputs in another order than its states, plus one more."""

    output_names: ClassVar[tuple[str, ...]] = ("energy", "omega", "theta")

    def output(self, x):
        theta, omega = x[0], x[1]
        return jnp.stack([0.5 * omega**2 - self.gravity * jnp.cos(theta), omega, theta])


class AnglePendulum(Pendulum):
    """The pendulum measuring its angle only."""

    output_names: ClassVar[tuple[str, ...]] = ("theta",)

    def output(self, x):
        return x[:1]


@pytest.fixture(scope="module")
def reordered_kbm():
    system = ReorderedPendulum()
    return identify(generate_dataset(system, 20, 10, 0.05, seed=0), rho=1)[0]


def test_state_rows_follow_the_output_names():
    assert state_rows(Pendulum()) == (0, 1)
    assert state_rows(ReorderedPendulum()) == (2, 1)
    with pytest.raises(InvalidInputError, match=r"\['omega'\] are not among its outputs"):
        state_rows(AnglePendulum())


def test_prediction_is_the_kbm_step_from_the_lifted_prediction(reordered_kbm):
    """Reference: a numpy loop over the identified A, B, H, lifting the predicted state each step."""
    kbm = reordered_kbm
    rng = np.random.default_rng(5)
    x0 = np.array([[0.3, -1.0], [-2.0, 0.5]])
    us = rng.uniform(-5.0, 5.0, (2, 6, 1))
    A, B, H = (np.asarray(a) for a in (kbm.A, kbm.B, kbm.H))
    lift, output = jax.jit(lambda x: kbm.lift(x)), jax.jit(lambda x: kbm.system.output(x))
    expected = np.zeros((2, 7, 3))
    for i in range(2):
        x = x0[i]
        expected[i, 0] = np.asarray(output(jnp.asarray(x)))
        for k in range(6):
            z = np.asarray(lift(jnp.asarray(x)))
            z_next = A @ z + B @ us[i, k] + us[i, k, 0] * (H[0] @ z)
            x = z_next[[2, 1]]  # theta is output 2, omega output 1
            expected[i, k + 1] = np.asarray(output(jnp.asarray(x)))
    predicted = predict_batch(ReliftedKBM(kbm), x0, us)
    np.testing.assert_allclose(predicted, expected, rtol=1e-10, atol=1e-12)
    rollout = jax.jit(lambda x, u: ReliftedKBM(kbm).rollout(x, u))
    for i in range(2):
        np.testing.assert_allclose(rollout(x0[i], us[i]), expected[i][:, [2, 1]], rtol=1e-10, atol=1e-12)
    assert np.max(np.abs(predicted - predict_batch(kbm, x0, us))) > 1e-9  # not the KBM's own prediction


@pytest.mark.parametrize("which", ["pendulum, outputs reordered",
                                   pytest.param("shipped tractor-trailer", marks=pytest.mark.slow)])
def test_closed_form_linearization_is_the_generic_jacfwd(which, reordered_kbm):
    """Reference: `AbstractLiftedModel.linearize_dynamics` (`jax.jacfwd` of the whole step) on
    a random estimate; rows reordered (the pendulum) and two inputs (the tractor-trailer)."""
    kbm = reordered_kbm if which.startswith("pendulum") else load_model(CHECKPOINT)[0]
    model = ReliftedKBM(kbm)
    n_x, m = kbm.system.n_x, kbm.B.shape[1]
    rng = np.random.default_rng(7)
    x_hat = jnp.asarray(0.3 * rng.standard_normal((6, n_x)) + (0.0 if n_x == 2 else np.r_[1.0, 1.0, 0, 0, 0, 0.5]))
    u_hat = jnp.asarray(0.2 * rng.standard_normal((5, m)))
    ours = jax.jit(lambda x, u: model.linearize_dynamics(x, u))(x_hat, u_hat)
    generic = jax.jit(lambda x, u: AbstractLiftedModel.linearize_dynamics(model, x, u))(x_hat, u_hat)
    for a, b in zip(ours, generic, strict=True):
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(b))))


def test_needs_a_kbm():
    with pytest.raises(InvalidInputError, match="must be a KBM"):
        ReliftedKBM(Pendulum())
