"""Chunked data stores (`kbjax.store`): the same trajectories as in memory, interrupted and
resumed runs, streaming identification, damaged or foreign stores, a full disk, the CLI."""

import errno
import os
from pathlib import Path

import numpy as np
import pytest

import kbjax.store
from kbjax.cli import main
from kbjax.dataset import generate_dataset, load_dataset
from kbjax.errors import DataFileError, InvalidInputError
from kbjax.identify import identify
from kbjax.store import StoreSpec, create_store, open_store, prefetched, write_chunks, write_store

N, STEPS, DT, SEED, CHUNK = 24, 4, 0.05, 5, 8  # three chunks of 8


@pytest.fixture(scope="module")
def in_memory(tractor):
    return generate_dataset(tractor, N, STEPS, DT, seed=SEED, chunk=12)


def spec(tractor, **changes):
    return StoreSpec(**{"system": tractor, "n": N, "steps": STEPS, "dt": DT, "seed": SEED, "chunk": CHUNK,
                        **changes})


@pytest.fixture(scope="module")
def store(tractor, tmp_path_factory):
    return write_store(tmp_path_factory.mktemp("store") / "data.zarr", spec(tractor))


def arrays(data):
    return [np.asarray(data.x[:]), np.asarray(data.u[:])] + [np.asarray(v[:]) for v in data.params.values()]


def test_store_holds_the_in_memory_trajectories_bit_for_bit(store, in_memory):
    opened = load_dataset(store.path)
    assert isinstance(opened, kbjax.store.StoredDataset)
    for got, want in zip(arrays(opened), arrays(in_memory), strict=True):
        assert got.dtype == np.float64 and np.array_equal(got, want)
    assert (opened.dt, opened.seed, opened.system, opened.steps) == (DT, SEED, "tractor_trailer", STEPS)
    assert opened.param_ranges == {k: tuple(v) for k, v in in_memory.param_ranges.items()}
    assert np.array_equal(opened.state_low, in_memory.state_low)
    assert opened.meta["complete"] and opened.meta["kbjax_version"] == kbjax.__version__
    # blocks cut across the store's chunks as the in-memory slices do
    for (x, u), (xm, um) in zip(opened.blocks(5), in_memory.blocks(5), strict=True):
        assert np.array_equal(x, xm) and np.array_equal(u, um)


def disk_bytes(path):
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def test_float32_store_is_the_data_rounded_and_says_so(tractor, store, in_memory, tmp_path):
    stored = write_store(tmp_path / "f32.zarr", spec(tractor, dtype="float32"))
    assert stored.meta["dtype"] == "float32"
    assert np.array_equal(stored.x[:], in_memory.x.astype(np.float32).astype(np.float64))
    assert disk_bytes(Path(stored.path) / "x") < 0.75 * disk_bytes(Path(store.path) / "x")


def test_interrupted_run_is_refused_then_resumed_to_the_same_store(tractor, store, tmp_path):
    path = tmp_path / "part.zarr"
    written = []

    def interrupt_after_two(i):
        written.append(i)
        if len(written) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_store(path, spec(tractor), on_chunk=interrupt_after_two)
    with pytest.raises(DataFileError, match=r"incomplete: 1 chunks \(2\) of 3 not written"):
        load_dataset(path)
    assert open_store(path, allow_incomplete=True).x[:16].shape == (16, STEPS + 1, tractor.n_x)
    with pytest.raises(DataFileError, match="chunk 2 of array 'x' is not written"):  # never read as data
        open_store(path, allow_incomplete=True).x[16:]
    with pytest.raises(InvalidInputError, match="exists"):
        create_store(path, spec(tractor))
    resumed = []
    write_store(path, spec(tractor), resume=True, on_chunk=resumed.append)
    assert resumed == [2]
    for got, want in zip(arrays(open_store(path)), arrays(store), strict=True):
        assert np.array_equal(got, want)


