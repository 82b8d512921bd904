"""Derivative lifting: Lie derivatives against finite differences and hand derivations, raw
counts, pruning (kept observables independent, dropped ones in their span), outputs first."""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kbjax import InvalidInputError
from kbjax.lifting import Lifting, Observable, build_lifting, evaluate, raw_observables, select_observables
from kbjax.systems import ControlAffineSystem

L0, LH, L1 = 3.6, 1.0, 6.0  # TractorTrailer defaults (Table I)
# Bases are [h_1 .. h_ny, x_1 .. x_nx]; vector fields 0 = f, j = g_j.
X0, Y0, TH0, TH1, TP, V = range(8, 14)  # tractor-trailer state bases
H_X1, H_Y1 = 6, 7  # trailer position outputs
F, G_OMEGA, G_A = 0, 1, 2


class _NoParams(eqx.Module):
    pass


class RotatingUnicycle(ControlAffineSystem):
    """`x = [px, py, th]`, `u = [v, w]`: `f = c [-py, px, 0]`, `g = [[cos th, 0], [sin th, 0],
    [0, 1]]`, a state-dependent input matrix (which the shipped systems do not have)."""

    c: float = 0.5
    name: ClassVar[str] = "rotating_unicycle"
    state_names: ClassVar[tuple[str, ...]] = ("px", "py", "th")
    input_names: ClassVar[tuple[str, ...]] = ("v", "w")
    output_names: ClassVar[tuple[str, ...]] = ("px", "py", "th")
    param_names: ClassVar[tuple[str, ...]] = ()

    def drift(self, x, params):
        return jnp.stack([-self.c * x[1], self.c * x[0], jnp.zeros_like(x[2])])

    def input_matrix(self, x, params):
        zero, one = jnp.zeros_like(x[2]), jnp.ones_like(x[2])
        return jnp.stack([jnp.stack([jnp.cos(x[2]), zero]), jnp.stack([jnp.sin(x[2]), zero]),
                          jnp.stack([zero, one])])

    def make_params(self):
        return _NoParams()

    @property
    def input_bounds(self):
        return -np.ones(2), np.ones(2)

    def state_box(self):
        return -np.array([2.0, 2.0, np.pi]), np.array([2.0, 2.0, np.pi])


# The one batch width of every eager evaluation here (tractor, pendulum, unicycle alike): eager
# JAX compiles each primitive once per shape, and most operations act on rows `x[i]: (WIDTH,)`,
# so sharing the width saves seconds per test. A finite-difference stack `[x, x +- h v_j]` of
# M states is (1 + 2 (m + 1)) M wide: 160 x 7 (m = 2) or 224 x 5 (m = 1).
WIDTH = 1120


def fresh_states(system, seed, n=WIDTH):
    """`(n_x, n)` states drawn like `system.sample_state` (numpy uniforms through
    `state_from_unit`), never used for pruning."""
    r = np.random.default_rng(seed).uniform(size=(n, system.n_x))
    return jax.vmap(system.state_from_unit)(jnp.asarray(r)).T


