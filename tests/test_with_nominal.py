"""`kbjax.systems.with_nominal`: a system whose nominal parameters are not `make_params`' defaults.

Independent checks: the lifting of the renominalized system equals the lifting of a subclass
whose `make_params` defaults are those values; its NM equals a numpy RK4 of eq. (1) at those
parameters; a checkpoint rebuilds it, and refuses the system at the default parameters.
"""

import functools

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import rk4_np, tractor_rhs_np

from kbjax.checkpoint import CheckpointError, load_model, save_model
from kbjax.dataset import generate_dataset
from kbjax.errors import InvalidInputError
from kbjax.identify import identify
from kbjax.lifting import build_lifting
from kbjax.models import NM
from kbjax.systems import Pendulum, PendulumParams, with_nominal

HEAVY = {"mass": 1.3, "damping": 0.2}


class HeavyPendulum(Pendulum):
    """The pendulum with the defaults of `make_params` at `HEAVY`."""

    def make_params(self, mass=HEAVY["mass"], damping=HEAVY["damping"]):
        return PendulumParams(mass=mass, damping=damping)


@pytest.fixture(scope="module")
def pendulum_states(pendulum):
    low, high = pendulum.state_box()
    return np.random.default_rng(3).uniform(low, high, (100, 2))


def test_nominal_params_take_the_values_and_keep_the_others(pendulum):
    light = with_nominal(pendulum, damping=0.3)
    params = light.nominal_params()
    assert (params.mass, params.damping) == (1.0, 0.3)
    assert pendulum.nominal_params().damping == 0.1  # the original is unchanged
    assert with_nominal(light) == pendulum


def test_lifting_equals_that_of_a_system_with_those_defaults(pendulum, pendulum_states):
    heavy = build_lifting(with_nominal(pendulum, **HEAVY), 1, samples=pendulum_states)
    reference = build_lifting(HeavyPendulum(), 1, samples=pendulum_states)
    paper = build_lifting(pendulum, 1, samples=pendulum_states)
    assert heavy.observables == reference.observables
    x = jnp.asarray(pendulum_states[:50].T)
    np.testing.assert_allclose(heavy.lift(x), reference.lift(x), rtol=1e-12, atol=1e-12)
    assert not np.allclose(heavy.lift(x)[: paper.N], paper.lift(x)[: heavy.N])  # the values matter


def test_nm_is_rk4_at_the_nominal_values(tractor):
    values = {"mu": 0.98, "kappa": 0.94}
    rng = np.random.default_rng(4)
    x0 = np.array([1.0, -2.0, 0.4, 0.1, 0.2, 0.8])
    us = rng.uniform(-2.0, 2.0, (30, 2))
    predicted = np.asarray(NM(with_nominal(tractor, **values), 0.05).predict(jnp.asarray(x0), jnp.asarray(us)))
    expected = rk4_np(functools.partial(tractor_rhs_np, **values), x0, us, 0.05)
    np.testing.assert_allclose(predicted[:, :6], expected, rtol=1e-10, atol=1e-10)
    paper = np.asarray(NM(tractor, 0.05).predict(jnp.asarray(x0), jnp.asarray(us)))
    assert np.max(np.abs(paper[:, :6] - expected)) > 1e-3


def test_checkpoint_rebuilds_the_renominalized_system(pendulum, tmp_path):
    data = generate_dataset(pendulum, 20, 10, 0.05, seed=0)
    heavy = with_nominal(pendulum, **HEAVY)
    model, _ = identify(data, rho=1, nominal=heavy)
    path = save_model(tmp_path / "heavy", model)
    loaded, _ = load_model(path)
    assert loaded.lifting.system == heavy
    assert loaded.lifting.system.nominal_params().mass == HEAVY["mass"]
    with pytest.raises(CheckpointError, match="dynamics other than"):
        load_model(path, system=pendulum)


@pytest.mark.parametrize("values, words", [
    ({"friction": 1.0}, "no parameter 'friction'"),
    ({"mass": float("nan")}, "NaN"),
    ({"mass": -1.0}, "must lie in"),
    ({"mass": "1"}, "real number"),
    ({"mass": np.ones(2)}, "real number"),
])
def test_bad_values_are_refused(pendulum, values, words):
    with pytest.raises(InvalidInputError, match=words):
        with_nominal(pendulum, **values)
