"""`kbjax generate --out NAME.zarr`: a chunked store, written by one or several processes."""

import sys
import time
from typing import TYPE_CHECKING

from ._types import UsageError, nonnegative_int, positive_int
from ._workers import local_workers

if TYPE_CHECKING:
    import argparse

DTYPE_CHOICES = ("float64", "float32")


def is_store_path(path) -> bool:
    """Whether `path` names a chunked store (a `.zarr` directory) rather than a `.npz` file."""
    return str(path).rstrip("/").endswith(".zarr")


def add_store_options(p):
    """The options of `kbjax generate` that apply to a `.zarr` store only."""
    p.add_argument("--dtype", choices=DTYPE_CHOICES, default="float64",
                   help="storage type of a .zarr store (float32 halves it; stated in its metadata)")
    p.add_argument("--resume", action="store_true",
                   help="continue the interrupted .zarr store --out: write only its missing chunks, and rewrite "
                        "those that no longer match their markers (damaged, moved or copied in; every written "
                        "chunk is read to check it); refused if --n, --steps, --dt, --seed, --system, --chunk "
                        "or --dtype differ")
    p.add_argument("--local-processes", type=positive_int, default=1, metavar="N",
                   help="N processes on this machine write the chunks of a .zarr store, each on its own "
                        "cores (default 1)")
    p.add_argument("--num-processes", type=positive_int, metavar="N",
                   help="a .zarr store written by N processes (on one host or several, sharing its directory), "
                   "each started with its --process-id: process P writes chunks P, P+N, ...; process 0 creates "
                   "the store and marks it complete once every process's chunks are written")
    p.add_argument("--process-id", type=nonnegative_int, metavar="P", help="with --num-processes: this process's index")
    p.add_argument("--coordinator", metavar="HOST:PORT",
                   help="with --num-processes: also join a jax.distributed run with this coordinator (as "
                   "`kbjax montecarlo`; the processes need none to share the chunks)")


def check_npz_options(args):
    """Refuse the store-only options for a `.npz` output."""
    used = [flag for flag, on in (("--dtype float32", args.dtype != "float64"), ("--resume", args.resume),
                                  ("--local-processes", args.local_processes > 1),
                                  ("--num-processes", args.num_processes is not None),
                                  ("--process-id", args.process_id is not None),
                                  ("--coordinator", args.coordinator is not None)) if on]
    if used:
        raise UsageError(f"{', '.join(used)}: only for a chunked store (--out NAME.zarr), not {args.out!r}")


def check_process_options(args: "argparse.Namespace") -> None:
    """Refuse inconsistent multi-process options of a store."""
    if (args.num_processes is None) != (args.process_id is None):
        raise UsageError("--num-processes and --process-id go together")
    if args.coordinator is not None and args.num_processes is None:
        raise UsageError("--coordinator needs --num-processes and --process-id")
    if args.num_processes is not None and args.process_id >= args.num_processes:
        raise UsageError(f"--process-id must be below --num-processes {args.num_processes}")
    if args.num_processes is not None and args.local_processes > 1:
        raise UsageError("--local-processes and --num-processes exclude each other")


def run_store(args) -> dict:
    """Write the store `args.out`; returns what `kbjax generate` reports."""
    from ..errors import DataFileError
    from ..store import StoreSpec, create_store, finish_store, n_chunks, removed_if_unwritten, write_chunks
    from ._systems import resolve_system

    check_process_options(args)
    start = time.perf_counter()
    spec = StoreSpec(resolve_system(args.system), args.n, args.steps, args.dt, args.seed, chunk=args.chunk,
                     dtype=args.dtype)
    if args.num_processes is not None:
        return _run_one_of_several(args, spec, start)
    rerun = "rerun the same command" + ("" if args.resume else " with --resume")
    try:
        with removed_if_unwritten(args.out):
            meta = dict(create_store(args.out, spec, args.resume).attrs["kbjax_dataset"])
            if args.local_processes > 1:
                written = _write_in_processes(args.out, spec.system, args.system, n_chunks(meta),
                                              args.local_processes, progress=not args.quiet)
            else:
                written = write_chunks(args.out, spec.system, progress=not args.quiet)
    except KeyboardInterrupt:
        print(f"kbjax: the chunks written are kept in {args.out}: {rerun} to write the rest", file=sys.stderr)
        raise
    missing = finish_store(args.out)
    if missing:
        raise DataFileError(f"{args.out!r}: {len(missing)} chunks were not written; {rerun}")
    return {"time_s": time.perf_counter() - start, "chunks": n_chunks(meta), "dtype": args.dtype,
            "processes": args.local_processes, "chunks_written": written.written, "repaired": written.repaired}


def _run_one_of_several(args, spec, start) -> dict:
    """Process `args.process_id` of `args.num_processes`: process 0 creates (or resumes) the
    store, writes its chunks, waits for the others' and marks the store complete; any other
    waits for the store, checks it is this run's, and writes its chunks."""
    from ..store import create_store, n_chunks, wait_for_chunks, wait_for_store, write_chunks

    process, processes = args.process_id, args.num_processes
    if args.coordinator is not None:
        from ..montecarlo import init_distributed

        init_distributed(args.coordinator, processes, process)
    if process != 0:
        wait_for_store(args.out)
    group = create_store(args.out, spec, resume=args.resume or process != 0)
    chunks = n_chunks(group.attrs["kbjax_dataset"])
    written = write_chunks(args.out, spec.system, range(process, chunks, processes), progress=not args.quiet)
    if process == 0:
        wait_for_chunks(args.out)
    return {"time_s": time.perf_counter() - start, "chunks": chunks, "dtype": args.dtype,
            "processes": processes, "process_id": process, "chunks_written": written.written,
            "repaired": written.repaired}


def _write_in_processes(path, system, system_spec, chunks, processes, progress):
    """Chunks `p, p + processes, ...` written by process `p`: this one (0), with `system`, and
    `processes - 1` workers, each building the system from `system_spec` (`--system`), started,
    pinned and stopped by `local_workers` (which here needs no `jax.distributed`: the processes
    share nothing but the store, each writing its own chunks). Returns process 0's `Written`."""
    from ..store import write_chunks

    cmd = [sys.executable, "-c", "from kbjax.cli._store import worker_main; worker_main()", str(path), system_spec]
    with local_workers(cmd, processes):
        return write_chunks(path, system, range(0, chunks, processes), progress=progress)


def worker_main() -> None:
    """A worker of `_write_in_processes`: `argv = [path, system, "--coordinator", ADDRESS,
    "--num-processes", N, "--process-id", P]` (as `local_workers` starts it)."""
    from ..errors import KbjaxError
    from ..store import n_chunks, open_store, write_chunks
    from ._systems import resolve_system

    path, system, options = sys.argv[1], sys.argv[2], dict(zip(sys.argv[3::2], sys.argv[4::2]))
    process, processes = int(options["--process-id"]), int(options["--num-processes"])
    try:
        plant = resolve_system(system)
        chunks = n_chunks(open_store(path, allow_incomplete=True, system=plant).meta)
        write_chunks(path, plant, range(process, chunks, processes))
    except KbjaxError as err:
        print(f"kbjax: error: {err}", file=sys.stderr)
        sys.exit(1)
