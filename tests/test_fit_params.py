"""Tests of kbjax.fit_params: loss gradients against finite differences, vmap(grad) against grad
of the summed loss, the forward-mode Gauss-Newton terms against reverse mode, recovery of known
parameters, the global optimum against scipy on an independent numpy RK4, conditioning flags,
the CLI and bad input.

Every fit uses chunks of 100 trajectories (free parameters (mu, kappa) or (mu,)), so the fitter
compiles twice for the whole file."""

import dataclasses
import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

from kbjax.cli import main
from kbjax.dataset import save_dataset
from kbjax.errors import InvalidInputError
from kbjax.fit_params import (
    GaussNewtonSettings,
    ParamFit,
    _gram,
    fit_params,
    fitted_nominal,
    prediction_loss,
    summarize,
)
from kbjax.models import NM
from kbjax.systems import Pendulum

BATCH = 100
SETTINGS = GaussNewtonSettings(batch=BATCH)
DT = 0.05
K, STEPS = 4, 10  # the gradient checks' batch; loss_jit compiles once for it
loss_jit = eqx.filter_jit(prediction_loss)


def components_first(data, k, steps):
    """`x0: (6, k)`, `us: (steps, 2, k)`, `xs: (steps+1, 6, k)` of the first `k` trajectories."""
    xs = np.transpose(data.x[:k, : steps + 1], (1, 2, 0))
    us = np.transpose(data.u[:k, :steps], (1, 2, 0))
    return jnp.asarray(xs[0]), jnp.asarray(us), jnp.asarray(xs)


def test_loss_matches_definition(tractor, small_dataset, numpy_reference):
    rhs, rk4 = numpy_reference
    x0, us, xs = components_first(small_dataset, K, STEPS)
    mu, kappa, w = np.linspace(0.9, 1.1, K), np.full(K, 0.8), np.arange(1.0, 7.0)
    params = tractor.make_params(mu=jnp.asarray(mu), kappa=jnp.asarray(kappa))
    loss = loss_jit(tractor, params, x0, us, xs, DT, jnp.asarray(w))
    for k in range(K):
        model = lambda x, u, k=k: rhs(x, u, mu[k], kappa[k])  # noqa: E731
        pred = rk4(model, np.asarray(x0[:, k]), np.asarray(us[:, :, k]), DT)
        expected = np.mean(w * (pred[1:] - np.asarray(xs[1:, :, k])) ** 2)
        np.testing.assert_allclose(loss[k], expected, rtol=1e-12)


@pytest.mark.slow  # compiles two reverse-mode rollouts (about 10 s each on the CI machine)
def test_gradients_match_finite_differences_and_vmap(tractor, small_dataset):
    k, steps = K, STEPS
    x0, us, xs = components_first(small_dataset, k, steps)
    # Away from the data's parameters and initial states, so that the gradients are not zero.
    mu, kappa = jnp.linspace(0.9, 1.05, k), jnp.full(k, 0.85)
    x0 = x0 + 0.01 * jnp.arange(6.0)[:, None]

    def total(mu, kappa, x0):
        return prediction_loss(tractor, tractor.make_params(mu=mu, kappa=kappa), x0, us, xs, DT).sum()

    def one(mu, kappa, x0, us, xs):  # a single trajectory: scalar parameters, x0: (6,)
        return prediction_loss(tractor, tractor.make_params(mu=mu, kappa=kappa), x0, us, xs, DT)

    @jax.jit
    def grads(mu, kappa, x0):
        g_sum = jax.grad(total, argnums=(0, 1, 2))(mu, kappa, x0)
        g_vmap = jax.vmap(jax.grad(one, argnums=(0, 1, 2)), in_axes=(0, 0, 1, 2, 2), out_axes=(0, 0, 1))(
            mu, kappa, x0, us, xs)
        return g_sum, g_vmap

    g_sum, g_vmap = grads(mu, kappa, x0)
    for a, b in zip(g_sum, g_vmap, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-18)

    # The fitter's forward-mode Gauss-Newton terms: J^T r = grad / 2, r^T r = the loss.
    x_data = np.transpose(np.asarray(xs), (2, 0, 1)).copy()
    x_data[:, 0] = np.asarray(x0).T
    gram = _gram(tractor, ("mu", "kappa"), jnp.stack([mu, kappa]), {}, jnp.asarray(x_data),
                 jnp.moveaxis(us, -1, 0), DT, jnp.full(6, 1 / np.sqrt(6 * steps)), jnp.ones(k, bool))
    np.testing.assert_allclose(gram[:, 0, 2], 0.5 * g_sum[0], rtol=1e-10)
    np.testing.assert_allclose(gram[:, 1, 2], 0.5 * g_sum[1], rtol=1e-10)

    def loss(mu, kappa, x0):
        return loss_jit(tractor, tractor.make_params(mu=mu, kappa=kappa), x0, us, xs, DT, jnp.ones(6)).sum()

    np.testing.assert_allclose(gram[:, 2, 2].sum(), loss(mu, kappa, x0), rtol=1e-12)
    h = 1e-5

    def central(arg, direction):
        args = [mu, kappa, x0]
        plus, minus = list(args), list(args)
        plus[arg], minus[arg] = args[arg] + h * direction, args[arg] - h * direction
        return (loss(*plus) - loss(*minus)) / (2 * h)

    for arg, grad in enumerate(g_sum):
        fd = np.zeros(grad.shape)
        for idx in np.ndindex(grad.shape):
            fd[idx] = central(arg, jnp.zeros(grad.shape).at[idx].set(1.0))
        assert np.max(np.abs(grad)) > 1e-5  # the check means something
        np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-7 * np.max(np.abs(fd)))


