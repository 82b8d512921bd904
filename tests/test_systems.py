"""The systems: eq. (1)-(4) against numpy and geometry, the layout contract, parameters."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kbjax.dataset import generate_dataset
from kbjax.errors import InvalidInputError
from kbjax.lifting import build_lifting
from kbjax.simulate import simulate
from kbjax.systems import (
    SYSTEMS,
    BallBeam,
    CartPole,
    LinearSystem,
    Pendulum,
    PlanarQuadrotor,
    TractorTrailer,
    check_system,
    get_system,
)


def random_states(rng, k, spread=3.0):
    """`(k, 6)` tractor-trailer states, wider than the data set's box (the model holds anywhere)."""
    return np.column_stack(
        [
            rng.uniform(-20, 20, (k, 2)),
            rng.uniform(-spread, spread, (k, 2)),
            rng.uniform(-1.5, 1.5, k),
            rng.uniform(-2, 2, k),
        ]
    )


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(0)
    k = 64
    return (
        random_states(rng, k),
        rng.uniform(-2, 2, (k, 2)),
        rng.uniform(0.5, 1.5, k),
        rng.uniform(0.5, 1.5, k),
    )


def test_tractor_dynamics_match_numpy_reference(tractor, numpy_reference, batch):
    rhs_np, _ = numpy_reference
    x, u, mu, kappa = batch
    dyn = jax.jit(lambda x, u, p: tractor.dynamics(x, u, p))
    got = dyn(x.T, u.T, tractor.make_params(mu=mu, kappa=kappa)).T
    np.testing.assert_allclose(got, rhs_np(x, u, mu, kappa), rtol=1e-13, atol=1e-14)


def test_batch_layout_equals_vmap_over_samples(tractor, batch):
    x, u, mu, kappa = batch
    params = tractor.make_params(mu=mu, kappa=kappa)
    batched = jax.jit(tractor.dynamics)(x.T, u.T, params)  # (6, K)
    one = lambda x, u, mu, kappa: tractor.dynamics(x, u, tractor.make_params(mu=mu, kappa=kappa))  # noqa: E731
    mapped = jax.jit(jax.vmap(one, out_axes=1))(x, u, mu, kappa)
    np.testing.assert_allclose(batched, mapped, rtol=1e-14, atol=1e-15)
    y_batched = jax.jit(tractor.output)(x.T)
    np.testing.assert_allclose(
        y_batched, jax.jit(jax.vmap(tractor.output, out_axes=1))(x), rtol=1e-14, atol=1e-14
    )


def test_trailer_position_is_the_hitch_geometry(tractor):
    """Eq. (2): the hitch is lH behind the tractor axle along theta0, the trailer axle l1
    behind the hitch along theta1."""
    x = random_states(np.random.default_rng(1), 200, spread=math.pi)
    y = np.asarray(jax.jit(tractor.output)(x.T)).T
    assert y.shape == (200, 8)
    np.testing.assert_array_equal(y[:, :6], x)
    tractor_axle, trailer_axle = x[:, :2], y[:, 6:]
    heading0 = np.column_stack([np.cos(x[:, 2]), np.sin(x[:, 2])])
    hitch = tractor_axle - tractor.lH * heading0
    np.testing.assert_allclose(np.linalg.norm(hitch - tractor_axle, axis=1), tractor.lH, rtol=1e-13)
    np.testing.assert_allclose(np.linalg.norm(hitch - trailer_axle, axis=1), tractor.l1, rtol=1e-12)
    # The trailer points from its axle to the hitch: that direction's angle is theta1.
    towbar = hitch - trailer_axle
    angle_error = np.angle(np.exp(1j * (np.arctan2(towbar[:, 1], towbar[:, 0]) - x[:, 3])))
    np.testing.assert_allclose(angle_error, 0.0, atol=1e-12)


