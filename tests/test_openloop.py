"""Open-loop study: errors against numpy, the oracle and floor rows, derivatives, bounds, sweep."""

import math

import jax
import numpy as np
import pytest

from kbjax.dataset import generate_dataset
from kbjax.errors import InvalidInputError
from kbjax.evaluation import check_lengths, compare, predict_batch
from kbjax.fit_params import fit_params
from kbjax.identify import identify
from kbjax.models import NM
from kbjax.simulate import rollout
from kbjax.studies.openloop import (
    FITTED,
    LENGTH_MODELS,
    MODEL_ORDER,
    RELIFTED,
    by_length_json,
    by_length_table,
    default_models,
    derivative_maxima,
    openloop_json,
    openloop_table,
    order_sweep,
    output_derivatives,
    run_by_length,
    sweep_table,
    target_checks,
    truncation_bounds,
)

DT = 0.05


@pytest.fixture(scope="module")
def kbm(small_dataset):
    return identify(small_dataset, rho=1)[0]


@pytest.fixture(scope="module")
def test_set(tractor):
    return generate_dataset(tractor, 24, 8, DT, seed=1)


@pytest.fixture(scope="module")
def result(tractor, kbm, test_set):
    return compare(tractor, default_models(kbm), test_set)


def outputs_np(x, l_h=1.0, l1=6.0):
    """Eq. (2) in numpy: `[x, x1, y1]` for states `x: (..., 6)`."""
    x1 = x[..., 0] - l_h * np.cos(x[..., 2]) - l1 * np.cos(x[..., 3])
    y1 = x[..., 1] - l_h * np.sin(x[..., 2]) - l1 * np.sin(x[..., 3])
    return np.concatenate([x, x1[..., None], y1[..., None]], axis=-1)


def mean_errors_np(y_true, y_pred):
    """Table II means by explicit loops over trajectories and steps 1..S."""
    sums = dict.fromkeys(("e_x0y0", "e_x1y1", "e_theta0", "e_theta1"), 0.0)
    M, S1 = y_true.shape[:2]
    for i in range(M):
        for k in range(1, S1):
            d = y_pred[i, k] - y_true[i, k]
            sums["e_x0y0"] += math.hypot(d[0], d[1])
            sums["e_x1y1"] += math.hypot(d[6], d[7])
            sums["e_theta0"] += abs(d[2])
            sums["e_theta1"] += abs(d[3])
    return {k: 1e4 * v / (M * (S1 - 1)) for k, v in sums.items()}


def test_true_outputs_match_numpy_plant(result, test_set, numpy_reference):
    rhs, rk4 = numpy_reference
    mu, kappa = test_set.params["mu"], test_set.params["kappa"]
    xs = rk4(lambda x, u: rhs(x, u, mu=mu, kappa=kappa), test_set.x[:, 0], test_set.u, DT)
    np.testing.assert_allclose(result.y_true, outputs_np(xs), rtol=0, atol=1e-11)
    assert 0.97 <= mu.min() and mu.max() <= 0.99 and np.all(kappa == 0.94)


def test_errors_equal_numpy_means(result):
    assert list(result.mean) == list(MODEL_ORDER)
    for name in MODEL_ORDER:
        want = mean_errors_np(result.y_true, result.y_pred[name])
        for key, value in want.items():
            assert result.mean[name][key] == pytest.approx(value, rel=1e-12)
            assert result.per_step[name][key].shape == (8,)
            assert np.mean(result.per_step[name][key]) == pytest.approx(value, rel=1e-12)


def test_nominal_rows_match_numpy_rk4(result, test_set, numpy_reference):
    rhs, rk4 = numpy_reference
    for name, mu, kappa in (("NM", 1.0, 1.0), ("calibrated nominal", 0.98, 0.94)):
        xs = rk4(lambda x, u, mu=mu, kappa=kappa: rhs(x, u, mu=mu, kappa=kappa), test_set.x[:, 0], test_set.u, DT)
        np.testing.assert_allclose(result.y_pred[name], outputs_np(xs), rtol=0, atol=1e-11)


def test_oracle_is_exact_and_calibrated_lies_between(tractor, result, test_set):
    def oracle(mu, kappa, x0, us):
        return NM(tractor, DT, tractor.make_params(mu=mu, kappa=kappa)).predict(x0, us)

    p = test_set.params
    y = np.asarray(jax.jit(jax.vmap(oracle))(p["mu"], p["kappa"], test_set.x[:, 0], test_set.u))
    exact = mean_errors_np(result.y_true, y)
    cal, nm = result.mean["calibrated nominal"], result.mean["NM"]
    for key in exact:
        assert exact[key] < 1e-8  # 1e-12 m or rad: the same RK4 of the same plant
        assert exact[key] < 0.1 * cal[key] and cal[key] < 0.5 * nm[key]


