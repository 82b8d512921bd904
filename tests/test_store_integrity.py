"""Chunked stores that were tampered with, or written with a user's own system: a store holds
the trajectories of the very system object it was given, a chunk is bound to its store, array
and index, and a damaged, moved, foreign or unfinished store is refused in one clear line (or
repaired by `--resume`), never read as other numbers."""

import errno
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_one_error_line, run_cli
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import kbjax.store
from kbjax.dataset import generate_dataset, load_dataset
from kbjax.errors import DataFileError, InvalidInputError, KbjaxError
from kbjax.store import StoreSpec, create_store, finish_store, write_chunks, write_store
from kbjax.systems import Pendulum

N, STEPS, DT, SEED, CHUNK = 24, 4, 0.05, 5, 8  # three chunks of 8
ARRAYS = ("x", "u", "params/mu", "params/kappa")


class LongPendulum(Pendulum):
    """The pendulum three times as long, under the registered pendulum's name."""

    length: float = 3.0


USER_MODULE = '''
import jax.numpy as jnp
import numpy as np
from kbjax.systems import Pendulum


class LongPendulum(Pendulum):
    length: float = 3.0


class NumpyPendulum(Pendulum):
    def drift(self, x, params):
        return np.stack([x[1], -self.gravity / self.length * np.sin(x[0]) - params.damping * x[1]])


class Duffing(Pendulum):
    name = "duffing_store_test"

    def drift(self, x, params):
        return jnp.stack([x[1], -x[0] - params.mass * x[0] ** 3 - params.damping * x[1]])
'''


@pytest.fixture
def user_dir(tmp_path, monkeypatch):
    """`tmp_path` as the current directory, holding the module `userstore34` of own systems."""
    (tmp_path / "userstore34.py").write_text(textwrap.dedent(USER_MODULE))
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def spec(system, **changes):
    return StoreSpec(**{"system": system, "n": N, "steps": STEPS, "dt": DT, "seed": SEED, "chunk": CHUNK, **changes})


@pytest.fixture(scope="module")
def stores(tractor, tmp_path_factory):
    """Two complete stores of one spec but seeds 5 and 6 (`"a"`, `"b"`)."""
    root = tmp_path_factory.mktemp("stores")
    return {"a": write_store(root / "a.zarr", spec(tractor)), "b": write_store(root / "b.zarr", spec(tractor, seed=6))}


def arrays(data):
    return [np.asarray(data.x[:]), np.asarray(data.u[:])] + [np.asarray(v[:]) for v in data.params.values()]


def copy_of(store, tmp_path, name="copy.zarr"):
    return Path(shutil.copytree(store.path, tmp_path / name))


def chunk_file(path, array, i):
    """The file of chunk `i` of `array` in the store `path` (zarr v3's default chunk keys)."""
    return Path(path) / array / "c" / str(i) / ("0/0" if array in ("x", "u") else "")


def small(*extra):
    return ["generate", "--n", str(N), "--steps", str(STEPS), "--seed", str(SEED), "--chunk", str(CHUNK), "--quiet",
            *extra]


# --- 1, 9: the system object itself, a user's own system ---

def test_a_store_holds_the_trajectories_of_the_system_object_it_was_given(tmp_path):
    long = LongPendulum()
    stored = write_store(tmp_path / "lp.zarr", spec(long))
    want = generate_dataset(long, N, STEPS, DT, seed=SEED)
    default = generate_dataset(Pendulum(), N, STEPS, DT, seed=SEED)
    assert not np.allclose(want.x, default.x)
    for got, ref in zip(arrays(load_dataset(stored.path, system=long)), arrays(want), strict=True):
        assert np.array_equal(got, ref)
    # read without it, the store does not pass for the registered pendulum's
    with pytest.raises(DataFileError, match="LongPendulum, which is not the registered one of that name"):
        load_dataset(stored.path)


