"""Chunked on-disk data sets: a Zarr v3 store written chunk by chunk and read lazily.

A store `NAME.zarr` (a directory) holds the arrays of a `Dataset`, chunked along trajectories:

- `x (K, S+1, n_x)`, `u (K, S, m)` and `params/NAME (K,)`, float64 or float32 (the `dtype`
  in the metadata), zstd-compressed with a CRC32C checksum per chunk; a chunk never written
  reads as NaN;
- `done (n_chunks, n_arrays)` uint64, the marker of each chunk of trajectories, each row its
  own file (processes that write different chunks never write the same file), set after the
  chunk's arrays: the digest of each array's chunk (`ARRAYS` order) keyed by the store's
  random `store_id` and bound to the array's name and the chunk's index, so a damaged chunk,
  one moved within the store or copied from another store, is refused by its name, never read
  as other numbers; a chunk with no marker (row 0) is not written;
- the group attribute `kbjax_dataset`: the metadata a `.npz` data set carries (system, dt,
  seed, steps, sampling bounds, parameter ranges, kbjax version), the system's class and the
  fingerprint of its dynamics (`kbjax.systems.identity`), plus `n`, `chunk`, `dtype`,
  `store_id` and `complete`, set only once every chunk's marker is.

Trajectory `i` is `kbjax.dataset.simulate_chunk`'s, which depends on `(seed, i)` only, so a
store holds the trajectories `generate_dataset` returns for the same arguments and system
object, bit for bit at float64, and a run interrupted and resumed (`write_store(...,
resume=True)`) writes the same store as one that was not; a resumed run also rewrites every
marked chunk whose arrays no longer match their marker.
"""

import contextlib
import dataclasses
import errno
import hashlib
import os
import queue
import re
import secrets
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from . import __version__
from .dataset import Dataset, block_rows, simulate_chunk
from .errors import DataFileError, InvalidInputError, KbjaxError
from .io import check_output_dir
from .progress import Progress
from .systems import SYSTEMS, get_system
from .systems.base import ControlAffineSystem, check_system
from .systems.identity import SystemIdentityError, check_fingerprint, fingerprint, import_path
from .validation import check_finite, check_positive

if TYPE_CHECKING:
    import zarr

__all__ = [
    "FORMAT", "ATTRIBUTE", "DTYPES", "IDENTITY", "ABANDONED_S", "StoreSpec", "Written", "n_chunks", "array_names",
    "create_store", "atomic_dir", "write_chunks", "removed_if_unwritten", "finish_store", "write_store", "open_store",
    "StoredArray", "StoredDataset", "prefetched",
]

FORMAT = 2
ATTRIBUTE = "kbjax_dataset"
DTYPES = ("float64", "float32")
# what a resumed run must share with the store it continues (its chunks are the same then); the
# system's dynamics and sampling boxes are compared apart (`_system_differences`)
IDENTITY = ("format", "system", "n", "steps", "dt", "seed", "chunk", "dtype", "param_ranges", "n_x", "m")
ABANDONED_S = 600.0  # a creation's temporary directory this old is a killed run's (one takes < 1 s)
_CREATED_HERE: set[str] = set()  # the `store_id`s of the stores this process created (`removed_if_unwritten`)
_REQUIRED = (*IDENTITY, "store_id", "system_class", "system_fingerprint", "state_low", "state_high", "input_low",
             "input_high", "complete")