def test_interrupted_creation_leaves_nothing_and_a_store_gets_the_umask_mode(tractor, tmp_path, monkeypatch):
    def interrupt(path, meta):
        (Path(path) / "x").mkdir()
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(kbjax.store, "_create_arrays", interrupt)
        with pytest.raises(KeyboardInterrupt):
            create_store(tmp_path / "new.zarr", spec(tractor))
    assert list(tmp_path.iterdir()) == []
    create_store(tmp_path / "new.zarr", spec(tractor))
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "new.zarr").stat().st_mode & 0o777 == 0o777 & ~umask


@pytest.mark.parametrize("change, named", [({"seed": 6}, "seed 5"), ({"steps": 5}, "steps 4"),
                                           ({"dt": 0.1}, "dt 0.05"), ({"n": 25}, "n 24"),
                                           ({"dtype": "float32"}, "dtype 'float64'")])
def test_resume_of_another_run_is_refused_naming_the_difference(tractor, store, change, named):
    with pytest.raises(InvalidInputError, match=f"another run: {named}"):
        create_store(store.path, spec(tractor, **change), resume=True)


@pytest.mark.slow
def test_identify_from_a_store_is_identify_in_memory(store, in_memory):
    a, _ = identify(in_memory, rho=1, chunk=10)
    b, report = identify(load_dataset(store.path), rho=1, chunk=10)
    assert report["n_samples"] == N * STEPS
    for name in ("A", "B", "H"):
        want, got = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * np.max(np.abs(want)))


@pytest.mark.parametrize("count", [1, 2, 3, 5])
def test_parts_of_the_blocks_are_the_blocks(store, in_memory, count):
    whole = list(in_memory.blocks(5))
    for data in (in_memory, store):
        parts = [block for index in range(count) for block in data.blocks(5, (index, count))]
        assert len(parts) == len(whole)
        for (x, u), (xw, uw) in zip(parts, whole, strict=True):
            assert np.array_equal(x, xw) and np.array_equal(u, uw)


IDENTIFY_PROCESS = """
import sys
import numpy as np
from kbjax.montecarlo import init_distributed
init_distributed(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
from kbjax.dataset import load_dataset
from kbjax.identify import identify
model, report = identify(load_dataset(sys.argv[4]), rho=1, chunk=50)
np.savez(sys.argv[5], A=model.A, B=model.B, H=model.H, n_samples=report["n_samples"])
"""


@pytest.mark.slow
def test_two_processes_identify_the_model_of_one(tractor, tmp_path):
    import socket
    import subprocess
    import sys

    # 960 samples: a well-posed fit (at 96 the Gram's condition number is ~4e7, and the two
    # summation orders differ by ~1e-8 through it, as the same sums added in one process do)
    many = write_store(tmp_path / "many.zarr", spec(tractor, n=240))

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        address = f"127.0.0.1:{s.getsockname()[1]}"
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    procs = [subprocess.Popen([sys.executable, "-c", IDENTIFY_PROCESS, address, "2", str(i), many.path,
                               str(tmp_path / f"p{i}.npz")], env=env, stderr=subprocess.PIPE) for i in range(2)]
    for proc in procs:
        assert proc.wait(timeout=300) == 0, proc.stderr.read().decode()[-2000:]
    one, _ = identify(many.load(), rho=1, chunk=50)
    for i in range(2):
        got = np.load(tmp_path / f"p{i}.npz")
        assert int(got["n_samples"]) == 240 * STEPS
        for name in ("A", "B", "H"):
            want = np.asarray(getattr(one, name))
            np.testing.assert_allclose(got[name], want, rtol=1e-10, atol=1e-10 * np.max(np.abs(want)))


def copy_store(store, tmp_path):
    import shutil

    return Path(shutil.copytree(store.path, tmp_path / "copy.zarr"))