def test_cli_store_of_a_subclass_under_a_registered_name_holds_its_trajectories(user_dir, capsys):
    from userstore34 import LongPendulum as Long

    status, _, err = run_cli(capsys, *small("--system", "userstore34:LongPendulum", "--out", "lp.zarr"))
    assert status == 0, err
    want = generate_dataset(Long(), N, STEPS, DT, seed=SEED)
    for got, ref in zip(arrays(load_dataset("lp.zarr", system=Long())), arrays(want), strict=True):
        assert np.array_equal(got, ref)
    status, _, err = run_cli(capsys, *small("--system", "pendulum", "--out", "lp.zarr", "--resume"))
    assert status == 1
    assert_one_error_line(err, "cannot resume", "dynamics other than")


def test_cli_own_system_generates_resumes_and_identifies_a_store(user_dir, capsys):
    status, _, err = run_cli(capsys, *small("--system", "userstore34:Duffing", "--out", "duff.zarr"))
    assert status == 0, err
    shutil.rmtree(user_dir / "duff.zarr" / "x" / "c" / "2")
    status, out, err = run_cli(capsys, *small("--system", "userstore34:Duffing", "--out", "duff.zarr", "--resume"))
    assert status == 0, err
    assert "rewrote 1 damaged chunks [2]" in out
    from userstore34 import Duffing

    want = generate_dataset(Duffing(), N, STEPS, DT, seed=SEED)
    for got, ref in zip(arrays(load_dataset("duff.zarr", system=Duffing())), arrays(want), strict=True):
        assert np.array_equal(got, ref)
    status, out, err = run_cli(capsys, "identify", "--data", "duff.zarr", "--system", "userstore34:Duffing",
                               "--order", "1", "--out", "duff_model", "--quiet")
    assert status == 0, err
    status, _, err = run_cli(capsys, "identify", "--data", "duff.zarr", "--order", "1", "--out", "m2", "--quiet")
    assert status == 1
    assert_one_error_line(err, "--system userstore34:Duffing")


class Exploding(Pendulum):
    """Finite where `check_system` probes it, but its RK4 steps overflow."""

    def drift(self, x, params):
        return 1e300 * x


def test_an_error_before_the_first_chunk_leaves_no_empty_store(tmp_path):
    with pytest.raises(InvalidInputError, match="states simulated for chunk 0 .* NaN/inf"):
        write_store(tmp_path / "e.zarr", spec(Exploding()))
    assert list(tmp_path.iterdir()) == []


# --- 11: a drift in numpy ---

def test_a_drift_in_numpy_is_one_line_saying_to_write_jnp(user_dir, capsys):
    status, _, err = run_cli(capsys, *small("--system", "userstore34:NumpyPendulum", "--out", "np.zarr"))
    assert status == 1
    assert_one_error_line(err, "cannot be traced", "jnp.sin(x[0])", "elementwise")
    assert not (user_dir / "np.zarr").exists() and list(user_dir.glob(".np.zarr.*")) == []
    status, _, err = run_cli(capsys, *small("--system", "userstore34:NumpyPendulum", "--out", "np.npz"))
    assert status == 1
    assert_one_error_line(err, "cannot be traced", "jnp.sin(x[0])")
    assert run_cli(capsys, *small("--system", "pendulum", "--out", "p.npz"))[0] == 0
    status, _, err = run_cli(capsys, "identify", "--data", "p.npz", "--system", "userstore34:NumpyPendulum",
                             "--order", "1", "--out", "m", "--quiet")
    assert status == 1
    assert_one_error_line(err, "cannot be traced", "jnp.sin(x[0])")


# --- 2: a chunk bound to its store, array and index ---