@dataclasses.dataclass(frozen=True)
class StoreSpec:
    """What a store holds: `n` trajectories of `steps` steps of `dt` s of `system` (the
    system object itself, simulated as it is) from `seed`, parameters drawn in `param_ranges`
    (`{name: (low, high)}`; the system's training ranges if `None`), `chunk` trajectories per
    chunk, stored as `dtype` (`"float64"` or `"float32"`)."""

    system: ControlAffineSystem
    n: int
    steps: int
    dt: float
    seed: int = 0
    param_ranges: dict | None = None
    chunk: int = 10_000
    dtype: str = "float64"

    def metadata(self) -> dict:
        """The checked metadata of a store of this spec, without its `store_id`
        (`InvalidInputError` on a bad field, or a system that cannot be simulated)."""
        system = self.system
        if not isinstance(system, ControlAffineSystem):
            raise InvalidInputError(f"system must be a kbjax system (kbjax.systems), got {type(system).__name__}")
        check_system(system)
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
        return {
            "format": FORMAT, "kbjax_version": __version__, **_system_record(system),
            "n": n, "steps": check_positive("steps", self.steps, integer=True),
            "dt": float(check_positive("dt", self.dt)), "seed": int(self.seed), "chunk": min(chunk, n),
            "dtype": self.dtype,
            "param_ranges": {k: [float(lo), float(hi)] for k, (lo, hi) in ranges.items()},
            "complete": False,
        }


def _system_record(system: ControlAffineSystem) -> dict:
    """What a store records of the system it was written with."""
    return {**_sampling(system), "system_class": import_path(system), "system_fingerprint": fingerprint(system)}


def _sampling(system):
    """The system's name, sizes and sampling boxes."""
    s_low, s_high = system.state_box()
    i_low, i_high = system.input_bounds
    return {"system": system.name, "n_x": system.n_x, "m": system.n_u,
            "state_low": np.asarray(s_low, float).tolist(), "state_high": np.asarray(s_high, float).tolist(),
            "input_low": np.asarray(i_low, float).tolist(), "input_high": np.asarray(i_high, float).tolist()}


def _system_differences(meta: dict, system: ControlAffineSystem) -> list[str]:
    """How `system` differs from the one the store of metadata `meta` was written with (its
    name, sizes, sampling boxes, and dynamics by fingerprint); empty if it is that system."""
    now = _sampling(system)
    diff = [f"{k} {meta[k]!r} (store) vs {now[k]!r} (now)" for k in ("system", "n_x", "m") if meta[k] != now[k]]
    if diff:
        return diff
    diff = [f"{k} {meta[k]} (store) vs {now[k]} (now)" for k in ("state_low", "state_high", "input_low", "input_high")
            if not np.allclose(meta[k], now[k], rtol=1e-12, atol=0.0)]
    try:
        check_fingerprint(system, {"class": meta["system_class"], "fingerprint": meta["system_fingerprint"]})
    except SystemIdentityError as err:
        diff.append(str(err))
    return diff


