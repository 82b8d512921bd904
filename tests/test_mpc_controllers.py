"""The iterative-QP controllers: fixed points, exact tracking with the true model, the OSQP
failure path, input clipping, no recompilation, and NMPC against CasADi + IPOPT."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CONTROLLER_HORIZON as HORIZON
from helpers import CONTROLLER_M as M
from helpers import CONTROLLER_N as N
from helpers import bilinear_controller, bilinear_reference, random_kbm, stable_kbm, window

from kbjax.errors import InvalidInputError
from kbjax.mpc import Constraints, MPCConfig, constraints_from_system, kbmpc, lmpc, nmpc
from kbjax.mpc import controllers as controllers_module


@pytest.fixture(scope="module")
def model():
    return stable_kbm()


@pytest.fixture(scope="module")
def controller(model):
    return bilinear_controller(model)


def test_bilinear_kbmpc_tracks_a_reachable_reference(model, controller):
    """Plant = prediction model; the reference is one of its trajectories; R ~ 0: the iterated
    QPs must reproduce the reference inputs and track it exactly."""
    z_ref, us = bilinear_reference(model, 40)
    x = z_ref[0]
    state = controller.init(x)
    errors, inputs = [], []
    for t in range(30):
        u, state, info = controller.step(state, x, window(z_ref, t))
        assert info.converged and info.qp_failures == 0
        x = np.asarray(model.step(jnp.asarray(x), jnp.asarray(u)))
        errors.append(np.max(np.abs(x - z_ref[t + 1])))
        inputs.append(u)
    assert max(errors) < 1e-5
    np.testing.assert_allclose(inputs, us[:30], atol=1e-4)


def test_converged_estimate_is_a_fixed_point(model, controller):
    z_ref, _ = bilinear_reference(model, 20, seed=1)
    x = z_ref[0] + 0.05
    plan, info = controller.solve(controller.init(x), x, window(z_ref, 0))
    assert info.converged and info.iterations > 1
    again, info2 = controller.solve(plan, x, window(z_ref, 0))
    assert info2.iterations == 1 and info2.step_norm < 1e-8
    np.testing.assert_allclose(again.u_hat, plan.u_hat, atol=1e-8)
    np.testing.assert_allclose(again.z_hat, plan.z_hat, atol=1e-8)
    # the converged estimate is a trajectory of the model from lift(x)
    z = np.asarray(plan.z_hat)
    np.testing.assert_allclose(z[0], x, atol=1e-12)
    f = jax.vmap(model.step)(plan.z_hat[:-1], plan.u_hat)
    np.testing.assert_allclose(z[1:], f, atol=1e-9)


def numpy_rollout(model, x, us):
    """The bilinear model's trajectory from `x` under `us`, in numpy."""
    A, B, H = (np.asarray(a) for a in (model.A, model.B, model.H))
    z = [np.asarray(x, np.float64)]
    for u in us:
        z.append(A @ z[-1] + B @ u + np.einsum("j,jnk,k->n", u, H, z[-1]))
    return np.array(z)


def test_kbm_rollout_matches_numpy():
    """`KBM.rollout` against `KBM.step`'s equation in numpy, for three inputs, jitted and not."""
    kbm = random_kbm(n=5, m=3, seed=2)
    rng = np.random.default_rng(2)
    z0, us = rng.normal(size=5), 0.3 * rng.normal(size=(7, 3))
    expected = numpy_rollout(kbm, z0, us)
    rollout = type(kbm).rollout
    for fn in (rollout, jax.jit(rollout)):
        np.testing.assert_allclose(fn(kbm, jnp.asarray(z0), jnp.asarray(us)), expected, rtol=1e-12, atol=1e-12)


def numpy_stage_residuals(model, x, z_hat, us):
    """`|z_hat[k+1] - step(z_k, u_k)|` with `z_0 = x` and `z_k = z_hat[k]` beyond, and
    `|z_hat[0] - x|`: `(N_p + 1, N)`, in numpy."""
    A, B, H = (np.asarray(a) for a in (model.A, model.B, model.H))
    starts = np.concatenate([np.asarray(x)[None], z_hat[1:-1]])
    predicted = starts @ A.T + us @ B.T + np.einsum("kj,jnl,kl->kn", us, H, starts)
    return np.abs(np.concatenate([(z_hat[0] - x)[None], z_hat[1:] - predicted]))


