"""`kbjax generate`: the identification data set (see `kbjax.dataset` for the distribution)."""

import argparse
import time

from ..progress import add_quiet_option
from ..resources import DT_RANGE
from ._output import emit
from ._store import add_store_options, check_npz_options, is_store_path, run_store
from ._systems import SYSTEM_HELP, resolve_system, system_spec
from ._types import nonnegative_int, positive_int, sampling_time


def add_parser(sub: "argparse._SubParsersAction") -> None:
    p = sub.add_parser(
        "generate",
        help="generate the identification data set (RK4 rollouts from random states and inputs)",
        description="Simulate N random trajectories of STEPS RK4 steps with per-trajectory slip "
        "parameters and save them as .npz (arrays x (N, STEPS+1, n_x), u (N, STEPS, m), one array "
        "per parameter, dt, seed, system and the sampling bounds).",
    )
    p.add_argument("--n", type=positive_int, default=50_000,
                   help="number of trajectories (default 50000; a data set larger than the available memory is "
                   "refused)")
    p.add_argument("--steps", type=positive_int, default=40, help="steps per trajectory (default 40)")
    p.add_argument("--dt", type=sampling_time, default=0.05,
                   help=f"sampling time in s (default 0.05; in [{DT_RANGE[0]:g}, {DT_RANGE[1]:g}])")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="random seed (default 0)")
    p.add_argument("--system", type=system_spec, default="tractor_trailer",
                   help=f"system to simulate: {SYSTEM_HELP} (default tractor_trailer)")
    p.add_argument("--chunk", type=positive_int, default=10_000, help="trajectories per batch (bounds memory)")
    p.add_argument("--out", required=True, help="output .npz file, or a chunked store NAME.zarr (a directory "
                   "written chunk by chunk as simulated: memory bounded by --chunk, whatever --n)")
    add_store_options(p)
    add_quiet_option(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> None:
    if is_store_path(args.out):
        info = run_store(args)
        share = "" if "process_id" not in info else \
            f" (process {info['process_id']} of {info['processes']} wrote {info['chunks_written']})"
        if info["repaired"]:
            share += f"; rewrote {len(info['repaired'])} damaged chunks {info['repaired'][:10]}"
        emit(args, f"wrote {args.out}: {args.n} trajectories x {args.steps} steps in {info['chunks']} chunks{share}, "
             f"dt={args.dt} s, seed={args.seed}, {args.dtype} ({info['time_s']:.1f} s)",
             {"out": args.out, "system": args.system, "n": args.n, "steps": args.steps, "dt": args.dt,
              "seed": args.seed, **info})
        return
    check_npz_options(args)
    from ..dataset import generate_dataset, save_dataset
    from ..io import check_writable

    check_writable(args.out)
    start = time.perf_counter()
    data = generate_dataset(resolve_system(args.system), args.n, args.steps, args.dt, args.seed,
                            chunk=args.chunk, progress=not args.quiet)
    save_dataset(args.out, data)
    seconds = time.perf_counter() - start
    emit(args, f"wrote {args.out}: {args.n} trajectories x {args.steps} steps, dt={args.dt} s, seed={args.seed} "
         f"({seconds:.1f} s)", {"out": args.out, "system": args.system, "n": args.n, "steps": args.steps,
                                "dt": args.dt, "seed": args.seed, "time_s": seconds})