def fd_states(system, seed):
    return fresh_states(system, seed, WIDTH // (1 + 2 * (system.n_u + 1)))


@pytest.fixture(scope="module")
def pendulum_liftings(pendulum):
    """Pruned pendulum liftings of order 0..3."""
    return [build_lifting(pendulum, rho, n_samples=300) for rho in range(4)]


@pytest.fixture(scope="module")
def tractor_rho0(tractor):
    return build_lifting(tractor, 0, n_samples=300)


def vector_field(system, j, x, params):
    """`f(x)` (j = 0) or `g_j(x)` at `x: (n_x, M)`, straight from the system's methods."""
    if j == 0:
        return system.drift(x, params)
    g = system.input_matrix(x, params)
    col = np.asarray(g)[:, j - 1]
    return jnp.broadcast_to(col[:, None], x.shape) if col.ndim == 1 else jnp.asarray(col)


def check_against_finite_differences(system, observables, x, params=None, h=1e-5, tol=1e-6):
    """`L_{w_n} ... L_{w_1} b` against the central difference of `L_{w_{n-1}} ... b` along
    `v_{w_n}`: `(phi(x + h v) - phi(x - h v)) / 2h`, for every observable (word non-empty).

    One `evaluate` call on the stacked states `[x, x +- h v_0, x +- h v_1, ...]`."""
    params = system.nominal_params() if params is None else params
    M, n_fields = x.shape[1], system.n_u + 1
    parents = [Observable(o.base, o.word[:-1]) for o in observables]
    steps = [h * vector_field(system, j, x, params) for j in range(n_fields)]
    stacked = jnp.concatenate([x] + [x + s for s in steps] + [x - s for s in steps], axis=1)
    values = np.asarray(evaluate(system, list(observables) + parents, stacked, params))
    exact, parent_values = values[: len(observables), :M], values[len(observables) :]
    for i, o in enumerate(observables):
        j = o.word[-1]
        up = parent_values[i, (1 + j) * M : (2 + j) * M]
        down = parent_values[i, (1 + n_fields + j) * M : (2 + n_fields + j) * M]
        err = np.max(np.abs((up - down) / (2 * h) - exact[i])) / (1.0 + np.max(np.abs(exact[i])))
        assert err < tol, (o.name(system), err)


# --- Lie derivatives ---------------------------------------------------------------------------
def test_tractor_lie_derivatives_match_finite_differences(tractor):
    """Every raw observable of order <= 1 of the states and the trailer position (h_1..h_6 are
    the states themselves), and 20 random ones of order 2, on fresh states."""
    x = fd_states(tractor, seed=101)
    low = [o for o in raw_observables(tractor, 1) if o.word and o.base in (H_X1, H_Y1, *range(X0, V + 1))]
    rng = np.random.default_rng(0)
    order2 = [o for o in raw_observables(tractor, 2) if len(o.word) == 3]
    picked = [order2[i] for i in rng.choice(len(order2), 20, replace=False)]
    check_against_finite_differences(tractor, low + picked, x)


def test_lie_derivatives_with_slip_parameters_match_finite_differences(tractor):
    """`evaluate` with non-nominal `params` (mu, kappa != 1) differentiates that vector field."""
    x = fd_states(tractor, seed=102)
    obs = [Observable(b, w) for b in (X0, TH0, TH1, H_X1) for w in [(F,), (F, F), (F, G_OMEGA)]]
    check_against_finite_differences(tractor, obs, x, tractor.make_params(mu=0.98, kappa=0.94))


@pytest.mark.parametrize("system_name", ["pendulum", "unicycle"])
def test_other_systems_lie_derivatives_match_finite_differences(system_name, pendulum):
    system = pendulum if system_name == "pendulum" else RotatingUnicycle()
    x = fd_states(system, seed=103)
    check_against_finite_differences(system, [o for o in raw_observables(system, 1) if o.word], x)


def test_tractor_lie_derivatives_match_hand_derivations(tractor):
    """Eq. (1) with mu = kappa = 1: d th0/dt = v tan(phi) / l0, d tan(phi)/dt = omega,
    dv/dt = a, so e.g. L_f x0 = v cos th0, L_f L_f x0 = -v^2 sin th0 tan(phi) / l0."""
    x = np.asarray(fresh_states(tractor, seed=104))
    _, _, th0, th1, tp, v = x
    d = th0 - th1
    c0, s0, c1 = np.cos(th0), np.sin(th0), np.cos(th1)
    th1_dot = v * (np.sin(d) - tp * np.cos(d) * LH / L0) / L1
    cases = {
        Observable(X0, (F,)): v * c0,
        Observable(Y0, (F,)): v * s0,
        Observable(X0, (G_OMEGA,)): 0 * v,
        Observable(TP, (G_OMEGA,)): 1 + 0 * v,
        Observable(V, (G_A,)): 1 + 0 * v,
        Observable(X0, (F, F)): -(v**2) * s0 * tp / L0,
        Observable(Y0, (F, F)): v**2 * c0 * tp / L0,
        Observable(X0, (F, G_A)): c0,
        Observable(X0, (F, G_OMEGA)): 0 * v,
        Observable(X0, (F, F, F)): -(v**3) * c0 * tp**2 / L0**2,
        Observable(X0, (F, F, G_OMEGA)): -(v**2) * s0 / L0,
        Observable(X0, (F, F, G_A)): -2 * v * s0 * tp / L0,
        Observable(TH0, (F,)): v * tp / L0,
        Observable(TH0, (F, F)): 0 * v,
        Observable(TH0, (F, G_OMEGA)): v / L0,
        Observable(TH0, (F, G_OMEGA, G_A)): 1 / L0 + 0 * v,
        Observable(TH1, (F,)): th1_dot,
        # trailer axle x1 = x0 - lH cos th0 - l1 cos th1 moves along its heading th1:
        Observable(H_X1, (F,)): v * c1 * (np.cos(d) + LH / L0 * tp * np.sin(d)),
        Observable(H_X1, (G_A,)): 0 * v,
        Observable(2, (F,)): v * tp / L0,  # h_theta0 has the tower of x_theta0
    }
    got = np.asarray(evaluate(tractor, list(cases), jnp.asarray(x)))
    for i, (o, want) in enumerate(cases.items()):
        np.testing.assert_allclose(got[i], want, rtol=1e-12, atol=1e-12, err_msg=o.name(tractor))


def test_lie_derivative_with_slip_is_mu_v_cos_theta0(tractor):
    """L_f x0 = mu v cos th0 and L_f th0 = mu v tan(kappa phi) / l0 for the slipping plant."""
    x = np.asarray(fresh_states(tractor, seed=105))
    mu, kappa = 0.98, 0.94
    got = np.asarray(evaluate(tractor, [Observable(X0, (F,)), Observable(TH0, (F,))], jnp.asarray(x),
                              tractor.make_params(mu=mu, kappa=kappa)))
    np.testing.assert_allclose(got[0], mu * x[5] * np.cos(x[2]), rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(got[1], mu * x[5] * np.tan(kappa * np.arctan(x[4])) / L0,
                               rtol=1e-12, atol=1e-14)


def test_state_dependent_input_matrix_hand_derivations():
    """Lie derivatives along a state-dependent g (unicycle) and their order (w_1 applied first)."""
    system = RotatingUnicycle(c=0.5)
    x = np.asarray(fresh_states(system, seed=106))
    px, py, th = x
    PX, PY, GV, GW = 3, 4, 1, 2
    cases = {
        Observable(PX, (F,)): -0.5 * py,
        Observable(PX, (F, F)): -0.25 * px,
        Observable(PX, (GV,)): np.cos(th),
        Observable(PX, (GV, GW)): -np.sin(th),  # L_gw L_gv px
        Observable(PX, (GW, GV)): 0 * px,  # L_gv L_gw px: L_gw px = 0
        Observable(PX, (GV, GW, GW)): -np.cos(th),
        Observable(PX, (F, GV)): -0.5 * np.sin(th),  # L_gv L_f px = L_gv (-c py)
        Observable(PX, (GV, F)): 0 * px,  # L_f cos th = 0: f has no th component
        Observable(PY, (GV, GW)): np.cos(th),
    }
    got = np.asarray(evaluate(system, list(cases), jnp.asarray(x)))
    for i, (o, want) in enumerate(cases.items()):
        np.testing.assert_allclose(got[i], want, rtol=1e-13, atol=1e-14, err_msg=o.name(system))


def test_observable_names(tractor):
    assert Observable(X0, (F, G_A)).name(tractor) == "L_g_a L_f x0"
    assert Observable(H_X1, ()).name(tractor) == "h_x1"


# --- raw observables ---------------------------------------------------------------------------
@pytest.mark.parametrize("rho", [0, 1, 2, 3])
def test_raw_observable_counts_and_order(rho, tractor, pendulum):
    """n_y + (n_y + n_x) sum_{k=1}^{rho+1} (m+1)^k: 50, 176, 554, 1688 for the tractor."""
    for system in (tractor, pendulum):
        raw = raw_observables(system, rho)
        per_base = sum((system.n_u + 1) ** k for k in range(1, rho + 2))
        assert len(raw) == system.n_y + (system.n_y + system.n_x) * per_base
        assert raw[: system.n_y] == [Observable(i, ()) for i in range(system.n_y)]
        assert len(set(raw)) == len(raw)
        assert all(1 <= len(o.word) <= rho + 1 for o in raw[system.n_y :])
    assert len(raw_observables(tractor, rho)) == {0: 50, 1: 176, 2: 554, 3: 1688}[rho]


@pytest.mark.parametrize("rho", [-1, 1.5, True, "2"])
def test_bad_rho_raises(rho, pendulum):
    with pytest.raises(InvalidInputError, match="rho"):
        build_lifting(pendulum, rho, n_samples=10)


# --- pruning -----------------------------------------------------------------------------------
def test_select_observables_on_a_known_matrix():
    """Columns [a, b, 0, 2a - 3b, 5, a b, 1e-12 a, a^2] keep 0, 1, 5, 7 (1e-12 a is zero
    against the largest RMS); the first `n_keep_first` are kept even when zero or dependent."""
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(2, 500))
    values = np.column_stack([a, b, 0 * a, 2 * a - 3 * b, 5 + 0 * a, a * b, 1e-12 * a, a**2])
    assert select_observables(values, 1) == [0, 1, 5, 7]
    assert select_observables(values, 3) == [0, 1, 2, 5, 7]
    # reversed: a^2, (1e-12 a: zero), a b, (5: constant), 2a - 3b, (0), b, (a: dependent)
    assert select_observables(values[:, ::-1], 1) == [0, 2, 4, 6]


def rank_and_span(kept, raw_values, dropped):
    """Relative singular values of the unit-RMS kept columns, and each dropped column's relative
    residual after projection onto [kept, 1]."""
    unit = kept / np.sqrt(np.mean(kept**2, axis=0))
    s = np.linalg.svd(unit, compute_uv=False)
    basis = np.column_stack([unit, np.ones(len(unit))])
    resid = []
    for r in dropped:
        col = raw_values[:, r]
        norm = np.linalg.norm(col)
        if norm < 1e-12 * np.sqrt(len(col)):
            resid.append(0.0)  # identically zero
            continue
        coef = np.linalg.lstsq(basis, col, rcond=None)[0]
        resid.append(np.linalg.norm(col - basis @ coef) / norm)
    return s / s[0], np.array(resid)


@pytest.mark.parametrize("name", ["tractor_rho0", "pendulum_rho2"])
def test_kept_are_independent_and_dropped_in_their_span_on_fresh_samples(name, request):
    lifting = request.getfixturevalue("tractor_rho0") if name == "tractor_rho0" else \
        request.getfixturevalue("pendulum_liftings")[2]
    system = lifting.system
    raw = raw_observables(system, lifting.rho)
    assert lifting.n_raw == len(raw) and system.n_y < lifting.N < len(raw)
    x = fresh_states(system, seed=6)
    raw_values = np.asarray(evaluate(system, raw, x)).T
    index = {o: i for i, o in enumerate(raw)}
    kept = [index[o] for o in lifting.observables]
    assert kept == sorted(kept)  # raw order, so the outputs come first
    np.testing.assert_allclose(np.asarray(lifting.lift(x)).T, raw_values[:, kept], rtol=1e-13, atol=1e-13)
    dropped = sorted(set(range(len(raw))) - set(kept))
    singular, resid = rank_and_span(raw_values[:, kept], raw_values, dropped)
    assert singular[-1] > 1e-6, singular[-1]  # numerical rank N
    assert np.max(resid) < 1e-6, raw[dropped[int(np.argmax(resid))]].name(system)


def test_tractor_rho0_keeps_the_hand_counted_observables(tractor_rho0):
    """rho = 0: the 8 outputs, then L_f of x0, y0, th0, th1, x1, y1 (every L_g is 0 or 1 and the
    towers of h_1..h_6 repeat those of the states): N = 14."""
    lifting = tractor_rho0
    assert lifting.n_raw == 50
    assert lifting.observables == tuple(Observable(i, ()) for i in range(8)) + tuple(
        Observable(b, (F,)) for b in (0, 1, 2, 3, H_X1, H_Y1))
    assert lifting.names()[8:] == [f"L_f h_{n}" for n in ("x0", "y0", "theta0", "theta1", "x1", "y1")]


def test_every_order_works_and_N_grows_with_rho(pendulum, pendulum_liftings):
    """rho = 0..3 on the pendulum; N is the rank of the raw set, which can only grow."""
    x = fresh_states(pendulum, seed=7)
    for rho, lifting in enumerate(pendulum_liftings):
        assert lifting.rho == rho and lifting.n_raw == len(raw_observables(pendulum, rho))
        z = np.asarray(lifting.lift(x))
        assert z.shape == (lifting.N, x.shape[1]) and np.all(np.isfinite(z))
    Ns = [lifting.N for lifting in pendulum_liftings]
    assert Ns == sorted(Ns) and Ns[-1] > Ns[0], Ns


def test_tractor_rho2_lifting(tractor, tractor_kbm, tractor_test_set, kbm_rollout):
    """The identified rho = 2 lifting: 554 raw, outputs first (C = [I, 0]), rank N on states
    the pruning never saw."""
    model, report = tractor_kbm
    lifting = model.lifting
    assert lifting.rho == 2 and lifting.n_raw == 554 and report["N"] == lifting.N
    assert 8 < lifting.N < 100
    assert lifting.observables[:8] == tuple(Observable(i, ()) for i in range(8))
    assert all(o in set(raw_observables(tractor, 2)) for o in lifting.observables)
    x0 = tractor_test_set.x[:, 0]
    z0 = np.asarray(kbm_rollout(model, x0, tractor_test_set.u[:, :20]))[:, 0]
    np.testing.assert_allclose(z0[:, :8], np.asarray(tractor.output(x0.T)).T, rtol=0, atol=1e-13)
    unit = z0 / np.sqrt(np.mean(z0**2, axis=0))
    s = np.linalg.svd(unit, compute_uv=False)
    assert s[-1] / s[0] > 1e-7, s[-1] / s[0]


def test_lifting_is_rebuilt_exactly_from_its_observables(pendulum, pendulum_liftings):
    lifting = pendulum_liftings[2]
    rebuilt = Lifting(pendulum, 2, tuple(Observable(o.base, tuple(o.word)) for o in lifting.observables),
                      lifting.n_raw)
    assert rebuilt == lifting and hash(rebuilt) == hash(lifting)
    x = fresh_states(pendulum, seed=8)
    np.testing.assert_array_equal(np.asarray(rebuilt.lift(x)), np.asarray(lifting(x)))


def test_pruning_is_decided_on_the_given_samples(pendulum, pendulum_liftings):
    """On states with omega = 0, L_f L_f omega = (b/m) g sin(theta) is a multiple of
    L_f L_f theta = -g sin(theta) there, so it is dropped; on the whole box it is kept."""
    samples = np.column_stack([np.linspace(-3, 3, 200), np.zeros(200)])
    wide = pendulum_liftings[1]
    narrow = build_lifting(pendulum, 1, samples=samples)
    dropped = Observable(1, (F, F))
    assert dropped in wide.observables and dropped not in narrow.observables
    assert narrow.N == wide.N - 1


def test_nonfinite_observables_raise(pendulum):
    samples = np.array([[0.1, 0.2], [np.nan, 0.0]] * 10)
    with pytest.raises(InvalidInputError, match="finite"):
        build_lifting(pendulum, 1, samples=samples)

