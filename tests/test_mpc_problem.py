"""MPC configuration and constraints: the paper's defaults, validation, the system's limits."""

import math

import numpy as np
import pytest

from kbjax.mpc.problem import Constraints, MPCConfig, constraints_from_system


def test_paper_defaults():
    c = MPCConfig()
    assert c.horizon == 20 and c.iter_max == 3 and c.defect_tol == 1e-3
    assert MPCConfig(defect_tol=None).defect_tol is None
    np.testing.assert_array_equal(np.diag(c.Q), [10, 10, 1, 1, 0, 0, 10, 10])
    np.testing.assert_array_equal(c.R, np.diag([0.01, 1.0]))
    np.testing.assert_array_equal(c.Q_N, 10 * c.Q)
    c.check_sizes(8, 2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"horizon": 0}, "horizon"), ({"horizon": 2.5}, "horizon"), ({"R": [1.0, 0.0]}, "R must be positive definite"),
     ({"Q": [[1.0, 2.0], [0.0, 1.0]]}, "Q must be symmetric"), ({"Q": [1.0, -1.0]}, "semidefinite"),
     ({"Q": [1.0, np.nan]}, "NaN"), ({"Q_N": [1.0]}, "Q_N must have the shape"), ({"iter_max": 0}, "iter_max"),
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
