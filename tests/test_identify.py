"""Identification: a closed lifting is identified to rounding, the streamed `identify` equals
lifting + `fit_bilinear` on the pairs, and the tractor-trailer KBM beats the nominal model."""

import dataclasses
import json
import sys
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from helpers import SMALL_CHUNK, lifted_pairs

from kbjax import InvalidInputError, simulate
from kbjax.dataset import Dataset, generate_dataset
from kbjax.edmd import fit_bilinear
from kbjax.identify import identify
from kbjax.lifting import Observable, build_lifting
from kbjax.models import KBM
from kbjax.systems import LinearSystem, Pendulum, TractorTrailer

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


def test_a_chunk_taken_in_sub_batches_is_the_chunk_taken_at_once(pendulum_data, pendulum_identified, monkeypatch):
    """Chunks of 25 lifted 4 trajectories at a time (7 sub-batches, the last one filled up with
    3 rows of weight 0) give the model of chunks lifted whole."""
    monkeypatch.setattr(sys.modules["kbjax.identify"], "LIFT_BATCH", 4)
    a, report = identify(pendulum_data, rho=1, chunk=25)
    b, want = pendulum_identified
    assert report["n_samples"] == want["n_samples"] == 60 * 8
    for name in ("A", "B", "H"):
        ref = np.asarray(getattr(b, name))
        np.testing.assert_allclose(getattr(a, name), ref, rtol=0, atol=1e-10 * np.max(np.abs(ref)))


def test_identify_needs_a_nominal_system_for_data_of_an_unknown_one(pendulum_data):
    data = dataclasses.replace(pendulum_data, system="no_such_system", plant=None)
    with pytest.raises(InvalidInputError, match="'no_such_system' is not a registered one.*nominal="):
        identify(data, rho=1)
    model, _ = identify(data, rho=1, nominal=Pendulum())
    assert model.lifting.system == Pendulum()


class MyPendulum(Pendulum):
    """A user's system, registered nowhere."""

    name: ClassVar[str] = "my_pendulum"


def test_the_nominal_system_is_an_argument_defaulting_to_the_datas_own():
    """Data of a pendulum of length 2.5: the lifting built on that length predicts better than
    one built on the default length 1, and is the one used when no nominal is given."""
    plant = Pendulum(length=2.5)
    data = generate_dataset(plant, 60, 8, DT, seed=3)
    test = generate_dataset(plant, 20, 20, DT, seed=9)

    def rms(model):
        pred = jax.vmap(model.predict)(jnp.asarray(test.x[:, 0]), jnp.asarray(test.u))
        return float(np.sqrt(np.mean((np.asarray(pred) - test.x) ** 2)))

    right, _ = identify(data, rho=2, nominal=Pendulum(length=2.5))
    wrong, _ = identify(data, rho=2, nominal=Pendulum())
    default, _ = identify(data, rho=2)
    assert default.lifting.system.length == 2.5 and default.lifting == right.lifting
    np.testing.assert_array_equal(default.A, right.A)
    assert rms(right) < 0.9 * rms(wrong)


def test_an_unregistered_system_goes_through_generate_identify_predict():
    system = MyPendulum(length=1.5)
    data = generate_dataset(system, 40, 8, DT, seed=1)
    model, _ = identify(data, rho=1)
    assert model.lifting.system == system
    x0, us = data.x[:3, 0], data.u[:3]
    pred = np.asarray(jax.vmap(model.predict)(jnp.asarray(x0), jnp.asarray(us)))
    assert pred.shape == data.x[:3].shape and np.all(np.isfinite(pred))
    assert np.max(np.abs(pred - data.x[:3])) < 0.1 * np.max(np.abs(data.x[:3]))


def test_a_nominal_system_of_other_sizes_or_states_is_refused(pendulum_data):
    with pytest.raises(InvalidInputError, match="nominal system 'tractor_trailer' has 6 states and 2 inputs, "
                                                "the data set 2 and 1"):
        identify(pendulum_data, rho=1, nominal=TractorTrailer())

    class Renamed(Pendulum):
        name: ClassVar[str] = "renamed"
        state_names: ClassVar[tuple[str, ...]] = ("angle", "rate")

    with pytest.raises(InvalidInputError, match=r"states \['angle', 'rate'\].*'pendulum' \['theta', 'omega'\]"):
        identify(pendulum_data, rho=1, nominal=Renamed())
    with pytest.raises(InvalidInputError, match="nominal must be a kbjax system"):
        identify(pendulum_data, rho=1, nominal="pendulum")


