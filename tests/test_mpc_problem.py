"""MPC configuration and constraints: the paper's defaults, the systems' weights, validation, the
system's limits."""

import math
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from kbjax.closed_loop import run_closed_loop
from kbjax.dataset import generate_dataset
from kbjax.identify import identify
from kbjax.mpc import kbmpc, lmpc
from kbjax.mpc.problem import Constraints, MPCConfig, constraints_from_system
from kbjax.simulate import rollout
from kbjax.systems import SYSTEMS, ControlAffineSystem, get_system


def test_paper_defaults(tractor):
    assert MPCConfig().Q is None and MPCConfig().R is None and MPCConfig().Q_N is None
    c = MPCConfig().for_system(tractor)
    assert c.horizon == 20 and c.iter_max == 3 and c.defect_tol == 1e-3
    assert MPCConfig(defect_tol=None).defect_tol is None
    np.testing.assert_array_equal(np.diag(c.Q), [10, 10, 1, 1, 0, 0, 10, 10])
    np.testing.assert_array_equal(c.R, np.diag([0.01, 1.0]))
    np.testing.assert_array_equal(c.Q_N, 10 * c.Q)
    c.check_sizes(8, 2)
    given = MPCConfig(Q=np.ones(8), R=[1.0, 2.0])
    assert given.for_system(tractor) is given  # nothing left out: nothing replaced
    with pytest.raises(ValueError, match="Q_N must have the shape of Q"):
        MPCConfig(Q_N=[1.0]).for_system(tractor)


class ScaledParams(eqx.Module):
    gain: float = 1.0


class Scaled(ControlAffineSystem):
    """`q' = v`, `v' = -gain q + F`, measured as `y = [2 q, v, q - v]`: three outputs of two
    states, with ranges known in closed form over the state box `q, v in [-1, 3]`."""

    name: ClassVar[str] = "scaled_outputs_test"
    state_names: ClassVar[tuple[str, ...]] = ("q", "v")
    input_names: ClassVar[tuple[str, ...]] = ("F",)
    output_names: ClassVar[tuple[str, ...]] = ("2q", "v", "q-v")
    param_names: ClassVar[tuple[str, ...]] = ("gain",)

    def drift(self, x, params):
        return jnp.stack([x[1], -params.gain * x[0]])

    def input_matrix(self, x, params):
        return np.array([[0.0], [1.0]])

    def output(self, x):
        return jnp.stack([2 * x[0], x[1], x[0] - x[1]])

    def make_params(self, gain=1.0):
        return ScaledParams(gain=gain)

    def training_param_ranges(self):
        return {"gain": (1.05, 1.15)}

    @property
    def input_bounds(self):
        return np.array([-5.0]), np.array([5.0])

    def state_box(self):
        return np.array([-1.0, -1.0]), np.array([3.0, 3.0])


def test_default_weights_are_brysons_rule_on_the_ranges():
    """`Q_i = 1 / s_i^2` with `s_i` half the output's range over the box, `R = 1 / r^2` with
    `r` half the input's: `2q` spans [-2, 6] (s = 4), `v` [-1, 3] (s = 2), `q - v` [-4, 4]
    (s = 4, reached at the box's corners), `F` [-5, 5] (r = 5)."""
    Q, R = Scaled().mpc_weights()
    np.testing.assert_allclose(Q, [1 / 16, 1 / 4, 1 / 16], rtol=1e-12)
    np.testing.assert_allclose(R, [1 / 25], rtol=1e-12)
    c = MPCConfig(horizon=30).for_system(Scaled())
    np.testing.assert_allclose(c.Q, np.diag(Q), rtol=0)
    np.testing.assert_allclose(c.Q_N, 100 * np.diag(Q), rtol=0)  # beyond 20 steps, as for given weights
    np.testing.assert_allclose(MPCConfig(R=[3.0]).for_system(Scaled()).R, [[3.0]])  # a given weight is kept


def test_study_systems_keep_their_studies_weights():
    from kbjax.studies.systems import SETTINGS

    expected = {"planar_quadrotor": ((10, 10, 1, 1, 1, 0.1), (1e-4, 1e-4)), "cart_pole": ((10, 10, 1, 1), (1e-2,)),
                "ball_beam": ((10, 1, 1, 0.1), (1e-3,))}
    for name, (Q, R) in expected.items():
        weights = get_system(name).mpc_weights()
        np.testing.assert_array_equal(weights[0], Q)
        np.testing.assert_array_equal(weights[1], R)
        assert (SETTINGS[name].Q, SETTINGS[name].R) == (Q, R)


def test_a_wrong_size_names_the_fix(tractor):
    with pytest.raises(ValueError, match=r"Q must be \(3, 3\) for this system \(3 outputs\), got \(8, 8\): "
                                         r"give weights .*MPCConfig\(Q=\.\.\., R=\.\.\.\).*--config"):
        lmpc(Scaled(), 0.05, MPCConfig(Q=tractor.mpc_weights()[0]))
    with pytest.raises(ValueError, match=r"R must be \(1, 1\) for this system \(1 inputs\)"):
        lmpc(Scaled(), 0.05, MPCConfig(R=[1.0, 1.0]))


