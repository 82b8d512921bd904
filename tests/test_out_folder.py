"""`kbjax.cli._out_folder`: a command's `--out` folder is locked for its run, and only the files
the command wrote there are replaced (`kbjax montecarlo`, `kbjax openloop-study`).

The lock is checked with two real processes: one holding the folder (a short script, or a
`kbjax montecarlo` run), the other a `kbjax montecarlo` on the same folder.
"""

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from helpers import X0, assert_one_error_line, planner_like_reference, run_cli

from kbjax.cli._out_folder import LOCK_FILE, MANIFEST_FILE, OutputFolder
from kbjax.errors import InvalidInputError
from kbjax.planning import save_reference

ROOT = Path(__file__).parent.parent
NAMES = ("a.md", "b.json")


def _written_by_us(folder, command="study", text="ours"):
    with OutputFolder(folder, command, NAMES) as out:
        out.writing()
        for name in NAMES:
            (folder / name).write_text(text)
        out.written()


def test_our_files_are_replaced_and_nothing_but_the_manifest_is_left(tmp_path):
    folder = tmp_path / "out"
    _written_by_us(folder)
    _written_by_us(folder, text="ours again")
    assert (folder / "a.md").read_text() == "ours again"
    assert sorted(p.name for p in folder.iterdir()) == sorted([*NAMES, MANIFEST_FILE])
    listed = json.loads((folder / MANIFEST_FILE).read_text())["files"]
    assert set(listed) == set(NAMES) and {e["command"] for e in listed.values()} == {"study"}


@pytest.mark.parametrize(("setup", "said"), [
    (lambda f: (f / "a.md").write_text("the user's"), "was not written by kbjax study"),
    (lambda f: (_written_by_us(f), (f / "a.md").write_text("edited")), "was changed since kbjax study wrote it"),
    (lambda f: _written_by_us(f, command="other"), "was not written by kbjax study"),
    (lambda f: (f / "a.md").symlink_to(f / "elsewhere.md"), "is a symbolic link"),
    (lambda f: (f / "b.json").mkdir(), "is not a regular file"),
])
def test_a_file_the_command_did_not_write_is_refused_and_kept(tmp_path, setup, said):
    folder = tmp_path / "out"
    folder.mkdir()
    setup(folder)
    before = {p.name: p.read_text() if p.is_file() else None for p in folder.iterdir()}
    with pytest.raises(InvalidInputError, match=said) as refused:
        OutputFolder(folder, "study", NAMES).__enter__()
    assert "it is not replaced" in str(refused.value)
    assert {p.name: p.read_text() if p.is_file() else None for p in folder.iterdir()} == before  # lock gone too


def test_a_folder_it_created_is_removed_when_nothing_was_written(tmp_path):
    with OutputFolder(tmp_path / "new", "study", NAMES):
        assert (tmp_path / "new" / LOCK_FILE).is_file()
    assert not (tmp_path / "new").exists()


_HOLDER = textwrap.dedent("""
    import sys, time
    from kbjax.cli._out_folder import OutputFolder
    with OutputFolder(sys.argv[1], "montecarlo", ["summary.json"]):
        print("locked", flush=True)
        sys.stdin.readline()
""")


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT), "KBJAX_CACHE_DIR": ""}


def _montecarlo(reference, out, *more):
    return [sys.executable, "-m", "kbjax", "montecarlo", "--reference", str(reference), "--controller", "lmpc",
            "--backend", "osqp", "--episodes", "2", "--steps", "2", "--horizon", "5", "--no-plots", "--quiet",
            "--out", str(out), *more]


