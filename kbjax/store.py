"""Chunked on-disk data sets: a Zarr v3 store written chunk by chunk and read lazily.

A store `NAME.zarr` (a directory) holds the arrays of a `Dataset`, chunked along trajectories:

- `x (K, S+1, n_x)`, `u (K, S, m)` and `params/NAME (K,)`, float64 or float32 (the `dtype`
  in the metadata), zstd-compressed with a CRC32C checksum per chunk, so a damaged chunk is
  refused, never read as other numbers; a chunk never written reads as NaN and is refused too;
- `done (n_chunks,)` uint8, one marker per chunk of trajectories, each its own file (processes
  that write different chunks never write the same file), set after the chunk's arrays;
- the group attribute `kbjax_dataset`: the metadata a `.npz` data set carries (system, dt,
  seed, steps, sampling bounds, parameter ranges, kbjax version) plus `n`, `chunk`, `dtype`,
  and `complete`, set only once every chunk's marker is.

Trajectory `i` is `kbjax.dataset.simulate_chunk`'s, which depends on `(seed, i)` only, so a
store holds the trajectories `generate_dataset` returns for the same arguments, bit for bit
at float64, and a run interrupted and resumed (`write_store(..., resume=True)`) writes the same
store as one that was not.
"""

import contextlib
import dataclasses
import errno
import os
import queue
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from . import __version__
from .dataset import Dataset, block_rows, simulate_chunk
from .errors import DataFileError, InvalidInputError
from .io import check_output_dir
from .progress import Progress
from .systems import get_system
from .validation import check_positive

if TYPE_CHECKING:
    import zarr

    from .systems.base import ControlAffineSystem

__all__ = [
    "FORMAT", "ATTRIBUTE", "DTYPES", "IDENTITY", "StoreSpec", "n_chunks", "create_store", "atomic_dir",
    "write_chunks", "finish_store", "write_store", "open_store", "StoredArray", "StoredDataset", "prefetched",
]

FORMAT = 1
ATTRIBUTE = "kbjax_dataset"
DTYPES = ("float64", "float32")
# what a resumed run must share with the store it continues (its chunks are the same then)
IDENTITY = ("format", "system", "n", "steps", "dt", "seed", "chunk", "dtype", "param_ranges", "n_x", "m")


@dataclasses.dataclass(frozen=True)
class StoreSpec:
    """What a store holds: `n` trajectories of `steps` steps of `dt` s of `system` from `seed`,
    parameters drawn in `param_ranges` (`{name: (low, high)}`; the system's training ranges if
    `None`), `chunk` trajectories per chunk, stored as `dtype` (`"float64"` or `"float32"`)."""

    system: object
    n: int
    steps: int
    dt: float
    seed: int = 0
    param_ranges: dict | None = None
    chunk: int = 10_000
    dtype: str = "float64"

    def metadata(self) -> dict:
        """The checked metadata of a store of this spec (`InvalidInputError` on a bad field)."""
        system = self.system
        n = check_positive("n", self.n, integer=True)
        chunk = check_positive("chunk", self.chunk, integer=True)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) or self.seed < 0:
            raise InvalidInputError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.dtype not in DTYPES:
            raise InvalidInputError(f"dtype must be one of {DTYPES}, got {self.dtype!r}")
        ranges = dict(system.training_param_ranges() if self.param_ranges is None else self.param_ranges)
        if set(ranges) != set(system.param_names):
            raise InvalidInputError(f"param_ranges must give a range for each of {system.param_names}")
        for name, (lo, hi) in ranges.items():
            if not lo <= hi:
                raise InvalidInputError(f"param_ranges[{name!r}] must have low <= high, got ({lo}, {hi})")
            system.check_params(system.make_params(**{name: np.array([lo, hi])}))
        s_low, s_high = system.state_box()
        i_low, i_high = system.input_bounds
        return {
            "format": FORMAT, "kbjax_version": __version__, "system": system.name,
            "n": n, "steps": check_positive("steps", self.steps, integer=True),
            "dt": float(check_positive("dt", self.dt)), "seed": int(self.seed), "chunk": min(chunk, n),
            "dtype": self.dtype, "n_x": system.n_x, "m": system.n_u,
            "param_ranges": {k: [float(lo), float(hi)] for k, (lo, hi) in ranges.items()},
            "state_low": np.asarray(s_low, float).tolist(), "state_high": np.asarray(s_high, float).tolist(),
            "input_low": np.asarray(i_low, float).tolist(), "input_high": np.asarray(i_high, float).tolist(),
            "complete": False,
        }


