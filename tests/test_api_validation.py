"""The public entry points check their arguments once (issue 19, defects 4, 5, 6, 9, 10): bad
shapes, dtypes, NaN/inf and unusable scalars give one `KbjaxError` naming the array (and the
trajectory and step of a NaN), predictions that are not finite are an error, and states or
inputs outside an identified model's training domain give the `OutOfDomainWarning`.

One small pendulum model (rho = 1, 9 trajectories) serves every test."""

import contextlib
import dataclasses
import json
import shutil

import numpy as np
import pytest
from helpers import assert_one_error_line, run_cli

from kbjax import CheckpointError, DataFileError, InvalidInputError
from kbjax.checkpoint import load_model, save_model
from kbjax.closed_loop import run_closed_loop
from kbjax.dataset import Dataset, generate_dataset, load_dataset, save_dataset
from kbjax.evaluation import predict_batch
from kbjax.fit_params import fit_params
from kbjax.identify import identify
from kbjax.io import save_npz
from kbjax.models import LKBM, LLNM, NM
from kbjax.mpc import MPCConfig, OutOfDomainWarning, lmpc
from kbjax.planning import load_reference

DT = 0.05


@pytest.fixture(scope="module")
def data(pendulum):
    return generate_dataset(pendulum, 9, 4, DT, seed=3)


@pytest.fixture(scope="module")
def kbm(data):
    return identify(data, rho=1)[0]


@pytest.fixture(scope="module")
def models(kbm, pendulum):
    nm = NM(pendulum, DT)
    return {"KBM": kbm, "LKBM": LKBM(kbm), "NM": nm, "LLNM": LLNM(nm)}


@pytest.fixture(scope="module")
def files(tmp_path_factory, data, kbm):
    """A saved data set and checkpoint of the pendulum model."""
    root = tmp_path_factory.mktemp("files")
    save_dataset(root / "data.npz", data)
    save_model(root / "ckpt", kbm)
    return root


