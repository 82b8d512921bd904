"""Bilinear EDMD: exact recovery, a numpy least-squares reference with the paper's regressor
order, streaming / chunk / permutation invariance, the ridge term, and bad input."""

import numpy as np
import pytest
from helpers import EDMD_M as M_IN
from helpers import EDMD_N as N
from helpers import bilinear_step, lstsq_reference, paper_design, random_bilinear

from kbjax import InvalidInputError
from kbjax.edmd import NormalEquations, chunk_sums, fit_bilinear, regressors

SAMPLES = 500

@pytest.fixture(scope="module")
def noisy_data():
    """Samples of a bilinear map plus a nonlinear term: the fit is a genuine least squares."""
    rng = np.random.default_rng(3)
    A, B, H = random_bilinear(rng)
    z = rng.normal(size=(SAMPLES, N))
    u = rng.uniform(-1, 1, (SAMPLES, M_IN))
    z_next = bilinear_step(A, B, H, z, u) + 0.1 * np.sin(3 * z[:, ::-1]) + 0.01 * rng.normal(size=(SAMPLES, N))
    return z, u, z_next


def assert_fits_equal(fit, ref, rtol):
    """`fit` and `ref` (a `BilinearFit` or `(A, B, H)`) agree to `rtol` of each matrix's largest entry."""
    as_tuple = lambda f: f if isinstance(f, tuple) else (f.A, f.B, f.H)  # noqa: E731
    for name, x, y in zip("ABH", as_tuple(fit), as_tuple(ref)):
        np.testing.assert_allclose(x, y, rtol=0, atol=rtol * np.max(np.abs(y)), err_msg=name)


def test_regressor_layout():
    rng = np.random.default_rng(0)
    z, u = rng.normal(size=(N, 7)), rng.normal(size=(M_IN, 7))
    phi = np.asarray(regressors(z, u))
    assert phi.shape == (N + M_IN * N + M_IN, 7)
    np.testing.assert_array_equal(phi[:N], z)
    np.testing.assert_array_equal(phi[N : 2 * N], u[0] * z)
    np.testing.assert_array_equal(phi[2 * N : 3 * N], u[1] * z)
    np.testing.assert_array_equal(phi[3 * N :], u)


def test_recovers_a_known_bilinear_system_exactly():
    rng = np.random.default_rng(1)
    A, B, H = random_bilinear(rng)
    z = rng.normal(size=(SAMPLES, N))
    u = rng.uniform(-2, 2, (SAMPLES, M_IN))
    fit = fit_bilinear(z, u, bilinear_step(A, B, H, z, u))
    np.testing.assert_allclose(fit.A, A, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fit.B, B, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fit.H, H, rtol=0, atol=1e-9)
    assert fit.A.shape == (N, N) and fit.B.shape == (N, M_IN) and fit.H.shape == (M_IN, N, N)
    # The residual is computed from the normal equations (T - 2 W.R + W.G W), which resolves
    # only about sqrt(eps) of the target's RMS: an exact fit reports ~1e-8, not 0.
    assert np.max(fit.relative_residual) < 1e-6
    assert fit.n_samples == SAMPLES and 1 <= fit.condition_number < 1e6


def test_matches_numpy_least_squares_on_the_papers_regressors(noisy_data):
    z, u, z_next = noisy_data
    fit = fit_bilinear(z, u, z_next)
    assert_fits_equal(fit, lstsq_reference(z, u, z_next), rtol=1e-9)
    residual = z_next - bilinear_step(fit.A, fit.B, fit.H, z, u)
    rms = np.sqrt(np.mean(residual**2, axis=0))
    np.testing.assert_allclose(fit.residual_rms, rms, rtol=1e-6)
    np.testing.assert_allclose(fit.relative_residual, rms / np.sqrt(np.mean(z_next**2, axis=0)), rtol=1e-6)
    assert np.all(fit.residual_rms > 1e-3)  # the nonlinear term is not fitted away
    Phi = np.column_stack([z] + [u[:, [j]] * z for j in range(M_IN)] + [u])
    d = np.linalg.norm(Phi, axis=0)
    np.testing.assert_allclose(fit.condition_number, np.linalg.cond(Phi / d) ** 2, rtol=1e-6)


@pytest.mark.parametrize("chunk", [1, 7, 64, 499, SAMPLES, 10 * SAMPLES])
def test_chunk_size_does_not_change_the_result(noisy_data, chunk):
    z, u, z_next = noisy_data
    ref = fit_bilinear(z, u, z_next, chunk=SAMPLES)
    fit = fit_bilinear(z, u, z_next, chunk=chunk)
    assert_fits_equal(fit, ref, rtol=1e-11)
    assert fit.n_samples == SAMPLES
    np.testing.assert_allclose(fit.residual_rms, ref.residual_rms, rtol=1e-6)


def test_streaming_equals_one_shot(noisy_data):
    """Normal equations accumulated over uneven pieces (as `identify` streams them) solve to the
    one-shot fit."""
    z, u, z_next = noisy_data
    eqs = NormalEquations(N, M_IN)
    for lo, hi in [(0, 100), (100, 101), (101, 350), (350, SAMPLES)]:
        mask = np.ones(hi - lo)
        eqs.add(chunk_sums(z[lo:hi].T, u[lo:hi].T, z_next[lo:hi].T, mask), hi - lo)
    assert eqs.count == SAMPLES
    assert_fits_equal(eqs.solve(), fit_bilinear(z, u, z_next), rtol=1e-11)


