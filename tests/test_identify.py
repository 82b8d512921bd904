"""Identification: a closed lifting is identified to rounding, the streamed `identify` equals
lifting + `fit_bilinear` on the pairs, and the tractor-trailer KBM beats the nominal model."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from helpers import SMALL_CHUNK, lifted_pairs

from kbjax import InvalidInputError, simulate
from kbjax.dataset import generate_dataset
from kbjax.edmd import fit_bilinear
from kbjax.identify import identify
from kbjax.lifting import Observable, build_lifting
from kbjax.models import KBM
from kbjax.systems import LinearSystem

DT = 0.05


def test_closed_lifting_is_identified_to_rounding():
    """dx/dt = A x + B u: every Lie derivative is in the span of x or constant, so the lifting is
    x itself (N = n_x) and RK4's map is exactly linear; the KBM reproduces the plant to
    rounding, and is RK4's polynomial in A dt (H = 0)."""
    rng = np.random.default_rng(0)
    A, B = rng.normal(size=(3, 3)) - np.eye(3), rng.normal(size=(3, 2))
    system = LinearSystem(A, B)
    lifting = build_lifting(system, 1, n_samples=200)
    assert lifting.observables == tuple(Observable(i, ()) for i in range(3)) and lifting.n_raw > 3
    x0, us = rng.uniform(-1, 1, (45, 3)), rng.uniform(-1, 1, (45, 30, 2))
    xs = np.asarray(simulate(system, x0, us, None, DT))  # 40 to train on (10 steps), 5 to test
    fit = fit_bilinear(*lifted_pairs(lifting, xs[:40, :11], us[:40, :10]))
    M = A * DT
    Ad = np.eye(3) + M + M @ M / 2 + M @ M @ M / 6 + M @ M @ M @ M / 24
    np.testing.assert_allclose(fit.A, Ad, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fit.H, 0, atol=1e-12)
    model = KBM(jnp.asarray(fit.A), jnp.asarray(fit.B), jnp.asarray(fit.H), lifting, DT)
    for x, u, want in zip(x0[40:], us[40:], xs[40:]):
        np.testing.assert_allclose(model.predict(jnp.asarray(x), jnp.asarray(u)), want, rtol=0, atol=1e-12)
    # and RK4 is within its O(dt^5) of the exact zero-order-hold map
    np.testing.assert_allclose(fit.A, scipy.linalg.expm(M), rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def pendulum_data(pendulum):
    return generate_dataset(pendulum, 60, 8, DT, seed=3)


@pytest.fixture(scope="module")
def pendulum_identified(pendulum_data):
    return identify(pendulum_data, rho=1, chunk=25)  # 60 = 25 + 25 + 10 (padded)


def test_identify_equals_lifting_and_fit_on_the_pairs(pendulum_data, pendulum_identified):
    """The streamed, padded, jitted accumulation of `identify` is the plain least squares."""
    model, report = pendulum_identified
    fit = fit_bilinear(*lifted_pairs(model.lifting, pendulum_data.x, pendulum_data.u))
    for name in ("A", "B", "H"):
        want = getattr(fit, name)
        np.testing.assert_allclose(getattr(model, name), want, rtol=0, atol=1e-9 * np.max(np.abs(want)))
    assert report["n_samples"] == fit.n_samples == 60 * 8
    np.testing.assert_allclose(report["condition_number"], fit.condition_number, rtol=1e-8)
    np.testing.assert_allclose(report["residual_rms_outputs"], fit.residual_rms[:2], rtol=1e-6, atol=1e-12)
    assert model.dt == DT and model.lifting.system.name == "pendulum"


def test_identify_does_not_depend_on_the_chunk_size(pendulum_data, pendulum_identified):
    a, _ = identify(pendulum_data, rho=1, chunk=60)  # one chunk, no padding
    b, _ = pendulum_identified
    assert a.lifting == b.lifting
    for name in ("A", "B", "H"):
        ref = np.asarray(getattr(a, name))
        np.testing.assert_allclose(getattr(b, name), ref, rtol=0, atol=1e-10 * np.max(np.abs(ref)))


def test_identify_rejects_an_unknown_system(pendulum_data):
    with pytest.raises(InvalidInputError, match="unknown system"):
        identify(dataclasses.replace(pendulum_data, system="no_such_system"), rho=1)


def test_tractor_report(tractor_kbm, small_dataset):
    model, report = tractor_kbm
    N = model.lifting.N
    assert report["N"] == N and report["n_raw"] == 554 and report["rho"] == 2
    assert report["n_samples"] == small_dataset.n_trajectories * small_dataset.steps
    assert np.isfinite(report["condition_number"]) and report["condition_number"] > 1
    assert len(report["residual_rms_outputs"]) == 8 and 0 <= report["relative_residual_max"] < 1
    assert model.A.shape == (N, N) and model.B.shape == (N, 2) and model.H.shape == (2, N, N)
    assert model.dt == small_dataset.dt


def test_tractor_kbm_predicts_the_true_plant_better_than_the_nominal_model(
        tractor, tractor_kbm, tractor_test_set, kbm_rollout):
    """20 steps from held-out states under the true plant (mu ~ U[0.97, 0.99], kappa = 0.94):
    the KBM, identified from 256 trajectories, learns the slip the nominal model ignores."""
    model, _ = tractor_kbm
    data = tractor_test_set
    x0, us = data.x[:, 0], data.u[:, :20]
    truth = np.moveaxis(np.asarray(tractor.output(np.moveaxis(data.x[:, :21], -1, 0))), 0, -1)
    kbm = np.asarray(kbm_rollout(model, x0, us))[..., :8]
    # NM (= `simulate` with mu = kappa = 1, see test_models) in the data set's chunks of 128
    # trajectories with per-trajectory parameters, so `simulate` reuses its compilation.
    ones = np.ones(SMALL_CHUNK)
    nominal = tractor.make_params(mu=ones, kappa=ones)
    xs = np.concatenate([simulate(tractor, x0[i : i + SMALL_CHUNK], data.u[i : i + SMALL_CHUNK], nominal, DT)
                         for i in range(0, len(x0), SMALL_CHUNK)])[:, :21]
    nm = np.moveaxis(np.asarray(tractor.output(np.moveaxis(xs, -1, 0))), 0, -1)

    def errors(y):
        return np.array([np.linalg.norm(y[..., 0:2] - truth[..., 0:2], axis=-1).mean(),
                         np.linalg.norm(y[..., 6:8] - truth[..., 6:8], axis=-1).mean(),
                         np.abs(y[..., 2] - truth[..., 2]).mean(), np.abs(y[..., 3] - truth[..., 3]).mean()])

    e_kbm, e_nm = errors(kbm), errors(nm)
    assert np.all(e_kbm < e_nm), (e_kbm, e_nm)
    assert np.all(e_kbm[:2] < 0.6 * e_nm[:2]), (e_kbm, e_nm)  # positions: 0.3x measured
