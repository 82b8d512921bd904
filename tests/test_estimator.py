"""Online parameter estimator: recovery of a known plant in closed loop, the recursion against
the batch minimizer of its cost (scipy, numpy RK4), fallback where the data carry no information."""

import equinox as eqx
import jax
import numpy as np
import pytest
from scipy.optimize import least_squares

from kbjax.errors import InvalidInputError
from kbjax.estimator import ParamEstimator

DT = 0.05
TRUE = {"mu": 0.955, "kappa": 0.91}
STEPS = 200  # every recorded loop has this length: `ParamEstimator.run` compiles once


def feedback_loop(numpy_reference, steps, noise=0.0, v_ref=0.8, steer=0.3, seed=0, **params):
    """A closed loop of the numpy RK4 plant under a proportional law steering tan(phi) toward
    `steer sin(0.5 t)` and v toward `v_ref`; the measured states `(steps+1, 6)` (with Gaussian
    noise of std `noise`) and the applied inputs `(steps, 2)`."""
    rhs, rk4 = numpy_reference
    rng = np.random.default_rng(seed)
    x = np.array([0.0, 0.0, 0.3, 0.2, 0.0, 0.0])
    xs, us = [x], []
    for t in range(steps):
        u = np.clip([4.0 * (steer * np.sin(0.5 * t * DT) - x[4]), 2.0 * (v_ref - x[5])], -2, 2)
        x = rk4(lambda x, u: rhs(x, u, **params), x, u[None], DT)[-1]
        xs.append(x)
        us.append(u)
    xs = np.array(xs)
    return xs + noise * rng.standard_normal(xs.shape) * (np.arange(6) < 4), np.array(us)


def final(states):
    return jax.tree.map(lambda a: a[-1], states)


def test_recovers_the_plant_parameters_in_closed_loop(tractor, numpy_reference):
    x, u = feedback_loop(numpy_reference, STEPS, **TRUE)
    est = ParamEstimator(tractor, DT)
    states = est.run(x, u)
    theta = np.asarray(states.theta)
    assert np.abs(theta[-1] - [0.955, 0.91]).max() < 2e-4
    assert abs(theta[100, 0] - 0.955) < 1e-4  # mu within 5 s of driving off
    np.testing.assert_array_equal(est.model_params(final(states)), theta[-1])
    # Each parameter leaves the prior once the data pin it down: mu at once, kappa after some steering.
    on_prior = np.asarray(est.data_information(states) < est.min_information).sum(axis=0)
    assert on_prior[0] <= 2 and 10 < on_prior[1] < STEPS


def test_recursion_is_the_minimizer_of_its_cost(tractor, numpy_reference):
    """With noisy measurements the estimate leaves the truth; the recursion still lands on the
    batch minimizer of sum lambda^(t-k) |r_k|^2_W + |theta - theta_0|^2_I0 (scipy, numpy RK4)."""
    rhs, rk4 = numpy_reference
    x, u = feedback_loop(numpy_reference, STEPS, noise=1e-3, **TRUE)
    est = ParamEstimator(tractor, DT, noise_std=1e-3, forgetting=0.99)
    theta = np.asarray(est.run(x, u).theta[-1])
    lam, w = 0.99 ** (np.arange(STEPS - 1, -1, -1) / 2), np.full(6, 1 / 1e-3)

    def residuals(p):
        pred = np.stack([rk4(lambda x, u: rhs(x, u, mu=p[0], kappa=p[1]), x[k], u[k][None], DT)[-1]
                         for k in range(STEPS)])
        return np.concatenate([((x[1:] - pred) * w * lam[:, None]).ravel(), (p - [0.98, 0.94]) / 0.05])

    batch = least_squares(residuals, [0.98, 0.94], xtol=1e-12, ftol=1e-12).x
    # The noise moves the optimum away from the truth; the recursion (one linearization per
    # sample) follows it to within a few percent of that offset.
    offset = np.abs(batch - [0.955, 0.91]).max()
    assert offset > 1e-3
    np.testing.assert_allclose(theta, batch, rtol=0, atol=0.05 * offset)


def test_falls_back_to_the_prior_where_the_data_carry_no_information(tractor, numpy_reference):
    est = ParamEstimator(tractor, DT)
    # Standing still (v = 0) while steering: nothing moves, so neither parameter is observable.
    x, u = feedback_loop(numpy_reference, STEPS, v_ref=0.0, **TRUE)
    assert np.all(x[:, :4] == x[0, :4])
    s = final(est.run(x, u))
    np.testing.assert_allclose(est.data_information(s), 0.0, atol=1e-9)
    np.testing.assert_array_equal(est.model_params(s), [0.98, 0.94])
    np.testing.assert_allclose(s.theta, [0.98, 0.94], rtol=0, atol=1e-15)
    # Driving straight (phi = 0): mu is estimated, kappa stays on the prior.
    x, u = feedback_loop(numpy_reference, STEPS, steer=0.0, **TRUE)
    s = final(est.run(x, u))
    assert abs(s.theta[0] - 0.955) < 1e-5
    np.testing.assert_array_equal(est.model_params(s), [s.theta[0], 0.94])


def test_forgets_and_falls_back_after_a_stop(tractor, numpy_reference):
    est = ParamEstimator(tractor, DT, forgetting=0.9)
    x, u = feedback_loop(numpy_reference, STEPS, steer=0.0, **TRUE)
    moving = final(est.run(x, u))
    assert est.model_params(moving)[0] == moving.theta[0]
    still = np.repeat(x[-1:], STEPS + 1, axis=0)
    still[:, 5] = 0.0
    stopped = final(est.run(still, np.zeros((STEPS, 2)), moving))
    assert est.model_params(stopped)[0] == 0.98
    assert 0.955 < stopped.theta[0] <= 0.98  # the estimate itself relaxes toward the prior


def test_skips_non_finite_transitions_and_keeps_the_bounds(tractor, numpy_reference):
    est = ParamEstimator(tractor, DT, low=[0.9, 0.85], high=[1.05, 1.05])
    x, u = feedback_loop(numpy_reference, STEPS, **TRUE)
    s0 = est.init()
    s = eqx.filter_jit(ParamEstimator.update)(est, s0, x[10], u[10], np.full(6, np.nan))
    np.testing.assert_array_equal(s.theta, s0.theta)
    np.testing.assert_array_equal(s.information, s0.information)
    x, u = feedback_loop(numpy_reference, STEPS, mu=0.6, kappa=0.91)
    assert float(final(est.run(x, u)).theta[0]) == 0.9


@pytest.mark.parametrize("kwargs, message", [
    ({"names": ("mu", "slip")}, "names must be"),
    ({"forgetting": 0.0}, "forgetting"),
    ({"prior": [1.5, 0.9], "high": [1.2, 1.0]}, "prior"),
    ({"noise_std": -1.0}, "positive"),
    ({"fixed": {"mu": 1.0}}, "fixed"),
])
def test_bad_input(tractor, kwargs, message):
    with pytest.raises(InvalidInputError, match=message):
        ParamEstimator(tractor, DT, **kwargs)
