"""RK4 simulation: closed forms, convergence order, scipy, batching, jit, retracing, bad input."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from kbjax import rk4_step, rollout, simulate
from kbjax.dataset import generate_dataset
from kbjax.systems import ControlAffineSystem, TractorTrailer


def constant_inputs(k, steps, omega=0.0, a=0.0):
    return np.broadcast_to(np.array([omega, a]), (k, steps, 2)).copy()


# --- closed forms ------------------------------------------------------------------------------
def test_straight_line_is_exact(tractor):
    """tan(phi) = 0, u = 0: x0 = x0(0) + mu v t cos(theta0) and the jack-knife angle decays as
    tan(d/2) = tan(d0/2) exp(-mu v t / l1)."""
    rng = np.random.default_rng(0)
    k, steps, dt = 16, 60, 0.05
    x0 = np.column_stack(
        [
            rng.uniform(-10, 10, (k, 2)),
            rng.uniform(-3, 3, k),
            np.zeros(k),
            np.zeros(k),
            rng.uniform(-1, 1, k),
        ]
    )
    x0[:, 3] = x0[:, 2] - rng.uniform(-1, 1, k)
    mu = rng.uniform(0.5, 1.5, k)
    xs = simulate(
        tractor, x0, constant_inputs(k, steps), tractor.make_params(mu=mu, kappa=0.94), dt
    )
    t = dt * np.arange(steps + 1)[None, :]
    speed = (mu * x0[:, 5])[:, None]
    np.testing.assert_allclose(
        xs[..., 0], x0[:, :1] + speed * t * np.cos(x0[:, 2:3]), rtol=0, atol=1e-12
    )
    np.testing.assert_allclose(
        xs[..., 1], x0[:, 1:2] + speed * t * np.sin(x0[:, 2:3]), rtol=0, atol=1e-12
    )
    np.testing.assert_array_equal(xs[..., 2], np.broadcast_to(x0[:, 2:3], (k, steps + 1)))
    np.testing.assert_array_equal(xs[..., 4:], np.broadcast_to(x0[:, None, 4:], (k, steps + 1, 2)))
    d0 = (x0[:, 2] - x0[:, 3])[:, None]
    d = 2 * np.arctan(np.tan(d0 / 2) * np.exp(-speed * t / tractor.l1))
    np.testing.assert_allclose(xs[..., 2] - xs[..., 3], d, rtol=0, atol=1e-10)


def test_constant_steering_drives_a_circle(tractor):
    """Constant tan(phi) and v: theta0 turns at w = mu v tan(kappa phi) / l0 and the tractor
    axle runs on a circle of radius l0 / tan(kappa phi); theta1 against solve_ivp."""
    k, steps, dt = 4, 200, 0.05
    tan_phi = np.array([0.3, -0.5, 0.6, 0.1])
    v = np.array([1.0, 0.8, -0.6, 0.5])
    mu, kappa = np.array([0.97, 0.99, 1.2, 0.8]), np.array([0.94, 1.0, 0.9, 1.1])
    x0 = np.column_stack(
        [
            [1.0, -2.0, 3.0, 0.0],
            [0.5, 4.0, -1.0, 2.0],
            [0.3, -2.0, 1.0, 3.0],
            [0.1, -2.2, 1.5, 2.5],
            tan_phi,
            v,
        ]
    )
    xs = simulate(
        tractor, x0, constant_inputs(k, steps), tractor.make_params(mu=mu, kappa=kappa), dt
    )
    t = dt * np.arange(steps + 1)[None, :]
    tan_kphi = np.tan(kappa * np.arctan(tan_phi))[:, None]
    w = (mu * v)[:, None] * tan_kphi / tractor.l0
    radius = tractor.l0 / tan_kphi  # signed: positive turns left
    th = x0[:, 2:3] + w * t
    np.testing.assert_allclose(xs[..., 2], th, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        xs[..., 0], x0[:, :1] + radius * (np.sin(th) - np.sin(x0[:, 2:3])), rtol=0, atol=1e-11
    )
    np.testing.assert_allclose(
        xs[..., 1], x0[:, 1:2] - radius * (np.cos(th) - np.cos(x0[:, 2:3])), rtol=0, atol=1e-11
    )
    for i in range(k):

        def th1_rate(_, th1, i=i):
            d = x0[i, 2] + w[i, 0] * _ - th1
            return (
                mu[i]
                * v[i]
                * (np.sin(d) - tan_kphi[i, 0] * np.cos(d) * tractor.lH / tractor.l0)
                / tractor.l1
            )

        ref = solve_ivp(
            th1_rate,
            (0, t[0, -1]),
            [x0[i, 3]],
            method="DOP853",
            t_eval=t[0],
            rtol=1e-12,
            atol=1e-12,
        )
        np.testing.assert_allclose(xs[i, :, 3], ref.y[0], rtol=0, atol=1e-9)


@pytest.fixture(scope="module")
def nonlinear_case():
    """Two hard-steering, accelerating tractor-trailer trajectories, inputs changing every 0.4 s."""
    x0 = np.array([[0.0, 0.0, 0.3, -0.5, 0.4, 0.9], [2.0, -1.0, -2.5, -2.0, -0.6, -1.0]])
    rng = np.random.default_rng(1)
    us = rng.uniform(-2, 2, (2, 10, 2))
    params = TractorTrailer().make_params(mu=np.array([0.97, 1.1]), kappa=np.array([0.94, 0.9]))
    return x0, us, params, 0.4


def test_rk4_converges_with_fourth_order(tractor, nonlinear_case):
    x0, us, params, hold = nonlinear_case

    step = eqx.filter_jit(rk4_step)  # one compilation serves every dt

    def final_state(substeps):  # each input held over `substeps` RK4 steps of hold / substeps
        x, dt = jnp.asarray(x0.T), jnp.float64(hold / substeps)
        for u in np.moveaxis(us, 0, -1):
            for _ in range(substeps):
                x = step(tractor, x, u, params, dt)
        return np.asarray(x).T

    reference = final_state(128)
    errors = [np.max(np.abs(final_state(m) - reference)) for m in (2, 4, 8)]
    orders = np.log2(np.array(errors[:-1]) / np.array(errors[1:]))
    assert errors[-1] > 1e-11, "errors this small would measure rounding, not truncation"
    assert np.all((orders >= 3.7) & (orders <= 4.3)), orders


def test_tractor_matches_solve_ivp(tractor, numpy_reference, nonlinear_case):
    """RK4 at 20 steps per held input against DOP853 integrated across each hold separately."""
    rhs_np, _ = numpy_reference
    x0, us, params, hold = nonlinear_case
    xs = simulate(tractor, x0, np.repeat(us, 20, axis=1), params, hold / 20)[:, ::20]
    for i in range(len(x0)):
        state, ref = x0[i], [x0[i]]
        for u in us[i]:
            sol = solve_ivp(
                lambda _, x, u=u, i=i: rhs_np(x, u, params.mu[i], params.kappa[i]),
                (0, hold),
                state,
                method="DOP853",
                rtol=1e-12,
                atol=1e-12,
            )
            state = sol.y[:, -1]
            ref.append(state)
        np.testing.assert_allclose(xs[i], np.array(ref), rtol=0, atol=1e-8)  # RK4 error: 2e-9


def test_gradient_with_respect_to_mu_is_the_closed_form(tractor):
    """On the straight line x0(T) = x0(0) + mu v T cos(theta0): d x0(T) / d mu = v T cos(theta0)."""
    x0 = jnp.array([1.0, 2.0, 0.7, 0.4, 0.0, 0.8])
    us = jnp.zeros((30, 2))

    def final_x(mu):
        return rollout(tractor, x0, us, tractor.make_params(mu=mu, kappa=0.94), 0.05)[-1, 0]

    # Forward mode: reverse mode through the scan takes several times longer to compile.
    slope = jax.jit(lambda mu: jax.jvp(final_x, (mu,), (1.0,))[1])(0.98)
    np.testing.assert_allclose(slope, 0.8 * 1.5 * math.cos(0.7), rtol=1e-13)


# --- the pendulum and a user-defined system -------------------------------------------------
def test_pendulum_matches_solve_ivp(pendulum):
    """Large swings under random torques held 0.02 s, each hold in 4 RK4 steps."""
    rng = np.random.default_rng(2)
    k, steps, dt = 3, 100, 0.02
    x0 = np.array([[0.5, 0.0], [2.5, -1.0], [-3.0, 3.0]])
    us = rng.uniform(-5, 5, (k, steps, 1))
    mass, damping = np.array([1.0, 0.7, 1.3]), np.array([0.1, 0.0, 0.5])
    params = pendulum.make_params(mass=mass, damping=damping)
    xs = simulate(pendulum, x0, np.repeat(us, 4, axis=1), params, dt / 4)[:, ::4]
    g_l, inertia = pendulum.gravity / pendulum.length, mass * pendulum.length**2
    for i in range(k):
        state, ref = x0[i], [x0[i]]
        for u in us[i, :, 0]:

            def rhs(_, x, u=u, i=i):
                return [x[1], -g_l * np.sin(x[0]) + (u - damping[i] * x[1]) / inertia[i]]

            state = solve_ivp(rhs, (0, dt), state, method="DOP853", rtol=1e-13, atol=1e-13).y[:, -1]
            ref.append(state)
        np.testing.assert_allclose(xs[i], np.array(ref), rtol=0, atol=1e-8)


def test_pendulum_small_angles_are_a_damped_oscillator(pendulum):
    """theta0 = 1e-4: theta'' + (b / m l^2) theta' + (g / l) theta = 0 up to O(theta0^3)."""
    mass, damping, dt, steps = 1.0, 0.3, 0.005, 1000
    xs = simulate(
        pendulum,
        np.array([[1e-4, 0.0]]),
        np.zeros((1, steps, 1)),
        pendulum.make_params(mass=mass, damping=damping),
        dt,
    )[0]
    zeta_w = damping / (mass * pendulum.length**2) / 2
    wd = math.sqrt(pendulum.gravity / pendulum.length - zeta_w**2)
    t = dt * np.arange(steps + 1)
    theta = 1e-4 * np.exp(-zeta_w * t) * (np.cos(wd * t) + zeta_w / wd * np.sin(wd * t))
    # RK4's error here is 6e-13, the neglected nonlinearity's below 3e-13.
    np.testing.assert_allclose(xs[:, 0], theta, rtol=0, atol=1.5e-12)