def test_trailer_axle_moves_along_its_heading(tractor, batch):
    """The theta1 row of eq. (1) is the trailer's no-side-slip constraint: with eq. (2), the
    trailer axle's velocity has no component across theta1 (for any mu, kappa)."""
    x, u, mu, kappa = batch
    params = tractor.make_params(mu=mu, kappa=kappa)

    def velocities(x):
        xdot = tractor.dynamics(x, u.T, params)
        return jax.jvp(tractor.output, (x,), (xdot,))[1]

    ydot = jax.jit(velocities)(x.T)
    th0, th1 = x[:, 2], x[:, 3]
    lateral1 = -np.sin(th1) * ydot[6] + np.cos(th1) * ydot[7]
    lateral0 = -np.sin(th0) * ydot[0] + np.cos(th0) * ydot[1]
    np.testing.assert_allclose(lateral1, 0.0, atol=1e-13)
    np.testing.assert_allclose(lateral0, 0.0, atol=1e-14)
    np.testing.assert_allclose(
        np.hypot(ydot[0], ydot[1]), mu * np.abs(x[:, 5]), rtol=1e-13, atol=1e-15
    )


def test_nominal_kappa_uses_tan_phi_directly(tractor, batch):
    x, u, _, _ = batch
    f = jax.jit(tractor.drift)(x.T, tractor.nominal_params())
    np.testing.assert_allclose(f[2], x[:, 5] * x[:, 4] / tractor.l0, rtol=1e-14, atol=1e-16)


def test_tractor_is_control_affine_in_omega_and_a(tractor, batch):
    x, u, mu, kappa = batch
    params = tractor.make_params(mu=mu, kappa=kappa)
    dyn = jax.jit(tractor.dynamics)
    diff = dyn(x.T, u.T, params) - dyn(x.T, np.zeros_like(u.T), params)
    np.testing.assert_allclose(diff[:4], 0.0, atol=1e-14)
    np.testing.assert_allclose(diff[4:], u.T, rtol=1e-15)
    np.testing.assert_array_equal(
        tractor.input_matrix(x[0], params), [[0, 0]] * 4 + [[1, 0], [0, 1]]
    )


def test_tractor_constraints_are_table_I(tractor):
    c = tractor.output_constraints
    assert c.names == ("tan_phi", "v", "jackknife")
    y = np.array([1.0, 2.0, 0.7, 0.2, 0.3, -0.4, 5.0, 6.0])
    np.testing.assert_allclose(c.G @ y, [0.3, -0.4, 0.5])
    np.testing.assert_allclose(c.upper, [math.tan(0.6), 1.0, math.pi / 3])
    np.testing.assert_allclose(c.lower, -c.upper)
    assert float(c.violation(y[None])) == 0.0
    jackknifed = y.copy()
    jackknifed[3] = 0.7 - math.pi / 3 - 0.1
    np.testing.assert_allclose(c.violation(jackknifed[None]), 0.1, rtol=1e-12)
    u_min, u_max = tractor.input_bounds
    np.testing.assert_array_equal(u_max, [2.0, 2.0])
    np.testing.assert_array_equal(u_min, -u_max)


def test_sample_state_is_inside_the_constraint_set(tractor):
    keys = jax.random.split(jax.random.key(3), 4000)
    x = np.asarray(jax.jit(jax.vmap(tractor.sample_state))(keys))
    low, high = tractor.state_box()
    assert np.all((x >= low) & (x <= high))
    jk = x[:, 2] - x[:, 3]
    assert np.all(np.abs(jk) <= math.pi / 3) and np.max(np.abs(jk)) > 0.95 * math.pi / 3
    assert np.all(np.abs(x[:, :2]) <= 10.0) and np.all(np.abs(x[:, 2]) <= math.pi)
    assert np.all(np.abs(x[:, 4]) <= math.tan(0.6)) and np.all(np.abs(x[:, 5]) <= 1.0)
    # Uniform: every decile of the normalised coordinates is populated about equally.
    normalised = (np.column_stack([x[:, :3], jk, x[:, 4:]]) - low) / (high - low)
    normalised[:, 3] = (jk + math.pi / 3) / (2 * math.pi / 3)
    counts = np.stack([np.histogram(col, bins=10, range=(0, 1))[0] for col in normalised.T])
    assert counts.min() > 300 and counts.max() < 500


