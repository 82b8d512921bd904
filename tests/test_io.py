"""Atomic output (`kbjax.io`): temporaries killed writers left are swept on the next write of
the same target, nothing else is touched, and a full disk is one error naming the output."""

import errno
import os
import pathlib
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from kbjax.errors import KbjaxError, OutputError
from kbjax.io import (
    atomic_path,
    load_npz,
    output_mode,
    save_npz,
    stale_temporaries,
    temporary_prefix,
    write_text,
)

DEAD_PID = 2**22 + 1  # above Linux's largest pid_max: never a running process


def temporary_of(path, pid, host=None):
    """The name a writer with process id `pid` (on `host`, a tag; default this one) gives its
    temporary for `path`."""
    ours = temporary_prefix(path)
    name = ours.replace(f".{os.getpid()}-", f".{pid}-", 1)
    if host is not None:
        name = name[: name.rindex("-") + 1] + host + "."
    return path.parent / (name + "abcd1234.tmp")


def test_temporaries_are_named_for_their_target_and_writer(tmp_path):
    out = tmp_path / "out.npz"
    with atomic_path(out) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(f".out.npz.{os.getpid()}-") and tmp.name.endswith(".tmp")
        tmp.write_text("x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.npz"]


def test_a_write_removes_only_dead_writers_temporaries_of_its_target(tmp_path):
    out = tmp_path / "out.npz"
    stale = [temporary_of(out, DEAD_PID), temporary_of(out, DEAD_PID).with_suffix(".tmp.old")]
    kept = [temporary_of(out, os.getpid()),  # a live writer's (this process)
            temporary_of(out, DEAD_PID, host="0badf00d"),  # another host's: its writer may be running
            temporary_of(tmp_path / "out.npz.1", DEAD_PID),  # another target's
            temporary_of(tmp_path / "other.npz", DEAD_PID),
            tmp_path / ".out.npz.abcd1234.tmp",  # not the pattern
            tmp_path / f".out.npz.{DEAD_PID}.abcd1234.tmp",
            tmp_path / "notes.txt"]
    for p in stale + kept:
        p.write_text("x")
    link = Path(str(temporary_of(out, DEAD_PID)).replace("abcd1234", "linklink"))
    link.symlink_to(tmp_path / "notes.txt")
    assert stale_temporaries(out) == sorted(stale)
    save_npz(out, a=np.arange(3))
    assert sorted(tmp_path.iterdir()) == sorted([out, link, *kept])
    np.testing.assert_array_equal(load_npz(out, "file")["a"], np.arange(3))


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    out = tmp_path / "out.txt"
    write_text(out, "old")
    with pytest.raises(RuntimeError), atomic_path(out) as tmp:
        tmp.write_text("new")
        raise RuntimeError
    assert sorted(tmp_path.iterdir()) == [out] and out.read_text() == "old"


@pytest.mark.slow
def test_the_temporary_of_a_killed_writer_is_swept_by_the_next_write(tmp_path):
    out = tmp_path / "out.txt"
    script = ("import os, signal, sys\n"
              "from kbjax.io import atomic_path\n"
              "with atomic_path(sys.argv[1]) as tmp:\n"
              "    tmp.write_bytes(b'x' * 100000)\n"
              "    os.kill(os.getpid(), signal.SIGKILL)\n")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    killed = subprocess.run([sys.executable, "-c", script, str(out)], env=env, timeout=120)
    assert killed.returncode == -signal.SIGKILL
    (left,) = tmp_path.iterdir()
    assert left.name.startswith(".out.txt.") and left.stat().st_size == 100000
    write_text(out, "done")
    assert sorted(tmp_path.iterdir()) == [out]


def disk_full(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def write_half_then_fill_the_disk(file, **arrays):
    file.write(b"PK" * 1000)
    disk_full()


@pytest.mark.parametrize("where", ["np.savez", "Path.write_text", "tempfile.mkstemp"])
def test_a_full_disk_is_one_error_naming_the_output_and_leaves_the_old_file(monkeypatch, tmp_path, where):
    out = tmp_path / "out.npz"
    write_text(out, "old")
    if where == "np.savez":
        monkeypatch.setattr(np, "savez", write_half_then_fill_the_disk)
    else:
        monkeypatch.setattr(*{"Path.write_text": (pathlib.Path, "write_text"),
                              "tempfile.mkstemp": (tempfile, "mkstemp")}[where], disk_full)
    with pytest.raises(OutputError) as caught:
        save_npz(out, a=np.arange(3)) if where == "np.savez" else write_text(out, "new")
    assert str(caught.value) == f"no space left on device writing {str(out)!r}"
    assert isinstance(caught.value, KbjaxError) and isinstance(caught.value, OSError)
    assert caught.value.errno == errno.ENOSPC and caught.value.filename == str(out)
    monkeypatch.undo()
    assert sorted(tmp_path.iterdir()) == [out] and out.read_text() == "old"


def test_other_errors_inside_an_atomic_write_are_not_renamed(tmp_path):
    with pytest.raises(FileNotFoundError), atomic_path(tmp_path / "out.txt"):
        open(tmp_path / "missing")
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(params=[0o022, 0o077], ids=["umask022", "umask077"])
def umask(request):
    previous = os.umask(request.param)
    yield request.param
    os.umask(previous)


def test_outputs_get_the_mode_open_would_give(tmp_path, umask):
    with open(tmp_path / "plain", "w") as plain:
        plain.write("x")
    save_npz(tmp_path / "a.npz", a=np.arange(3))
    write_text(tmp_path / "b.txt", "x")
    modes = {p.name: p.stat().st_mode & 0o777 for p in tmp_path.iterdir()}
    assert modes == dict.fromkeys(["plain", "a.npz", "b.txt"], 0o666 & ~umask)
    assert output_mode(directory=True) == 0o777 & ~umask
