"""`kbjax tracking-study`: the closed-loop tracking study (paper Table III, Fig. 3-4)."""

import argparse
import time

from ..progress import add_quiet_option
from ..shipped import shipped_model_path
from ._output import emit
from ._types import positive_float, positive_int


def add_parser(sub: "argparse._SubParsersAction") -> None:
    p = sub.add_parser(
        "tracking-study",
        help="closed-loop tracking study: K-BMPC, NMPC, LMPC and the oracle NMPC on one reference",
        description="Track a reference with K-BMPC (the identified model), nominal NMPC, LMPC and an "
        "oracle NMPC that knows the plant's mu and kappa; write table.md, tracking.json and figures.",
    )
    p.add_argument("--reference", required=True, help="reference .npz written by `kbjax plan`")
    p.add_argument("--model", default=str(shipped_model_path()),
                   help="KBM checkpoint directory (default: the shipped tractor_trailer_rho2)")
    p.add_argument("--mu", type=positive_float, default=0.98, help="plant's longitudinal slip (default 0.98)")
    p.add_argument("--kappa", type=positive_float, default=0.94, help="plant's side slip (default 0.94)")
    p.add_argument("--horizon", type=positive_int, default=20,
                   help="prediction horizon N_p in steps (default 20, the paper's)")
    p.add_argument("--out", required=True, help="output directory")
    add_quiet_option(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> None:
    from ..checkpoint import load_model
    from ..io import check_output_dir
    from ..mpc import MPCConfig
    from ..planning import load_reference
    from ..studies.tracking import run_tracking_study, write_study
    from ..systems import TractorTrailer

    check_output_dir(args.out)
    start = time.perf_counter()
    system = TractorTrailer()
    system.check_params(system.make_params(mu=args.mu, kappa=args.kappa))
    reference = load_reference(args.reference)
    kbm, _ = load_model(args.model, system=system)
    results = run_tracking_study(reference, kbm, system, args.mu, args.kappa, config=MPCConfig(horizon=args.horizon),
                                 progress=not args.quiet)
    write_study(results, args.out, walls=reference.walls, footprint=reference.footprint)
    seconds = time.perf_counter() - start
    errors = ", ".join(f"{row} {r.metrics['e_x0y0']:.4f}" for row, r in results.items())
    emit(args, f"wrote {args.out}/ (table.md, tracking.json, path.png, errors.png, inputs.png, cost_time.png): "
         f"mean e_x0y0 (m) {errors} ({seconds:.0f} s)",
         {"out": args.out, "metrics": {row: r.metrics for row, r in results.items()}, "time_s": seconds})
