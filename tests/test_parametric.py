"""Parametric KBM family: the regression against `edmd.fit_bilinear`, the multilinear
combination by hand, and its predictions against KBMs identified at a fixed (mu, kappa)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kbjax.edmd import fit_bilinear
from kbjax.errors import InvalidInputError
from kbjax.evaluation import compare
from kbjax.parametric import DEFAULT_BOX, family_dataset, identify_parametric

DT = 0.05
TRUE = {"mu": (0.95, 0.95), "kappa": (0.9, 0.9)}


@pytest.fixture(scope="module")
def lifting(tractor_family):
    return tractor_family.lifting


@pytest.fixture(scope="module")
def family(tractor_family):
    return tractor_family


@pytest.fixture(scope="module")
def fixed_data(tractor):
    """Data of the one plant (0.95, 0.9), drawn like the family's (the same shapes: one compilation)."""
    return family_dataset(tractor, 300, 40, DT, box=TRUE, seed=5)


def test_a_fixed_parameter_family_is_the_bilinear_edmd_fit(lifting, fixed_data):
    """With every parameter held, the family is one KBM: the plain bilinear EDMD of the same data."""
    data = fixed_data
    model, report = identify_parametric(data, lifting, ridge=0.0)
    assert model.names == () and dict(model.fixed) == {"mu": 0.95, "kappa": 0.9} and report["P"] == 1
    z = np.asarray(jax.jit(lifting.lift)(data.x.reshape(-1, 6).T)).T.reshape(300, 41, -1)
    fit = fit_bilinear(z[:, :-1].reshape(-1, lifting.N), data.u.reshape(-1, 2), z[:, 1:].reshape(-1, lifting.N))
    kbm = model.at(jnp.zeros(0))
    for ours, want in ((kbm.A, fit.A), (kbm.B, fit.B), (kbm.H, fit.H)):
        np.testing.assert_allclose(ours, want, rtol=0, atol=1e-8 * np.abs(want).max())


def test_members_are_multilinear_combinations(family):
    model = family
    assert model.names == ("mu", "kappa") and model.box == tuple(DEFAULT_BOX.values()) and model.A.shape[0] == 4
    mu, kappa = 0.93, 1.01
    s = [(mu - 0.975) / 0.075, (kappa - 0.95) / 0.1]
    c = np.array([1.0, s[0], s[1], s[0] * s[1]])
    np.testing.assert_allclose(model.coefficients(jnp.array([mu, kappa])), c, rtol=1e-14)
    kbm = model.at(jnp.array([mu, kappa]))
    np.testing.assert_allclose(kbm.A, np.einsum("p,pij->ij", c, model.A), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(kbm.H, np.einsum("p,pjik->jik", c, model.H), rtol=1e-13, atol=1e-15)
    assert model.params(jnp.array([mu, kappa])).kappa == kappa


def test_member_predicts_like_a_kbm_identified_at_the_parameters(tractor, lifting, family, fixed_data):
    """At (0.95, 0.9) the family's member predicts as well as a KBM fitted to data of exactly that
    plant, and far better than the member of another plant."""
    model = family
    fixed, _ = identify_parametric(fixed_data, lifting)
    test = family_dataset(tractor, 50, 20, DT, box=TRUE, seed=9)
    models = {"member": model.at(jnp.array([0.95, 0.9])), "fixed": fixed.at(jnp.zeros(0)),
              "other": model.at(jnp.array([1.0, 0.98]))}
    mean = compare(tractor, models, test).mean
    for key in ("e_x0y0", "e_x1y1", "e_theta0"):
        assert mean["member"][key] < 1.5 * mean["fixed"][key]
        assert mean["other"][key] > 3 * mean["member"][key]


def test_bad_input(tractor, lifting, small_dataset):
    with pytest.raises(InvalidInputError, match="box must give"):
        identify_parametric(small_dataset, lifting, box={"mu": (0.9, 1.0)})
    with pytest.raises(InvalidInputError, match="varies"):
        identify_parametric(small_dataset, lifting, box={"mu": (0.98, 0.98), "kappa": (0.94, 0.94)})
    with pytest.raises(InvalidInputError, match="input_fraction"):
        family_dataset(tractor, 2, 2, DT, input_fraction=0.0)