def n_chunks(meta: dict) -> int:
    """The number of chunks of trajectories of a store with metadata `meta`."""
    return -(-meta["n"] // meta["chunk"])


def array_names(meta: dict) -> list[str]:
    """The data arrays of a store with metadata `meta`, in the order of the columns of `done`."""
    return ["x", "u", *(f"params/{name}" for name in meta["param_ranges"])]


def _shapes(meta):
    K, S = meta["n"], meta["steps"]
    return {"x": (K, S + 1, meta["n_x"]), "u": (K, S, meta["m"]), **{f"params/{k}": (K,) for k in meta["param_ranges"]},
            "done": (n_chunks(meta), len(array_names(meta)))}


def _codecs():
    from zarr.codecs import Crc32cCodec, ZstdCodec

    return [ZstdCodec(level=1), Crc32cCodec()]


def _digest(meta: dict, name: str, index: int, values: np.ndarray) -> int:
    """The marker of chunk `index` of array `name` holding `values` (as stored) in the store of
    metadata `meta`: a 64-bit keyed digest, never 0 (0 is "not written")."""
    h = hashlib.blake2b(digest_size=8, key=bytes.fromhex(meta["store_id"]))
    h.update(f"{name}\0{index}\0{values.dtype.str}\0{values.shape}\0".encode())
    h.update(np.ascontiguousarray(values).tobytes())
    return int.from_bytes(h.digest(), "little") or 1


def create_store(path: str | os.PathLike, spec: StoreSpec, resume: bool = False) -> "zarr.Group":
    """Create the empty store `path` for `spec` (its arrays, no chunk written), or with `resume`
    open the existing one, refusing one whose run differs (naming each field that differs).
    Returns the zarr group. A path that exists is refused without `resume` (nothing deleted);
    so is a store larger than the free space of its disk (before compression). Temporary
    directories that killed creations of `path` left beside it (older than `ABANDONED_S`) are
    removed."""
    meta = spec.metadata()
    path = Path(path)
    if path.is_symlink() and not path.exists():
        raise InvalidInputError(f"{str(path)!r} is a symbolic link to {os.readlink(path)!r}, which does not exist: "
                                "remove the link or create the directory it points to")
    if path.exists():
        if not path.is_dir():
            raise InvalidInputError(f"{str(path)!r} is a file, not a data store (a NAME.zarr directory): remove it "
                                    "or choose another name")
        if not resume:
            raise InvalidInputError(f"{str(path)!r} exists: pass --resume (resume=True) to continue "
                                    "writing it, or remove it")
        group = _open_group(path, "r+")
        old = _metadata(path, group)
        diff = [f"{k} {old.get(k)!r} (store) vs {meta[k]!r} (now)" for k in IDENTITY if old.get(k) != meta[k]]
        diff = diff or _system_differences(old, spec.system)
        if diff:
            raise InvalidInputError(f"cannot resume {str(path)!r}: it was written by another run: " + "; ".join(diff))
        return group
    check_output_dir(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _sweep_abandoned(path)
    _check_free_space(path, meta)
    store_id = secrets.token_hex(16)
    with atomic_dir(path) as tmp:  # an interrupted creation leaves no half-made store at `path`
        _create_arrays(tmp, {**meta, "store_id": store_id})
    _CREATED_HERE.add(store_id)
    return _open_group(path, "r+")


def _check_free_space(path, meta):
    """Refuse a store whose arrays (uncompressed: zstd saves little on simulated states) exceed
    the free space of the disk it goes on."""
    values = sum(int(np.prod(shape)) for name, shape in _shapes(meta).items() if name != "done")
    need = values * np.dtype(meta["dtype"]).itemsize + 8 * int(np.prod(_shapes(meta)["done"]))
    free = shutil.disk_usage(path.parent).free
    if need > free:
        raise InvalidInputError(f"a store of n={meta['n']} trajectories x {meta['steps']} steps ({meta['dtype']}) "
                                f"needs about {_bytes(need)} before compression, but {str(path.parent)!r} has "
                                f"{_bytes(free)} free: lower n or steps, store float32, or free space")


def _bytes(n):
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.3g} {unit}"
        n /= 1000


def _sweep_abandoned(path):
    """Remove the temporary directories of creations of `path` (`atomic_dir`'s names) that a
    killed process left: ours by name, and not changed for `ABANDONED_S` s."""
    ours = re.compile(re.escape(f".{path.name}.") + r"[a-z0-9_]{8}\.tmp")
    now = time.time()
    with contextlib.suppress(OSError), os.scandir(path.parent) as entries:  # sweeping is a courtesy
        for entry in entries:
            if ours.fullmatch(entry.name) and entry.is_dir(follow_symlinks=False) \
                    and now - entry.stat(follow_symlinks=False).st_mtime > ABANDONED_S:
                shutil.rmtree(entry.path, ignore_errors=True)


def _create_arrays(path, meta):
    import zarr

    group = zarr.open_group(path, mode="w-")
    c = meta["chunk"]
    for name, shape in _shapes(meta).items():
        if name == "done":
            group.create_array(name, shape=shape, chunks=(1, shape[1]), dtype="uint64", fill_value=0)
        else:
            group.create_array(name, shape=shape, chunks=(c, *shape[1:]), dtype=meta["dtype"],
                               compressors=_codecs(), fill_value=np.nan)
    group.attrs[ATTRIBUTE] = meta


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Yield a temporary directory path beside `path`; rename it onto `path` (which must not
    exist) only if the block succeeds, else remove it. `InvalidInputError` if another process
    created `path` meanwhile."""
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
    umask = os.umask(0)
    os.umask(umask)
    try:
        tmp.chmod(0o777 & ~umask)  # the mode an ordinary mkdir gives, not mkdtemp's 0700
        yield tmp
        try:
            os.rename(tmp, path)
        except OSError as err:
            if err.errno not in (errno.EEXIST, errno.ENOTEMPTY, errno.ENOTDIR, errno.EISDIR):
                raise
            raise InvalidInputError(f"{str(path)!r} was created by another process while this one created it: "
                                    "let that one write it, or continue it with --resume (resume=True)") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


class Written(NamedTuple):
    """What `write_chunks` did: `written` chunks simulated and written, of which `repaired`
    (their indices) had been marked written but no longer matched their markers."""

    written: int
    repaired: list[int]


def write_chunks(path: str | os.PathLike, system: ControlAffineSystem, chunk_ids: Iterable[int] | None = None,
                 progress: bool = False, on_chunk: Callable[[int], None] | None = None) -> Written:
    """Simulate `system` (which must be the store's: `InvalidInputError` naming what differs)
    and write the chunks `chunk_ids` (all by default) of the store `path` that are not marked
    done or whose arrays no longer match their markers (these are read to check them); call
    `on_chunk(i)` after chunk `i` is written and marked. Memory is bounded by one chunk. A full
    or read-only disk raises `DataFileError` (the chunks written stay, marked, and a resumed
    run writes the rest). Returns what was written (`Written`)."""
    group = _open_group(Path(path), "r+")
    meta = _metadata(path, group)
    arrays = _arrays(path, group, meta)
    if not isinstance(system, ControlAffineSystem):
        raise InvalidInputError(f"system must be a kbjax system (kbjax.systems), got {type(system).__name__}")
    diff = _system_differences(meta, system)
    if diff:
        raise InvalidInputError(f"data store {str(path)!r} was written with another system ("
                                f"{meta['system_class']}): " + "; ".join(diff))
    check_system(system)
    ids = range(n_chunks(meta)) if chunk_ids is None else list(chunk_ids)
    marked = _marked(path, meta)
    check = [i for i in ids if marked[i]]
    with Progress(len(check), desc="check", unit="chunks", enabled=progress and bool(check)) as shown:
        repaired = []
        for i in check:
            if not _intact(path, arrays, meta, i):
                repaired.append(i)
            shown.update(1)
    todo = sorted([i for i in ids if not marked[i]] + repaired)
    sizes = {i: min(meta["chunk"], meta["n"] - i * meta["chunk"]) for i in todo}
    with Progress(sum(sizes.values()), desc="generate", unit="trajectories", enabled=progress) as shown:
        for i in todo:
            _write_chunk(path, arrays, meta, system, i)
            shown.update(sizes[i])
            if on_chunk is not None:
                on_chunk(i)
    return Written(len(todo), repaired)


def _intact(path, arrays, meta, i):
    """Whether every array's chunk `i` of the store matches its marker."""
    try:
        for column, name in enumerate(array_names(meta)):
            StoredArray(path, name, arrays[name], arrays["done"], column, meta).chunk(i)
    except DataFileError:
        return False
    return True


def _write_chunk(path, arrays, meta, system, i):
    """Simulate chunk `i` of the store `path` (its `arrays`, metadata `meta`) with `system`,
    write its arrays, then its marker."""
    start = i * meta["chunk"]
    size = min(meta["chunk"], meta["n"] - start)
    ranges = {k: tuple(v) for k, v in meta["param_ranges"].items()}
    x, u, p = simulate_chunk(system, ranges, meta["steps"], meta["dt"], meta["seed"], start, size)
    check_finite(f"the states simulated for chunk {i} (trajectories {start}..{start + size - 1})", x,
                 ("trajectory", "step", "component"))
    values = {"x": x, "u": u, **{f"params/{k}": v for k, v in p.items()}}
    rows = slice(start, start + size)
    try:
        digests = []
        for name in array_names(meta):
            stored = values[name].astype(meta["dtype"])
            arrays[name][rows] = stored
            digests.append(_digest(meta, name, i, stored))
        arrays["done"][i] = np.array(digests, np.uint64)
    except OSError as err:
        if err.errno in (errno.ENOSPC, errno.EDQUOT):
            why, fix = "the disk is full", "free space"
        elif err.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
            why, fix = f"the store is not writable ({os.strerror(err.errno)})", "make it writable"
        else:
            why, fix = str(err), "fix that"
        raise DataFileError(
            f"cannot write chunk {i} of {str(path)!r}: {why}; the {int(np.sum(_marked(path, meta)))} chunks "
            f"written are kept: {fix} and rerun with --resume (resume=True)"
        ) from None


def _marked(path, meta) -> np.ndarray:
    """`(n_chunks,)` bool: the chunks whose marker file exists, from one listing of the
    markers' directory (a store of many chunks is not read marker by marker)."""
    marked = np.zeros(n_chunks(meta), bool)
    try:
        with os.scandir(Path(path) / "done" / "c") as entries:
            ids = [int(e.name) for e in entries if e.name.isdigit()]
    except FileNotFoundError:
        return marked
    ids = [i for i in ids if i < len(marked)]
    marked[ids] = True
    return marked


def finish_store(path: str | os.PathLike) -> list[int]:
    """Mark the store `path` complete if every chunk is written; return the missing chunks."""
    group = _open_group(Path(path), "r+")
    meta = _metadata(path, group)
    missing = np.flatnonzero(~_marked(path, meta)).tolist()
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
    missing chunks and those that no longer match their markers. A store this call created is
    removed again if an error stops it before any chunk is written. Returns the store opened
    for reading."""
    with removed_if_unwritten(path):
        create_store(path, spec, resume)
        write_chunks(path, spec.system, progress=progress, on_chunk=on_chunk)
    finish_store(path)
    return open_store(path, system=spec.system)


@contextlib.contextmanager
def removed_if_unwritten(path: str | os.PathLike) -> Iterator[None]:
    """Remove the store `path` if a `KbjaxError` leaves the block while no chunk of it is
    marked written and this process created it (`create_store`, inside the block or before):
    an error leaves no empty store of ours behind (an interrupt does: a resumed run continues
    it), and a store another process created is never removed."""
    try:
        yield
    except KbjaxError:
        with contextlib.suppress(KbjaxError):  # a store too damaged to tell is left as it is
            meta = _metadata(path, _open_group(path, "r"))
            if meta["store_id"] in _CREATED_HERE and not _marked(path, meta).any():
                shutil.rmtree(path)
        raise


def _open_group(path, mode):
    import zarr

    if not Path(path).is_dir():
        what = "is a file, not a data store (a NAME.zarr directory)" if Path(path).exists() else "does not exist"
        raise DataFileError(f"data store {str(path)!r} {what}")
    try:
        return zarr.open_group(path, mode=mode)
    except Exception as err:  # zarr's errors for a foreign or damaged directory
        raise DataFileError(f"{str(path)!r} is not a readable zarr store ({err})") from None


def _metadata(path, group):
    meta = group.attrs.get(ATTRIBUTE)
    if isinstance(meta, dict) and isinstance(meta.get("format"), int) and meta["format"] < FORMAT:
        raise DataFileError(f"{str(path)!r} is a kbjax data store of format {meta['format']}, which this kbjax "
                            f"(format {FORMAT}) no longer reads: generate it again")
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DataFileError(f"{str(path)!r} is not a kbjax data store of format {FORMAT} "
                            f"(attribute {ATTRIBUTE!r}: {meta!r:.80})")
    missing = [k for k in _REQUIRED if k not in meta]
    if missing:
        raise DataFileError(f"data store {str(path)!r}: its metadata lacks {missing}")
    return meta


def _arrays(path, group, meta) -> dict:
    """`{name: zarr.Array}` of the store's arrays (`array_names` and `done`), each checked to
    have the shape its metadata gives; `DataFileError` naming an array that is missing, has
    another shape or damaged metadata."""
    arrays = {}
    for name, shape in _shapes(meta).items():
        try:
            array = group[name]
        except KeyError:
            array = None
        except Exception as err:  # zarr's and json's errors for a damaged NAME/zarr.json
            raise DataFileError(f"data store {str(path)!r}: the metadata of array {name!r} ({name}/zarr.json) is "
                                f"damaged ({type(err).__name__}: {str(err):.80})") from None
        got = getattr(array, "shape", None)
        if got != shape:
            raise DataFileError(f"data store {str(path)!r}: array {name!r} has shape {got}, but system "
                                f"{meta['system']!r} with n={meta['n']}, steps={meta['steps']} needs {shape}")
        arrays[name] = array
    return arrays


def _describe(ids, limit=10):
    shown = ", ".join(map(str, ids[:limit]))
    return f"{len(ids)} chunks ({shown}{', ...' if len(ids) > limit else ''})"


def _own_system(path, meta, system):
    """The system the store was written with: `system` or the registered system of its name,
    whichever is it (`_system_differences`); `None` if `system` is given but neither is; a
    `DataFileError` saying what to pass if neither is and `system` is `None`."""
    name = meta["system"]
    candidates = [system] if system is not None else []
    if name in SYSTEMS:
        candidates.append(get_system(name))
    for candidate in candidates:
        if not _system_differences(meta, candidate):
            return candidate
    if system is not None:
        return None
    which = "the registered one of that name" if name in SYSTEMS else "a registered one"
    raise DataFileError(f"data store {str(path)!r} was written with system {name!r} of class "
                        f"{meta['system_class']}, which is not {which}: pass it (open_store(path, system=...), "
                        f"load_dataset(path, system=...), kbjax identify --system {meta['system_class']})")


def open_store(path: str | os.PathLike, allow_incomplete: bool = False,
               system: ControlAffineSystem | None = None) -> "StoredDataset":
    """Open the store `path` for lazy reading. `system`: the system the store was written with
    when it is not a registered one (a user's class; `_own_system`). Refuses (`DataFileError`)
    a directory that is no kbjax store, a store whose arrays do not fit its metadata, one of an
    unknown system without `system`, and, unless `allow_incomplete`, a store not marked
    complete, naming its missing chunks."""
    group = _open_group(Path(path), "r")
    meta = _metadata(path, group)
    arrays = _arrays(path, group, meta)
    own = _own_system(path, meta, system)
    if not meta["complete"] and not allow_incomplete:
        missing = np.flatnonzero(~_marked(path, meta)).tolist()
        if missing:
            raise DataFileError(f"data store {str(path)!r} is incomplete: {_describe(missing)} of "
                                f"{n_chunks(meta)} not written (resume the run that writes it)")
        raise DataFileError(f"data store {str(path)!r}: every chunk is written, but the run that wrote it stopped "
                            "before marking it complete: rerun it with --resume (resume=True) to check its chunks "
                            "and mark it")
    return StoredDataset(str(path), arrays, meta, own)


class StoredArray:
    """A read-only float64 view of a stored array: `a[rows]` reads only the chunks it covers,
    each checked against its marker, and refuses a damaged, unwritten, moved or foreign one
    (`DataFileError` naming the array and the chunk)."""

    def __init__(self, path: str | os.PathLike, name: str, array: "zarr.Array", markers: "zarr.Array", column: int,
                 meta: dict) -> None:
        self._path, self._name, self._array, self._markers, self._column = path, name, array, markers, column
        self._meta, self._last = meta, (None, None)
        self.shape, self.ndim, self.dtype = array.shape, array.ndim, np.dtype(np.float64)

    def __len__(self):
        return self.shape[0]

    def chunk(self, i: int) -> np.ndarray:
        """The rows of chunk `i`, float64, after checking them against the chunk's marker."""
        if self._last[0] == i:
            return self._last[1]
        c, K = self._meta["chunk"], self.shape[0]
        where = f"data store {str(self._path)!r}: chunk {i} of array {self._name!r}"
        try:
            marker = int(self._markers[i, self._column])
            stored = np.asarray(self._array[i * c : min((i + 1) * c, K)])
        except (ValueError, RuntimeError, OSError) as err:  # a checksum or decompression error
            raise DataFileError(f"{where} (or its marker) is damaged ({err})") from None
        if marker == 0:
            raise DataFileError(f"{where} is not written (its marker is missing): resume the run that writes it")
        if np.all(np.isnan(stored)):
            raise DataFileError(f"{where} is missing (its file was removed), though marked written")
        if _digest(self._meta, self._name, i, stored) != marker:
            raise DataFileError(f"{where} is not the one written there: it was changed, moved from another chunk or "
                                "copied from another store (rerun the run that wrote it with --resume to rewrite it)")
        values = stored.astype(np.float64)
        if not np.all(np.isfinite(values)):
            raise DataFileError(f"{where} holds NaN/inf")
        self._last = (i, values)
        return values

    def __getitem__(self, key):
        """`a[rows]`, `a[rows, ...]` (slices, ints, integer arrays of rows) as numpy reads them;
        `a[traj, step]` with two integer arrays the elements `a[traj[k], step[k]]`."""
        first, rest = (key[0], key[1:]) if isinstance(key, tuple) else (key, ())
        K, c = self.shape[0], self._meta["chunk"]
        if isinstance(first, slice):
            rows = np.arange(*first.indices(K))
        else:
            rows = np.asarray(first)
            if rows.dtype.kind not in "iu" or np.any((rows < -K) | (rows >= K)):
                raise IndexError(f"rows {first!r:.60} out of range for {K} trajectories")
            rows = np.where(rows < 0, rows + K, rows)
        ids = np.unique(rows // c)
        if len(ids) == 0:
            return np.empty((0, *self.shape[1:]))[(slice(None), *rest)]
        block = np.concatenate([self.chunk(int(i)) for i in ids])
        local = np.searchsorted(ids, rows // c) * c + rows % c  # only the last chunk is short, and it is last
        return block[(local, *rest)]

    def __array__(self, dtype=None, copy=None):
        return self[:] if dtype is None else self[:].astype(dtype)


class StoredDataset:
    """A data set in a store, read lazily: the fields of a `Dataset` (`x`, `u`, `params` as
    `StoredArray`s), plus `chunk`, `dtype` and `path`; `blocks(size)` streams it and `load()`
    reads it whole into a `Dataset`. `plant`: the system the store was written with, or `None`
    if it was opened with a system that is not it."""

    def __init__(self, path: str, arrays: dict, meta: dict, plant: ControlAffineSystem | None) -> None:
        self.path, self.meta, self.plant = path, meta, plant
        stored = {name: StoredArray(path, name, arrays[name], arrays["done"], column, meta)
                  for column, name in enumerate(array_names(meta))}
        self.x, self.u = stored["x"], stored["u"]
        self.params = {k: stored[f"params/{k}"] for k in meta["param_ranges"]}
        self.dt, self.seed, self.system = meta["dt"], meta["seed"], meta["system"]
        self.chunk, self.dtype = meta["chunk"], meta["dtype"]
        self.param_ranges = {k: tuple(v) for k, v in meta["param_ranges"].items()}
        for name in ("state_low", "state_high", "input_low", "input_high"):
            setattr(self, name, np.asarray(meta[name]))

    valid = None  # a store holds simulated trajectories: every step is used

    @property
    def n_trajectories(self) -> int:
        return self.meta["n"]

    def own_system(self) -> ControlAffineSystem | None:
        """The system the data come from (`Dataset.own_system`): `plant`."""
        return self.plant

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
                       self.param_ranges, plant=self.plant)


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