# A tiny KBM's training domain is its data's initial box; a plant trajectory may leave it.
@pytest.mark.filterwarnings("ignore::kbjax.mpc.domain.OutOfDomainWarning")
@pytest.mark.parametrize("system", [*sorted(SYSTEMS), "scaled"])
def test_kbmpc_with_default_settings_runs_a_closed_loop(system):
    """`kbmpc(kbm)` with nothing else given, on a tiny KBM of each shipped system and of a user's
    system with 3 outputs, tracks a trajectory of the plant for a few steps without a failed QP:
    the nominal plant's from near the centre of its state box under a constant input a little
    off the centre of its bounds."""
    system = Scaled() if system == "scaled" else get_system(system)
    dt = 0.05
    # The user's outputs are linear in its two states: a lifting of them is rank-deficient, so the
    # fit needs a ridge (an unregularized one is refused).
    kbm, _ = identify(generate_dataset(system, 60, 8, dt, seed=0), 1, ridge=1e-8 if system.name == Scaled.name else 0.0)
    controller = kbmpc(kbm)
    np.testing.assert_array_equal(np.diag(controller.config.Q), system.mpc_weights()[0])
    low, high = (np.asarray(b, np.float64) for b in system.state_box())
    u_min, u_max = system.input_bounds
    x0 = low + (high - low) * np.linspace(0.45, 0.55, system.n_x)
    x = np.asarray(rollout(system, x0, np.tile(u_min + 0.55 * (u_max - u_min), (8, 1)), system.nominal_params(), dt))
    y_ref = np.asarray(system.output(jnp.asarray(x.T))).T
    run = run_closed_loop(controller, system, y_ref, x0, None, dt, steps=3)
    assert run.metrics["qp_failures"] == 0 and run.metrics["steps"] == 3
    assert np.all(np.isfinite(run.y)) and np.all(np.isfinite(run.u))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"horizon": 0}, "horizon"), ({"horizon": 2.5}, "horizon"), ({"R": [1.0, 0.0]}, "R must be positive definite"),
     ({"Q": [[1.0, 2.0], [0.0, 1.0]]}, "Q must be symmetric"), ({"Q": [1.0, -1.0]}, "semidefinite"),
     ({"Q": [1.0, np.nan]}, "NaN"), ({"Q": [1.0, 1.0], "Q_N": [1.0]}, "Q_N must have the shape"),
     ({"iter_max": 0}, "iter_max"),
     ({"tol": -1.0}, "tol"), ({"defect_tol": 0.0}, "defect_tol"), ({"R": np.ones((2, 2, 2))}, "R must be")],
)
def test_config_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MPCConfig(**kwargs)


def test_config_sizes_must_fit_the_system():
    with pytest.raises(ValueError, match="Q must be"):
        MPCConfig(Q=[1.0, 1.0]).check_sizes(8, 2)
    with pytest.raises(ValueError, match="R must be"):
        MPCConfig(R=[1.0]).check_sizes(8, 2)


def test_tractor_constraints(tractor):
    c = constraints_from_system(tractor)
    assert c.n_input_rows == 2 and c.n_output_rows == 3
    assert c.names == ("omega", "a", "tan_phi", "v", "jackknife")
    np.testing.assert_array_equal(c.upper, [2.0, 2.0, math.tan(0.6), 1.0, math.pi / 3])
    np.testing.assert_array_equal(c.lower, -c.upper)
    # |theta0 - theta1| <= pi/3 is the row [0, 0, 1, -1, 0, 0, 0, 0] on y
    np.testing.assert_array_equal(c.E[4], [0, 0, 1, -1, 0, 0, 0, 0])
    y = np.zeros((3, 8))
    y[1, 2] = 1.2  # jack-knife angle 1.2 > pi/3
    assert c.violation(y) == pytest.approx(1.2 - math.pi / 3)
    assert c.violation(y, u=np.array([[0.0, 0.0], [0.0, -2.5]])) == pytest.approx(0.5)
    narrow = constraints_from_system(tractor, input_bounds=(-np.ones(2), np.ones(2)))
    np.testing.assert_array_equal(narrow.upper[:2], [1.0, 1.0])


def test_constraints_put_input_rows_first_and_validate():
    E = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    F = np.array([[0.0], [1.0], [2.0]])
    c = Constraints(E, F, [-1, -2, -3], [1, 2, 3], names=("out", "box", "mixed"))
    assert c.names == ("box", "mixed", "out") and c.n_input_rows == 2
    np.testing.assert_array_equal(c.lower, [-2, -3, -1])
    with pytest.raises(ValueError, match="lower <= upper"):
        Constraints(E, F, [1, 0, 0], [0, 1, 1])
    with pytest.raises(ValueError, match="same number of rows"):
        Constraints(E, F[:2], [0, 0, 0], [1, 1, 1])
    with pytest.raises(ValueError, match="one entry per row"):
        Constraints(E, F, [0, 0, 0], [1, 1, 1], names=("a",))
    with pytest.raises(ValueError, match="must have E"):
        c.check_sizes(3, 1)
