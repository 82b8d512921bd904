"""`kbjax identify`: derivative lifting + bilinear EDMD on a data set, saved as a checkpoint."""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from ..progress import add_quiet_option
from ..resources import MAX_ORDER
from ._output import emit
from ._systems import SYSTEM_HELP, resolve_system, system_spec
from ._types import nonnegative_float, order, positive_int


def add_parser(sub: "argparse._SubParsersAction") -> None:
    p = sub.add_parser(
        "identify",
        help="identify a Koopman bilinear model (derivative lifting + bilinear EDMD)",
        description="Build the pruned derivative lifting of order --order from the nominal model, "
        "fit z+ = A z + B u + sum_j u_j H_j z to every step of the data set, and save the model "
        "as an orbax checkpoint directory.",
    )
    p.add_argument("--data", required=True, help="data set written by `kbjax generate`: a .npz file, or a "
                   ".zarr store (read chunk by chunk: memory bounded by --chunk); or any .npz of measured "
                   "trajectories with arrays x (K, S+1, n_x), u (K, S, m), dt, and optionally mask (K, S+1) "
                   "marking the measured states of episodes of different lengths")
    p.add_argument("--system", type=system_spec, default=None,
                   help="the nominal system the lifting is built on, at its nominal parameters: "
                   f"{SYSTEM_HELP} (default: the data set's own; measured data that do not name one need it)")
    p.add_argument("--order", type=order, default=2, help=f"derivative order rho (default 2, at most {MAX_ORDER}; "
                   "the raw lifting grows like (m+1)^(rho+1), and a job that needs more memory than is available "
                   "is refused)")
    p.add_argument("--ridge", type=nonnegative_float, default=0.0, help="Tikhonov regularization (default 0)")
    p.add_argument("--chunk", type=positive_int, default=1000, help="trajectories per batch (bounds memory)")
    p.add_argument("--out", required=True, help="output checkpoint directory (replaced if it exists)")
    p.add_argument("--local-processes", type=positive_int, default=1, metavar="N",
                   help="N processes on this machine, each on its own cores, accumulate a share of the chunks; "
                   "their sums are added here (the model of one process, up to rounding; default 1)")
    add_quiet_option(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> None:
    from ..checkpoint import check_checkpoint_path, save_model
    from ..dataset import load_dataset
    from ..identify import identify
    from ..provenance import versions
    check_checkpoint_path(args.out)
    start = time.perf_counter()
    nominal = None if args.system is None else resolve_system(args.system)
    fit = {"ridge": args.ridge, "chunk": args.chunk, "progress": not args.quiet, "nominal": nominal}
    if args.local_processes > 1:
        data, model, report = _identify_in_processes(args, fit)
    else:
        data = load_dataset(args.data, system=nominal)
        model, report = identify(data, args.order, **fit)
    produced_by = versions()
    info = {"data_seed": data.seed, "data_trajectories": data.n_trajectories, "data_steps": data.steps,
            "data_param_ranges": data.param_ranges, "report": report, "versions": produced_by}
    save_model(args.out, model, info)
    report["identify_s"] = time.perf_counter() - start
    r = report
    emit(args, f"wrote {args.out}: KBM of order rho = {r['rho']}, N = {r['N']} lifted states (of {r['n_raw']}), "
         f"fitted to {r['n_samples']} samples, condition number {r['condition_number']:.3g} "
         f"({r['identify_s']:.1f} s)",
         {"out": str(args.out), **{k: r[k] for k in ("N", "n_raw", "rho", "n_samples", "condition_number",
                                                      "identify_s")}, "versions": produced_by})


def _identify_in_processes(args, fit):
    """`(data, model, report)` of `identify` with the blocks split between this process (part 0)
    and `args.local_processes - 1` workers (`worker_main`), which write their sums to files
    that this process adds in process order: no collectives."""
    from ..dataset import load_dataset
    from ..identify import Share, identify
    from ._workers import local_workers

    n = args.local_processes
    with tempfile.TemporaryDirectory(prefix="kbjax-identify-") as parts:
        cmd = [sys.executable, "-c", "from kbjax.cli.identify import worker_main; worker_main()", args.data, parts,
               str(args.order), str(args.chunk), args.system or ""]
        with local_workers(cmd, n):
            data = load_dataset(args.data, system=fit["nominal"])
            model, report = identify(data, args.order, **fit,
                                     share=Share((0, n), lambda eqs: _add_parts(eqs, Path(parts), n)))
    return data, model, report


def _part_file(parts, i):
    return Path(parts) / f"part{i}.npz"


def _add_parts(eqs, parts, n, poll_s=0.1):
    """`eqs` plus the sums of workers `1 .. n-1`, waiting for their files (a worker that fails
    raises its `WorkerError`)."""
    import numpy as np

    from ._workers import failed_worker

    for i in range(1, n):
        while not _part_file(parts, i).exists():
            failed = failed_worker()
            if failed is not None:
                raise failed
            time.sleep(poll_s)
        with np.load(_part_file(parts, i)) as part:
            eqs.add((part["G"], part["R"], part["T"]), int(part["count"]), (part["lower"], part["upper"]))
    return eqs


def worker_main() -> None:
    """A worker of `_identify_in_processes`: `argv = [data, parts_dir, order, chunk, system,
    "--coordinator", ADDRESS, "--num-processes", N, "--process-id", P]` (as `local_workers`
    starts it); writes the sums of part `P` of `N` to `parts_dir/partP.npz`."""
    import numpy as np

    from ..dataset import load_dataset
    from ..errors import KbjaxError
    from ..identify import normal_equations
    from ._systems import resolve_system
    from ._workers import exit_with_parent

    exit_with_parent()
    data_path, parts, order, chunk, system = sys.argv[1:6]
    options = dict(zip(sys.argv[6::2], sys.argv[7::2]))
    process, processes = int(options["--process-id"]), int(options["--num-processes"])
    try:
        nominal = resolve_system(system) if system else None
        _, eqs, _, _ = normal_equations(load_dataset(data_path, system=nominal), int(order), int(chunk),
                                        nominal=nominal,
                                        part=(process, processes))
    except KbjaxError as err:
        print(f"kbjax: error: {err}", file=sys.stderr)
        sys.exit(1)
    tmp = _part_file(parts, process).with_suffix(".tmp.npz")
    np.savez(tmp, G=eqs.G, R=eqs.R, T=eqs.T, count=eqs.count, lower=eqs.lower, upper=eqs.upper)
    os.replace(tmp, _part_file(parts, process))