def test_damaged_chunk_is_refused_naming_the_array(store, tmp_path):
    path = copy_store(store, tmp_path)
    chunk = path / "x" / "c" / "1" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    opened = open_store(path)
    assert opened.x[:8].shape[0] == 8  # the other chunks still read
    with pytest.raises(DataFileError, match="chunk 1 of array 'x'.*damaged"):
        opened.x[8:16]
    with pytest.raises(DataFileError, match="damaged"):
        list(opened.blocks(10))


def test_deleted_chunk_is_refused(store, tmp_path):
    path = copy_store(store, tmp_path)
    (path / "u" / "c" / "2" / "0" / "0").unlink()
    with pytest.raises(DataFileError, match="chunk 2 of array 'u' is missing"):
        identify(open_store(path), rho=1, chunk=10)


def test_foreign_or_mismatched_store_is_refused(store, tmp_path):
    import zarr

    path = copy_store(store, tmp_path)
    group = zarr.open_group(path, mode="r+")
    meta = group.attrs["kbjax_dataset"]
    group.attrs["kbjax_dataset"] = {**meta, "system": "pendulum"}
    with pytest.raises(DataFileError, match="system 'pendulum' of class .*TractorTrailer, which is not the registered"):
        open_store(path)
    group.attrs["kbjax_dataset"] = {**meta, "n_x": 2}
    with pytest.raises(DataFileError, match=r"'x' has shape \(24, 5, 6\), but .* needs \(24, 5, 2\)"):
        open_store(path)
    zarr.open_group(tmp_path / "other.zarr", mode="w")
    with pytest.raises(DataFileError, match="not a kbjax data store"):
        load_dataset(tmp_path / "other.zarr")
    with pytest.raises(DataFileError, match="does not exist"):
        load_dataset(tmp_path / "none.zarr")


def test_full_disk_keeps_the_chunks_written_and_resumes(tractor, store, tmp_path, monkeypatch):
    import zarr

    path = tmp_path / "full.zarr"
    create_store(path, spec(tractor))
    real = zarr.Array.__setitem__
    calls = []

    def fill_disk_in_second_chunk(self, key, value):
        calls.append(self.path)
        if len(calls) == 6:  # chunk 0 wrote x, u, mu, kappa and its marker; now chunk 1's x
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, key, value)

    monkeypatch.setattr(zarr.Array, "__setitem__", fill_disk_in_second_chunk)
    with pytest.raises(DataFileError, match=r"chunk 1 .*the disk is full; the 1 chunks written are kept"):
        write_chunks(path, tractor)
    monkeypatch.setattr(zarr.Array, "__setitem__", real)
    assert calls[:6] == ["x", "u", "params/mu", "params/kappa", "done", "x"]
    assert write_store(path, spec(tractor), resume=True) is not None
    for got, want in zip(arrays(open_store(path)), arrays(store), strict=True):
        assert np.array_equal(got, want)


def test_prefetched_keeps_order_and_raises_the_producers_error():
    assert list(prefetched(iter(range(5)))) == list(range(5))

    def failing():
        yield 1
        raise DataFileError("chunk 3 is damaged")

    with pytest.raises(DataFileError, match="chunk 3"):
        list(prefetched(failing()))


def test_cli_generate_store_and_identify(store, tmp_path, capsys):
    out = tmp_path / "cli.zarr"
    argv = ["generate", "--n", str(N), "--steps", str(STEPS), "--seed", str(SEED), "--chunk", str(CHUNK),
            "--out", str(out), "--quiet"]
    assert main(argv) == 0
    for got, want in zip(arrays(open_store(out)), arrays(store), strict=True):
        assert np.array_equal(got, want)
    assert main(argv) == 1  # exists, no --resume
    assert main(argv[:-1] + ["--resume", "--seed", "6", "--quiet"]) == 1
    assert main(["generate", "--n", "3", "--out", str(tmp_path / "d.npz"), "--dtype", "float32"]) == 2  # a usage error
    err = capsys.readouterr().err
    assert "another run: seed 5 (store) vs 6 (now)" in err and "only for a chunked store" in err