def test_defect_test_stops_at_a_trajectory_of_the_model(model):
    """With `defect_tol`, the iterations stop once every stage of the estimate follows from the
    one before by the model to that tolerance: `info.defect` is the largest of the stage
    residuals computed independently in numpy (C = I here), and the plan's rollout is close."""
    controller = bilinear_controller(model, defect_tol=1e-3)
    z_ref, _ = bilinear_reference(model, 20, seed=1)
    x = z_ref[0] + 0.05
    plan, info = controller.solve(controller.init(x), x, window(z_ref, 0))
    z_hat, u_hat = np.asarray(plan.z_hat), np.asarray(plan.u_hat)
    residuals = numpy_stage_residuals(model, x, z_hat, u_hat)
    assert info.converged and info.step_norm > controller.config.tol
    assert 0 < info.defect < 1e-3
    assert info.defect == pytest.approx(residuals.max(), rel=1e-9, abs=1e-14)
    assert np.max(np.abs(numpy_rollout(model, x, u_hat) - z_hat)) < 2e-2
    # Without the defect test the same problem takes more QPs, to a plan within the tolerance.
    strict, info_strict = bilinear_controller(model).solve(controller.init(x), x, window(z_ref, 0))
    assert info_strict.iterations > info.iterations
    np.testing.assert_allclose(plan.z_hat, strict.z_hat, atol=2e-2)


def test_estimate_defect_is_the_largest_stage_residual(model):
    """`estimate_defect` of the model's own rollout is 0 (to rounding); of an estimate built
    stage by stage as the model's step plus `delta` in one output, it is `delta` (each stage's
    residual), as numpy computes it, while the estimate's distance from the rollout adds the
    residuals up over the stages; jit and no jit agree."""
    controller = bilinear_controller(model, defect_tol=1e-3)
    rng = np.random.default_rng(3)
    x, us = rng.normal(size=N), 0.2 * rng.normal(size=(HORIZON, M))
    rollout = numpy_rollout(model, x, us)
    delta = 1e-4 * np.eye(N)[2]
    shot = [x]
    for k in range(HORIZON):
        shot.append(numpy_rollout(model, shot[-1], us[k : k + 1])[1] + delta)
    shot = np.array(shot)
    defect = controllers_module.estimate_defect
    for fn in (defect, jax.jit(defect)):
        on_rollout = fn(controller.problem, jnp.asarray(x), jnp.asarray(rollout), jnp.asarray(us))
        assert float(on_rollout) < 1e-12
        got = float(fn(controller.problem, jnp.asarray(x), jnp.asarray(shot), jnp.asarray(us)))
        assert got == pytest.approx(numpy_stage_residuals(model, x, shot, us).max(), rel=1e-9)
        assert got == pytest.approx(1e-4, rel=1e-6)
    assert np.max(np.abs(shot - rollout)) > 3e-4


def test_infeasible_qp_falls_back_to_the_shifted_plan(model):
    """An extra row `omega >= 2` contradicts the box `|omega| <= 1`: every QP is infeasible."""
    base = constraints_from_system(model.lifting.system)
    E = np.concatenate([base.E, np.zeros((1, N))])
    F = np.concatenate([base.F, [[1.0, 0.0]]])
    cons = Constraints(E, F, np.append(base.lower, 2.0), np.append(base.upper, np.inf))
    ctrl = bilinear_controller(model, cons)
    z_ref, _ = bilinear_reference(model, 20)
    plan0 = np.array([[0.5, -3.0]] * HORIZON) + np.arange(HORIZON)[:, None] * [0.01, 0.0]
    state = ctrl.init(z_ref[0])
    state = controllers_module.MPCState(state.z_hat, jnp.asarray(plan0), state.y_dual)
    x = z_ref[0]
    for t in range(3):
        u, state, info = ctrl.step(state, x, window(z_ref, t))
        assert info.qp_failures == 1 and info.iterations == 0 and not info.converged
        assert info.status == "primal infeasible"
        np.testing.assert_array_equal(u, np.clip(plan0[min(t, HORIZON - 1)], -1.0, 1.0))
        x = np.asarray(model.step(jnp.asarray(x), jnp.asarray(u)))
        assert np.all(np.isfinite(x))


def test_non_finite_state_is_a_counted_failure(model, controller):
    z_ref, _ = bilinear_reference(model, 20)
    state = controller.init(z_ref[0])
    u0, state, _ = controller.step(state, z_ref[0], window(z_ref, 0))
    planned = np.asarray(state.u_hat[0])
    u, state, info = controller.step(state, np.full(N, np.nan), window(z_ref, 1))
    assert info.qp_failures == 1 and info.status == "non-finite QP data"
    np.testing.assert_array_equal(u, np.clip(planned, -1.0, 1.0))
    assert np.all(np.isfinite(np.asarray(state.z_hat)))
    # the next finite measurement is solved normally again
    _, _, info = controller.step(state, z_ref[1], window(z_ref, 1))
    assert info.qp_failures == 0 and info.converged


