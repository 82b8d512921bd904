"""Controller safety: soft output constraints (exact penalty), the wall-time bound per step, the
fallback on a broken estimate, and the training-domain check.

References: a double integrator whose least speed violation is known in closed form, the hard
QP's duals (the exact-penalty threshold), an independent rollout of the linear model, and the
domain rows written out by hand from Table I."""

import functools
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CONTROLLER_HORIZON as HORIZON
from helpers import CONTROLLER_M as M
from helpers import CONTROLLER_N as N
from helpers import (
    IdentityLifting,
    bilinear_controller,
    bilinear_reference,
    condense_jit,
    random_problem,
    sensitivities_jit,
    stable_kbm,
    window,
)

from kbjax.closed_loop import run_closed_loop
from kbjax.lifting import Lifting, build_lifting
from kbjax.models import KBM
from kbjax.mpc import MPCConfig, MPCState, constraints_from_system, controllers, kbmpc, nmpc_config
from kbjax.mpc.condense import constraint_pattern, dual_shift_order, hessian_pattern, n_slacks, soften
from kbjax.mpc.domain import MARGIN, OutOfDomainWarning, outside, training_domain
from kbjax.mpc.osqp_backend import OSQPBackend
from kbjax.mpc.qp import QPStatus
from kbjax.systems import LinearSystem, Pendulum, TractorTrailer
from kbjax.systems.base import LinearConstraints

TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 50000}
DT, V_MAX, A_MAX = 0.05, 1.0, 2.0


_build_qp = eqx.filter_jit(controllers.build_qp)


def first_qp(ctrl, x, y_ref):
    """`build_qp`'s QP and sensitivities at `ctrl.init(x)`, the initial state, and OSQP's
    solution of it."""
    state = ctrl.init(x)
    qp, _, sens = _build_qp(ctrl.problem, x, y_ref, state.z_hat, state.u_hat)
    return qp, sens, state, ctrl.backend.solve_qp(qp, state.y_dual)


@functools.cache
def double_integrator_model():
    """A KBM `[p, v]+ = [p + dt v + dt^2/2 a, v + dt a]` (exact) with `|a| <= 2`; one object,
    so that its controllers share their compiled code."""
    system = LinearSystem([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], u_max=A_MAX)
    A = np.array([[1.0, DT], [0.0, 1.0]])
    B = np.array([[DT**2 / 2], [DT]])
    return KBM(jnp.asarray(A), jnp.asarray(B), jnp.zeros((1, 2, 2)), IdentityLifting(system), DT)


@functools.cache
def model():
    return stable_kbm()


def double_integrator(horizon=8, osqp_settings=TIGHT, **config):
    """K-BMPC of `double_integrator_model` with the output row `|v| <= 1`."""
    model = double_integrator_model()
    system = model.lifting.system
    speed = LinearConstraints(np.array([[0.0, 1.0]]), np.array([-V_MAX]), np.array([V_MAX]), ("v",))
    cons = constraints_from_system(system, output_constraints=speed)
    cfg = MPCConfig(**{"horizon": horizon, "Q": [1.0, 0.1], "R": [1e-3], "Q_N": [1.0, 0.1], "iter_max": 1,
                       "defect_tol": None, **config})
    return kbmpc(model, cfg, cons, osqp_settings=osqp_settings)


def test_soft_constraints_solve_a_state_beyond_the_speed_limit_with_the_least_violation():
    """From v = 1.5 the speed can fall by at most dt a_max = 0.1 per step: every hard QP is
    infeasible; the soft one is solved, with slack max(0, 0.5 - 0.1 k) at stage k (full
    braking), the violation of the plan's own predicted speeds."""
    x, y_ref = np.array([0.0, 1.5]), np.zeros((8, 2))
    hard = double_integrator()
    _, info = hard.solve(hard.init(x), x, y_ref)
    assert info.qp_failures == 1 and info.status == "primal infeasible"

    soft = double_integrator(soft_output_weight=1e3)
    plan, info = soft.solve(soft.init(x), x, y_ref)
    expected = np.maximum(0.0, 0.5 - 0.1 * np.arange(1, 9))
    assert info.qp_failures == 0 and info.iterations == 1
    assert info.slack == pytest.approx(0.4, abs=1e-7)
    np.testing.assert_allclose(np.asarray(plan.u_hat)[:5, 0], -A_MAX, atol=1e-7)
    np.testing.assert_allclose(np.maximum(np.asarray(plan.z_hat)[1:, 1] - V_MAX, 0.0), expected, atol=1e-7)

    # The slacks themselves: one per stage, equal to the violation of the QP's predicted outputs.
    _, sens, state, sol = first_qp(soft, x, y_ref)
    n, n_s = 8, n_slacks(soft.problem.constraints, 8)
    assert sol.status == QPStatus.SOLVED and len(sol.x) == n + 2 * n_s and n_s == 8
    e = sol.x[n : n + n_s] - sol.x[n + n_s :]
    v = np.asarray(state.z_hat + sens.dz(jnp.asarray(sol.x[:n])))[1:, 1]
    np.testing.assert_allclose(-e, np.maximum(v - V_MAX, 0.0), atol=1e-7)
    np.testing.assert_allclose(-e, expected, atol=1e-7)
    assert np.all(sol.x[n:] >= -1e-9)


