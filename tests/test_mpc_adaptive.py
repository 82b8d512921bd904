"""Adaptive K-BMPC: the offline model until the data pin the parameters down, K-BMPC of the true
member when the parameters are known, and tracking of an unknown plant like the known member."""

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import X0, planner_like_reference

from kbjax.closed_loop import run_closed_loop
from kbjax.errors import InvalidInputError
from kbjax.estimator import ParamEstimator
from kbjax.mpc import MPCState, kbmpc
from kbjax.mpc.adaptive import AdaptiveKBMPC, kbmpc_adaptive

DT = 0.05
PLANT = {"mu": 0.95, "kappa": 0.9}


@pytest.fixture(scope="module")
def family(tractor_family):
    return tractor_family


@pytest.fixture(scope="module")
def reference(tractor):
    return planner_like_reference(tractor, X0, 30)  # 15 s: forward, then slowing down


def test_first_step_is_the_offline_kbmpc(family, reference):
    adaptive = kbmpc_adaptive(family)
    offline = kbmpc(adaptive.offline)
    np.testing.assert_array_equal(adaptive.offline.A, family.at(jnp.array([0.98, 0.94])).A)
    window = reference.y[1:21]
    s = adaptive.init(reference.x0)
    u, s1, info = adaptive.step(s, reference.x0, window)
    u_off, s_off, info_off = offline.step(offline.init(reference.x0), reference.x0, window)
    np.testing.assert_array_equal(u, u_off)
    np.testing.assert_array_equal(s1.mpc.u_hat, s_off.u_hat)
    assert info.cost == info_off.cost and s1.last[0] is not None
    plan, _ = adaptive.solve(s1, reference.x0, window)
    assert isinstance(plan, MPCState) and plan.u_hat.shape == (20, 2)


def test_a_step_uses_and_returns_the_updated_estimate(tractor, family, reference):
    """The second step's state holds the estimator's update by the first transition, and its
    plan is that of K-BMPC with the family's member at the updated estimate."""
    tight = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 100000}  # plans equal to 1e-8, not OSQP's 1e-5
    adaptive = kbmpc_adaptive(family, osqp_settings=tight, min_information=1e-12)  # any data moves the model
    window = reference.y[1:21]
    attributes = dict(vars(adaptive))
    s0 = adaptive.init(reference.x0)
    u0, s1, _ = adaptive.step(s0, reference.x0, window)
    x1 = np.asarray(reference.x0) + np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.05])  # a transition the prior misses
    plan, _ = adaptive.solve(s1, x1, reference.y[2:22])
    u1, s2, _ = adaptive.step(s1, x1, reference.y[2:22])
    # the estimate lives in the state: no attribute is replaced by a step, and the same state
    # gives the same step again
    assert all(vars(adaptive)[k] is v for k, v in attributes.items() if k != "_warned")
    np.testing.assert_allclose(adaptive.step(s1, x1, reference.y[2:22])[0], u1, rtol=0, atol=1e-8)
    expected = adaptive.estimator.update(s1.estimate, reference.x0, u0, x1)
    np.testing.assert_allclose(s2.estimate.theta, expected.theta, rtol=0, atol=1e-12)
    assert np.max(np.abs(np.asarray(expected.theta) - np.asarray(s1.estimate.theta))) > 1e-6
    member = kbmpc(family.at(adaptive.estimator.model_params(expected)), osqp_settings=tight)
    member_plan, _ = member.solve(s1.mpc, x1, reference.y[2:22])
    np.testing.assert_allclose(plan.u_hat, member_plan.u_hat, rtol=0, atol=1e-7)
    offline_plan, _ = kbmpc(adaptive.offline, osqp_settings=tight).solve(s1.mpc, x1, reference.y[2:22])
    assert np.max(np.abs(offline_plan.u_hat - member_plan.u_hat)) > 1e-5


def test_falls_back_to_the_offline_model_while_standing_still(tractor, family):
    """A vehicle at rest asked to stay: the slip is unobservable, so every step is the offline
    K-BMPC's."""
    x0 = np.zeros(6)
    y_ref = np.repeat(np.asarray(tractor.output(x0))[None], 12, axis=0)
    adaptive = kbmpc_adaptive(family)
    offline = kbmpc(adaptive.offline)
    true = tractor.make_params(**PLANT)
    a = run_closed_loop(adaptive, tractor, y_ref, x0, true, DT)
    b = run_closed_loop(offline, tractor, y_ref, x0, true, DT)
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-10)
    states = adaptive.estimator.run(a.x, a.u)
    assert np.all(np.asarray(adaptive.estimator.data_information(states)) < adaptive.estimator.min_information)


def test_with_the_true_parameters_it_is_kbmpc_of_that_member(tractor, family, reference):
    """Told the plant's parameters (the prior), the estimate stays there and the controller is
    K-BMPC with the family's member at the truth, step for step."""
    adaptive = kbmpc_adaptive(family, prior=[PLANT["mu"], PLANT["kappa"]])
    member = kbmpc(family.at(jnp.array([PLANT["mu"], PLANT["kappa"]])))
    true = tractor.make_params(**PLANT)
    a = run_closed_loop(adaptive, tractor, reference.y, reference.x0, true, DT, steps=60)
    b = run_closed_loop(member, tractor, reference.y, reference.x0, true, DT, steps=60)
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-8)
    theta = np.asarray(adaptive.estimator.run(a.x, a.u).theta)
    np.testing.assert_allclose(theta, np.broadcast_to([0.95, 0.9], theta.shape), rtol=0, atol=1e-10)


@pytest.mark.slow
def test_tracks_an_unknown_plant_like_the_known_member(tractor, family, reference):
    true = tractor.make_params(**PLANT)
    adaptive = kbmpc_adaptive(family)
    runs = {name: run_closed_loop(c, tractor, reference.y, reference.x0, true, DT)
            for name, c in (("adaptive", adaptive), ("offline", kbmpc(adaptive.offline)),
                            ("member", kbmpc(family.at(jnp.array([0.95, 0.9])))))}
    m = {name: r.metrics for name, r in runs.items()}
    assert m["adaptive"]["qp_failures"] == 0 and m["adaptive"]["max_input_violation"] == 0.0
    for key in ("e_x0y0", "e_x1y1"):
        assert m["adaptive"][key] < 1.2 * m["member"][key]
        assert m["offline"][key] > 1.5 * m["adaptive"][key]
    theta = np.asarray(adaptive.estimator.run(runs["adaptive"].x, runs["adaptive"].u).theta[-1])
    assert abs(theta[0] - 0.95) < 1e-3
    assert adaptive.model_params(adaptive.init(reference.x0)) == {"mu": 0.98, "kappa": 0.94}


def test_bad_input(tractor, family):
    with pytest.raises(InvalidInputError, match="ParametricKBM"):
        kbmpc_adaptive(family.at(jnp.array([0.98, 0.94])))
    with pytest.raises(InvalidInputError, match="does not estimate"):
        AdaptiveKBMPC(family, ParamEstimator(tractor, DT, names=("mu",)))
    with pytest.raises(InvalidInputError, match="prior"):
        kbmpc_adaptive(family, prior=[1.2, 0.94])  # outside the family's box
