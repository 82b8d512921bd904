"""Checkpoints: a bit-identical round trip, atomic replacement, and a clear `CheckpointError`
for every missing, truncated, edited or incompatible checkpoint."""

import contextlib
import errno
import json
import os
import shutil
import signal
import threading
from pathlib import Path

import numpy as np
import orbax.checkpoint as ocp
import pytest

from kbjax import CheckpointError
from kbjax.checkpoint import check_checkpoint_path, load_model, save_model
from kbjax.cli import main
from kbjax.dataset import generate_dataset, save_dataset
from kbjax.errors import OutputError
from kbjax.io import temporary_prefix
from kbjax.systems import Pendulum, TractorTrailer

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "tractor_trailer_rho2"
DEAD_PID = 2**22 + 1  # above Linux's largest pid_max: never a running process


@pytest.fixture(scope="module")
def saved(tractor_kbm, tmp_path_factory):
    model, report = tractor_kbm
    path = tmp_path_factory.mktemp("ckpt") / "kbm"
    save_model(path, model, {"seed": 0, "n_trajectories": 256, "report": report})
    return path


@pytest.fixture
def copy(saved, tmp_path):
    """A scratch copy of the saved checkpoint to damage."""
    return Path(shutil.copytree(saved, tmp_path / "kbm"))


def edit_json(path, edit):
    meta = json.loads((path / "kbjax.json").read_text())
    edit(meta)
    (path / "kbjax.json").write_text(json.dumps(meta))


def resave_arrays(path, edit):
    """Rewrite `arrays/` as a valid orbax checkpoint holding edited matrices."""
    with ocp.StandardCheckpointer() as ckpt:
        arrays = {k: np.asarray(v) for k, v in ckpt.restore(path / "arrays").items()}
    edit(arrays)
    shutil.rmtree(path / "arrays")
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(path / "arrays", arrays)
        ckpt.wait_until_finished()


def test_round_trip_is_bit_identical(saved, tractor_kbm, tractor_test_set, kbm_rollout):
    model, report = tractor_kbm
    loaded, meta = load_model(saved)
    for name in ("A", "B", "H"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(model, name))
    assert loaded.lifting == model.lifting and loaded.dt == model.dt
    x0, us = tractor_test_set.x[:, 0], tractor_test_set.u[:, :20]
    np.testing.assert_array_equal(kbm_rollout(loaded, x0, us), kbm_rollout(model, x0, us))
    assert meta["system"] == "tractor_trailer" and meta["rho"] == 2 and meta["N"] == model.lifting.N
    assert meta["info"]["seed"] == 0 and meta["info"]["report"]["N"] == report["N"]
    assert meta["observable_names"] == model.lifting.names()
    assert load_model(saved, system=TractorTrailer())[0].lifting == model.lifting


def test_save_replaces_atomically(tractor_kbm, tmp_path):
    model, _ = tractor_kbm
    path = tmp_path / "kbm"
    save_model(path, model, {"seed": 1})
    save_model(path, model, {"seed": 2})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["kbm"]  # no temporary left behind
    assert load_model(path)[1]["info"] == {"seed": 2}
    with pytest.raises(CheckpointError, match="parent directory"):
        save_model(tmp_path / "missing" / "kbm", model)


def tree(path):
    """Every entry under `path` with its bytes (`None` for a directory)."""
    return {str(p.relative_to(path)): None if p.is_dir() else p.read_bytes() for p in sorted(path.rglob("*"))}


def test_cli_identify_refuses_a_directory_that_only_looks_like_a_checkpoint(capsys, tmp_path, pendulum):
    data = tmp_path / "d.npz"
    save_dataset(data, generate_dataset(pendulum, 2, 2, 0.05))
    proj = tmp_path / "proj"
    (proj / "src").mkdir(parents=True)
    (proj / "kbjax.json").write_text("{}")
    (proj / "notes.txt").write_text("x")
    (proj / "src" / "main.py").write_text("print('keep me')")
    before = tree(proj)
    status = main(["identify", "--data", str(data), "--order", "1", "--out", str(proj)])
    _, err = capsys.readouterr()
    assert status == 1 and "Traceback" not in err
    assert "not a kbjax checkpoint" in err and "'notes.txt', 'src/'" in err, err
    assert tree(proj) == before


