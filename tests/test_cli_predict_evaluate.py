"""`kbjax predict` and `kbjax openloop-study`: outputs against the library, files written, bad inputs."""

import json

import numpy as np
import pytest
from helpers import assert_one_error_line, run_cli

from kbjax.checkpoint import save_model
from kbjax.cli._out_folder import MANIFEST_FILE
from kbjax.dataset import generate_dataset
from kbjax.evaluation import predict_batch
from kbjax.identify import identify
from kbjax.studies.openloop import FITTED, MODEL_ORDER


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, small_dataset):
    kbm, report = identify(small_dataset, rho=1)
    path = tmp_path_factory.mktemp("ckpt") / "kbm"
    info = {"data_seed": small_dataset.seed, "data_trajectories": small_dataset.n_trajectories,
            "data_steps": small_dataset.steps, "data_param_ranges": small_dataset.param_ranges}
    save_model(path, kbm, info)
    return path, kbm


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, tractor):
    data = generate_dataset(tractor, 5, 6, 0.05, seed=3)
    path = tmp_path_factory.mktemp("in") / "in.npz"
    np.savez(path, x0=data.x[:, 0], u=data.u)
    return path, data


def test_predict_kbm_equals_the_library(capsys, tmp_path, checkpoint, inputs):
    (ckpt, kbm), (in_file, data) = checkpoint, inputs
    out = tmp_path / "y.npz"
    status, stdout, err = run_cli(capsys, "predict", "--model", ckpt, "--predictor", "kbm",
                                  "--inputs", in_file, "--out", out)
    assert status == 0, err
    assert "(5, 7, 8)" in stdout
    with np.load(out) as f:
        assert list(f.files) == ["y"]
        y = f["y"]
    np.testing.assert_array_equal(y, predict_batch(kbm, data.x[:, 0], data.u))


def test_predict_nm_equals_numpy_rk4(capsys, tmp_path, checkpoint, inputs, numpy_reference):
    rhs, rk4 = numpy_reference
    (ckpt, _), (in_file, data) = checkpoint, inputs
    out = tmp_path / "y.npz"
    status, _, err = run_cli(capsys, "predict", "--model", ckpt, "--predictor", "nm",
                             "--inputs", in_file, "--out", out)
    assert status == 0, err
    xs = rk4(rhs, data.x[:, 0], data.u, 0.05)
    with np.load(out) as f:
        np.testing.assert_allclose(f["y"][..., :6], xs, rtol=0, atol=1e-12)


def _bad_inputs(data):
    x0, u = data.x[:, 0], data.u
    nan = x0.copy()
    nan[1, 2] = np.nan
    return {
        "missing": ({"x0": x0}, "missing arrays ['u']"),
        "x0 width": ({"x0": x0[:, :5], "u": u}, "x0 must have shape"),
        "u count": ({"x0": x0, "u": u[:3]}, "u must have shape"),
        "u zero steps": ({"x0": x0, "u": u[:, :0]}, "u must have shape"),
        "nan": ({"x0": nan, "u": u}, "x0 contains 1 NaN"),
        "text": ({"x0": np.array(["a", "b"]), "u": u}, "must be a numeric array"),
    }


@pytest.mark.parametrize("case", ["missing", "x0 width", "u count", "u zero steps", "nan", "text"])
def test_predict_rejects_bad_inputs(capsys, tmp_path, checkpoint, inputs, case):
    arrays, message = _bad_inputs(inputs[1])[case]
    bad = tmp_path / "bad.npz"
    np.savez(bad, **arrays)
    out = tmp_path / "y.npz"
    status, _, err = run_cli(capsys, "predict", "--model", checkpoint[0], "--inputs", bad, "--out", out)
    assert status == 1
    assert_one_error_line(err, message)
    assert not out.exists()


def test_predict_rejects_unreadable_files_and_options(capsys, tmp_path, checkpoint, inputs):
    ckpt, in_file, out = checkpoint[0], inputs[0], tmp_path / "y.npz"
    garbage = tmp_path / "garbage.npz"
    garbage.write_text("not a zip")
    for argv, words, expected in (  # 1: a data error, 2: a usage error
        (["--model", ckpt, "--inputs", tmp_path / "none.npz", "--out", out], ["does not exist"], 1),
        (["--model", ckpt, "--inputs", garbage, "--out", out], ["not a readable .npz"], 1),
        (["--model", tmp_path, "--inputs", in_file, "--out", out], ["not a kbjax checkpoint"], 1),
        (["--model", ckpt, "--inputs", in_file, "--out", tmp_path / "no" / "y.npz"], ["does not exist"], 1),
        (["--model", ckpt, "--predictor", "mpc", "--inputs", in_file, "--out", out], ["--predictor"], 2),
    ):
        status, _, err = run_cli(capsys, "predict", *argv)
        assert status == expected, argv
        assert_one_error_line(err, *words)
    assert not out.exists()