@pytest.mark.slow
def test_cli_two_processes_write_the_same_store(store, tmp_path):
    out = tmp_path / "two.zarr"
    assert main(["generate", "--n", str(N), "--steps", str(STEPS), "--seed", str(SEED), "--chunk", str(CHUNK),
                 "--out", str(out), "--local-processes", "2", "--quiet"]) == 0
    for got, want in zip(arrays(open_store(out)), arrays(store), strict=True):
        assert np.array_equal(got, want)


@pytest.mark.slow
def test_cli_identify_in_two_processes_is_identify_in_one(tractor, tmp_path):
    from kbjax.checkpoint import load_model

    many = write_store(tmp_path / "many.zarr", spec(tractor, n=240))  # 960 samples: see above
    out = tmp_path / "two"
    assert main(["identify", "--data", many.path, "--order", "1", "--chunk", "50", "--local-processes", "2",
                 "--out", str(out), "--quiet"]) == 0
    one, _ = identify(many, rho=1, chunk=50)
    two = load_model(out)[0]
    for name in ("A", "B", "H"):
        want, got = np.asarray(getattr(one, name)), np.asarray(getattr(two, name))
        assert not np.array_equal(got, 0 * want)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * np.max(np.abs(want)))


def test_completion_waits_for_every_chunk(tractor, store, tmp_path):
    path = tmp_path / "half.zarr"
    create_store(path, spec(tractor))
    write_chunks(path, tractor, range(0, 3, 2))  # process 0 of 2; process 1's chunk 1 never comes
    with pytest.raises(DataFileError, match=r"no chunk was written for 0.2 s, 1 chunks \(1\) are missing"):
        kbjax.store.wait_for_chunks(path, stall_s=0.2, poll_s=0.05)
    assert not open_store(path, allow_incomplete=True).meta["complete"]
    write_chunks(path, tractor, [1])
    kbjax.store.wait_for_chunks(path, stall_s=0.2, poll_s=0.05)
    for got, want in zip(arrays(open_store(path)), arrays(store), strict=True):
        assert np.array_equal(got, want)


@pytest.mark.slow
def test_cli_processes_given_their_ids_write_the_same_store(store, tmp_path):
    import subprocess
    import sys

    out = tmp_path / "ids.zarr"
    argv = ["generate", "--n", str(N), "--steps", str(STEPS), "--seed", str(SEED), "--chunk", str(CHUNK),
            "--out", str(out), "--num-processes", "2", "--quiet"]
    # process 1 starts first: it waits for process 0 to create the store
    other = subprocess.Popen([sys.executable, "-m", "kbjax", *argv, "--process-id", "1"], stderr=subprocess.PIPE)
    try:
        assert main(argv + ["--process-id", "0"]) == 0
        assert other.wait(timeout=300) == 0, other.stderr.read().decode()[-2000:]
    finally:
        other.kill()
    assert open_store(out).meta["complete"]
    for got, want in zip(arrays(open_store(out)), arrays(store), strict=True):
        assert np.array_equal(got, want)
    assert main(argv + ["--process-id", "2"]) == 2


@pytest.mark.parametrize("extra, named", [(["--num-processes", "2"], "go together"),
                                          (["--process-id", "0"], "go together"),
                                          (["--coordinator", "h:1"], "--coordinator needs"),
                                          (["--num-processes", "2", "--process-id", "2"], "below --num-processes 2"),
                                          (["--num-processes", "2", "--process-id", "0", "--local-processes", "2"],
                                           "exclude each other")])
def test_cli_process_options_that_do_not_fit_are_usage_errors(tmp_path, capsys, extra, named):
    out = tmp_path / "d.zarr"
    assert main(["generate", "--n", "3", "--out", str(out), "--quiet", *extra]) == 2
    assert named in capsys.readouterr().err and not out.exists()
    assert main(["generate", "--n", "3", "--out", str(tmp_path / "d.npz"), "--quiet", *extra]) == 2