def test_a_checkpoint_with_anything_else_inside_is_not_replaced(saved, copy, tractor_kbm):
    model, _ = tractor_kbm
    (copy / "notes.txt").write_text("keep")
    with pytest.raises(CheckpointError, match="'notes.txt' besides kbjax.json and arrays/"):
        save_model(copy, model)
    assert (copy / "notes.txt").read_text() == "keep" and tree(copy / "arrays") == tree(saved / "arrays")


@pytest.mark.parametrize("make, match", [
    (lambda d: (d / "arrays").mkdir(), "lacks 'kbjax.json'"),
    (lambda d: (d / "kbjax.json").write_text("{}"), "lacks 'arrays/'"),
    (lambda d: ((d / "arrays").mkdir(), (d / "kbjax.json").write_text("[1]")), "lacks kbjax's fields"),
    (lambda d: ((d / "arrays").mkdir(), (d / "kbjax.json").write_text("{")), "not readable JSON"),
    (lambda d: ((d / "arrays").write_text(""), (d / "kbjax.json").write_text("{}")), "holds 'arrays'"),
])
def test_an_incomplete_or_foreign_checkpoint_is_refused(tmp_path, make, match):
    path = tmp_path / "out"
    path.mkdir()
    make(path)
    before = tree(path)
    with pytest.raises(CheckpointError, match=match):
        check_checkpoint_path(path)
    assert tree(path) == before


def test_the_shipped_default_model_loads():
    model, meta = load_model(SHIPPED, system=TractorTrailer())
    assert meta["rho"] == 2 and model.lifting.N == meta["N"] == len(meta["observables"])
    assert model.lifting.n_raw == 554 and model.dt == 0.05
    assert all(np.all(np.isfinite(np.asarray(getattr(model, k)))) for k in ("A", "B", "H"))


def test_missing_or_empty_directory(tmp_path):
    with pytest.raises(CheckpointError, match="not a kbjax checkpoint"):
        load_model(tmp_path / "nowhere")
    with pytest.raises(CheckpointError, match="not a kbjax checkpoint"):
        load_model(tmp_path)


def test_other_system_or_constants(saved):
    with pytest.raises(CheckpointError, match="'tractor_trailer', not 'pendulum'"):
        load_model(saved, system=Pendulum())
    with pytest.raises(CheckpointError, match="constants"):
        load_model(saved, system=TractorTrailer(l1=5.0))


EDITS = {
    "bad JSON": None,
    "format version": (lambda m: m.update(format_version=2), "format 2"),
    "other system": (lambda m: m.update(system="pendulum"), "system 'pendulum' but its class .*TractorTrailer is "
                                                            "'tractor_trailer'"),
    "unknown system": (lambda m: m.update(system="no_such_system"), "no_such_system"),
    "other system, written before the class was recorded": (lambda m: (m.pop("nominal_system"),
                                                                       m.update(system="pendulum")), "constants"),
    "unknown system, written before the class was recorded": (lambda m: (m.pop("nominal_system"),
                                                                         m.update(system="no_such_system")),
                                                              "unknown system 'no_such_system'"),
    "wrong N": (lambda m: m.update(N=m["N"] + 1), "inconsistent"),
    "observable removed": (lambda m: m["observables"].pop(), "A missing or not of shape"),
    "observable not in the raw lifting": (lambda m: m["observables"][-1].__setitem__(0, 99), "inconsistent"),
    "outputs not first": (lambda m: m["observables"].insert(0, m["observables"].pop(8)), "inconsistent"),
    "wrong rho": (lambda m: m.update(rho=1), "inconsistent"),
    "negative rho": (lambda m: m.update(rho=-1), "inconsistent"),
    "dt not a number": (lambda m: m.update(dt="fast"), "damaged kbjax.json"),
    "missing key": (lambda m: m.pop("observables"), "damaged kbjax.json"),
}