def test_inputs_are_clipped_to_the_physical_limits(model):
    """The QP's input rows allow |u| <= 5, the system's limits are 1: the plan may exceed them,
    the applied input never does."""
    system = model.lifting.system
    cons = constraints_from_system(system, input_bounds=(-5 * np.ones(M), 5 * np.ones(M)))
    ctrl = bilinear_controller(model, cons)
    z_ref = np.array([[3.0, -3.0, 2.0, 1.0]] * (HORIZON + 1))
    state = ctrl.init(np.zeros(N))
    u, state, info = ctrl.step(state, np.zeros(N), window(z_ref, 0))
    plan, _ = ctrl.solve(ctrl.init(np.zeros(N)), np.zeros(N), window(z_ref, 0))
    assert np.max(np.abs(np.asarray(plan.u_hat[0]))) > 1.0
    np.testing.assert_array_equal(u, np.clip(np.asarray(plan.u_hat[0]), -1.0, 1.0))


def test_no_recompilation_across_steps(model, controller):
    z_ref, _ = bilinear_reference(model, 20)
    state, x = controller.init(z_ref[0]), z_ref[0]
    for t in range(2):
        _, state, _ = controller.step(state, x, window(z_ref, t))
    jitted = (controllers_module._qp, controllers_module._update)
    sizes = [f._cache_size() for f in jitted]
    for t in range(2, 6):
        _, state, _ = controller.step(state, z_ref[t] + 0.01 * t, window(z_ref, t))
    assert [f._cache_size() for f in jitted] == sizes


def test_float32_steps_do_not_recompile_and_nonlinear_models_are_refused(model, tractor):
    """`precision="float32"` (`kbjax.mpc.precision`): the estimate is float32 from step to step,
    so the second step reuses the first one's compilation; the input is float64. A nonlinear
    prediction model (LMPC's) or an unknown precision is refused."""
    config = MPCConfig(horizon=HORIZON, Q=np.ones(N), R=1e-2 * np.ones(M), Q_N=np.ones(N))
    ctrl = kbmpc(model, config, precision="float32")
    z_ref, _ = bilinear_reference(model, 20)
    state = ctrl.init(z_ref[0])
    assert state.z_hat.dtype == state.u_hat.dtype == jnp.float32
    u, state, _ = ctrl.step(state, z_ref[0], window(z_ref, 0))
    jitted = (controllers_module._qp, controllers_module._update)
    sizes = [f._cache_size() for f in jitted]
    for t in range(1, 4):
        u, state, info = ctrl.step(state, z_ref[t], window(z_ref, t))
        assert u.dtype == np.float64 and info.qp_failures == 0
    assert state.z_hat.dtype == jnp.float32 and [f._cache_size() for f in jitted] == sizes
    nominal = lmpc(tractor).problem.model
    with pytest.raises(InvalidInputError, match="float32"):
        controllers_module.IterativeMPC(nominal, tractor, precision="float32")
    with pytest.raises(InvalidInputError, match="precision"):
        kbmpc(model, config, precision="float16")


# --- NMPC on the tractor-trailer ----------------------------------------------------------


@pytest.fixture(scope="module")
def tractor_nmpc(tractor):
    return nmpc(tractor)


def tractor_problems(tractor):
    """`(x0, y_ref (20, 8))`: a turn from a perturbed start; one asking for v above v_max and a
    large steering angle (constraints active); one reversing."""
    out = []
    for x0, v_ref, turn in [((0.0, 0.0, 0.1, 0.0, 0.05, 0.5), 0.6, 0.3),
                            ((1.0, -0.5, 0.3, 0.2, 0.0, 0.8), 1.4, 1.2),
                            ((0.0, 0.0, 0.0, 0.1, 0.0, -0.4), -0.6, -0.4)]:
        t = 0.05 * np.arange(1, 21)
        heading = x0[2] + turn * t / t[-1]
        xs = np.stack([x0[0] + v_ref * t * np.cos(heading), x0[1] + v_ref * t * np.sin(heading),
                       heading, heading - 0.05, np.full(20, 0.1), np.full(20, v_ref)], axis=1)
        y = np.asarray(jax.vmap(tractor.output)(jnp.asarray(xs)))
        out.append((np.array(x0), y))
    return out