@pytest.mark.parametrize("how", ["swapped", "foreign", "foreign with its marker"])
def test_a_swapped_or_foreign_chunk_is_refused_naming_it(stores, tmp_path, how):
    path = copy_of(stores["a"], tmp_path)
    if how == "swapped":
        one, zero = chunk_file(path, "x", 1).read_bytes(), chunk_file(path, "x", 0).read_bytes()
        chunk_file(path, "x", 0).write_bytes(one)
        chunk_file(path, "x", 1).write_bytes(zero)
    else:
        files = [chunk_file("", name, 1) for name in ARRAYS]
        if how == "foreign with its marker":
            files.append(Path("done/c/1/0"))
        for file in files:
            shutil.copyfile(Path(stores["b"].path) / file, path / file)
    data = load_dataset(path)
    with pytest.raises(DataFileError, match="chunk [01] of array 'x' is not the one written there"):
        data.x[:]
    with pytest.raises(DataFileError, match="not the one written there"):
        list(data.blocks(10))


def test_cli_identify_refuses_a_store_with_a_chunk_of_another_store(stores, tmp_path, capsys):
    path = copy_of(stores["a"], tmp_path, "z1.zarr")
    shutil.copyfile(chunk_file(stores["b"].path, "x", 1), chunk_file(path, "x", 0))
    status, _, err = run_cli(capsys, "identify", "--data", path, "--order", "1", "--out", tmp_path / "m", "--quiet")
    assert status == 1
    assert_one_error_line(err, "chunk 0 of array 'x'", "copied from another store")
    assert not (tmp_path / "m").exists()


# --- 10: damaged array metadata ---

@pytest.mark.parametrize("array", ["x", "u", "params/mu"])
def test_a_truncated_array_metadata_is_one_line(stores, tmp_path, capsys, array):
    path = copy_of(stores["a"], tmp_path)
    os.truncate(path / array / "zarr.json", 50)
    with pytest.raises(DataFileError, match=f"array '{array}' \\({array}/zarr.json\\) is damaged"):
        load_dataset(path)
    status, _, err = run_cli(capsys, "identify", "--data", path, "--order", "1", "--out", tmp_path / "m", "--quiet")
    assert status == 1
    assert_one_error_line(err, f"{array}/zarr.json")


# --- 13: what killed creations leave ---

def test_a_creation_sweeps_its_abandoned_temporary_directories_only(tractor, tmp_path):
    old = tmp_path / ".d.zarr.k3j_x9a2.tmp"
    (old / "x").mkdir(parents=True)
    fresh = tmp_path / ".d.zarr.fresh123.tmp"
    fresh.mkdir()
    others = [tmp_path / ".d.zarr.mine.tmp", tmp_path / ".e.zarr.abcdefgh.tmp", tmp_path / ".d.zarr.abcdefgh.tmp.keep"]
    for other in others:
        other.mkdir()
    not_a_dir = tmp_path / ".d.zarr.zzzzzzzz.tmp"
    not_a_dir.write_text("a user's file")
    long_ago = time.time() - 2 * kbjax.store.ABANDONED_S
    for entry in [old, old / "x", *others, not_a_dir]:
        os.utime(entry, (long_ago, long_ago))
    create_store(tmp_path / "d.zarr", spec(tractor))
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted(["d.zarr", fresh.name, not_a_dir.name, *(o.name for o in others)])


@pytest.mark.slow
def test_a_killed_creation_is_swept_by_the_next_one(tractor, tmp_path):
    script = textwrap.dedent(f"""
        import os, signal
        import kbjax.store as store
        from kbjax.systems import TractorTrailer
        def die(path, meta):
            (path / "x").mkdir()
            os.kill(os.getpid(), signal.SIGKILL)
        store._create_arrays = die
        store.create_store({str(tmp_path / 'k.zarr')!r}, store.StoreSpec(TractorTrailer(), 24, 4, 0.05))
    """)
    proc = subprocess.run([sys.executable, "-c", script], env={**os.environ, "JAX_PLATFORMS": "cpu"}, timeout=120)
    assert proc.returncode == -9
    (debris,) = tmp_path.glob(".k.zarr.*.tmp")
    long_ago = time.time() - 2 * kbjax.store.ABANDONED_S
    os.utime(debris, (long_ago, long_ago))
    create_store(tmp_path / "k.zarr", spec(tractor))
    assert [p.name for p in tmp_path.iterdir()] == ["k.zarr"]