def rewritten(src, dst, **replace):
    with np.load(src, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    save_npz(dst, **(arrays | replace))
    return dst


# --- predictions (19.4, 19.6, 19.9) -------------------------------------------------------------


@pytest.mark.parametrize("name", ["KBM", "LKBM", "NM", "LLNM"])
def test_predict_refuses_what_it_cannot_predict(models, data, name):
    model, x0, us = models[name], data.x[0, 0], data.u[0]
    assert np.all(np.isfinite(np.asarray(model.predict(x0, us))))
    first_nan = r"x0 contains 1 NaN/inf value\(s\), the first at trajectory 0"
    for bad_x0, match in ((np.array([np.nan, 0.0]), first_nan),
                          (x0 + 1j, "x0 must be a numeric array of real numbers.*complex"),
                          (np.array([True, False]), "x0 must be .*booleans"),
                          (np.array(["0", "1"]), "x0 must be .*strings"),
                          (np.zeros(3), r"do not fit the model \(n_x = 2, m = 1\)"),
                          (np.zeros((1, 2)), r"x0 must be \(n_x,\) and us \(S, m\)")):
        with pytest.raises(InvalidInputError, match=match):
            model.predict(bad_x0, us)
    with pytest.raises(InvalidInputError, match="us contains .* trajectory 0, step 2"):
        model.predict(x0, np.where(np.arange(4)[:, None] == 2, np.inf, us))
    us_nan = data.u[:2].copy()
    us_nan[1, 2, 0] = np.nan
    where = r"us contains 1 NaN/inf value\(s\), the first at trajectory 1, step 2"
    with pytest.raises(InvalidInputError, match=where):
        predict_batch(model, data.x[:2, 0], us_nan)
    # a finite state whose prediction overflows
    huge = data.x[0, 0] * 1e300 if name == "LLNM" else np.array([0.0, 1e308])
    with pytest.warns(OutOfDomainWarning) if name in ("KBM", "LKBM") else contextlib.nullcontext():
        with pytest.raises(InvalidInputError, match="prediction of trajectory 0 is not finite from step 1"):
            model.predict(huge, us)


@pytest.mark.parametrize("name", ["KBM", "LKBM"])
def test_predictions_outside_the_training_domain_warn(models, data, name):
    """The state and input domain of the data set; inside it (its own trajectories) nothing warns
    (pytest turns warnings into errors)."""
    model = models[name]
    predict_batch(model, data.x[:, 0], data.u)
    x0 = data.x[:2, 0].copy()
    x0[1, 1] = 10.0  # omega; trained on [-4, 4]
    with pytest.warns(OutOfDomainWarning, match=rf"{name}.predict: the initial state of trajectory 1 .*omega = 10"):
        predict_batch(model, x0, data.u[:2])
    us = data.u[:2].copy()
    us[1, 3, 0] = 6e6  # 1e6 times the input limit 5 (well past the margin)
    with pytest.warns(OutOfDomainWarning, match="the input of trajectory 1, step 3 .*tau = 6e"):
        predict_batch(model, data.x[:2, 0], us)


def test_cli_predict_refuses_complex_inputs_and_nonfinite_outputs(capsys, tmp_path, files, data):
    out = tmp_path / "y.npz"
    cases = {"complex.npz": (dict(x0=data.x[:2, 0] + 0.5j, u=data.u[:2]), ["x0", "complex"]),
             "huge.npz": (dict(x0=np.array([[0.0, 0.0], [0.0, 1e308]]), u=data.u[:2]), ["trajectory 1 is not finite"])}
    for name, (arrays, words) in cases.items():
        save_npz(tmp_path / name, **arrays)
        with pytest.warns(OutOfDomainWarning) if name == "huge.npz" else contextlib.nullcontext():
            status, _, err = run_cli(capsys, "predict", "--model", str(files / "ckpt"), "--inputs",
                                     str(tmp_path / name), "--out", str(out))
        assert status != 0
        assert_one_error_line(err, *words)
        assert not out.exists()


# --- data sets (19.5, 19.6, 19.9) ----------------------------------------------------------------


@pytest.mark.parametrize("replace, words", [
    (dict(dt=np.float64(0.0)), ["dt must be a positive finite number, got 0.0"]),
    (dict(dt=np.float64(np.nan)), ["dt must be a positive finite number, got nan"]),
    (dict(dt=np.array([0.05, 0.05])), ["dt must be a single number"]),
    (dict(dt=np.array("0.05")), ["dt must be a numeric array", "strings"]),
    (dict(seed=np.float64(1.5)), ["seed must be one integer"]),
    (dict(state_low=np.array([np.nan, 0.0])), ["state_low contains"]),
    (dict(x=np.ones((9, 5, 2), bool)), ["x must be a numeric array", "booleans"]),
    (dict(u=np.zeros((9, 4, 1), complex)), ["u must be a numeric array", "complex"]),
    (dict(mass=np.full(9, "a")), ["parameter array 'mass'", "strings"]),
])
def test_cli_identify_and_fit_params_refuse_bad_data_files(capsys, tmp_path, files, replace, words):
    bad = rewritten(files / "data.npz", tmp_path / "bad.npz", **replace)
    with pytest.raises(DataFileError, match="bad.npz"):
        load_dataset(bad)
    for command, out in (("identify", tmp_path / "ckpt"), ("fit-params", tmp_path / "fit.json")):
        extra = ["--order", "0"] if command == "identify" else []
        status, _, err = run_cli(capsys, command, "--data", str(bad), *extra, "--out", str(out))
        assert status != 0
        assert_one_error_line(err, "bad.npz", *words)
        assert not out.exists()


def test_integer_data_files_are_read_as_floats(tmp_path, files, data):
    ints = rewritten(files / "data.npz", tmp_path / "ints.npz", x=np.round(data.x).astype(np.int32),
                     u=np.round(data.u).astype(np.int64))
    back = load_dataset(ints)
    assert back.x.dtype == back.u.dtype == np.float64
    np.testing.assert_array_equal(back.x, np.round(data.x))


def test_datasets_are_checked_when_made_and_identified(data, pendulum):
    for change, match in ((dict(dt=0.0), "dt must be a positive"), (dict(dt=np.nan), "dt must be a positive"),
                          (dict(dt="0.05"), "dt must be a positive number"),
                          (dict(u=data.u.astype(complex)), "u must be .*complex"),
                          (dict(params={"mass": data.params["mass"]}), "params must hold"),
                          (dict(param_ranges={"mass": (1.0, np.nan)}), r"param_ranges\['mass'\] contains")):
        with pytest.raises(InvalidInputError, match=match):
            dataclasses.replace(data, **change)
    broken = dataclasses.replace(data, x=data.x.copy())
    broken.x[3, 2, 1] = np.nan  # in place, after the check on construction
    where = r"x contains 1 NaN/inf value\(s\), the first at trajectory 3, step 2"
    for entry in (lambda: identify(broken, rho=1), lambda: fit_params(broken)):
        with pytest.raises(InvalidInputError, match=where):
            entry()
    for kwargs, match in ((dict(system="pendulum"), "system must be a kbjax system"),
                          (dict(param_ranges={"mass": ("a", "b"), "damping": (0.1, 0.1)}),
                           r"param_ranges\['mass'\] must be a numeric"),
                          (dict(param_ranges=[1, 2]), "param_ranges must give a range"),
                          (dict(seed=2**64), "seed must be a non-negative integer")):
        with pytest.raises(InvalidInputError, match=match):
            generate_dataset(**{"system": pendulum, "n": 2, "steps": 2, "dt": DT, **kwargs})
    assert isinstance(data, Dataset)


# --- closed loop ---------------------------------------------------------------------------------


def test_run_closed_loop_checks_its_controller_and_params(pendulum):
    ctrl = lmpc(pendulum, DT, MPCConfig(horizon=2, Q=np.ones(2), R=np.ones(1)))
    y_ref, x0 = np.zeros((3, pendulum.n_y)), np.zeros(pendulum.n_x)
    for kwargs, match in ((dict(controller="lmpc"), "controller must be a kbjax controller"),
                          (dict(system="pendulum"), "system must be a kbjax system"),
                          (dict(params={"mass": 1.0}), "params must be pendulum's parameters"),
                          (dict(params=pendulum.make_params(mass=np.array([1.0, 1.1]))),
                           r"parameter mass must be one number .* got an array of shape \(2,\)"),
                          (dict(x0=x0 + 1j), "x0 must be .*complex"),
                          (dict(y_ref=np.where(np.arange(3)[:, None] == 1, np.nan, y_ref)),
                           "y_ref contains .* sample 1")):
        with pytest.raises(InvalidInputError, match=match):
            run_closed_loop(**{"controller": ctrl, "system": pendulum, "y_ref": y_ref, "x0": x0, "dt": DT,
                               **kwargs})


# --- messages (19.10) -----------------------------------------------------------------------------


def test_messages_say_what_is_wrong(tmp_path, files):
    (tmp_path / "text.npz").write_text("x,y\n1,2\n")
    with pytest.raises(DataFileError, match="text.npz' is not a readable .npz file: it is not a zip archive"):
        load_dataset(tmp_path / "text.npz")
    ckpt = tmp_path / "ckpt"
    shutil.copytree(files / "ckpt", ckpt)
    meta = json.loads((ckpt / "kbjax.json").read_text())
    for fmt, words in (("1", r"has format '1' \(str, not int\); this kbjax reads 1"),
                       (True, r"has format True \(bool, not int\)"), (2, "has format 2; this kbjax reads 1")):
        (ckpt / "kbjax.json").write_text(json.dumps({**meta, "format_version": fmt}))
        with pytest.raises(CheckpointError, match=words):
            load_model(ckpt)


def test_a_one_sample_reference_is_refused_as_too_short(tmp_path, tractor):
    from helpers import X0, planner_like_reference

    from kbjax.planning import save_reference

    good = tmp_path / "ref.npz"
    save_reference(good, planner_like_reference(tractor, X0, 2))
    with np.load(good) as f:
        arrays = {k: f[k] for k in f.files}
    one = {**arrays, "t": arrays["t"][:1], "x": arrays["x"][:1], "y": arrays["y"][:1], "u": arrays["u"][:0]}
    save_npz(tmp_path / "one.npz", **one)
    with pytest.raises(DataFileError, match=r"y must be \(T, n_y\) with T >= 2 samples, got shape \(1, 8\)"):
        load_reference(tmp_path / "one.npz")
    save_npz(tmp_path / "complex.npz", **{**arrays, "walls": arrays["walls"] + 0j})
    with pytest.raises(DataFileError, match="walls must be a numeric array .*complex"):
        load_reference(tmp_path / "complex.npz")