def test_nmpc_fixed_point(tractor, tractor_nmpc):
    x0, y_ref = tractor_problems(tractor)[0]
    plan, info = tractor_nmpc.solve(tractor_nmpc.init(x0), x0, y_ref)
    assert info.converged
    again, info2 = tractor_nmpc.solve(plan, x0, y_ref)
    assert info2.iterations == 1 and info2.step_norm < 1e-6
    np.testing.assert_allclose(again.u_hat, plan.u_hat, atol=1e-6)


def casadi_nmpc(tractor, x0, y_ref, config):
    """The same NLP (eq. 14 with the nominal RK4 model) by multiple shooting in CasADi + IPOPT."""
    ca = pytest.importorskip("casadi")
    l0, lH, l1, dt = tractor.l0, tractor.lH, tractor.l1, 0.05

    def f(x, u):
        th0, th1, tp, v = x[2], x[3], x[4], x[5]
        return ca.vertcat(v * ca.cos(th0), v * ca.sin(th0), v * tp / l0,
                          v * (ca.sin(th0 - th1) - tp * ca.cos(th0 - th1) * lH / l0) / l1, u[0], u[1])

    def rk4(x, u):
        k1 = f(x, u)
        k2 = f(x + dt / 2 * k1, u)
        k3 = f(x + dt / 2 * k2, u)
        k4 = f(x + dt * k3, u)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def h(x):
        return ca.vertcat(x, x[0] - lH * ca.cos(x[2]) - l1 * ca.cos(x[3]),
                          x[1] - lH * ca.sin(x[2]) - l1 * ca.sin(x[3]))

    opti = ca.Opti()
    X, U = opti.variable(6, HORIZON_T + 1), opti.variable(2, HORIZON_T)
    opti.subject_to(X[:, 0] == x0)
    J = 0
    for k in range(HORIZON_T):
        opti.subject_to(X[:, k + 1] == rk4(X[:, k], U[:, k]))
        opti.subject_to(opti.bounded(-tractor.omega_max, U[0, k], tractor.omega_max))
        opti.subject_to(opti.bounded(-tractor.a_max, U[1, k], tractor.a_max))
        J += ca.mtimes([U[:, k].T, config.R, U[:, k]])
        x = X[:, k + 1]
        opti.subject_to(opti.bounded(-np.tan(tractor.phi_max), x[4], np.tan(tractor.phi_max)))
        opti.subject_to(opti.bounded(-tractor.v_max, x[5], tractor.v_max))
        opti.subject_to(opti.bounded(-tractor.jackknife_max, x[2] - x[3], tractor.jackknife_max))
        e = h(x) - y_ref[k]
        J += ca.mtimes([e.T, config.Q_N if k == HORIZON_T - 1 else config.Q, e])
    opti.minimize(J)
    opti.set_initial(X, np.tile(x0[:, None], (1, HORIZON_T + 1)))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "tol": 1e-12, "sb": "yes"})
    sol = opti.solve()
    return float(sol.value(J)), np.asarray(sol.value(U)).T


HORIZON_T = 20


def test_nmpc_matches_casadi_ipopt(tractor, tractor_nmpc):
    pytest.importorskip("casadi")
    for x0, y_ref in tractor_problems(tractor):
        plan, info = tractor_nmpc.solve(tractor_nmpc.init(x0), x0, y_ref)
        assert info.converged and info.qp_failures == 0
        cost_ref, u_ref = casadi_nmpc(tractor, x0, y_ref, tractor_nmpc.config)
        assert abs(info.cost - cost_ref) <= 1e-4 * max(1.0, cost_ref)
        np.testing.assert_allclose(plan.u_hat, u_ref, atol=1e-3)