def test_soft_constraints_applied_in_closed_loop_bring_the_speed_back():
    soft = double_integrator(soft_output_weight=1e3, osqp_settings=None)  # the controller's tolerances
    state, x = soft.init(np.array([0.0, 1.5])), np.array([0.0, 1.5])
    A, B = np.asarray(soft.problem.model.A), np.asarray(soft.problem.model.B)
    for _ in range(8):
        u, state, info = soft.step(state, x, np.zeros((8, 2)))
        assert info.qp_failures == 0 and np.all(np.abs(u) <= A_MAX)
        x = A @ x + B @ u
    assert x[1] <= V_MAX + 1e-7


def hard_and_soft(weight):
    """The bilinear test model with an active output row `|y_0| <= 0.2` (the reference asks
    for 0.5): the hard QP at the initial estimate, and the soft one with `weight`."""
    base = constraints_from_system(model().lifting.system,
                                   output_constraints=LinearConstraints(np.eye(1, N), [-0.2], [0.2], ("y0",)))
    z_ref = np.full((HORIZON + 1, N), 0.5)
    x = np.array([0.1, -0.2, 0.1, 0.4])
    out = []
    for config in ({}, {"soft_output_weight": weight, "soft_output_quadratic": 1e-6}):
        ctrl = kbmpc(model(), MPCConfig(**{"horizon": HORIZON, "Q": np.ones(N), "R": 1e-2 * np.ones(M),
                                         "Q_N": np.ones(N), **config}), base, osqp_settings=TIGHT)
        out.append((ctrl, first_qp(ctrl, x, window(z_ref, 0))[3]))
    return out


def test_soft_constraints_are_an_exact_penalty():
    """With the penalty above the hard QP's largest output-row dual, the soft QP's increment is
    the hard one and every slack is zero; below it, the soft QP trades violation for cost."""
    (hard, h), _ = hard_and_soft(1.0)
    assert h.status == QPStatus.SOLVED
    n, n_in = HORIZON * M, hard.problem.constraints.n_input_rows * HORIZON
    dual = np.max(np.abs(h.y[n_in:]))
    assert dual > 1e-2  # the output row is active
    (_, _), (_, s) = hard_and_soft(1.5 * dual)
    assert s.status == QPStatus.SOLVED
    np.testing.assert_allclose(s.x[:n], h.x, atol=1e-6)
    assert np.max(np.abs(s.x[n:])) < 1e-7
    (_, _), (_, s_low) = hard_and_soft(0.5 * dual)
    assert np.max(s_low.x[n:]) > 1e-3


def test_soften_adds_the_penalty_and_keeps_the_hard_rows():
    """`soften`'s QP against numpy: cost `J + rho |e| + sigma e^2` of the free slack
    `e = s_plus - s_minus`, output rows `l <= A_out du + e <= u`, hard rows unchanged; its
    patterns cover every nonzero."""
    lin, u_hat, y_ref, Q, R, Q_N, cons = random_problem(4)
    horizon, m = u_hat.shape
    qp, _ = condense_jit(lin, sensitivities_jit(lin), u_hat, y_ref, Q, R, Q_N, cons)
    rho, sigma = 3.0, 0.25
    soft = jax.jit(lambda qp: soften(qp, cons, horizon, rho, sigma))(qp)
    n, n_s, rng = horizon * m, n_slacks(cons, horizon), np.random.default_rng(0)
    x = rng.normal(size=n + 2 * n_s)
    du, sp, sm = x[:n], x[n : n + n_s], x[n + n_s :]
    P, q, A = (np.asarray(a) for a in (qp.P, qp.q, qp.A))
    want = 0.5 * du @ P @ du + q @ du + rho * np.sum(sp + sm) + sigma * np.sum(sp**2 + sm**2)
    assert float(soft.objective(jnp.asarray(x))) == pytest.approx(want, rel=1e-12)
    rows = A @ du
    rows[len(rows) - n_s :] += sp - sm
    np.testing.assert_allclose(np.asarray(soft.A) @ x, np.concatenate([rows, sp, sm]), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(soft.l), np.concatenate([np.asarray(qp.l), np.zeros(2 * n_s)]))
    np.testing.assert_array_equal(np.asarray(soft.u), np.concatenate([np.asarray(qp.u), np.full(2 * n_s, np.inf)]))
    assert not np.any((np.asarray(soft.A) != 0) & ~constraint_pattern(cons, horizon, soft=True))
    assert not np.any((np.asarray(soft.P) != 0) & ~hessian_pattern(cons, horizon, m, soft=True))


