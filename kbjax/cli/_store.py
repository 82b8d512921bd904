"""`kbjax generate --out NAME.zarr`: a chunked store, written by one or several processes."""

import sys
import time

from ._types import positive_int
from ._workers import local_workers

DTYPE_CHOICES = ("float64", "float32")


def is_store_path(path) -> bool:
    """Whether `path` names a chunked store (a `.zarr` directory) rather than a `.npz` file."""
    return str(path).rstrip("/").endswith(".zarr")


def add_store_options(p):
    """The options of `kbjax generate` that apply to a `.zarr` store only."""
    p.add_argument("--dtype", choices=DTYPE_CHOICES, default="float64",
                   help="storage type of a .zarr store (float32 halves it; stated in its metadata)")
    p.add_argument("--resume", action="store_true",
                   help="continue the interrupted .zarr store --out: write only its missing chunks "
                        "(refused if --n, --steps, --dt, --seed, --system, --chunk or --dtype differ)")
    p.add_argument("--local-processes", type=positive_int, default=1, metavar="N",
                   help="N processes on this machine write the chunks of a .zarr store, each on its own "
                        "cores (default 1)")


def check_npz_options(args):
    """Refuse the store-only options for a `.npz` output."""
    from ._types import UsageError

    used = [flag for flag, on in (("--dtype float32", args.dtype != "float64"), ("--resume", args.resume),
                                  ("--local-processes", args.local_processes > 1)) if on]
    if used:
        raise UsageError(f"{', '.join(used)}: only for a chunked store (--out NAME.zarr), not {args.out!r}")


def run_store(args) -> dict:
    """Write the store `args.out`; returns what `kbjax generate` reports."""
    from ..errors import DataFileError
    from ..store import StoreSpec, create_store, finish_store, n_chunks, write_chunks
    from ._systems import resolve_system

    start = time.perf_counter()
    spec = StoreSpec(resolve_system(args.system), args.n, args.steps, args.dt, args.seed, chunk=args.chunk,
                     dtype=args.dtype)
    meta = dict(create_store(args.out, spec, args.resume).attrs["kbjax_dataset"])
    try:
        if args.local_processes > 1:
            _write_in_processes(args.out, n_chunks(meta), args.local_processes, progress=not args.quiet)
        else:
            write_chunks(args.out, progress=not args.quiet)
    except KeyboardInterrupt:
        print(f"kbjax: the chunks written are kept in {args.out}: rerun the same command with --resume "
              "to write the rest", file=sys.stderr)
        raise
    missing = finish_store(args.out)
    if missing:
        raise DataFileError(f"{args.out!r}: {len(missing)} chunks were not written; rerun with --resume")
    return {"time_s": time.perf_counter() - start, "chunks": n_chunks(meta), "dtype": args.dtype,
            "processes": args.local_processes}


def _write_in_processes(path, chunks, processes, progress):
    """Chunks `p, p + processes, ...` written by process `p`: this one (0) and `processes - 1`
    workers started, pinned and stopped by `local_workers` (which here needs no
    `jax.distributed`: the processes share nothing but the store, each writing its own chunks)."""
    from ..store import write_chunks

    cmd = [sys.executable, "-c", "from kbjax.cli._store import worker_main; worker_main()", str(path)]
    with local_workers(cmd, processes):
        write_chunks(path, range(0, chunks, processes), progress=progress)


def worker_main():
    """A worker of `_write_in_processes`: `argv = [path, "--coordinator", ADDRESS,
    "--num-processes", N, "--process-id", P]` (as `local_workers` starts it)."""
    from ..errors import KbjaxError
    from ..store import n_chunks, open_store, write_chunks

    path, options = sys.argv[1], dict(zip(sys.argv[2::2], sys.argv[3::2]))
    process, processes = int(options["--process-id"]), int(options["--num-processes"])
    try:
        chunks = n_chunks(open_store(path, allow_incomplete=True).meta)
        write_chunks(path, range(process, chunks, processes))
    except KbjaxError as err:
        print(f"kbjax: error: {err}", file=sys.stderr)
        sys.exit(1)
