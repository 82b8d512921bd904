"""Input validation across the public API and the CLI: each bad argument, file or output path
gets one kbjax error naming it, raised before any expensive work.

Cases already covered next to their modules (simulate, generate_dataset, load_dataset,
load_reference, load_model, the MPC configuration) are not repeated here; this file holds the
checks the audit of issue 7 added."""

import json
import shutil
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    X0,
    assert_one_error_line,
    bilinear_controller,
    planner_like_reference,
    resign_checkpoint,
    run_cli,
    stable_kbm,
)

import kbjax.checkpoint
import kbjax.dataset
import kbjax.planning
from kbjax import CheckpointError, InvalidInputError
from kbjax.checkpoint import check_checkpoint_path, save_model
from kbjax.closed_loop import run_closed_loop
from kbjax.dataset import generate_dataset, save_dataset
from kbjax.edmd import fit_bilinear
from kbjax.evaluation import predict_batch
from kbjax.identify import identify
from kbjax.io import check_output_dir, save_npz
from kbjax.lifting import Lifting
from kbjax.models import KBM, NM
from kbjax.mpc import IterativeMPC, MPCConfig, MPCState, constraints_from_system, kbmpc, lmpc
from kbjax.planning import save_reference
from kbjax.systems import Pendulum
from kbjax.systems.base import LinearConstraints

SHIPPED = Path(__file__).parent.parent / "checkpoints" / "tractor_trailer_rho2"


def refuse(what):
    def fail(*args, **kwargs):
        raise AssertionError(f"{what} ran although an argument was invalid")

    return fail


# --- the library --------------------------------------------------------------------------------


@pytest.mark.parametrize("kwargs, match", [
    ({"z": np.full((5, 3), np.nan)}, "z contains"),
    ({"u": "abc"}, "u must be a numeric array"),
    ({"z_next": np.full((5, 3), np.inf)}, "z_next contains"),
    ({"chunk": 0}, "chunk must be a positive integer"),
])
def test_fit_bilinear_rejects_nonfinite_non_numeric_and_bad_chunks(kwargs, match):
    args = {"z": np.ones((5, 3)), "u": np.zeros((5, 1)), "z_next": np.ones((5, 3)), **kwargs}
    with pytest.raises(InvalidInputError, match=match):
        fit_bilinear(**args)


@pytest.mark.parametrize("kwargs, match", [
    ({"data": {"x": 1}}, "data must be a Dataset"),
    ({"ridge": -1.0}, "ridge"),
    ({"ridge": np.nan}, "ridge"),
    ({"chunk": 0}, "chunk"),
    ({"n_prune_samples": 0}, "n_prune_samples"),
])
def test_identify_rejects_bad_arguments_before_lifting(monkeypatch, pendulum, kwargs, match):
    monkeypatch.setattr(sys.modules["kbjax.identify"], "build_lifting", refuse("build_lifting"))
    data = generate_dataset(pendulum, 4, 3, 0.05)
    with pytest.raises(InvalidInputError, match=match):
        identify(**{"data": data, "rho": 1, **kwargs})


@pytest.fixture
def pendulum_kbm(pendulum):
    return KBM(jnp.eye(2), jnp.zeros((2, 1)), jnp.zeros((1, 2, 2)), Lifting(pendulum, 0, (), 0), 0.05)


def test_save_model_refuses_paths_it_would_damage(tmp_path, pendulum_kbm):
    with pytest.raises(InvalidInputError, match="model must be a KBM"):
        save_model(tmp_path / "ckpt", NM(Pendulum(), 0.05))
    (tmp_path / "file").write_text("keep")
    (tmp_path / "work").mkdir()
    (tmp_path / "work" / "notes.txt").write_text("keep")
    for path, match in ((tmp_path / "missing" / "ckpt", "parent directory .* does not exist"),
                        (tmp_path / "file", "exists and is not a directory"),
                        (tmp_path / "work", "not a kbjax checkpoint; it is not replaced")):
        with pytest.raises(CheckpointError, match=match):
            save_model(path, pendulum_kbm)
    assert (tmp_path / "file").read_text() == "keep" and (tmp_path / "work" / "notes.txt").read_text() == "keep"
    (tmp_path / "empty").mkdir()
    assert check_checkpoint_path(tmp_path / "empty") == (tmp_path / "empty").absolute()