class LeakyIntegratorParams(eqx.Module):
    leak: float = 0.0


class LeakyIntegrator(ControlAffineSystem):
    """dx/dt = -leak x + u: a system written by a user, outside kbjax."""

    name = "leaky_integrator"
    state_names = ("x",)
    input_names = ("u",)
    output_names = ("x",)
    param_names = ("leak",)

    def drift(self, x, params):
        return -params.leak * x

    def input_matrix(self, x, params):
        return np.ones((1, 1))

    def make_params(self, leak=0.0):
        return LeakyIntegratorParams(leak=leak)

    @property
    def input_bounds(self):
        return np.array([-1.0]), np.array([1.0])

    def state_box(self):
        return np.array([-1.0]), np.array([1.0])

    def training_param_ranges(self):
        return {"leak": (0.0, 1.0)}


def test_user_defined_system_runs_through_simulate():
    system = LeakyIntegrator()
    rng = np.random.default_rng(3)
    steps, dt = 50, 0.1
    us = rng.uniform(-1, 1, (2, steps, 1))
    x0 = np.array([[0.5], [-0.2]])
    xs = simulate(system, x0, us, system.make_params(leak=np.array([0.0, 0.5])), dt)
    # leak = 0: RK4 integrates a piecewise-constant rate exactly.
    np.testing.assert_allclose(
        xs[0, :, 0], 0.5 + dt * np.concatenate([[0], np.cumsum(us[0, :, 0])]), atol=1e-13
    )
    # leak = 0.5: the exact zero-order-hold discretisation, to RK4's local error of about
    # (leak dt)^5 / 120 (|x| + |u| / leak) = 8e-9 a step.
    decay, x, exact = math.exp(-0.05), -0.2, [-0.2]
    for u in us[1, :, 0]:
        x = decay * x + (1 - decay) / 0.5 * u
        exact.append(x)
    np.testing.assert_allclose(xs[1, :, 0], exact, atol=steps * 8e-9)
    data = generate_dataset(system, 5, 3, dt, seed=0)
    assert data.x.shape == (5, 4, 1) and np.all(
        (data.params["leak"] >= 0) & (data.params["leak"] <= 1)
    )