def test_measured_arrays_give_the_simulated_sets_model(pendulum_data, pendulum_identified):
    measured = Dataset.from_arrays(pendulum_data.x, pendulum_data.u, DT, system="pendulum")
    assert measured.seed is None and measured.params == {} and measured.valid is None
    model, report = identify(measured, rho=1, chunk=25)
    want, want_report = pendulum_identified
    assert model.lifting == want.lifting and report["n_samples"] == want_report["n_samples"]
    for name in ("A", "B", "H"):
        np.testing.assert_allclose(getattr(model, name), getattr(want, name), rtol=0, atol=1e-10)


def test_ragged_episodes_use_only_their_measured_pairs(pendulum_data):
    """Episodes of 3..8 steps, given as lists and as padded arrays with a mask (NaN in the padding),
    identify the least-squares fit of their (x_k, u_k, x_{k+1}) pairs alone."""
    lengths = 3 + np.arange(30) % 6
    xs = [pendulum_data.x[i, : s + 1] for i, s in enumerate(lengths)]
    us = [pendulum_data.u[i, :s] for i, s in enumerate(lengths)]
    model, report = identify(Dataset.from_arrays(xs, us, DT, system=Pendulum()), rho=1, chunk=7)
    assert report["n_samples"] == lengths.sum()
    z = [np.asarray(model.lifting.lift(jnp.asarray(x.T))).T for x in xs]  # (S_i+1, N)
    z_now, z_next, u = np.concatenate([a[:-1] for a in z]), np.concatenate([a[1:] for a in z]), np.concatenate(us)
    phi = np.concatenate([z_now] + [u[:, j : j + 1] * z_now for j in range(u.shape[1])] + [u], axis=1)
    K = np.linalg.lstsq(phi, z_next, rcond=None)[0].T  # (N, D): [A, H_1, B]
    N = model.lifting.N
    scale = np.max(np.abs(K))
    np.testing.assert_allclose(model.A, K[:, :N], rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(model.H[0], K[:, N : 2 * N], rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(model.B, K[:, 2 * N :], rtol=0, atol=1e-9 * scale)

    S = lengths.max()
    x = np.full((30, S + 1, 2), np.nan)
    u_pad = np.full((30, S, 1), np.nan)
    for i, s in enumerate(lengths):
        x[i, : s + 1], u_pad[i, :s] = xs[i], us[i]
    padded, _ = identify(Dataset.from_arrays(x, u_pad, DT, mask=np.isfinite(x[:, :, 0]), system="pendulum"),
                         rho=1, chunk=7)
    for name in ("A", "B", "H"):
        np.testing.assert_array_equal(getattr(padded, name), getattr(model, name))


def test_tractor_report(tractor_kbm, small_dataset):
    model, report = tractor_kbm
    N = model.lifting.N
    assert report["N"] == N and report["n_raw"] == 554 and report["rho"] == 2
    assert report["n_samples"] == small_dataset.n_trajectories * small_dataset.steps
    assert np.isfinite(report["condition_number"]) and report["condition_number"] > 1
    D = N + 2 * N + 2  # the rank tolerance of kbjax.edmd.scaled_ridge_solve: D eps of the largest eigenvalue
    assert report["condition_number"] * D * np.finfo(np.float64).eps < 1e-6, report["condition_number"]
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


@pytest.mark.slow
def test_cli_identifies_any_npz_of_x_u_dt_given_its_system(pendulum_data, pendulum_identified, tmp_path, capsys):
    from kbjax.cli import main

    path = tmp_path / "measured.npz"
    np.savez(path, x=pendulum_data.x, u=pendulum_data.u, dt=DT)
    args = ["identify", "--data", str(path), "--order", "1", "--out", str(tmp_path / "m"), "--quiet", "--json"]
    assert main(args) == 1
    assert "nominal" in capsys.readouterr().err
    assert main(args + ["--system", "pendulum"]) == 0
    printed = json.loads(capsys.readouterr().out)
    _, want = pendulum_identified
    assert (printed["N"], printed["n_samples"]) == (want["N"], want["n_samples"])


def test_the_shipped_fit_is_far_from_the_rank_tolerance():
    """The study's identification (the shipped checkpoint's recorded report) is determined with
    a margin of more than 1e6 in condition number."""
    from pathlib import Path

    meta = json.loads((Path(__file__).parents[1] / "checkpoints" / "tractor_trailer_rho2" / "kbjax.json").read_text())
    report, D = meta["info"]["report"], 3 * meta["N"] + 2
    assert report["condition_number"] * D * np.finfo(np.float64).eps < 1e-6, report["condition_number"]


@pytest.mark.parametrize("case", ["5 samples", "one trajectory repeated 40 times"])
def test_cli_refuses_data_that_do_not_determine_the_model_naming_ridge(pendulum_data, tmp_path, capsys, case):
    """Pendulum at rho = 2: N = 6, 13 regressors, of rank 5. Before, both were fitted (exit 0,
    condition number inf)."""
    from helpers import assert_one_error_line

    from kbjax.cli import main

    x, u = (pendulum_data.x[:5, :2], pendulum_data.u[:5, :1]) if case == "5 samples" else (
        np.repeat(pendulum_data.x[:1, :6], 40, 0), np.repeat(pendulum_data.u[:1, :5], 40, 0))
    path, out = tmp_path / "d.npz", tmp_path / "m"
    np.savez(path, x=x, u=u, dt=DT)
    args = ["identify", "--data", str(path), "--system", "pendulum", "--out", str(out), "--quiet"]
    assert main(args) == 1
    assert_one_error_line(capsys.readouterr().err, "does not determine the model", "the 13 regressors",
                          "numerical rank 5", "--ridge", "ridge=")
    assert not out.exists()
    assert main([*args, "--ridge", "1e-8"]) == 0 and out.is_dir()


@pytest.fixture(scope="module")
def strong_inputs_identified(pendulum):
    """A pendulum identified from measured trajectories driven by twice its declared torque
    limit (as a real actuator's data may be): inputs up to 2 tau_max, states beyond its box."""
    rng = np.random.default_rng(5)
    tau = pendulum.tau_max
    x0 = rng.uniform(-1, 1, (60, 2))
    u = rng.uniform(-2 * tau, 2 * tau, (60, 8, 1))
    x = np.asarray(simulate(pendulum, x0, u, None, DT))
    data = Dataset.from_arrays(x, u, DT, system=pendulum)
    return data, identify(data, rho=1)[0]


def test_identify_records_what_its_data_spanned(strong_inputs_identified, pendulum):
    """The recorded ranges are numpy's min and max over the data, on the declared domain's rows."""
    from kbjax.mpc import training_domain
    from kbjax.mpc.domain import declared_domain

    data, model = strong_inputs_identified
    rows = np.asarray(declared_domain(pendulum).G)
    g = data.x.reshape(-1, 2) @ rows.T
    recorded = model.data_domain
    np.testing.assert_array_equal(recorded.G, rows)
    np.testing.assert_allclose(recorded.lower, g.min(0), rtol=0, atol=1e-15)
    np.testing.assert_allclose(recorded.upper, g.max(0), rtol=0, atol=1e-15)
    np.testing.assert_allclose(recorded.u_lower, data.u.reshape(-1, 1).min(0), rtol=0, atol=0)
    np.testing.assert_allclose(recorded.u_upper, data.u.reshape(-1, 1).max(0), rtol=0, atol=0)
    np.testing.assert_array_equal(training_domain(model).upper, recorded.upper)


def test_predictions_warn_outside_the_datas_range_not_the_declared_box(strong_inputs_identified, pendulum):
    """Before, inputs the data held (1.5 tau_max) were flagged as outside "the model's training
    domain", the declared box [-tau_max, tau_max]."""
    import warnings

    from kbjax.mpc import OutOfDomainWarning

    _, model = strong_inputs_identified
    tau, x0 = pendulum.tau_max, np.zeros(2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", OutOfDomainWarning)
        model.predict(x0, np.full((3, 1), 1.5 * tau))
    with pytest.warns(OutOfDomainWarning, match=r"the input of trajectory 0, step 0 is outside the model's "
                                                r"training domain, its identification data's \(tau = "):
        model.predict(x0, np.full((3, 1), 3 * tau))


@pytest.mark.slow
def test_two_processes_record_what_the_whole_data_set_spanned(strong_inputs_identified, tmp_path):
    from kbjax.checkpoint import load_model
    from kbjax.cli import main
    from kbjax.dataset import save_dataset

    data, model = strong_inputs_identified
    save_dataset(tmp_path / "d.npz", data)
    assert main(["identify", "--data", str(tmp_path / "d.npz"), "--order", "1", "--chunk", "20", "--local-processes",
                 "2", "--out", str(tmp_path / "two"), "--quiet"]) == 0
    two = load_model(tmp_path / "two")[0].data_domain
    for name in ("lower", "upper", "u_lower", "u_upper"):
        np.testing.assert_array_equal(getattr(two, name), getattr(model.data_domain, name), err_msg=name)
