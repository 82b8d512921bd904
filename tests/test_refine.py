"""kbjax.refine: the multi-step refinement lowers the validation rollout loss; its gradient; bad input."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kbjax.dataset import generate_dataset
from kbjax.errors import InvalidInputError
from kbjax.identify import identify
from kbjax.refine import _lifted_trajectories, _windows_loss, refine, rollout_loss


@pytest.fixture(scope="module")
def pendulum_problem(pendulum):
    """An EDMD model of the pendulum from few short pairs, and 30-step training/validation sets."""
    kbm, _ = identify(generate_dataset(pendulum, 40, 5, 0.05, seed=0), rho=1)
    train = generate_dataset(pendulum, 60, 30, 0.05, seed=1)
    validation = generate_dataset(pendulum, 40, 30, 0.05, seed=2)
    return kbm, train, validation


def test_refined_model_predicts_validation_data_better(pendulum_problem):
    kbm, train, validation = pendulum_problem
    refined = refine(kbm, train, validation, horizons=(30,), iterations=6, one_step_weight=0.0)
    before, after = rollout_loss(kbm, validation, 30), rollout_loss(refined, validation, 30)
    assert after < 0.9 * before
    assert refined.lifting == kbm.lifting and refined.dt == kbm.dt
    again = refine(kbm, train, validation, horizons=(30,), iterations=6, one_step_weight=0.0)
    np.testing.assert_array_equal(np.asarray(again.A), np.asarray(refined.A))


def test_rollout_loss_gradient_matches_finite_differences(pendulum_problem):
    kbm, train, _ = pendulum_problem
    z, y = _lifted_trajectories(kbm, train)
    L = 8
    args = (z[:5, 0], jnp.asarray(train.u[:5, :L]), y[:5, 1 : L + 1], jnp.ones(kbm.n_y))

    def loss_of(A, H):
        return _windows_loss(eqx.tree_at(lambda m: (m.A, m.H), kbm, (A, H)), *args)

    gA, gH = jax.grad(loss_of, argnums=(0, 1))(kbm.A, kbm.H)
    rng = np.random.default_rng(0)
    for _ in range(3):
        dA, dH = rng.standard_normal(kbm.A.shape), rng.standard_normal(kbm.H.shape)
        eps = 1e-6
        fd = (loss_of(kbm.A + eps * dA, kbm.H + eps * dH) - loss_of(kbm.A - eps * dA, kbm.H - eps * dH)) / (2 * eps)
        analytic = jnp.sum(gA * dA) + jnp.sum(gH * dH)
        np.testing.assert_allclose(float(analytic), float(fd), rtol=1e-5)


@pytest.mark.parametrize("kwargs", [
    {"horizons": (0,)}, {"horizons": (-5, 10)}, {"horizons": ()}, {"horizons": 10},
    {"horizons": (10, 31)},  # longer than the training trajectories
    {"iterations": 0}, {"one_step_weight": -1.0}, {"one_step_weight": float("nan")},
    {"output_weights": np.ones(3)}, {"output_weights": np.zeros(2)}, {"output_weights": [1.0, -1.0]},
    {"seed": -1},
])
def test_bad_arguments_are_refused(pendulum_problem, kwargs):
    kbm, train, validation = pendulum_problem
    with pytest.raises(InvalidInputError):
        refine(kbm, train, validation, **{"horizons": (10,), "iterations": 1, **kwargs})


def test_bad_models_and_data_are_refused(pendulum_problem, tractor):
    kbm, train, validation = pendulum_problem
    with pytest.raises(InvalidInputError, match="kbm must be a KBM"):
        refine((kbm, {}), train, validation, horizons=(10,))
    with pytest.raises(InvalidInputError, match="Dataset"):
        refine(kbm, (train.x, train.u), validation, horizons=(10,))
    with pytest.raises(InvalidInputError, match="system"):
        refine(kbm, generate_dataset(tractor, 2, 12, 0.05, seed=0), validation, horizons=(10,))
    short = generate_dataset(kbm.system, 5, 4, 0.05, seed=3)
    with pytest.raises(InvalidInputError, match="fewer than the horizon"):
        refine(kbm, train, short, horizons=(10,))
    with pytest.raises(InvalidInputError, match="horizon"):
        rollout_loss(kbm, validation, 0)