def test_fit_recovers_per_trajectory_parameters(small_dataset):
    data = small_dataset  # 256 trajectories: three chunks of 100, the last one padded
    fit = fit_params(data, {"mu": "per-trajectory", "kappa": "global"}, settings=SETTINGS)
    assert fit.converged and fit.iterations <= 8
    assert fit.well_conditioned.all()
    mu_err = np.abs(fit.params["mu"] - data.params["mu"])
    assert mu_err.mean() < 1e-9 and mu_err.max() < 1e-8
    assert abs(fit.params["kappa"] - 0.94) < 1e-9
    assert fit.loss_history[-1] < 1e-20 < fit.loss_history[0]

    report = summarize(fit, data.params)
    json.dumps(report)
    entry = report["params"]["mu"]
    assert entry["vs_true"]["n"] == 256 and entry["vs_true"]["mae"] == pytest.approx(mu_err.mean())
    assert entry["vs_true"]["correlation"] > 0.999999
    assert entry["std"] == pytest.approx(np.std(data.params["mu"]), rel=1e-6)
    assert report["params"]["kappa"]["estimate"] == pytest.approx(0.94, abs=1e-9)

    fit = fit_params(data, {"mu": "per-trajectory", "kappa": "per-trajectory"}, settings=SETTINGS)
    assert np.abs(fit.params["mu"] - data.params["mu"]).max() < 1e-8
    assert np.abs(fit.params["kappa"] - 0.94).max() < 1e-8
    fit = fit_params(data, {"mu": "per-trajectory", "kappa": 0.94}, settings=SETTINGS)
    assert fit.modes == {"mu": "per-trajectory", "kappa": "fixed"} and fit.params["kappa"] == 0.94
    assert np.abs(fit.params["mu"] - data.params["mu"]).max() < 1e-8


def test_global_fit_matches_scipy_on_numpy_rk4(tractor, small_dataset, numpy_reference):
    """The global (mu, kappa) least-squares optimum against scipy's least_squares on residuals of
    the independent numpy model and integrator."""
    rhs, rk4 = numpy_reference
    data = small_dataset
    fit = fit_params(data, settings=SETTINGS)

    def residual(theta):
        pred = rk4(lambda x, u: rhs(x, u, theta[0], theta[1]), data.x[:, 0], data.u, DT)
        return (pred[:, 1:] - data.x[:, 1:]).ravel()

    ref = scipy.optimize.least_squares(residual, [1.0, 1.0], xtol=1e-12, ftol=1e-12, gtol=1e-12)
    np.testing.assert_allclose([fit.params["mu"], fit.params["kappa"]], ref.x, atol=1e-9)
    np.testing.assert_allclose(fit.loss.mean(), np.mean(ref.fun**2), rtol=1e-6)
    # The best single model is not the mean of the true slips (the fit weighs informative
    # trajectories more), but lies within their range.
    assert 0.97 < fit.params["mu"] < 0.99

    nm = fitted_nominal(tractor, DT, fit)
    assert isinstance(nm, NM) and nm.dt == DT and nm.system == tractor
    assert (nm.params.mu, nm.params.kappa) == (fit.params["mu"], fit.params["kappa"])