def test_ipopt_nmpc_matches_the_handwritten_nlp_and_nmpc_with_slip(tractor):
    """`IpoptNMPC` (the benchmark's baseline) solves the NLP written out above, and with slip
    parameters the same problem as `nmpc(params=...)`."""
    pytest.importorskip("casadi")
    from kbjax.mpc.ipopt_nmpc import IpoptNMPC

    ipopt = IpoptNMPC(tractor, 0.05, ipopt_options={"tol": 1e-12})
    slip = tractor.make_params(mu=0.98, kappa=0.94)
    ipopt_slip = IpoptNMPC(tractor, 0.05, params=slip, ipopt_options={"tol": 1e-12})
    sqp_slip = nmpc(tractor, 0.05, params=slip)
    for x0, y_ref in tractor_problems(tractor):
        plan, info = ipopt.solve(ipopt.init(x0), x0, y_ref)
        cost_ref, u_ref = casadi_nmpc(tractor, x0, y_ref, ipopt.config)
        assert info.converged and info.cost == pytest.approx(cost_ref, rel=1e-8, abs=1e-10)
        np.testing.assert_allclose(plan.u_hat, u_ref, atol=1e-6)
        plan, info = ipopt_slip.solve(ipopt_slip.init(x0), x0, y_ref)
        sqp_plan, sqp_info = sqp_slip.solve(sqp_slip.init(x0), x0, y_ref)
        assert sqp_info.converged and abs(info.cost - sqp_info.cost) <= 1e-4 * max(1.0, info.cost)
        np.testing.assert_allclose(plan.u_hat, sqp_plan.u_hat, atol=1e-3)


@pytest.mark.slow
def test_fatrop_nmpc_matches_ipopt_nmpc(tractor):
    """CasADi + fatrop (structure detection on the stage-ordered NLP) solves the same problem as
    CasADi + IPOPT: the same first input on each test problem, and the same closed loop over
    a few steps of a reversing reference against a slipping plant."""
    pytest.importorskip("casadi")
    from kbjax.closed_loop import run_closed_loop
    from kbjax.mpc.ipopt_nmpc import IpoptNMPC

    ipopt = IpoptNMPC(tractor, 0.05, ipopt_options={"tol": 1e-10})
    fatrop = IpoptNMPC(tractor, 0.05, solver="fatrop", ipopt_options={"tol": 1e-10})
    assert (ipopt.name, fatrop.name) == ("ipopt-nmpc", "fatrop-nmpc")
    for x0, y_ref in tractor_problems(tractor):
        (plan_i, info_i), (plan_f, info_f) = (c.solve(c.init(x0), x0, y_ref) for c in (ipopt, fatrop))
        assert info_i.converged and info_f.converged
        np.testing.assert_allclose(plan_f.u_hat[0], plan_i.u_hat[0], atol=1e-5)
        assert info_f.cost == pytest.approx(info_i.cost, rel=1e-6)
    x0, y_ref = tractor_problems(tractor)[2]
    y_ref = np.concatenate([np.asarray(tractor.output(jnp.asarray(x0)))[None], y_ref])
    slip = tractor.make_params(mu=0.98, kappa=0.94)
    runs = [run_closed_loop(c, tractor, y_ref, x0 + [0.0, 0.05, 0.0, 0.0, 0.0, 0.0], slip, 0.05, steps=8)
            for c in (ipopt, fatrop)]
    assert all(r.metrics["qp_failures"] == 0 for r in runs)
    np.testing.assert_allclose(runs[1].u, runs[0].u, atol=1e-5)
    np.testing.assert_allclose(runs[1].x, runs[0].x, atol=1e-6)


def test_ipopt_nmpc_rejects_an_unknown_solver(tractor):
    from kbjax.mpc.ipopt_nmpc import IpoptNMPC

    with pytest.raises(InvalidInputError, match="'ipopt' or 'fatrop'"):
        IpoptNMPC(tractor, solver="snopt")


def test_ipopt_nmpc_rejects_other_systems(model):
    pytest.importorskip("casadi")
    from kbjax.mpc.ipopt_nmpc import IpoptNMPC

    with pytest.raises(NotImplementedError, match="tractor-trailer"):
        IpoptNMPC(model.lifting.system)


def test_with_timings_reports_every_stage_of_a_step(model, controller):
    """The benchmark hook: the stages of each jitted call and QP solve, in order, from a copy
    of the controller; the controller itself reports nothing and steps the same."""
    z_ref, _ = bilinear_reference(model, 20)
    stages = []
    timed = controller.with_timings(lambda stage, seconds: stages.append((stage, seconds)))
    state = controller.init(z_ref[0])
    u, _, info = timed.step(state, z_ref[0], window(z_ref, 0))
    names = [name for name, _ in stages]
    assert names[0] == "qp_build" and names.count("solve") == info.iterations + info.qp_failures >= 1
    assert names.count("update") == info.iterations and names.count("qp_build") == names.count("solve")
    assert all(seconds >= 0 for _, seconds in stages)
    u_plain, _, _ = controller.step(state, z_ref[0], window(z_ref, 0))
    assert len(stages) == len(names)
    np.testing.assert_allclose(u_plain, u, rtol=0, atol=1e-4)