# --- batching, jit, per-trajectory parameters ------------------------------------------------
def test_batch_equals_a_loop_of_single_trajectories(tractor, small_dataset):
    x0, us = small_dataset.x[:6, 0], small_dataset.u[:6]
    params = tractor.make_params(
        mu=small_dataset.params["mu"][:6], kappa=small_dataset.params["kappa"][:6]
    )
    batch = simulate(tractor, x0, us, params, 0.05)
    for i in range(6):
        one = simulate(
            tractor, x0[i : i + 1], us[i : i + 1], jax.tree.map(lambda p, i=i: p[i], params), 0.05
        )
        np.testing.assert_allclose(batch[i], one[0], rtol=1e-13, atol=1e-13)


def test_vmap_of_one_sample_equals_the_batch_layout(tractor, small_dataset):
    x0, us = small_dataset.x[:6, 0], small_dataset.u[:6]
    mu, kappa = small_dataset.params["mu"][:6], small_dataset.params["kappa"][:6]

    def one(x0, us, mu, kappa):  # x0: (6,), us: (S, 2)
        return rollout(tractor, x0, us, tractor.make_params(mu=mu, kappa=kappa), 0.05)

    mapped = jax.jit(jax.vmap(one))(x0, us, mu, kappa)
    batch = jax.jit(one)(x0.T, np.moveaxis(us, 0, -1), mu, kappa)  # (S+1, 6, K)
    np.testing.assert_allclose(mapped, np.transpose(batch, (2, 0, 1)), rtol=1e-13, atol=1e-13)