def test_masked_samples_do_not_count(noisy_data):
    """Padding rows with mask 0 contribute nothing (what makes fixed-shape chunks exact)."""
    z, u, z_next = noisy_data
    rng = np.random.default_rng(4)
    junk = [rng.normal(size=(50, k)) for k in (N, M_IN, N)]
    full = [np.concatenate([a, j]).T for a, j in zip((z, u, z_next), junk)]
    mask = np.concatenate([np.ones(SAMPLES), np.zeros(50)])
    eqs = NormalEquations(N, M_IN)
    eqs.add(chunk_sums(*full, mask), SAMPLES)
    assert_fits_equal(eqs.solve(), fit_bilinear(z, u, z_next), rtol=1e-11)


def test_sample_order_does_not_change_the_result(noisy_data):
    z, u, z_next = noisy_data
    perm = np.random.default_rng(5).permutation(SAMPLES)
    assert_fits_equal(fit_bilinear(z[perm], u[perm], z_next[perm], chunk=64),
                      fit_bilinear(z, u, z_next, chunk=64), rtol=1e-11)


def test_ridge_is_tikhonov_on_the_column_scaled_problem_and_shrinks(noisy_data):
    z, u, z_next = noisy_data
    Phi = np.column_stack([z] + [u[:, [j]] * z for j in range(M_IN)] + [u])
    d = np.linalg.norm(Phi, axis=0)
    # the paper's column order: z, u_1 z, u_1, u_2 z, u_2
    d_paper = np.concatenate([d[:N]] + [np.append(d[N + j * N : N + (j + 1) * N], d[N + M_IN * N + j])
                                        for j in range(M_IN)])
    norms, residuals = [], []
    for ridge in [0.0, 1e-4, 1e-2, 1.0, 1e3]:
        fit = fit_bilinear(z, u, z_next, ridge=ridge)
        assert_fits_equal(fit, lstsq_reference(z, u, z_next, np.sqrt(ridge) * d_paper), rtol=1e-8)
        W = np.concatenate([fit.A.T] + [fit.H[j].T for j in range(M_IN)] + [fit.B.T])  # (D, N)
        norms.append(np.linalg.norm(W * d[:, None]))
        residuals.append(np.linalg.norm(fit.residual_rms))
    assert np.all(np.diff(norms) < 0), norms
    assert np.all(np.diff(residuals) > 0), residuals
    assert norms[-1] < 1e-2 * norms[0]


@pytest.mark.parametrize("shapes", [
    ((10, N), (10, M_IN), (10, N + 1)),  # z_next wider than z
    ((10, N), (9, M_IN), (10, N)),  # u has fewer samples
    ((10, N), (10,), (10, N)),  # u not (M, m)
    ((10 * N,), (10, M_IN), (10 * N,)),  # z not (M, N)
    ((10, N), (10, M_IN), (11, N)),  # z_next has more samples
])
def test_bad_shapes_raise(shapes):
    z, u, z_next = (np.zeros(s) for s in shapes)
    with pytest.raises(ValueError, match="z, z_next must be"):
        fit_bilinear(z, u, z_next)


def test_bad_ridge_and_no_samples_raise(noisy_data):
    z, u, z_next = noisy_data
    for ridge in (-1e-3, np.nan, np.inf):
        with pytest.raises(InvalidInputError, match="ridge"):
            fit_bilinear(z, u, z_next, ridge=ridge)
    with pytest.raises(InvalidInputError, match="no samples"):
        fit_bilinear(z[:0], u[:0], z_next[:0])


D = N + M_IN * N + M_IN


def _undetermined(noisy_data, case):
    z, u, z_next = noisy_data
    if case == "fewer samples than regressors":
        return z[:12], u[:12], z_next[:12]
    if case == "repeated samples":
        return tuple(np.tile(a[:12], (40, 1)) for a in (z, u, z_next))
    return z, np.column_stack([u[:, 0], np.full(len(u), 0.5)]), z_next  # u_2 z = z / 2


MILD_DEFICIENCY = pytest.mark.xfail(strict=True, reason="a rank above D / 2 with enough samples is fitted, not "
                                    "refused (the cart-pole study's lifting has such a rank and predicts well)")


@pytest.mark.parametrize("case", ["fewer samples than regressors",
                                  pytest.param("repeated samples", marks=MILD_DEFICIENCY),
                                  pytest.param("an input held constant", marks=MILD_DEFICIENCY)])
def test_samples_that_do_not_determine_the_model_are_refused_unless_regularized(noisy_data, case):
    """The rank in the refusal is numpy's (an SVD of the paper's regressors); a ridge below the
    rank tolerance does not count as one, 1e-8 does."""
    z, u, z_next = _undetermined(noisy_data, case)
    rank = np.linalg.matrix_rank(paper_design(z, u))
    assert rank < D
    with pytest.raises(InvalidInputError, match=rf"does not determine the model: the {D} regressors .* of "
                                                rf"its {len(z)} samples.* have numerical rank {rank};.*--ridge"):
        fit_bilinear(z, u, z_next)
    with pytest.raises(InvalidInputError, match=f"numerical rank {rank}"):
        fit_bilinear(z, u, z_next, ridge=1e-30)
    fit = fit_bilinear(z, u, z_next, ridge=1e-8)
    assert all(np.all(np.isfinite(a)) for a in (fit.A, fit.B, fit.H))


def test_an_ill_conditioned_but_determined_fit_is_kept(noisy_data):
    """A column scaled by 1e-6 leaves the scaled problem as it was; nearly collinear columns
    (condition number ~1e10) still determine the model and are fitted as numpy's least squares."""
    z, u, z_next = noisy_data
    z = z.copy()
    z[:, 1] = z[:, 0] + 1e-5 * z[:, 1]
    fit = fit_bilinear(z, u, z_next)
    assert 1e8 < fit.condition_number < 1e13
    assert_fits_equal(fit, lstsq_reference(z, u, z_next), rtol=1e-4)