def test_standstill_trajectory_is_flagged(small_dataset):
    """A vehicle that never moves carries no information on the slip: it is flagged, keeps its
    starting value, and is left out of the errors against the truth; the others are unaffected."""
    data = small_dataset
    x, u = data.x[:BATCH].copy(), data.u[:BATCH].copy()
    # Trajectory 0 stands still (v = 0, no acceleration): only tan(phi) moves, by the steering
    # input, which RK4 integrates exactly.
    u[0, :, 1] = 0.0
    x[0] = x[0, 0]
    x[0, :, 5] = 0.0
    x[0, 1:, 4] += np.cumsum(u[0, :, 0]) * DT
    params = {name: values[:BATCH] for name, values in data.params.items()}
    still = dataclasses.replace(data, x=x, u=u, params=params)
    fit = fit_params(still, {"mu": "per-trajectory"}, settings=SETTINGS, init={"mu": 1.0, "kappa": 0.94})
    assert fit.information["mu"][0] < 2e-12 and fit.information["mu"][1:].min() > 1e-6
    assert list(np.flatnonzero(~fit.well_conditioned)) == [0]
    assert fit.params["mu"][0] == pytest.approx(1.0, abs=1e-9)
    assert np.abs(fit.params["mu"][1:] - params["mu"][1:]).max() < 1e-8
    report = summarize(fit, params)
    assert report["n_poorly_conditioned"] == 1
    assert report["params"]["mu"]["n_poorly_conditioned"] == 1
    assert report["params"]["mu"]["vs_true"]["n"] == BATCH - 1
    assert report["params"]["mu"]["vs_true_all"]["max_abs_error"] == pytest.approx(1.0 - params["mu"][0])


def test_cli_fit_params(tmp_path, small_dataset, capsys):
    path = tmp_path / "data.npz"
    save_dataset(path, small_dataset)
    out, out_npz = tmp_path / "fit.json", tmp_path / "fit.npz"
    assert main(["fit-params", "--data", str(path), "--out", str(out), "--per-trajectory",
                 "--batch", str(BATCH), "--out-npz", str(out_npz), "--json"]) == 0
    report = json.loads(out.read_text())
    assert set(report) >= {"global", "per_trajectory", "time_s"}
    assert report["global"]["modes"] == {"mu": "global", "kappa": "global"}
    per = report["per_trajectory"]
    assert per["modes"] == {"mu": "per-trajectory", "kappa": "global"}
    assert per["params"]["mu"]["vs_true"]["mae"] < 1e-9
    assert per["n_poorly_conditioned"] == 0
    with np.load(out_npz) as f:
        np.testing.assert_allclose(f["mu"], small_dataset.params["mu"], atol=1e-8)
        np.testing.assert_array_equal(f["mu_true"], small_dataset.params["mu"])
        assert f["mu_information"].shape == f["loss"].shape == (256,) and f["well_conditioned"].all()
    assert json.loads(capsys.readouterr().out)["out"] == str(out)

    assert main(["fit-params", "--data", str(tmp_path / "missing.npz"), "--out", str(out)]) == 1
    assert main(["fit-params", "--data", str(path), "--out", str(out), "--mode", "slip=global"]) == 1
    assert main(["fit-params", "--data", str(path), "--out", str(out), "--per-trajectory",
                 "--mode", "mu=global"]) == 2  # options that contradict each other: a usage error
    assert main(["fit-params", "--data", str(path), "--out", str(out), "--mode", "kappa=sometimes"]) == 2
    assert main(["fit-params", "--data", str(path), "--out", str(out), "--mode", "kappa=nan"]) == 1
    err = capsys.readouterr().err
    assert err.count("kbjax: error:") == 3 and err.count("kbjax fit-params: error:") == 2 and "kappa" in err
    with pytest.raises(SystemExit):
        main(["fit-params", "--data", str(path), "--out", str(out), "--mode", "kappa"])