def test_jit_equals_eager(tractor, small_dataset):
    x0, us = small_dataset.x[:3, 0], small_dataset.u[:3, :4]
    params = tractor.make_params(mu=jnp.asarray(small_dataset.params["mu"][:3]), kappa=0.94)
    jitted = simulate(tractor, x0, us, params, 0.05)
    with jax.disable_jit():
        eager = rollout(
            tractor, jnp.asarray(x0.T), jnp.asarray(np.moveaxis(us, 0, -1)), params, 0.05
        )
    np.testing.assert_allclose(jitted, np.transpose(eager, (2, 0, 1)), rtol=1e-13, atol=1e-13)


def test_each_trajectory_uses_its_own_mu(tractor):
    x0 = np.tile([0.0, 0.0, 0.2, 0.1, 0.3, 1.0], (2, 1))
    us = constant_inputs(2, 40, omega=0.5, a=0.5)
    both = simulate(
        tractor, x0, us, tractor.make_params(mu=np.array([0.97, 1.3]), kappa=0.94), 0.05
    )
    for i, mu in enumerate((0.97, 1.3)):
        alone = simulate(tractor, x0[:1], us[:1], tractor.make_params(mu=mu, kappa=0.94), 0.05)
        np.testing.assert_allclose(both[i], alone[0], rtol=1e-14, atol=1e-14)
    assert np.max(np.abs(both[0, -1, :2] - both[1, -1, :2])) > 0.1


def test_output_layout_and_dtype(tractor, small_dataset):
    x0, us = small_dataset.x[:5, 0].astype(np.float32), small_dataset.u[:5, :7]
    xs = simulate(tractor, x0, us, dt=0.05)
    assert xs.shape == (5, 8, 6) and xs.dtype == jnp.float64
    np.testing.assert_array_equal(xs[:, 0], x0.astype(np.float64))


# --- no retracing --------------------------------------------------------------------------------
TRACES = []