def n_chunks(meta: dict) -> int:
    """The number of chunks of trajectories of a store with metadata `meta`."""
    return -(-meta["n"] // meta["chunk"])


def _codecs():
    from zarr.codecs import Crc32cCodec, ZstdCodec

    return [ZstdCodec(level=1), Crc32cCodec()]


def create_store(path: str | os.PathLike, spec: StoreSpec, resume: bool = False) -> "zarr.Group":
    """Create the empty store `path` for `spec` (its arrays, no chunk written), or with `resume`
    open the existing one, refusing one whose run differs (naming each field that differs).
    Returns the zarr group. A path that exists is refused without `resume` (nothing deleted)."""
    meta = spec.metadata()
    path = Path(path)
    if path.exists():
        if not resume:
            raise InvalidInputError(f"{str(path)!r} exists: pass --resume (resume=True) to continue "
                                    "writing it, or remove it")
        group = _open_group(path, "r+")
        old = _metadata(path, group)
        diff = [f"{k} {old.get(k)!r} (store) vs {meta[k]!r} (now)" for k in IDENTITY if old.get(k) != meta[k]]
        if diff:
            raise InvalidInputError(f"cannot resume {str(path)!r}: it was written by another run: " + "; ".join(diff))
        return group
    check_output_dir(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(path) as tmp:  # an interrupted creation leaves no half-made store at `path`
        _create_arrays(tmp, meta)
    return _open_group(path, "r+")


def _create_arrays(path, meta):
    import zarr

    K, S, c = meta["n"], meta["steps"], meta["chunk"]
    group = zarr.open_group(path, mode="w-")
    for name, shape in (("x", (K, S + 1, meta["n_x"])), ("u", (K, S, meta["m"]))):
        group.create_array(name, shape=shape, chunks=(c, *shape[1:]), dtype=meta["dtype"],
                           compressors=_codecs(), fill_value=np.nan)
    params = group.create_group("params")
    for name in meta["param_ranges"]:
        params.create_array(name, shape=(K,), chunks=(c,), dtype=meta["dtype"], compressors=_codecs(),
                            fill_value=np.nan)
    group.create_array("done", shape=(n_chunks(meta),), chunks=(1,), dtype="uint8", fill_value=0)
    group.attrs[ATTRIBUTE] = meta


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield a temporary directory path beside `path`; rename it onto `path` (which must not
    exist) only if the block succeeds, else remove it."""
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
    umask = os.umask(0)
    os.umask(umask)
    try:
        tmp.chmod(0o777 & ~umask)  # the mode an ordinary mkdir gives, not mkdtemp's 0700
        yield tmp
        os.rename(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_chunks(path: str | os.PathLike, chunk_ids: Iterable[int] | None = None, progress: bool = False,
                 on_chunk: Callable[[int], None] | None = None) -> int:
    """Simulate and write the chunks `chunk_ids` (all by default) of the store `path` that are
    not marked done; call `on_chunk(i)` after chunk `i` is written and marked. Memory is bounded
    by one chunk. A full disk raises `DataFileError` (the chunks written stay, marked, and a
    resumed run writes the rest). Returns the number of chunks written."""
    group = _open_group(Path(path), "r+")
    meta = _metadata(path, group)
    ids = range(n_chunks(meta)) if chunk_ids is None else list(chunk_ids)
    todo = [i for i in ids if not group["done"][i]]
    sizes = {i: min(meta["chunk"], meta["n"] - i * meta["chunk"]) for i in todo}
    with Progress(sum(sizes.values()), desc="generate", unit="trajectories", enabled=progress) as shown:
        for i in todo:
            _write_chunk(path, group, meta, i)
            shown.update(sizes[i])
            if on_chunk is not None:
                on_chunk(i)
    return len(todo)


def _write_chunk(path, group, meta, i):
    """Simulate chunk `i` of the store `path` (its `group`, metadata `meta`), write its arrays,
    then its marker."""
    start = i * meta["chunk"]
    size = min(meta["chunk"], meta["n"] - start)
    ranges = {k: tuple(v) for k, v in meta["param_ranges"].items()}
    x, u, p = simulate_chunk(get_system(meta["system"]), ranges, meta["steps"], meta["dt"], meta["seed"],
                             start, size)
    rows = slice(start, start + size)
    try:
        group["x"][rows] = x.astype(meta["dtype"])
        group["u"][rows] = u.astype(meta["dtype"])
        for name, values in p.items():
            group["params"][name][rows] = values.astype(meta["dtype"])
        group["done"][i] = 1
    except OSError as err:
        why = "the disk is full" if err.errno in (errno.ENOSPC, errno.EDQUOT) else str(err)
        raise DataFileError(
            f"cannot write chunk {i} of {str(path)!r}: {why}; the {int(np.sum(group['done'][:]))} chunks "
            "written are kept: free space and rerun with --resume (resume=True)"
        ) from None


def finish_store(path: str | os.PathLike) -> list[int]:
    """Mark the store `path` complete if every chunk is written; return the missing chunks."""
    group = _open_group(Path(path), "r+")
    meta = _metadata(path, group)
    missing = np.flatnonzero(group["done"][:] == 0).tolist()
    if not missing and not meta["complete"]:
        group.attrs[ATTRIBUTE] = {**meta, "complete": True}
    return missing


def wait_for_store(path: str | os.PathLike, timeout_s: float = 600.0, poll_s: float = 0.5) -> None:
    """Wait until the store `path` exists (another process creates it), up to `timeout_s` s;
    `DataFileError` after that."""
    deadline = time.monotonic() + timeout_s
    while not Path(path).is_dir():
        if time.monotonic() > deadline:
            raise DataFileError(f"data store {str(path)!r} was not created within {timeout_s:g} s (process 0 "
                                "of the run creates it)")
        time.sleep(poll_s)


def wait_for_chunks(path: str | os.PathLike, stall_s: float = 600.0, poll_s: float = 0.5) -> None:
    """Wait until every chunk of the store `path` is marked written (by any process), then mark
    the store complete (`finish_store`). `DataFileError` naming the missing chunks if none is
    added for `stall_s` s (a process of the run has stopped: its chunks are written by a rerun
    with `resume=True`)."""
    missing = finish_store(path)
    last_change = time.monotonic()
    while missing:
        if time.monotonic() - last_change > stall_s:
            raise DataFileError(f"data store {str(path)!r}: no chunk was written for {stall_s:g} s, "
                                f"{_describe(missing)} are missing: rerun the processes that write them "
                                "with --resume (resume=True)")
        time.sleep(poll_s)
        now = finish_store(path)
        if len(now) < len(missing):
            last_change = time.monotonic()
        missing = now


def write_store(path: str | os.PathLike, spec: StoreSpec, resume: bool = False, progress: bool = False,
                on_chunk: Callable[[int], None] | None = None) -> "StoredDataset":
    """Generate the data set `spec` into the store `path` chunk by chunk (see the module
    docstring); with `resume`, continue an interrupted run of the same spec, writing only the
    missing chunks. Returns the store opened for reading."""
    create_store(path, spec, resume)
    write_chunks(path, progress=progress, on_chunk=on_chunk)
    finish_store(path)
    return open_store(path)


def _open_group(path, mode):
    import zarr

    if not Path(path).is_dir():
        raise DataFileError(f"data store {str(path)!r} does not exist")
    try:
        return zarr.open_group(path, mode=mode)
    except Exception as err:  # zarr's errors for a foreign or damaged directory
        raise DataFileError(f"{str(path)!r} is not a readable zarr store ({err})") from None


def _metadata(path, group):
    meta = group.attrs.get(ATTRIBUTE)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DataFileError(f"{str(path)!r} is not a kbjax data store of format {FORMAT} "
                            f"(attribute {ATTRIBUTE!r}: {meta!r:.80})")
    return meta


def _describe(ids, limit=10):
    shown = ", ".join(map(str, ids[:limit]))
    return f"{len(ids)} chunks ({shown}{', ...' if len(ids) > limit else ''})"


def open_store(path: str | os.PathLike, allow_incomplete: bool = False) -> "StoredDataset":
    """Open the store `path` for lazy reading. Refuses (`DataFileError`) a directory that is no
    kbjax store, a store of an unknown system or whose arrays do not fit its system, and, unless
    `allow_incomplete`, a store not marked complete, naming its missing chunks."""
    group = _open_group(Path(path), "r")
    meta = _metadata(path, group)
    try:
        system = get_system(meta["system"])
    except InvalidInputError as err:
        raise DataFileError(f"data store {str(path)!r}: {err}") from None
    K, S = meta["n"], meta["steps"]
    expected = {"x": (K, S + 1, system.n_x), "u": (K, S, system.n_u),
                **{f"params/{name}": (K,) for name in system.param_names}}
    for name, shape in expected.items():
        try:
            got = group[name].shape
        except KeyError:
            got = None
        if got != shape:
            raise DataFileError(f"data store {str(path)!r}: array {name!r} has shape {got}, but system "
                                f"{system.name!r} with n={K}, steps={S} needs {shape}")
    if not meta["complete"] and not allow_incomplete:
        missing = np.flatnonzero(group["done"][:] == 0).tolist()
        raise DataFileError(f"data store {str(path)!r} is incomplete: {_describe(missing)} of "
                            f"{n_chunks(meta)} not written (resume the run that writes it)")
    return StoredDataset(str(path), group, meta, system)


class StoredArray:
    """A read-only float64 view of a stored array: `a[rows]` reads only the chunks it covers
    and refuses a damaged or unwritten one (`DataFileError` naming it)."""

    def __init__(self, path: str | os.PathLike, name: str, array: "zarr.Array") -> None:
        self._path, self._name, self._array = path, name, array
        self.shape, self.ndim, self.dtype = array.shape, array.ndim, np.dtype(np.float64)

    def __len__(self):
        return self.shape[0]

    def __getitem__(self, key):
        """`a[rows]`, `a[rows, ...]` (slices, ints) as zarr reads them; `a[traj, step]` with two
        integer arrays the elements `a[traj[k], step[k]]`, as numpy's fancy indexing."""
        try:
            if isinstance(key, tuple) and len(key) == 2 and all(isinstance(k, np.ndarray) for k in key):
                rows, inverse = np.unique(key[0], return_inverse=True)
                values = self._array.oindex[rows][inverse, key[1]]
            else:
                values = self._array[key]
        except (ValueError, RuntimeError, OSError) as err:  # a checksum or decompression error
            raise DataFileError(f"data store {self._path!r}: array {self._name!r}: a chunk of the "
                                f"rows read ({key!r:.60}) is damaged ({err})") from None
        values = np.asarray(values, dtype=np.float64)
        if not np.all(np.isfinite(values)):
            raise DataFileError(f"data store {self._path!r}: array {self._name!r} holds NaN/inf in the "
                                f"rows read ({key!r:.60}): a chunk not written or damaged")
        return values

    def __array__(self, dtype=None, copy=None):
        return self[:] if dtype is None else self[:].astype(dtype)


class StoredDataset:
    """A data set in a store, read lazily: the fields of a `Dataset` (`x`, `u`, `params` as
    `StoredArray`s), plus `chunk`, `dtype` and `path`; `blocks(size)` streams it and `load()`
    reads it whole into a `Dataset`."""

    def __init__(self, path: Path, group: "zarr.Group", meta: dict, system: "ControlAffineSystem") -> None:
        self.path, self.meta = path, meta
        self.x = StoredArray(path, "x", group["x"])
        self.u = StoredArray(path, "u", group["u"])
        self.params = {k: StoredArray(path, f"params/{k}", group["params"][k]) for k in system.param_names}
        self.dt, self.seed, self.system = meta["dt"], meta["seed"], meta["system"]
        self.chunk, self.dtype = meta["chunk"], meta["dtype"]
        self.param_ranges = {k: tuple(v) for k, v in meta["param_ranges"].items()}
        for name in ("state_low", "state_high", "input_low", "input_high"):
            setattr(self, name, np.asarray(meta[name]))

    valid = None  # a store holds simulated trajectories: every step is used

    @property
    def n_trajectories(self) -> int:
        return self.meta["n"]

    def own_system(self) -> "ControlAffineSystem":

        """The registered system the data come from (`Dataset.own_system`)."""
        return get_system(self.system)

    @property
    def steps(self) -> int:
        return self.meta["steps"]

    def blocks(self, size: int, part: tuple[int, int] = (0, 1)) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """`(x, u)` of trajectories `0..size-1`, `size..2 size-1`, ... as float64 (the last may be
        shorter), the blocks `Dataset.blocks(size, part)` gives; each stored chunk they cover is
        read once, the next one in a thread while the caller works on the current one."""
        return prefetched(self._blocks(size, block_rows(self.n_trajectories, size, part)))

    def _blocks(self, size, rows):
        pieces, have = [], 0
        for start in range(rows.start - rows.start % self.chunk, rows.stop, self.chunk):
            read = slice(max(start, rows.start), min(start + self.chunk, rows.stop))
            x, u = self.x[read], self.u[read]
            at = 0
            while at < len(x):
                take = min(size - have, len(x) - at)
                pieces.append((x[at : at + take], u[at : at + take]))
                have, at = have + take, at + take
                if have == size:
                    yield _join(pieces)
                    pieces, have = [], 0
        if pieces:
            yield _join(pieces)

    def load(self) -> Dataset:
        """The whole data set in memory (float64)."""
        return Dataset(self.x[:], self.u[:], {k: v[:] for k, v in self.params.items()}, self.dt, self.seed,
                       self.system, self.state_low, self.state_high, self.input_low, self.input_high,
                       self.param_ranges)


def _join(pieces):
    if len(pieces) == 1:
        return pieces[0]
    return np.concatenate([p[0] for p in pieces]), np.concatenate([p[1] for p in pieces])


def prefetched(items: Iterable, depth: int = 1) -> Iterator:
    """The items of `items`, produced in a thread up to `depth` ahead of the consumer; an
    exception there is raised here; closing the iterator stops the thread."""
    out = queue.Queue(maxsize=depth)
    stop = threading.Event()
    end = object()

    def put(entry):
        while not stop.is_set():
            try:
                out.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def produce():
        try:
            for item in items:
                if not put((None, item)):
                    return
            put((None, end))
        except BaseException as err:  # handed to the consumer
            put((err, None))

    thread = threading.Thread(target=produce, daemon=True)
    thread.start()
    try:
        while True:
            err, item = out.get()
            if err is not None:
                raise err
            if item is end:
                return
            yield item
    finally:
        stop.set()
        thread.join()