def test_soft_controller_shifts_every_dual_block_one_stage():
    ctrl = double_integrator(horizon=4, soft_output_weight=10.0)
    cons = ctrl.problem.constraints
    n_in, n_out = cons.n_input_rows, cons.n_output_rows
    rows = np.arange(ctrl.backend.n_c)
    blocks = np.split(rows, np.cumsum([4 * n_in, 4 * n_out, 4 * n_out]))  # input, output, s+, s-
    expected = []
    for block, r in zip(blocks, (n_in, n_out, n_out, n_out)):
        stages = block.reshape(4, r)
        expected.append(np.concatenate([stages[1:], stages[-1:]]).ravel())
    np.testing.assert_array_equal(ctrl._shift_duals(rows), np.concatenate(expected))
    np.testing.assert_array_equal(dual_shift_order(cons, 4, soft=True), np.concatenate(expected))
    np.testing.assert_array_equal(dual_shift_order(cons, 4), np.concatenate(expected[:2]))


def test_wall_time_bound_stops_after_the_first_qp():
    """With `max_step_time` ~ 0 a step stops after one QP (the time is checked between QPs),
    keeps that QP's estimate, and says so; without it the same step iterates on."""
    z_ref, _ = bilinear_reference(model(), 20, seed=1)
    x = z_ref[0] + 0.3
    common = {"horizon": HORIZON, "Q": np.ones(N), "R": 1e-6 * np.ones(M), "Q_N": np.ones(N), "iter_max": 10,
              "tol": 1e-12, "defect_tol": None}
    runs = {}
    for label, extra in (("bounded", {"max_step_time": 1e-9}), ("free", {}), ("one QP", {"iter_max": 1})):
        ctrl = kbmpc(model(), MPCConfig(**{**common, **extra}), osqp_settings=TIGHT)
        runs[label] = ctrl.solve(ctrl.init(x), x, window(z_ref, 0))
    plan, info = runs["bounded"]
    assert info.iterations == 1 and info.time_limited and not info.converged and info.qp_failures == 0
    assert runs["free"][1].iterations > 1 and not runs["free"][1].time_limited
    assert not runs["one QP"][1].time_limited
    np.testing.assert_array_equal(plan.u_hat, runs["one QP"][0].u_hat)


def test_non_finite_estimate_gives_a_zero_input_and_a_fresh_start():
    """A state holding NaN inputs fails the QP; the applied input is 0 (inside the limits),
    and the next estimate is `init(x)`'s, so the following step is solved again."""
    ctrl = bilinear_controller(model())
    z_ref, _ = bilinear_reference(ctrl.problem.model, 20)
    x = z_ref[0]
    good = ctrl.init(x)
    broken = MPCState(good.z_hat, jnp.full_like(good.u_hat, jnp.nan), np.full_like(good.y_dual, np.nan))
    u, state, info = ctrl.step(broken, x, window(z_ref, 0))
    assert info.qp_failures == 1 and np.array_equal(u, np.zeros(M))
    assert np.all(np.isfinite(np.asarray(state.u_hat))) and np.all(np.isfinite(state.y_dual))
    _, _, info = ctrl.step(state, x, window(z_ref, 1))
    assert info.qp_failures == 0


