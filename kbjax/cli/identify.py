"""`kbjax identify`: derivative lifting + bilinear EDMD on a data set, saved as a checkpoint."""

import json
import sys
import time

from ._types import nonnegative_float, nonnegative_int, positive_int


def add_parser(sub):
    p = sub.add_parser(
        "identify",
        help="identify a Koopman bilinear model (derivative lifting + bilinear EDMD)",
        description="Build the pruned derivative lifting of order --order from the nominal model, "
        "fit z+ = A z + B u + sum_j u_j H_j z to every step of the data set, and save the model "
        "as an orbax checkpoint directory.",
    )
    p.add_argument("--data", required=True, help="data set .npz written by `kbjax generate`")
    p.add_argument("--order", type=nonnegative_int, default=2, help="derivative order rho (default 2)")
    p.add_argument("--ridge", type=nonnegative_float, default=0.0, help="Tikhonov regularization (default 0)")
    p.add_argument("--chunk", type=positive_int, default=1000, help="trajectories per batch (bounds memory)")
    p.add_argument("--out", required=True, help="output checkpoint directory (replaced if it exists)")
    p.set_defaults(run=run)


def run(args):
    from ..checkpoint import check_checkpoint_path, save_model
    from ..dataset import load_dataset
    from ..identify import identify
    from ..provenance import versions

    check_checkpoint_path(args.out)
    start = time.perf_counter()
    data = load_dataset(args.data)
    model, report = identify(data, args.order, ridge=args.ridge, chunk=args.chunk, progress=sys.stderr.isatty())
    produced_by = versions()
    info = {"data_seed": data.seed, "data_trajectories": data.n_trajectories, "data_steps": data.steps,
            "data_param_ranges": data.param_ranges, "report": report, "versions": produced_by}
    save_model(args.out, model, info)
    report["identify_s"] = time.perf_counter() - start
    print(json.dumps({"out": str(args.out), **{k: report[k] for k in
                      ("N", "n_raw", "rho", "n_samples", "condition_number", "identify_s")},
                      "versions": produced_by}))