def test_a_second_command_on_a_locked_folder_is_refused_with_one_line(tmp_path, tractor):
    """A process holds the folder; `kbjax montecarlo` on it exits 1 with one line naming the
    holder, before any work, and leaves the folder as it was; once the holder is gone it runs."""
    save_reference(tmp_path / "ref.npz", planner_like_reference(tractor, X0, 1))
    out = tmp_path / "mcc"
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out)], env=_env(), stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "locked\n"
        second = subprocess.run(_montecarlo(tmp_path / "ref.npz", out), env=_env(), capture_output=True, text=True,
                                timeout=300)
        assert second.returncode == 1, second.stderr
        assert_one_error_line(second.stderr, f"output directory {str(out)!r} is in use by another kbjax command "
                              f"(process {holder.pid})")
        assert sorted(p.name for p in out.iterdir()) == [LOCK_FILE]
    finally:
        holder.communicate("\n", timeout=60)
    assert not out.exists()  # the holder created it and wrote nothing


@pytest.mark.slow
def test_two_montecarlo_runs_on_one_folder_at_once(tmp_path, tractor):
    """Two `kbjax montecarlo` processes with the same `--out`: the second started while the first
    runs is refused (exit 1, one line); the first writes its outputs, which are its own."""
    save_reference(tmp_path / "ref.npz", planner_like_reference(tractor, X0, 2))
    out = tmp_path / "mcc"
    first = subprocess.Popen(_montecarlo(tmp_path / "ref.npz", out, "--episodes", "6", "--steps", "20"), env=_env(),
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out / LOCK_FILE).exists():
            assert first.poll() is None and time.monotonic() < deadline, first.stderr and first.stderr.read()
            time.sleep(0.05)
        second = subprocess.run(_montecarlo(tmp_path / "ref.npz", out, "--seed", "1"), env=_env(),
                                capture_output=True, text=True, timeout=300)
        assert first.poll() is None, "the first run ended before the second was refused: make it longer"
        stdout, stderr = first.communicate(timeout=600)
    finally:
        if first.poll() is None:
            first.kill()
    assert second.returncode == 1 and "is in use by another kbjax command" in second.stderr, second.stderr
    assert first.returncode == 0, stderr
    assert json.loads((out / "summary.json").read_text())["seed"] == 0
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST_FILE, "episodes.npz", "summary.json", "summary.md"]


@pytest.mark.slow
def test_montecarlo_replaces_its_own_outputs_only(tmp_path, tractor, capsys):
    """A second run into the same folder replaces the first's files; a folder with the user's own
    `summary.md` is refused naming it, before any work, and the file is kept."""
    save_reference(tmp_path / "ref.npz", planner_like_reference(tractor, X0, 1))
    out = tmp_path / "mc"
    args = _montecarlo(tmp_path / "ref.npz", out)[3:]
    assert run_cli(capsys, *args)[0] == 0
    assert run_cli(capsys, *args, "--seed", "1")[0] == 0
    assert json.loads((out / "summary.json").read_text())["seed"] == 1
    (out / "summary.md").write_text("my notes")
    status, _, err = run_cli(capsys, *args)
    assert status == 1
    assert_one_error_line(err, f"{str(out / 'summary.md')!r} was changed since kbjax montecarlo wrote it")
    assert (out / "summary.md").read_text() == "my notes"


@pytest.mark.parametrize(("command", "mine"), [
    (["montecarlo", "--reference", "missing.npz", "--controller", "lmpc"], "summary.json"),
    (["openloop-study", "--model", "missing-checkpoint"], "table.md"),
])
def test_a_users_file_in_out_is_refused_before_any_work(tmp_path, capsys, command, mine):
    """`--out myproj` holding the user's own file of an output's name: one line naming it, exit 1,
    every file kept (the missing reference or model is not even read)."""
    out = tmp_path / "myproj"
    out.mkdir()
    (out / mine).write_text("mine")
    status, _, err = run_cli(capsys, *command, "--out", out)
    assert status == 1
    assert_one_error_line(err, f"{str(out / mine)!r} was not written by kbjax {command[0]}; it is not replaced")
    assert sorted(p.name for p in out.iterdir()) == [mine] and (out / mine).read_text() == "mine"