@pytest.mark.parametrize(
    "name, value",
    [("mu", 0.0), ("mu", 2.5), ("mu", np.nan), ("kappa", -0.1), ("mu", np.array([1.0, 3.0]))],
)
def test_check_params_rejects_out_of_range(tractor, name, value):
    with pytest.raises(ValueError, match=name):
        tractor.check_params(tractor.make_params(**{name: value}))


def test_check_params_accepts_the_closed_upper_end(tractor):
    tractor.check_params(tractor.make_params(mu=2.0, kappa=np.array([1e-9, 2.0])))


def test_pendulum_dynamics_match_numpy(pendulum):
    rng = np.random.default_rng(2)
    k = 50
    x = rng.uniform(-4, 4, (2, k))
    u = rng.uniform(-5, 5, (1, k))
    mass, damping = rng.uniform(0.5, 2, k), rng.uniform(0, 1, k)
    got = jax.jit(pendulum.dynamics)(x, u, pendulum.make_params(mass=mass, damping=damping))
    inertia = mass * pendulum.length**2
    want = np.stack(
        [
            x[1],
            -pendulum.gravity / pendulum.length * np.sin(x[0]) + (u[0] - damping * x[1]) / inertia,
        ]
    )
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-14)
    # Its input gain depends on the parameters, unlike the tractor-trailer's constant g.
    g1, g2 = (pendulum.input_matrix(x[:, 0], pendulum.make_params(mass=m)) for m in (1.0, 2.0))
    np.testing.assert_allclose(np.asarray(g1)[:, 0], [0.0, 1.0])
    np.testing.assert_allclose(np.asarray(g2)[:, 0], [0.0, 0.5])


def test_linear_system_is_A_x_plus_B_u():
    rng = np.random.default_rng(4)
    A, B = rng.normal(size=(3, 3)), rng.normal(size=(3, 2))
    sys = LinearSystem(A, B)
    assert (sys.n_x, sys.n_u, sys.n_y) == (3, 2, 3)
    x, u = rng.normal(size=(3, 7)), rng.normal(size=(2, 7))
    np.testing.assert_allclose(
        sys.dynamics(jnp.asarray(x), jnp.asarray(u), sys.make_params()),
        A @ x + B @ u,
        rtol=1e-13,
        atol=1e-14,
    )


@pytest.mark.parametrize("shapes", [((3, 2), (3, 1)), ((3, 3), (2, 1)), ((3,), (3, 1))])
def test_linear_system_rejects_bad_shapes(shapes):
    with pytest.raises(ValueError, match="A must be"):
        LinearSystem(np.zeros(shapes[0]), np.zeros(shapes[1]))


def test_get_system():
    assert sorted(SYSTEMS) == ["ball_beam", "cart_pole", "pendulum", "planar_quadrotor", "tractor_trailer"]
    for name, cls in [("tractor_trailer", TractorTrailer), ("pendulum", Pendulum),
                      ("planar_quadrotor", PlanarQuadrotor), ("cart_pole", CartPole), ("ball_beam", BallBeam)]:
        assert isinstance(get_system(name), cls) and get_system(name).name == name
    with pytest.raises(ValueError, match="unknown system 'car'.*pendulum"):
        get_system("car")


ALL_SYSTEMS = [TractorTrailer(), Pendulum(), PlanarQuadrotor(), CartPole(), BallBeam()]


@pytest.mark.parametrize("system", ALL_SYSTEMS, ids=lambda s: s.name)
def test_declared_sizes_match_the_model(system):
    x = jnp.asarray(np.mean(system.state_box(), axis=0))
    u = jnp.zeros(system.n_u)
    p = system.nominal_params()
    assert jax.eval_shape(system.dynamics, x, u, p).shape == (system.n_x,)
    assert jax.eval_shape(system.output, x).shape == (system.n_y,)
    assert len(system.input_bounds[0]) == system.n_u
    assert system.output_constraints.G.shape[1] == system.n_y
    assert set(system.param_names) == set(system.training_param_ranges())
    assert check_system(system) is system