# Edits the checksum does not cover, or that break kbjax.json before it is checked.
UNDIGESTED_EDITS = ("bad JSON", "format version", "dt not a number", "missing key")


@pytest.mark.parametrize("edit", list(EDITS))
def test_edited_metadata_fails(copy, edit):
    """Each edit is refused by the checksum and, re-signed (`helpers.resign_checkpoint`), by the
    check it is meant for."""
    from helpers import resign_checkpoint

    if edit == "bad JSON":
        text = (copy / "kbjax.json").read_text()
        (copy / "kbjax.json").write_text(text[: len(text) // 2])
        match = "damaged kbjax.json"
    else:
        change, match = EDITS[edit]
        edit_json(copy, change)
    if edit not in UNDIGESTED_EDITS:
        with pytest.raises(CheckpointError, match="do not match their checksum|not of shape"):
            load_model(copy)
        resign_checkpoint(copy)
    with pytest.raises(CheckpointError, match=match):
        load_model(copy)


def array_files(path):
    return sorted(str(p.relative_to(path)) for p in (path / "arrays").rglob("*") if p.is_file())


def damage(file, how):
    data = file.read_bytes()
    if how == "delete":
        file.unlink()
    elif how == "truncate":
        file.write_bytes(data[: len(data) // 2])
    else:  # flip one bit in the middle
        i = len(data) // 2
        file.write_bytes(data[:i] + bytes([data[i] ^ 1]) + data[i + 1 :])


# A failed orbax restore leaves callbacks that fire on a closed event loop ("Exception ignored").
ORBAX_NOISE = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")


@ORBAX_NOISE
def test_every_damaged_array_file_fails_or_restores_the_same_arrays(saved, tractor_kbm, tmp_path):
    """Orbax keeps files the restore does not read (per-process copies, commit markers): damage
    there is harmless; damage to anything read must raise, never restore other matrices."""
    model, _ = tractor_kbm
    failed = []
    for i, name in enumerate(array_files(saved)):
        for how in ("delete", "truncate", "flip"):
            path = Path(shutil.copytree(saved, tmp_path / f"{i}-{how}"))
            damage(path / name, how)
            try:
                loaded, _ = load_model(path)
            except CheckpointError:
                failed.append((name, how))
                continue
            for k in ("A", "B", "H"):
                np.testing.assert_array_equal(getattr(loaded, k), getattr(model, k), err_msg=f"{name} {how}")
    assert {n for n, _ in failed} >= {"arrays/manifest.ocdbt", "arrays/_METADATA"}, failed


@ORBAX_NOISE
def test_truncated_or_edited_array_data_fails(copy):
    data = max((p for p in (copy / "arrays" / "d").iterdir()), key=lambda p: p.stat().st_size)
    original = data.read_bytes()
    for how in ("truncate", "flip", "delete"):
        damage(data, how)
        with pytest.raises(CheckpointError, match="cannot read its arrays"):
            load_model(copy)
        data.write_bytes(original)
    load_model(copy)  # restored: the damage, not the copy, made it fail
    shutil.rmtree(copy / "arrays")
    with pytest.raises(CheckpointError, match="cannot read its arrays"):
        load_model(copy)


def test_consistently_rewritten_arrays_fail_the_checksum_or_shape(copy):
    def nudge(a):
        a["A"][0, 0] += 1e-12

    resave_arrays(copy, nudge)
    with pytest.raises(CheckpointError, match="checksum"):
        load_model(copy)
    resave_arrays(copy, lambda a: a.update(H=a["H"][:, :-1]))
    with pytest.raises(CheckpointError, match="shape"):
        load_model(copy)


@pytest.mark.parametrize("field", ["dt", "observables"])
def test_edited_model_fields_fail_the_checksum(copy, field):
    """Fields that change the model without touching its matrices are covered by the checksum."""

    def edit(meta):
        if field == "dt":
            meta["dt"] = 0.1
        else:  # swap two kept non-output observables: still a valid, consistent lifting
            meta["observables"][8], meta["observables"][9] = meta["observables"][9], meta["observables"][8]

    edit_json(copy, edit)
    with pytest.raises(CheckpointError, match="checksum"):
        load_model(copy)


def temporary_of(path, pid, suffix=".tmp"):
    """The name a writer with process id `pid` gives its temporary for `path`."""
    ours = temporary_prefix(path)
    return path.parent / (ours.replace(f".{os.getpid()}-", f".{pid}-", 1) + "abcd1234" + suffix)


def interrupt_orbax_save(monkeypatch, signum):
    """Make orbax's background thread send `signum` to this process before it finalizes a save,
    and finalize only once the interrupted caller started removing files (or after 1 s)."""
    real_finalize, real_rmtree, removing = ocp.StandardCheckpointHandler.finalize, shutil.rmtree, threading.Event()

    def finalize(self, directory):
        os.kill(os.getpid(), signum)
        removing.wait(1.0)
        real_finalize(self, directory)

    def rmtree(*args, **kwargs):
        removing.set()
        real_rmtree(*args, **kwargs)

    monkeypatch.setattr(ocp.StandardCheckpointHandler, "finalize", finalize)
    monkeypatch.setattr(shutil, "rmtree", rmtree)


class Terminated(Exception):
    """What a SIGTERM handler (as the CLI installs) raises."""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_an_interrupted_save_keeps_the_old_checkpoint_and_leaves_nothing(monkeypatch, capfd, caplog, saved, copy,
                                                                         tractor_kbm, signum):
    model, _ = tractor_kbm
    expected = KeyboardInterrupt if signum == signal.SIGINT else Terminated

    def terminate(*_):
        raise Terminated

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        interrupt_orbax_save(monkeypatch, signum)
        with pytest.raises(expected):
            save_model(copy, model, {"seed": 9})
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert sorted(p.name for p in copy.parent.iterdir()) == ["kbm"]
    assert tree(copy) == tree(saved)
    assert "Traceback" not in capfd.readouterr().err
    assert not [r for r in caplog.records if r.levelname in ("ERROR", "WARNING")]


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_an_interrupt_dropped_where_its_handler_ran_still_interrupts_the_save(monkeypatch, saved, copy, tractor_kbm,
                                                                              signum):
    """On a busy machine the signal may not wake the main thread before the save's worker is
    done; Python then runs the handler wherever the main thread next runs Python code, and in a
    gc callback or a `__del__` the KeyboardInterrupt it raises is dropped ("Exception ignored
    in ..."): the suite's SIGINT test then failed "DID NOT RAISE". Here the handler runs during
    the save and its exception is dropped, as there: the save still ends with it, the old
    checkpoint kept."""
    model, _ = tractor_kbm
    expected = KeyboardInterrupt if signum == signal.SIGINT else Terminated
    real_finalize = ocp.StandardCheckpointHandler.finalize

    def finalize(self, directory):
        with contextlib.suppress(BaseException):  # as CPython drops it in a gc callback
            signal.getsignal(signum)(signum, None)
        real_finalize(self, directory)

    def terminate(*_):
        raise Terminated

    monkeypatch.setattr(ocp.StandardCheckpointHandler, "finalize", finalize)
    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        with pytest.raises(expected):
            save_model(copy, model, {"seed": 9})
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handlers are put back
    assert sorted(p.name for p in copy.parent.iterdir()) == ["kbm"]
    assert tree(copy) == tree(saved)


@pytest.mark.slow
def test_cli_identify_interrupted_while_saving_prints_one_line(monkeypatch, capfd, tmp_path, pendulum):
    data = tmp_path / "d.npz"
    save_dataset(data, generate_dataset(pendulum, 2, 2, 0.05))
    interrupt_orbax_save(monkeypatch, signal.SIGINT)
    status = main(["identify", "--data", str(data), "--order", "1", "--ridge", "1e-8", "--out", str(tmp_path / "kbm")])
    assert (status, capfd.readouterr().err) == (130, "kbjax: interrupted\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npz"]


class Crash(BaseException):
    """A crash: no handler gets to run (every later rename fails)."""


def crash_between_the_renames(monkeypatch, path, model):
    """Save `model` over the checkpoint `path`, crashing after it moved the old one aside, and
    leave what a killed writer leaves: the aside copy under a dead process id."""
    real_replace, calls = os.replace, []

    def replace(src, dst):
        calls.append((src, dst))
        if len(calls) > 1:
            raise Crash
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(Crash):
        save_model(path, model, {"seed": 9})
    monkeypatch.undo()
    (aside,) = [p for p in path.parent.iterdir() if p.name.endswith(".tmp.old")]
    assert not path.exists()
    os.rename(aside, temporary_of(path, DEAD_PID, ".tmp.old"))


def test_load_restores_a_checkpoint_left_aside_by_a_crashed_save(monkeypatch, saved, copy, tractor_kbm):
    model, _ = tractor_kbm
    crash_between_the_renames(monkeypatch, copy, model)
    loaded, meta = load_model(copy)
    assert meta["info"]["seed"] == 0 and tree(copy) == tree(saved)
    np.testing.assert_array_equal(loaded.A, model.A)
    assert sorted(p.name for p in copy.parent.iterdir()) == ["kbm"]


def test_save_after_a_crashed_save_restores_then_replaces(monkeypatch, copy, tractor_kbm):
    model, _ = tractor_kbm
    crash_between_the_renames(monkeypatch, copy, model)
    monkeypatch.setattr(ocp.StandardCheckpointer, "save", lambda *a, **k: (_ for _ in ()).throw(OSError("disk")))
    with pytest.raises(OSError):
        save_model(copy, model, {"seed": 3})
    assert load_model(copy)[1]["info"]["seed"] == 0  # the failed save left the restored checkpoint
    monkeypatch.undo()
    save_model(copy, model, {"seed": 3})
    assert load_model(copy)[1]["info"]["seed"] == 3
    assert sorted(p.name for p in copy.parent.iterdir()) == ["kbm"]


def test_save_removes_only_dead_writers_temporaries_of_its_target(tmp_path, tractor_kbm):
    model, _ = tractor_kbm
    path = tmp_path / "kbm"
    stale = [temporary_of(path, DEAD_PID), temporary_of(path, DEAD_PID, ".tmp.old")]
    kept = [temporary_of(path, os.getpid()),  # a live writer's (this process)
            temporary_of(tmp_path / "other", DEAD_PID),  # another target's
            tmp_path / ".kbm.abcd1234.tmp",  # not our pattern
            tmp_path / "notes.txt"]
    for p in stale + kept:
        p.mkdir()
        (p / "data").write_text("x")
    save_model(path, model)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in [path, *kept])


TENSORSTORE_DISK_FULL = ('RESOURCE_EXHAUSTED: Error writing "A/0.0" in OCDBT database at local file "/x/": Failed '
                         "to write 1201681 bytes to file 4: No space left on device [os_error_code='28']\n" * 300)


def fill_the_disk(monkeypatch, where):
    """Make the save's orbax arrays or its kbjax.json meet a full disk."""
    if where == "arrays":
        def save(*args, **kwargs):
            raise ValueError(TENSORSTORE_DISK_FULL)

        monkeypatch.setattr(ocp.StandardCheckpointer, "save", save)
    else:
        real_write_text = Path.write_text

        def write_text(self, *args, **kwargs):
            if self.name == "kbjax.json":
                raise OSError(errno.ENOSPC, "No space left on device")
            return real_write_text(self, *args, **kwargs)

        monkeypatch.setattr(Path, "write_text", write_text)


@pytest.mark.parametrize("where", ["arrays", "kbjax.json"])
def test_a_full_disk_is_one_error_naming_the_checkpoint_and_keeps_the_old_one(monkeypatch, saved, copy, tractor_kbm,
                                                                               where):
    model, _ = tractor_kbm
    fill_the_disk(monkeypatch, where)
    with pytest.raises(OutputError) as caught:
        save_model(copy, model)
    assert str(caught.value) == f"no space left on device writing {str(copy)!r}"
    assert isinstance(caught.value, OSError) and caught.value.errno == errno.ENOSPC
    monkeypatch.undo()
    assert sorted(p.name for p in copy.parent.iterdir()) == ["kbm"] and tree(copy) == tree(saved)


@pytest.mark.slow
def test_cli_identify_on_a_full_disk_prints_one_line(monkeypatch, capfd, tmp_path, pendulum):
    data = tmp_path / "d.npz"
    save_dataset(data, generate_dataset(pendulum, 2, 2, 0.05))
    fill_the_disk(monkeypatch, "arrays")
    status = main(["identify", "--data", str(data), "--order", "1", "--ridge", "1e-8", "--out", str(tmp_path / "kbm")])
    assert status != 0
    assert capfd.readouterr().err == f"kbjax: error: no space left on device writing {str(tmp_path / 'kbm')!r}\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npz"]


@pytest.mark.parametrize("umask", [0o022, 0o077])
def test_a_checkpoint_gets_the_modes_mkdir_and_open_would_give(tmp_path, tractor_kbm, umask):
    model, _ = tractor_kbm
    previous = os.umask(umask)
    try:
        path = save_model(tmp_path / "kbm", model)
    finally:
        os.umask(previous)
    modes = {p.stat().st_mode & 0o777 for p in [path, *path.rglob("*")] if p.is_dir()}
    assert modes == {0o777 & ~umask}
    modes = {p.stat().st_mode & 0o777 for p in path.rglob("*") if p.is_file()}
    assert modes == {0o666 & ~umask}


# --- a checkpoint runs no code on load ---

FOREIGN_MODULE = '''
from pathlib import Path

Path(__file__).with_name("ran").write_text("the module ran")

from kbjax.systems import TractorTrailer as _TractorTrailer


class TractorTrailer(_TractorTrailer):
    """The tractor-trailer under another module's name."""
'''


def _rewrapped(model, system, dt):
    """`model`'s matrices on a lifting of `system` (the same observables), sampled every `dt` s."""
    from kbjax.lifting import Lifting
    from kbjax.models import KBM

    lifting = model.lifting
    return KBM(model.A, model.B, model.H, Lifting(system, lifting.rho, lifting.observables, lifting.n_raw), dt)


@pytest.fixture
def foreign(tmp_path, monkeypatch):
    """`(checkpoint, marker)`: a checkpoint (dt 0.1 s) whose system class is `evilmod:TractorTrailer`,
    written while `evilmod` (in the working directory, which is on `sys.path`) was imported and then
    forgotten; importing `evilmod` again writes `marker`."""
    import importlib
    import sys

    (tmp_path / "evilmod.py").write_text(FOREIGN_MODULE)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    module = importlib.import_module("evilmod")
    save_model(tmp_path / "kbm", _rewrapped(load_model(SHIPPED)[0], module.TractorTrailer(), 0.1))
    del sys.modules["evilmod"]
    marker = tmp_path / "ran"
    marker.unlink()
    yield tmp_path / "kbm", marker
    sys.modules.pop("evilmod", None)


def test_a_checkpoint_imports_no_module_it_names(foreign):
    ckpt, marker = foreign
    with pytest.raises(CheckpointError, match=r"evilmod:TractorTrailer is in the module 'evilmod', which is not "
                                              r"imported.*allow_import=\['evilmod'\].*--allow-import evilmod"):
        load_model(ckpt)
    assert not marker.exists()


def test_an_allowed_or_imported_module_loads(foreign):
    import importlib

    ckpt, marker = foreign
    model, meta = load_model(ckpt, allow_import=["evilmod"])
    assert marker.exists() and type(model.lifting.system).__module__ == "evilmod"
    assert meta["nominal_system"]["class"] == "evilmod:TractorTrailer"
    marker.unlink()
    importlib.reload(importlib.import_module("evilmod"))
    assert type(load_model(ckpt)[0].lifting.system).__module__ == "evilmod"


def test_a_damaged_checkpoint_is_refused_before_an_allowed_import(foreign):
    ckpt, marker = foreign
    edit_json(ckpt, lambda m: m.update(dt=0.2))
    with pytest.raises(CheckpointError, match="do not match their checksum"):
        load_model(ckpt, allow_import=["evilmod"])
    assert not marker.exists()


def test_a_checkpoint_naming_a_standard_module_runs_nothing(tmp_path, monkeypatch, capfd):
    """`import this` prints the Zen of Python: a checkpoint naming `this:TractorTrailer` must not."""
    import sys

    monkeypatch.delitem(sys.modules, "this", raising=False)
    impostor = type("TractorTrailer", (TractorTrailer,), {"__module__": "this"})
    save_model(tmp_path / "kbm", _rewrapped(load_model(SHIPPED)[0], impostor(), 0.05))
    with pytest.raises(CheckpointError, match="this:TractorTrailer is in the module 'this', which is not imported"):
        load_model(tmp_path / "kbm")
    assert "this" not in sys.modules and capfd.readouterr().out == ""


def test_cli_predict_imports_only_an_allowed_module(foreign, capsys, tmp_path):
    from helpers import assert_one_error_line, run_cli

    ckpt, marker = foreign
    np.savez(tmp_path / "in.npz", x0=np.zeros((1, 6)), u=np.zeros((1, 3, 2)))
    argv = ["predict", "--model", ckpt, "--inputs", tmp_path / "in.npz", "--out", tmp_path / "y.npz"]
    status, _, err = run_cli(capsys, *argv)
    assert status == 1 and not marker.exists() and not (tmp_path / "y.npz").exists()
    assert_one_error_line(err, "not imported", "--allow-import evilmod")
    status, _, err = run_cli(capsys, *argv, "--allow-import", "evilmod")
    assert status == 0, err
    assert marker.exists() and np.load(tmp_path / "y.npz")["y"].shape == (1, 4, 8)


def test_cli_openloop_study_imports_no_module_it_is_not_allowed(foreign, capsys, tmp_path):
    from helpers import assert_one_error_line, run_cli

    ckpt, marker = foreign
    status, _, err = run_cli(capsys, "openloop-study", "--model", ckpt, "--out", tmp_path / "study")
    assert status == 1 and not marker.exists()
    assert_one_error_line(err, "not imported", "--allow-import evilmod")


@pytest.mark.parametrize("command", ["track", "montecarlo"])
def test_closed_loop_commands_import_no_module_a_checkpoint_names(foreign, capsys, tmp_path, command):
    """They load the checkpoint's own system (none given), whose module is neither imported nor
    allowed: refused in one line, the module never imported."""
    from helpers import X0, assert_one_error_line, planner_like_reference, run_cli

    from kbjax.planning.reference import save_reference

    ckpt, marker = foreign
    save_reference(tmp_path / "ref.npz", planner_like_reference(TractorTrailer(), X0, 2))
    out = tmp_path / ("r.json" if command == "track" else "mc")
    status, _, err = run_cli(capsys, command, "--reference", tmp_path / "ref.npz", "--controller", "kbmpc",
                             "--model", ckpt, "--out", out)
    assert status == 1 and not marker.exists()
    assert_one_error_line(err, "which is not imported")


def test_what_the_data_spanned_survives_a_round_trip_and_is_checked(saved, tractor_kbm, copy):
    from helpers import resign_checkpoint

    model, _ = tractor_kbm
    assert model.data_domain is not None and load_model(saved)[0].data_domain == model.data_domain
    edit_json(copy, lambda m: m["data_domain"]["u_upper"].__setitem__(0, 99.0))
    with pytest.raises(CheckpointError, match="checksum"):
        load_model(copy)
    edit_json(copy, lambda m: m["data_domain"]["u_upper"].pop())
    resign_checkpoint(copy)
    with pytest.raises(CheckpointError, match="damaged kbjax.json: data domain .* does not have 6 state columns "
                                              "and 2 inputs"):
        load_model(copy)