@pytest.mark.parametrize("field", ["batch", "max_iter", "tol", "ridge", "max_step", "min_information"])
def test_bad_settings(field):
    with pytest.raises(InvalidInputError, match=field):
        GaussNewtonSettings(**{field: 0})


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"modes": {"slip": "global"}}, "unknown parameters"),
        ({"modes": {"mu": "local"}}, "modes\\['mu'\\]"),
        ({"modes": {"mu": float("nan")}}, "finite"),
        ({"modes": {"mu": 3.0}}, "parameter mu"),
        ({"modes": {"mu": 1.0, "kappa": 1.0}}, "nothing to fit"),
        ({"init": {"mu": np.ones(3)}}, "init\\['mu'\\]"),
        ({"init": {"mu": 1.0}, "modes": {"mu": 1.0}}, "not fitted"),
        ({"weights": -np.ones(6)}, "weights"),
        ({"weights": np.ones(5)}, "weights"),
        ({"settings": {"batch": 10}}, "settings must be a GaussNewtonSettings"),
        ({"system": Pendulum()}, "does not match"),
    ],
)
def test_bad_input(small_dataset, kwargs, message):
    with pytest.raises(InvalidInputError, match=message):
        fit_params(small_dataset, **kwargs)


def test_bad_input_other(tractor, small_dataset):
    with pytest.raises(InvalidInputError, match="Dataset"):
        fit_params({"x": small_dataset.x})
    per_trajectory = ParamFit(
        system="tractor_trailer", modes={"mu": "per-trajectory", "kappa": "global"},
        params={"mu": np.ones(2), "kappa": 1.0}, information={"mu": np.ones(2)},
        well_conditioned=np.ones(2, bool), min_information=1e-6, loss=np.zeros(2), loss_history=[0.0],
        iterations=1, converged=True, time_s=0.0, weights=np.ones(6))
    with pytest.raises(InvalidInputError, match="per-trajectory"):
        fitted_nominal(tractor, DT, per_trajectory)
    with pytest.raises(InvalidInputError, match="lacks"):
        fitted_nominal(tractor, DT, {"mu": 0.98})
    with pytest.raises(InvalidInputError, match="dt"):
        fitted_nominal(tractor, 0.0, {"mu": 0.98, "kappa": 0.94})


def test_cli_fit_params_writes_strict_json_when_a_true_parameter_is_nan(tmp_path, small_dataset, capsys):
    """A NaN true mu makes the errors against the truth NaN: written as null and listed (or the
    data set refused), never as a non-standard `NaN`."""
    mu = small_dataset.params["mu"].copy()
    mu[0] = np.nan
    path, out = tmp_path / "data.npz", tmp_path / "fit.json"
    save_dataset(path, small_dataset)
    with np.load(path) as f:  # the NaN written into the file: a Dataset with it is refused when it is made
        np.savez(path, **{k: mu if k == "mu" else f[k] for k in f.files})
    rc = main(["fit-params", "--data", str(path), "--out", str(out), "--per-trajectory", "--batch", str(BATCH),
               "--max-iter", "2", "--json"])
    captured = capsys.readouterr()

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    if rc != 0:  # refused at input: one line, no report
        assert len(captured.err.strip().splitlines()) == 1 and not out.exists()
        return
    report = json.loads(out.read_text(), parse_constant=refuse)
    assert report["per_trajectory"]["params"]["mu"]["vs_true"]["mae"] is None
    assert "per_trajectory.params.mu.vs_true.mae" in report["non_finite_written_as_null"]
    assert json.loads(captured.out, parse_constant=refuse)["per_trajectory"]["mu"]["mae"] is None