def test_config_safety_settings_are_checked_and_kept_by_nmpc_config():
    c = nmpc_config(MPCConfig(soft_output_weight=5.0, soft_output_quadratic=0.5, max_step_time=0.02))
    assert (c.soft_output_weight, c.soft_output_quadratic, c.max_step_time) == (5.0, 0.5, 0.02)
    assert c.iter_max == 50 and MPCConfig().soft_output_weight is None and MPCConfig().max_step_time is None
    assert MPCConfig(soft_output_weight=7.0).soft_output_quadratic == 700.0
    for bad in ({"soft_output_weight": 0.0}, {"soft_output_weight": np.inf}, {"soft_output_quadratic": -1.0},
                {"max_step_time": -0.1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            MPCConfig(**bad)


# --- the training domain -------------------------------------------------------------------


def test_tractor_domain_is_the_jackknife_angle_steering_and_speed():
    """Positions and the heading (over a full turn) are symmetries of the lifting; what is left
    of Table I's box is |theta0 - theta1| <= pi/3, |tan phi| <= tan 0.6, |v| <= 1."""
    tractor = TractorTrailer()
    domain = training_domain(KBM(None, None, None, Lifting(tractor, 2, (), 0), DT))
    G = np.zeros((3, 6))
    G[0, 2], G[0, 3], G[1, 4], G[2, 5] = 1.0, -1.0, 1.0, 1.0
    np.testing.assert_allclose(domain.G, G, atol=1e-12)
    np.testing.assert_allclose(domain.upper, [np.pi / 3, np.tan(0.6), 1.0], rtol=1e-12)
    np.testing.assert_allclose(domain.lower, -domain.upper, rtol=1e-12)
    assert domain.names == ("theta0 - theta1", "tan_phi", "v")
    far = np.array([500.0, -300.0, 7.0, 7.0 - 0.5, 0.5, -0.9])  # far away, after a turn: inside
    assert not outside(domain, far)
    for i, value in ((3, 7.0 - 1.2), (4, 0.75), (5, 1.05)):
        assert outside(domain, np.where(np.arange(6) == i, value, far))
    assert not outside(domain, np.where(np.arange(6) == 5, 1.0 + 0.5 * MARGIN * 2.0, far))


def test_domains_of_other_models():
    """The pendulum: its angle is periodic, its rate bounded; a linear system: its whole box;
    a model without a derivative lifting: none."""
    pendulum = Pendulum()
    domain = training_domain(KBM(None, None, None, Lifting(pendulum, 1, (), 0), DT))
    np.testing.assert_array_equal(domain.G, [[0.0, 1.0]])
    np.testing.assert_allclose(domain.upper, [pendulum.omega_max / 2])
    linear = LinearSystem([[0.0, 1.0], [-1.0, 0.0]], [[0.0], [1.0]], box=2.0)
    domain = training_domain(KBM(None, None, None, Lifting(linear, 1, (), 0), DT))
    np.testing.assert_array_equal(domain.G, np.eye(2))
    np.testing.assert_allclose(domain.upper, [2.0, 2.0])
    assert training_domain(model()) is None


@pytest.fixture(scope="module")
def pendulum_kbm():
    """A pendulum KBM with a derivative lifting (its matrices only need to be stable)."""
    pendulum = Pendulum()
    lifting = build_lifting(pendulum, rho=0, n_samples=200)
    rng = np.random.default_rng(0)
    A = 0.9 * np.eye(lifting.N) + 0.01 * rng.normal(size=(lifting.N, lifting.N))
    B = 0.05 * rng.normal(size=(lifting.N, 1))
    return KBM(jnp.asarray(A), jnp.asarray(B), jnp.zeros((1, lifting.N, lifting.N)), lifting, DT)


def test_leaving_the_domain_is_warned_once_and_counted(pendulum_kbm):
    pendulum = pendulum_kbm.lifting.system
    cfg = MPCConfig(horizon=3, Q=[1.0, 0.1], R=[0.1], Q_N=[1.0, 0.1])
    ctrl = kbmpc(pendulum_kbm, cfg)
    limit = pendulum.omega_max / 2
    inside, beyond = np.array([0.5, 0.5 * limit]), np.array([3.5, 1.5 * limit])  # theta beyond pi is fine
    state = ctrl.init(inside)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, state, info = ctrl.step(state, inside, np.zeros((3, 2)))
    assert not info.out_of_domain
    with pytest.warns(OutOfDomainWarning, match="omega"):
        _, state, info = ctrl.step(state, beyond, np.zeros((3, 2)))
    assert info.out_of_domain
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per controller
        _, state, info = ctrl.step(state, beyond, np.zeros((3, 2)))
    assert info.out_of_domain and np.all(np.isfinite(info.cost))
    assert kbmpc(pendulum_kbm, cfg, domain=None).domain is None

    # In closed loop: the count is the number of plant states outside, counted independently.
    with pytest.warns(OutOfDomainWarning):
        r = run_closed_loop(kbmpc(pendulum_kbm, cfg), pendulum, np.zeros((21, 2)), beyond, dt=DT)
    expected = int(np.sum(np.abs(r.x[:-1, 1]) > limit * (1 + 2 * MARGIN)))
    assert r.metrics["out_of_domain_steps"] == expected > 0
    assert r.metrics["max_input_violation"] == 0.0 and np.all(np.isfinite(r.u))


def test_hard_default_is_unchanged_by_the_safety_settings():
    """With no safety setting the backend's QP has the increments only and no slack rows."""
    ctrl = double_integrator()
    assert ctrl.backend.n == 8 and ctrl.backend.n_c == 8 * 2 and ctrl.problem.soft_weight is None
    state = ctrl.init(np.zeros(2))
    _, _, info = ctrl.step(state, np.zeros(2), np.zeros((8, 2)))
    assert info.slack == 0.0 and not info.time_limited and not info.out_of_domain
    assert info.status in ("solved", "solved inaccurate")
    with pytest.raises(ValueError, match="P_pattern"):
        OSQPBackend(2, np.ones((1, 2), bool), np.zeros((2, 2), bool))