def test_output_directories(tmp_path):
    (tmp_path / "file").write_text("")
    assert check_output_dir(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # checking creates nothing
    with pytest.raises(InvalidInputError, match="exists and is not a directory"):
        check_output_dir(tmp_path / "file")
    with pytest.raises(InvalidInputError, match="cannot be created"):
        check_output_dir(tmp_path / "file" / "out")


def test_models_and_predictions_check_their_inputs(tractor):
    for dt in (0.0, -0.05, np.nan):
        with pytest.raises(InvalidInputError, match="dt must be a positive"):
            NM(tractor, dt)
    with pytest.raises(InvalidInputError, match="parameter mu"):
        lmpc(tractor, params=tractor.make_params(mu=5.0))
    nm = NM(tractor, 0.05)
    with pytest.raises(InvalidInputError, match="us contains"):
        predict_batch(nm, np.zeros((2, 6)), np.full((2, 3, 2), np.nan))
    with pytest.raises(InvalidInputError, match=r"x0 \(2, 5\) and us \(2, 3, 2\) do not fit the model"):
        predict_batch(nm, np.zeros((2, 5)), np.zeros((2, 3, 2)))


def test_constraints_from_system_rejects_a_misshapen_output_matrix(tractor):
    bad = LinearConstraints(np.ones((2, 4)), -np.ones(2), np.ones(2), ("a", "b"))
    with pytest.raises(InvalidInputError, match=r"output_constraints.G must be \(n_c, 8\)"):
        constraints_from_system(tractor, output_constraints=bad)


@pytest.fixture(scope="module")
def controller():
    return bilinear_controller(stable_kbm())


def test_controller_step_rejects_foreign_states_and_bad_arguments(controller):
    x, y_ref = np.zeros(4), np.zeros((10, 4))
    state = controller.init(x)
    other = bilinear_controller(stable_kbm())
    short = IterativeMPC(other.problem.model, other.system, MPCConfig(horizon=3, Q=np.ones(4), R=np.ones(2)))
    for bad_state in (None, short.init(x), MPCState(state.z_hat, state.u_hat[:3], state.y_dual)):
        with pytest.raises(InvalidInputError, match="state must be an MPCState of this controller"):
            controller.step(bad_state, x, y_ref)
    with pytest.raises(InvalidInputError, match=r"x must have shape \(4\)"):
        controller.step(state, np.zeros(5), y_ref)
    with pytest.raises(InvalidInputError, match="y_ref contains"):
        controller.step(state, x, np.full((10, 4), np.nan))


def test_controller_constructors_name_their_bad_arguments(controller):
    model, system = controller.problem.model, controller.system
    with pytest.raises(InvalidInputError, match="config must be an MPCConfig"):
        IterativeMPC(model, system, config={"horizon": 5})
    with pytest.raises(InvalidInputError, match="constraints must be a Constraints"):
        IterativeMPC(model, system, constraints=system.output_constraints)
    with pytest.raises(InvalidInputError, match="domain must be"):
        IterativeMPC(model, system, controller.config, domain="everywhere")
    with pytest.raises(InvalidInputError, match="model must be a KBM"):
        kbmpc(NM(system, 0.05))


def test_closed_loop_rejects_a_controller_sampled_at_another_dt(tractor):
    ctrl = lmpc(tractor, 0.05, MPCConfig(horizon=3))
    with pytest.raises(InvalidInputError, match="sampled every 0.05 s, the loop .* every 0.1 s"):
        run_closed_loop(ctrl, tractor, np.zeros((5, 8)), np.zeros(6), dt=0.1)


# --- the command line ---------------------------------------------------------------------------


def test_cli_identify_checks_its_output_before_reading_the_data(capsys, tmp_path, monkeypatch, pendulum):
    monkeypatch.setattr(kbjax.dataset, "load_dataset", refuse("load_dataset"))
    data = tmp_path / "d.npz"
    save_dataset(data, generate_dataset(pendulum, 2, 2, 0.05))
    (tmp_path / "file").write_text("keep")
    (tmp_path / "work").mkdir()
    (tmp_path / "work" / "a.txt").write_text("keep")
    for out, words in ((tmp_path / "no" / "ckpt", [str(tmp_path / "no"), "does not exist"]),
                       (tmp_path / "file", [str(tmp_path / "file"), "not a directory"]),
                       (tmp_path / "work", [str(tmp_path / "work"), "not a kbjax checkpoint"])):
        status, stdout, err = run_cli(capsys, "identify", "--data", str(data), "--order", "0", "--out", str(out))
        assert status == 1 and stdout == ""
        assert_one_error_line(err, *words)
    assert (tmp_path / "work" / "a.txt").read_text() == "keep"


@pytest.mark.parametrize("command, extra, patched", [
    ("tracking-study", ["--reference", "ref.npz"], (kbjax.planning, "load_reference")),
    ("openloop-study", ["--model", str(SHIPPED)], (kbjax.checkpoint, "load_model")),
])
def test_cli_studies_check_their_output_directory_first(capsys, tmp_path, monkeypatch, command, extra, patched):
    monkeypatch.setattr(*patched, refuse(patched[1]))
    (tmp_path / "file").write_text("keep")
    for out, words in ((tmp_path / "file", ["exists and is not a directory"]),
                       (tmp_path / "file" / "out", ["cannot be created", "is a file"])):
        status, _, err = run_cli(capsys, command, *extra, "--out", str(out))
        assert status == 1
        assert_one_error_line(err, *words)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


def test_cli_track_rejects_a_reference_sampled_at_another_dt(capsys, tmp_path, tractor):
    good = tmp_path / "ref.npz"
    save_reference(good, planner_like_reference(tractor, X0, 2))
    with np.load(good) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["dt"], arrays["t"] = np.float64(0.1), 2 * arrays["t"]
    save_npz(tmp_path / "slow.npz", **arrays)
    status, _, err = run_cli(capsys, "track", "--reference", str(tmp_path / "slow.npz"), "--controller", "lmpc",
                             "--out", str(tmp_path / "r.json"))
    assert status == 1
    assert_one_error_line(err, "slow.npz", "sampled every 0.1 s, expected dt = 0.05 s")
    assert not (tmp_path / "r.json").exists()


@pytest.mark.skipif(not (SHIPPED / "kbjax.json").is_file(), reason="the shipped checkpoint is not in this checkout")
@pytest.mark.parametrize("edit, words", [
    ({"format_version": 2}, ["has format 2", "reads 1"]),
    ({"system": "pendulum"}, ["pendulum"]),
])
def test_cli_rejects_a_checkpoint_of_another_version_or_system(capsys, tmp_path, edit, words):
    ckpt = tmp_path / "ckpt"
    shutil.copytree(SHIPPED, ckpt)
    meta = json.loads((ckpt / "kbjax.json").read_text())
    (ckpt / "kbjax.json").write_text(json.dumps({**meta, **edit}))
    resign_checkpoint(ckpt)  # else the checksum, checked first, refuses the edit before what is tested here
    save_npz(tmp_path / "in.npz", x0=np.zeros((1, 6)), u=np.zeros((1, 2, 2)))
    status, _, err = run_cli(capsys, "predict", "--model", str(ckpt), "--inputs", str(tmp_path / "in.npz"),
                             "--out", str(tmp_path / "y.npz"))
    assert status == 1
    assert_one_error_line(err, str(ckpt), *words)
    assert not (tmp_path / "y.npz").exists()