# --- systems that are wrong fail at first use ---------------------------------------------------


class DriftTooShort(Pendulum):
    name = "drift_too_short"

    def drift(self, x, params):
        return super().drift(x, params)[:1]


class InputMatrixFlat(Pendulum):
    """g as `(n_x, *batch)` instead of `(n_x, m, *batch)`."""

    name = "input_matrix_flat"

    def input_matrix(self, x, params):
        return super().input_matrix(x, params)[:, 0]


class DriftFlattensBatch(Pendulum):
    """Right for one sample, wrong in the components-first batch layout."""

    name = "drift_flattens_batch"

    def drift(self, x, params):
        return super().drift(x, params).reshape(-1)


class DriftNaN(Pendulum):
    name = "drift_nan"

    def drift(self, x, params):
        return super().drift(x, params) / (x[1] - x[1])  # 0/0 on every state


class InputMatrixInf(Pendulum):
    name = "input_matrix_inf"

    def input_matrix(self, x, params):
        return super().input_matrix(x, params) / 0.0


class OutputRaises(Pendulum):
    name = "output_raises"

    def output(self, x):
        return x @ np.ones((3, 3))  # a shape error inside the user's function


class DriftInNumpy(Pendulum):
    """Runs eagerly, but numpy cannot take the tracers of jit and grad."""

    name = "drift_in_numpy"

    def drift(self, x, params):
        return np.stack([x[1], -np.sin(x[0]) - params.damping * x[1]])


BROKEN = [
    (DriftTooShort(), r"'drift_too_short' \(DriftTooShort\): drift .*returned shape \(1,\)"),
    (InputMatrixFlat(), r"'input_matrix_flat' \(InputMatrixFlat\): input_matrix .*returned shape \(2,\) "
                        r"for x of shape \(2,\), expected \(2, 1\) \("),
    (DriftFlattensBatch(), r"'drift_flattens_batch' \(DriftFlattensBatch\): drift .*returned shape \(4,\) "
                           r"for x of shape \(2, 2\), expected \(2, 2\)"),
    (DriftNaN(), r"'drift_nan' \(DriftNaN\): drift .*NaN/inf"),
    (InputMatrixInf(), r"'input_matrix_inf' \(InputMatrixInf\): input_matrix .*NaN/inf"),
    (OutputRaises(), r"'output_raises' \(OutputRaises\): output .*raised"),
    (DriftInNumpy(), r"'drift_in_numpy' \(DriftInNumpy\): drift .*cannot be traced by jax "
                     r"\(TracerArrayConversionError\).*elementwise on the components: jnp.sin\(x\[0\]\)"),
]


@pytest.mark.parametrize("system, message", BROKEN, ids=lambda c: getattr(c, "name", "_"))
def test_broken_system_is_refused_at_first_use(system, message):
    with pytest.raises(InvalidInputError, match=message):
        check_system(system)
    with pytest.raises(InvalidInputError, match=message):
        simulate(system, np.zeros((1, 2)), np.zeros((1, 3, 1)))
    with pytest.raises(InvalidInputError, match=message):
        generate_dataset(system, 4, 3, 0.05)
    with pytest.raises(InvalidInputError, match=message):
        build_lifting(system, 1, samples=np.zeros((4, 2)))


def test_check_system_remembers_a_system_that_passed(monkeypatch):
    system = Pendulum(length=1.7)
    check_system(system)
    calls = []
    monkeypatch.setattr(Pendulum, "drift", lambda self, x, p: calls.append(1) or jnp.zeros_like(x))
    check_system(system)
    check_system(Pendulum(length=1.7))  # an equal system
    assert calls == []
    check_system(Pendulum(length=1.8))  # a different one is checked
    assert calls