# --- 14: absurd sizes, many chunks ---

def test_a_store_larger_than_the_disk_is_refused_at_once(tmp_path):
    command = f"ulimit -v {8 << 20}; exec {sys.executable} -m kbjax generate --n 100000000000 --chunk 1000 --out " \
              f"{tmp_path / 'huge.zarr'}"
    proc = subprocess.run(["bash", "-c", command], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert_one_error_line(proc.stderr, "needs about 262 TB before compression", "free")
    assert list(tmp_path.iterdir()) == []  # refused before the store is created


def test_the_markers_of_many_chunks_are_scanned_in_one_listing(pendulum, tmp_path, monkeypatch):
    path = tmp_path / "many.zarr"
    create_store(path, spec(pendulum, n=20_000, chunk=1, steps=1))
    import zarr

    def no_reads(self, key):
        raise AssertionError(f"read {self.path}[{key}]")

    monkeypatch.setattr(zarr.Array, "__getitem__", no_reads)
    start = time.monotonic()
    assert len(finish_store(path)) == 20_000
    assert time.monotonic() - start < 5.0


# --- 15: messages that said something else ---

def test_a_plain_file_named_zarr_is_not_a_store(tractor, tmp_path, capsys):
    path = tmp_path / "X.zarr"
    path.write_text("a user's file")
    with pytest.raises(DataFileError, match="is a file, not a data store"):
        load_dataset(path)
    status, _, err = run_cli(capsys, *small("--out", path))
    assert status == 1
    assert_one_error_line(err, "is a file, not a data store")
    assert path.read_text() == "a user's file"


def test_a_dangling_symlink_or_a_second_creator_is_one_line(tractor, tmp_path, capsys, monkeypatch):
    link = tmp_path / "link.zarr"
    link.symlink_to(tmp_path / "nowhere")
    status, _, err = run_cli(capsys, *small("--out", link))
    assert status == 1
    assert_one_error_line(err, "symbolic link", "does not exist")
    assert link.is_symlink() and not (tmp_path / "nowhere").exists()

    real = kbjax.store._create_arrays

    def another_creator_first(path, meta):
        real(path, meta)
        real(tmp_path / "both.zarr", {**meta, "store_id": "ab" * 16})

    monkeypatch.setattr(kbjax.store, "_create_arrays", another_creator_first)
    status, _, err = run_cli(capsys, *small("--out", tmp_path / "both.zarr"))
    assert status == 1
    assert_one_error_line(err, "created by another process")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["both.zarr", "link.zarr"]


def test_a_store_written_but_not_marked_complete_says_so(tractor, stores, tmp_path):
    path = tmp_path / "unmarked.zarr"
    create_store(path, spec(tractor))
    write_chunks(path, tractor)
    with pytest.raises(DataFileError, match="every chunk is written, but the run that wrote it stopped before marking"):
        load_dataset(path)
    write_store(path, spec(tractor), resume=True)
    for got, want in zip(arrays(load_dataset(path)), arrays(stores["a"]), strict=True):
        assert np.array_equal(got, want)


def test_resume_of_a_complete_store_repairs_a_damaged_chunk(stores, tmp_path, capsys):
    path = copy_of(stores["a"], tmp_path, "r.zarr")
    data = bytearray(chunk_file(path, "u", 1).read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk_file(path, "u", 1).write_bytes(bytes(data))
    status, out, err = run_cli(capsys, *small("--out", path, "--resume"))
    assert status == 0, err
    assert "rewrote 1 damaged chunks [1]" in out
    for got, want in zip(arrays(load_dataset(path)), arrays(stores["a"]), strict=True):
        assert np.array_equal(got, want)


def test_an_interrupted_resume_does_not_ask_for_resume(stores, tmp_path, capsys, monkeypatch):
    path = tmp_path / "i.zarr"

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(kbjax.store, "write_chunks", interrupt)
    assert run_cli(capsys, *small("--out", path))[0] == 130
    status, _, err = run_cli(capsys, *small("--out", path, "--resume"))
    assert status == 130
    assert "rerun the same command to write the rest" in err and "with --resume" not in err


def test_a_read_only_store_says_so(tractor, tmp_path, monkeypatch):
    import zarr

    path = tmp_path / "ro.zarr"
    create_store(path, spec(tractor))

    def read_only(self, key, value):
        raise OSError(errno.EROFS, "Read-only file system")

    monkeypatch.setattr(zarr.Array, "__setitem__", read_only)
    with pytest.raises(DataFileError, match=r"chunk 0 .*the store is not writable \(Read-only file system\).*"
                                            "make it writable and rerun with --resume") as caught:
        write_chunks(path, tractor)
    assert "free space" not in str(caught.value)


# --- the property: a damaged store is read as written, or refused ---

def files_of(path):
    return sorted(str(p.relative_to(path)) for p in Path(path).rglob("*") if p.is_file() and "/c/" in str(p))


DAMAGE = st.lists(st.tuples(st.sampled_from(["flip", "truncate", "delete", "swap", "foreign", "foreign same place"]),
                            st.integers(0, 10**6), st.integers(0, 10**6)), min_size=1, max_size=3)


def damage(path, other, ops):
    """Apply `ops` to the chunk and marker files of the store `path` (`other`: a store of another
    seed)."""
    for op, a, b in ops:
        files = files_of(path)
        if not files:
            return
        target = Path(path) / files[a % len(files)]
        if op == "flip":
            data = bytearray(target.read_bytes())
            if data:
                data[b % len(data)] ^= 1 << (b % 8)
                target.write_bytes(bytes(data))
        elif op == "truncate":
            os.truncate(target, b % max(1, target.stat().st_size))
        elif op == "delete":
            target.unlink()
        elif op == "swap":
            second = Path(path) / files[b % len(files)]
            x, y = target.read_bytes(), second.read_bytes()
            target.write_bytes(y)
            second.write_bytes(x)
        else:
            theirs = files_of(other)
            source = Path(other) / (files[a % len(files)] if op == "foreign same place" else theirs[b % len(theirs)])
            target.write_bytes(source.read_bytes())


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ops=DAMAGE)
def test_a_damaged_store_reads_as_written_or_is_refused(stores, tmp_path, ops):
    path = tmp_path / "damaged.zarr"
    shutil.rmtree(path, ignore_errors=True)
    shutil.copytree(stores["a"].path, path)
    damage(path, stores["b"].path, ops)
    want = arrays(stores["a"])
    try:
        data = load_dataset(path)
        got = arrays(data)
        blocks = list(data.blocks(5))
    except KbjaxError:
        return
    for g, w in zip(got, want, strict=True):
        assert np.array_equal(g, w), ops
    assert np.array_equal(np.concatenate([x for x, _ in blocks]), want[0]), ops


@pytest.mark.slow
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ops=DAMAGE, stop=st.integers(0, 2))
def test_a_run_stopped_damaged_and_resumed_writes_the_store_of_one_run(tractor, stores, tmp_path, ops, stop):
    path = tmp_path / "stopped.zarr"
    shutil.rmtree(path, ignore_errors=True)
    written = []

    def stop_after(i):
        written.append(i)
        if len(written) > stop:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_store(path, spec(tractor), on_chunk=stop_after)
    damage(path, stores["b"].path, ops)
    try:
        write_store(path, spec(tractor), resume=True)
    except KbjaxError:  # damaged beyond a chunk (its group or array metadata): refused, never read
        return
    for got, want in zip(arrays(load_dataset(path)), arrays(stores["a"]), strict=True):
        assert np.array_equal(got, want), ops