def test_evaluate_writes_table_json_and_figures(capsys, tmp_path, checkpoint):
    out = tmp_path / "results" / "openloop"
    status, stdout, err = run_cli(capsys, "openloop-study", "--model", checkpoint[0], "--n", 6, "--steps", 4,
                                  "--seed", 1, "--orders", 0, "--train-n", 16, "--fit-n", 16, "--lengths", 5, 2, 5,
                                  "--lengths-n", 3, "--out", out)
    assert status == 0, err
    files = {"table.md", "openloop.json", "error_propagation.png", "order_sweep.md", "order_sweep.png"}
    assert {p.name for p in out.iterdir()} == files | {MANIFEST_FILE}  # no temporary files left
    report = json.loads((out / "openloop.json").read_text())
    assert list(report["mean"]) == [*MODEL_ORDER, FITTED]
    assert len(report["per_step"]["KBM"]["e_x0y0"]) == 4
    # Fitted to the first 16 training trajectories (mu ~ U[0.97, 0.99], kappa = 0.94).
    assert report["config"]["fitted_params"] == {"mu": pytest.approx(0.98, abs=0.01),
                                                 "kappa": pytest.approx(0.94, abs=0.01)}
    assert report["config"]["calibrated_params"] == {"mu": pytest.approx(0.98), "kappa": pytest.approx(0.94)}
    assert report["order_sweep"]["train_trajectories"] == 16 and list(report["order_sweep"]["orders"]) == ["0"]
    by_length = report["by_length"]
    assert by_length["lengths"] == [2, 5] and (by_length["n"], by_length["steps"]) == (3, 5)
    assert list(by_length["mean"]) == ["KBM", "KBM (re-lifted)", "NM", "calibrated nominal"]
    assert by_length["ratio_to_NM"]["mean"]["NM"]["e_x0y0"] == {"2": 1.0, "5": 1.0}
    relifted = by_length["ratio_to_NM"]["mean"]["KBM (re-lifted)"]["e_x0y0"]["5"]
    assert "after 5 steps / NM's: KBM " in stdout and f"KBM (re-lifted) {relifted:.3f}" in stdout
    table = (out / "table.md").read_text()
    assert "## Errors by prediction length" in table and "| model | 2 steps (0.1 s) | 5 steps (0.25 s) |" in table
    for name in [*MODEL_ORDER, FITTED]:
        assert f"| {name} |" in table
    assert stdout.count("\n") == 1 and stdout.startswith(f"wrote {out}/ (table.md, openloop.json")
    assert f"KBM {report['mean']['KBM']['e_x0y0']:.2f}" in stdout
    for png in ("error_propagation.png", "order_sweep.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The calibrated nominal row is NM at the training distribution's midpoint.
    nm = report["mean"]["NM"]["e_x0y0"]
    assert 0 < report["mean"]["calibrated nominal"]["e_x0y0"] < nm


def test_evaluate_rejects_the_training_seed_and_bad_orders(capsys, tmp_path, checkpoint):
    out = tmp_path / "r"
    status, _, err = run_cli(capsys, "openloop-study", "--model", checkpoint[0], "--seed", 0, "--out", out)
    assert status == 1
    assert_one_error_line(err, "training data's seed")
    status, _, err = run_cli(capsys, "openloop-study", "--model", checkpoint[0], "--orders", "1,x", "--out", out)
    assert status == 2
    assert_one_error_line(err, "--orders")
    for bad in ("0", "-3", "1001", "x"):
        status, _, err = run_cli(capsys, "openloop-study", "--model", checkpoint[0], "--lengths", 10, bad, "--out", out)
        assert status == 2, bad
        assert_one_error_line(err, "--lengths", "prediction length in [1, 1000]")
    assert not out.exists()



def test_evaluate_takes_the_fitted_parameters_from_a_fit_params_report(capsys, tmp_path, checkpoint):
    fitted = tmp_path / "fit.json"
    fitted.write_text(json.dumps({"global": {"params": {"mu": {"estimate": 0.9},
                                                        "kappa": {"estimate": 0.8}}}}))
    out = tmp_path / "r"
    status, _, err = run_cli(capsys, "openloop-study", "--model", checkpoint[0], "--n", 6, "--steps", 4,
                             "--fitted", fitted, "--out", out)
    assert status == 0, err
    report = json.loads((out / "openloop.json").read_text())
    assert report["config"]["fitted_params"] == {"mu": 0.9, "kappa": 0.8}
    assert str(fitted) in report["config"]["fitted_source"]
    # mu = 0.9 is far from every test plant's (0.97..0.99): worse than the calibrated model.
    assert report["mean"][FITTED]["e_x0y0"] > 2 * report["mean"]["calibrated nominal"]["e_x0y0"]
    fitted.write_text(json.dumps({"global": {"params": {"mu": {"estimate": 0.9}}}}))
    status, _, err = run_cli(capsys, "openloop-study", "--model", checkpoint[0], "--fitted", fitted, "--out", out)
    assert status == 1
    assert_one_error_line(err, "--fitted", "kappa")
