"""`kbjax identify`: derivative lifting + bilinear EDMD on a data set, saved as a checkpoint."""

import time

from ..progress import add_quiet_option
from ..resources import MAX_ORDER
from ._output import emit
from ._systems import SYSTEM_HELP, resolve_system, system_spec
from ._types import nonnegative_float, order, positive_int


def add_parser(sub):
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
    add_quiet_option(p)
    p.set_defaults(run=run)


def run(args):
    from ..checkpoint import check_checkpoint_path, save_model
    from ..dataset import load_dataset
    from ..identify import identify
    from ..provenance import versions
    check_checkpoint_path(args.out)
    start = time.perf_counter()
    nominal = None if args.system is None else resolve_system(args.system)
    data = load_dataset(args.data, system=nominal)
    model, report = identify(data, args.order, ridge=args.ridge, chunk=args.chunk, progress=not args.quiet,
                             nominal=nominal)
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