def test_kbm_beats_the_nominal_model_on_positions(result):
    # Even a rho = 1 model from 256 trajectories learns the mean slip the nominal model lacks.
    for key in ("e_x0y0", "e_x1y1"):
        assert result.mean["KBM"][key] < result.mean["NM"][key]


def test_kbm_rows_equal_a_numpy_bilinear_rollout(kbm, result, test_set):
    A, B, H = (np.asarray(a) for a in (kbm.A, kbm.B, kbm.H))
    z = np.asarray(kbm.lift(test_set.x[:, 0].T)).T  # (M, N), the lifting is tested elsewhere
    ys = [z[:, :8]]
    for k in range(test_set.steps):
        u = test_set.u[:, k]
        z = z @ A.T + u @ B.T + np.einsum("mj,jnk,mk->mn", u, H, z)
        ys.append(z[:, :8])
    np.testing.assert_allclose(result.y_pred["KBM"], np.stack(ys, axis=1), rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="x0 must be"):
        predict_batch(kbm, test_set.x[:3, 0], test_set.u[:2])


def test_relifted_row_equals_a_numpy_relifted_rollout(kbm, result, test_set):
    """Each step: lift the state, one bilinear step in numpy, read the state back from its rows."""
    A, B, H = (np.asarray(a) for a in (kbm.A, kbm.B, kbm.H))
    lift = jax.jit(lambda x: kbm.lift(x.T).T)  # (M, n_x) -> (M, N), the lifting is tested elsewhere
    x = test_set.x[:, 0]
    ys = [outputs_np(x)]
    for k in range(test_set.steps):
        z, u = np.asarray(lift(x)), test_set.u[:, k]
        x = (z @ A.T + u @ B.T + np.einsum("mj,jnk,mk->mn", u, H, z))[:, :6]
        ys.append(outputs_np(x))
    np.testing.assert_allclose(result.y_pred[RELIFTED], np.stack(ys, axis=1), rtol=1e-9, atol=1e-9)
    assert not np.allclose(result.y_pred[RELIFTED], result.y_pred["KBM"], rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def by_length(kbm, test_set):
    """The by-length study on the test set's trajectories (the same draw: its compiled predictions)."""
    result = run_by_length(kbm, (8, 2, 5, 2), n=test_set.n_trajectories, seed=1)
    return result, by_length_json(result, (5, 8, 2))


def test_by_length_equals_each_length_predicted_alone(kbm, test_set, by_length):
    """Reference: the errors at step k in numpy, from the longest predictions and (k = 5) from each
    model predicting only the first k steps."""
    result, report = by_length
    assert report["lengths"] == [2, 5, 8] and report["n"] == 24 and report["steps"] == 8
    assert list(report["mean"]) == list(LENGTH_MODELS)
    np.testing.assert_array_equal(result.data.x, test_set.x)
    truth = outputs_np(test_set.x)
    models = default_models(kbm)
    for name in LENGTH_MODELS:
        for k in (2, 5, 8):
            y = result.y_pred[name][:, k]
            if k == 5:
                alone = predict_batch(models[name], test_set.x[:, 0], test_set.u[:, :k])[:, -1]
                np.testing.assert_allclose(alone, y, rtol=1e-12, atol=1e-12)
            e = 1e4 * np.hypot(*(y - truth[:, k])[:, :2].T)
            assert report["mean"][name]["e_x0y0"][k] == pytest.approx(e.mean(), rel=1e-9)
            assert report["median"][name]["e_x0y0"][k] == pytest.approx(np.median(e), rel=1e-9)
            e_th1 = 1e4 * np.abs(y - truth[:, k])[:, 3]
            assert report["mean"][name]["e_theta1"][k] == pytest.approx(e_th1.mean(), rel=1e-9)
            nm = 1e4 * np.hypot(*(result.y_pred["NM"][:, k] - truth[:, k])[:, :2].T).mean()
            assert report["ratio_to_NM"]["mean"][name]["e_x0y0"][k] == pytest.approx(e.mean() / nm, rel=1e-9)
    table = by_length_table(report)
    assert "| model | 2 steps (0.1 s) | 5 steps (0.25 s) | 8 steps (0.4 s) |" in table
    kbm_row = report["mean"]["KBM"]["e_x0y0"]
    assert f"| KBM | {kbm_row[2]:.2f} ({report['ratio_to_NM']['mean']['KBM']['e_x0y0'][2]:.3f}) |" in table
    assert "| NM | " in table and "(1.000) |" in table


def test_lengths_must_lie_within_the_trajectories(result):
    assert check_lengths([8, 1, 8]) == (1, 8)
    for bad, words in (([], "at least one"), ([0], "positive integers"), ([3, -1], "positive integers"),
                       ([2.5], "positive integers"), ([True], "positive integers")):
        with pytest.raises(InvalidInputError, match=words):
            check_lengths(bad, 8)
    with pytest.raises(InvalidInputError, match=r"length 9 is longer than the test trajectories \(8 steps\)"):
        result.at_lengths([4, 9])
    assert result.at_lengths([8])["mean"]["NM"]["e_x0y0"][8] == pytest.approx(result.per_step["NM"]["e_x0y0"][7])


def test_target_checks():
    mean = {"KBM": 1, "LKBM": 2, "NM": 4, "LLNM": 5, "calibrated nominal": 0.9}
    mean = {m: dict.fromkeys(("e_x0y0", "e_x1y1", "e_theta0", "e_theta1"), v) for m, v in mean.items()}
    mean["LKBM"]["e_theta1"] = 4.5
    checks = target_checks(mean)
    assert checks["ordering_KBM<LKBM<NM<LLNM"] == {"e_x0y0": True, "e_x1y1": True, "e_theta0": True,
                                                  "e_theta1": False}
    assert checks["KBM/NM_position"] == {"e_x0y0": 0.25, "e_x1y1": 0.25}
    assert checks["pass"] == {"ordering": False, "KBM<=0.4NM": True, "KBM<=1.5calibrated": True}


def test_reports_hold_every_row(result):
    config = {"model": "m", "rho": 1, "N": 27, "n": 24, "steps": 8, "seed": 1,
              "calibrated_params": {"mu": 0.98, "kappa": 0.94}}
    table = openloop_table(result, config)
    for name in MODEL_ORDER:
        assert f"| {name} | {result.mean[name]['e_x0y0']:.2f}" in table
    assert "| KBM | " in table and "(6.12)" in table and "(53.90)" in table
    report = openloop_json(result, config)
    assert report["mean"] == result.mean and len(report["per_step"]["LLNM"]["e_theta1"]) == 8


def flattened_steps(system, data):
    """States `(n_x, K*S)`, applied inputs `(m, K*S)` and parameters of every step of `data`
    (the layout `derivative_maxima` uses, so the tests share its compiled derivatives)."""
    S = data.steps
    x = data.x[:, :-1].reshape(-1, system.n_x).T
    u = data.u.reshape(-1, system.n_u).T
    return x, u, system.make_params(**{k: np.repeat(v, S) for k, v in data.params.items()})


def test_output_derivatives_match_closed_form_and_finite_differences(tractor, test_set):
    x, u, params = flattened_steps(tractor, test_set)
    d = np.asarray(output_derivatives(tractor, x, u, params, 3))
    np.testing.assert_allclose(d[0], np.asarray(tractor.output(x)), rtol=0, atol=1e-14)
    mu, kappa = params.mu, params.kappa
    np.testing.assert_allclose(d[1, 0], mu * x[5] * np.cos(x[2]), rtol=1e-13, atol=1e-15)  # dx0/dt
    np.testing.assert_allclose(d[1, 2], mu * x[5] * np.tan(kappa * np.arctan(x[4])) / 3.6, rtol=1e-12)
    # d^2 and d^3 of every output: central differences of the flow with u held.
    h = 1e-3
    flow = jax.jit(lambda dt: tractor.output(rollout(tractor, x, u[None], params, dt)[-1]))
    ys = [np.asarray(flow(sign * h)) for sign in (-2, -1, 1, 2)]
    y0 = d[0]
    second = (ys[1] - 2 * y0 + ys[2]) / h**2
    third = (ys[3] - 2 * ys[2] + 2 * ys[1] - ys[0]) / (2 * h**3)
    np.testing.assert_allclose(d[2], second, rtol=0, atol=1e-6 * (1 + np.abs(d[2]).max()))
    np.testing.assert_allclose(d[3], third, rtol=0, atol=1e-4 * (1 + np.abs(d[3]).max()))


def test_taylor_bound_bounds_the_one_step_taylor_error(tractor, test_set):
    """The bound's own claim: a Taylor polynomial of degree rho+1 along the true plant errs by
    less than the bound over one step."""
    rho = 1
    maxima = derivative_maxima(tractor, test_set, rho + 2)
    bound = truncation_bounds(maxima, rho, 1, DT)["taylor"]
    x, u, params = flattened_steps(tractor, test_set)
    d = np.asarray(output_derivatives(tractor, x, u, params, rho + 2))
    taylor = sum(d[n] * DT**n / math.factorial(n) for n in range(rho + 2))
    truth = np.asarray(tractor.output(test_set.x[:, 1:].reshape(-1, 6).T))
    err = 1e4 * np.linalg.norm((truth - taylor)[[0, 1]], axis=0)
    # The maximum over sampled states only estimates the supremum along the step that the
    # remainder needs: the largest error comes within a few percent of the bound, and may pass it.
    assert 0.5 * bound["e_x0y0"][0] < err.max() < 1.1 * bound["e_x0y0"][0]
    err_th = 1e4 * np.abs(truth - taylor)[2]
    assert err_th.max() < 1.1 * bound["e_theta0"][0]


def test_truncation_bounds_shape():
    maxima = {"e_x0y0": np.array([0.0, 1.0, 2.0, 3.0])}
    b = truncation_bounds(maxima, 1, 4, 0.5)
    t = 0.5 * np.arange(1, 5)
    np.testing.assert_allclose(b["taylor"]["e_x0y0"], 1e4 * t**3 / 6 * 3.0)
    np.testing.assert_allclose(b["printed"]["e_x0y0"], 1e4 * t**2 / 2 * 2.0)


def test_order_sweep(small_dataset, test_set, kbm, result):
    sweep = order_sweep(small_dataset, test_set, orders=(0,))
    assert list(sweep["orders"]) == ["0"] and len(sweep["derivative_maxima"]["e_x0y0"]) == 3
    r0 = sweep["orders"]["0"]
    assert r0["N"] < kbm.lifting.N
    bound0 = truncation_bounds({k: np.asarray(v) for k, v in sweep["derivative_maxima"].items()}, 0, 8, DT)
    for key in ("e_x0y0", "e_x1y1"):
        assert r0["mean"][key] > result.mean["KBM"][key]  # rho = 1 predicts better than rho = 0
        np.testing.assert_allclose(r0["bound_per_step"]["taylor"][key], bound0["taylor"][key])
        assert r0["bound_mean"]["taylor"][key] == pytest.approx(np.mean(bound0["taylor"][key]))
    text = sweep_table(sweep, result.mean["calibrated nominal"])
    assert "| 0 (" in text and "calibrated nominal" in text


def test_fitted_nominal_row(tractor, kbm, small_dataset, test_set, result, numpy_reference):
    """The fitted nominal row is the RK4 plant at the parameters fitted to the training set: it
    recovers the training distribution's mean slip without being told the ranges."""
    fitted = fit_params(small_dataset).global_params()
    assert fitted["mu"] == pytest.approx(np.mean(small_dataset.params["mu"]), abs=5e-4)
    assert fitted["kappa"] == pytest.approx(0.94, abs=2e-3)  # a single mu is a misfit; kappa absorbs some
    models = default_models(kbm, fitted=fitted)
    assert list(models) == [*MODEL_ORDER, FITTED]
    with_fit = compare(tractor, {FITTED: models[FITTED]}, test_set)
    rhs, rk4 = numpy_reference
    xs = rk4(lambda x, u: rhs(x, u, **fitted), test_set.x[:, 0], test_set.u, DT)
    np.testing.assert_allclose(with_fit.y_pred[FITTED], outputs_np(xs), rtol=0, atol=1e-11)
    # As close to the floor as the calibrated nominal model (both miss only each trajectory's mu).
    for key in ("e_x0y0", "e_x1y1"):
        cal = result.mean["calibrated nominal"][key]
        assert with_fit.mean[FITTED][key] == pytest.approx(cal, rel=0.1)
    config = {"model": "m", "rho": 1, "N": 27, "n": 24, "steps": 8, "seed": 1,
              "calibrated_params": {"mu": 0.98, "kappa": 0.94}, "fitted_params": fitted, "fitted_source": "test"}
    merged = compare(tractor, models, test_set)
    table = openloop_table(merged, config)
    assert f"| {FITTED} | {merged.mean[FITTED]['e_x0y0']:.2f} (-)" in table
    assert f"mu = {fitted['mu']:.5g}" in table and "(test)" in table
