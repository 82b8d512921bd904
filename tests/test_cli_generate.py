"""`kbjax generate`: help, a small run, bad arguments, unwritable outputs, atomic writes."""

import os
import subprocess
import sysconfig
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_one_error_line, run_cli

import kbjax.dataset
import kbjax.io
from kbjax.dataset import generate_dataset, load_dataset
from kbjax.systems import TractorTrailer

SMALL = ["--n", "6", "--steps", "4", "--dt", "0.05", "--seed", "2"]


@pytest.mark.parametrize("argv", [["--help"], ["generate", "--help"]])
def test_help_exits_zero(capsys, argv):
    status, out, _ = run_cli(capsys, *argv)
    assert status == 0
    assert "generate" in out
    if argv[0] == "generate":
        for option in ("--n", "--steps", "--dt", "--seed", "--system", "--out"):
            assert option in out


def test_no_command_is_a_usage_error(capsys):
    status, _, err = run_cli(capsys)
    assert status == 2
    assert_one_error_line(err, "COMMAND")


def test_generate_writes_a_loadable_data_set(capsys, tmp_path):
    out_file = tmp_path / "train.npz"
    status, out, err = run_cli(capsys, "generate", *SMALL, "--out", str(out_file))
    assert status == 0, err
    assert out.startswith(f"wrote {out_file}: 6 trajectories x 4 steps") and out.count("\n") == 1
    data = load_dataset(out_file)
    want = generate_dataset(TractorTrailer(), 6, 4, 0.05, seed=2)
    assert (data.system, data.seed, data.dt) == ("tractor_trailer", 2, 0.05)
    np.testing.assert_array_equal(data.x, want.x)
    np.testing.assert_array_equal(data.u, want.u)
    np.testing.assert_array_equal(data.params["mu"], want.params["mu"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["train.npz"]


def test_generate_replaces_an_existing_file_and_other_systems_work(capsys, tmp_path):
    out_file = tmp_path / "p.npz"
    out_file.write_text("old")
    status, _, err = run_cli(
        capsys, "generate", *SMALL, "--system", "pendulum", "--out", str(out_file)
    )
    assert status == 0, err
    assert load_dataset(out_file).x.shape == (6, 5, 2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.npz"]


@pytest.mark.parametrize(
    "option, value, words",
    [
        ("--n", "0", ["--n", "positive integer", "'0'"]),
        ("--n", "-3", ["--n"]),
        ("--n", "2.5", ["--n"]),
        ("--steps", "abc", ["--steps", "'abc'"]),
        ("--dt", "-1", ["--dt", "positive", "'-1'"]),
        ("--dt", "0", ["--dt"]),
        ("--dt", "nan", ["--dt"]),
        ("--dt", "inf", ["--dt"]),
        ("--seed", "-1", ["--seed", "non-negative"]),
        ("--chunk", "0", ["--chunk"]),
        ("--system", "car", ["--system", "car"]),
    ],
)
def test_bad_numbers_exit_nonzero_with_one_error_line(capsys, tmp_path, option, value, words):
    argv = dict(zip(SMALL[::2], SMALL[1::2], strict=True)) | {
        option: value,
        "--out": str(tmp_path / "d.npz"),
    }
    status, out, err = run_cli(capsys, "generate", *[a for kv in argv.items() for a in kv])
    assert status != 0 and out == ""
    assert_one_error_line(err, *words)
    assert list(tmp_path.iterdir()) == []


def test_missing_out_is_a_usage_error(capsys, tmp_path):
    status, _, err = run_cli(capsys, "generate", *SMALL)
    assert status == 2
    assert_one_error_line(err, "--out")


@pytest.fixture
def no_generation(monkeypatch):
    """Fail the test if the command gets as far as simulating."""

    def refuse(*args, **kwargs):
        raise AssertionError("generate_dataset ran although the output was unwritable")

    monkeypatch.setattr(kbjax.dataset, "generate_dataset", refuse)


@pytest.mark.parametrize(
    "target, words",
    [
        (lambda d: d / "missing" / "d.npz", ["does not exist", "missing"]),
        (lambda d: d, ["is a directory"]),
        (lambda d: d / "file.txt" / "d.npz", ["does not exist", "file.txt"]),
    ],
    ids=["missing-directory", "directory", "below-a-file"],
)
def test_unwritable_output_fails_before_simulating(capsys, tmp_path, no_generation, target, words):
    (tmp_path / "file.txt").write_text("keep")
    status, out, err = run_cli(capsys, "generate", *SMALL, "--out", str(target(tmp_path)))
    assert status == 1 and out == ""
    assert err.count("\n") == 1 and err.startswith("kbjax: error: ")
    assert_one_error_line(err, *words)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt"]


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root may write anywhere")
def test_read_only_directory(capsys, tmp_path, no_generation):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o555)
    status, _, err = run_cli(capsys, "generate", *SMALL, "--out", str(locked / "d.npz"))
    assert status == 1
    assert_one_error_line(err, "not writable")
    assert list(locked.iterdir()) == []


def test_failure_while_writing_keeps_the_old_file_and_no_temp_file(capsys, tmp_path, monkeypatch):
    out_file = tmp_path / "d.npz"
    out_file.write_text("old")

    def disk_full(fh, **arrays):
        fh.write(b"PK\x03\x04 partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(kbjax.io.np, "savez", disk_full)
    status, _, err = run_cli(capsys, "generate", *SMALL, "--out", str(out_file))
    assert status == 1
    assert err == f"kbjax: error: no space left on device writing {str(out_file)!r}\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npz"]
    assert out_file.read_text() == "old"


def test_interrupt_exits_130_and_writes_nothing(capsys, tmp_path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(kbjax.dataset, "generate_dataset", interrupted)
    status, _, err = run_cli(capsys, "generate", *SMALL, "--out", str(tmp_path / "d.npz"))
    assert status == 130 and err == "kbjax: interrupted\n"
    assert list(tmp_path.iterdir()) == []


def console_script():
    script = Path(sysconfig.get_path("scripts")) / "kbjax"
    assert script.exists(), f"the kbjax console script is not installed at {script}"
    return script


def test_console_script(tmp_path):
    out_file = tmp_path / "d.npz"
    proc = subprocess.run(
        [console_script(), "generate", *SMALL, "--out", out_file],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("wrote ")
    assert load_dataset(out_file).x.shape == (6, 5, 6)