class CountingTractor(TractorTrailer):
    """Counts how often `drift` is traced (a Python side effect runs only while tracing)."""

    def drift(self, x, params):
        TRACES.append(x.shape)
        return super().drift(x, params)


def test_second_call_with_the_same_shapes_does_not_retrace(small_dataset):
    x0, us = small_dataset.x[:9, 0], small_dataset.u[:9, :11]
    TRACES.clear()
    simulate(CountingTractor(), x0, us, CountingTractor().make_params(mu=0.98, kappa=0.94), 0.05)
    traced = len(TRACES)
    assert traced > 0
    # New values, a new but equal system object, another dt, other parameter values: no retrace.
    simulate(
        CountingTractor(),
        x0 + 1.0,
        us * 0.5,
        CountingTractor().make_params(mu=0.97, kappa=0.9),
        0.1,
    )
    assert len(TRACES) == traced
    simulate(CountingTractor(), x0[:4], us[:4])  # a new batch size does compile again
    assert len(TRACES) > traced


def test_generate_dataset_does_not_retrace():
    TRACES.clear()
    generate_dataset(CountingTractor(), 7, 3, 0.05, seed=0)
    traced = len(TRACES)
    generate_dataset(CountingTractor(), 7, 3, 0.05, seed=1)
    assert traced > 0 and len(TRACES) == traced


# --- bad input ---------------------------------------------------------------------------------
def _good(k=3, steps=4):
    x0 = np.tile([0.0, 0.0, 0.2, 0.1, 0.3, 1.0], (k, 1))
    return x0, constant_inputs(k, steps)


@pytest.mark.parametrize(
    "change, match",
    [
        (dict(x0=np.zeros((3, 5))), r"x0 must have shape \(\*, 6\), got \(3, 5\)"),
        (dict(x0=np.zeros(6)), r"x0 must have shape"),
        (dict(x0=np.zeros((0, 6))), r"x0 must hold at least one"),
        (dict(x0=np.full((3, 6), np.nan)), r"x0 contains 18 NaN"),
        (dict(x0="abc"), r"x0 must be a numeric array"),
        (dict(us=np.zeros((3, 4, 3))), r"us must have shape \(3, \*, 2\)"),
        (dict(us=np.zeros((4, 4, 2))), r"us must have shape \(3, \*, 2\), got \(4, 4, 2\)"),
        (dict(us=np.zeros((3, 2))), r"us must have shape"),
        (dict(us=np.array([[[np.inf, 0.0]]] * 3)), r"us contains 3 NaN/inf"),
        (dict(dt=-0.05), r"dt must be a positive finite number, got -0.05"),
        (dict(dt=0.0), r"dt must be a positive"),
        (dict(dt=np.nan), r"dt must be a positive"),
        (dict(dt="fast"), r"dt must be a positive number, got 'fast'"),
        (
            dict(params=TractorTrailer().make_params(mu=0.0)),
            r"mu must lie in \(0.0, 2.0\], got 0.0",
        ),
        (
            dict(params=TractorTrailer().make_params(mu=2.5)),
            r"mu must lie in \(0.0, 2.0\], got 2.5",
        ),
        (
            dict(params=TractorTrailer().make_params(mu=np.array([1.0, -1.0, 1.0]))),
            r"mu must lie in",
        ),
        (dict(params=TractorTrailer().make_params(kappa=np.nan)), r"kappa contains NaN"),
        (
            dict(params=TractorTrailer().make_params(mu=np.ones(4))),
            r"mu must be a scalar or have shape \(3,\)",
        ),
    ],
)
def test_bad_input_raises_value_error_naming_it(tractor, change, match):
    x0, us = _good()
    args = dict(x0=x0, us=us, params=None, dt=0.05) | change
    with pytest.raises(ValueError, match=match):
        simulate(tractor, **args)


def test_zero_steps_returns_the_initial_states(tractor):
    x0, _ = _good()
    np.testing.assert_array_equal(simulate(tractor, x0, np.zeros((3, 0, 2))), x0[:, None])
