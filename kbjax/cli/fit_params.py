"""`kbjax fit-params`: fit the physical parameters of a data set's system through the simulator."""

import argparse
import time

from ..errors import InvalidInputError
from ..progress import add_quiet_option
from ._output import emit
from ._types import UsageError, check_distinct_files, positive_int


def _mode(text):
    """`NAME=MODE` -> `(NAME, MODE)`, MODE a float if it reads as one (`fit_params` checks it)."""
    name, sep, mode = text.partition("=")
    if not sep or not name or not mode:
        raise argparse.ArgumentTypeError(f"expected NAME=MODE (global, per-trajectory or a number), got {text!r}")
    try:
        return name, float(mode)
    except ValueError:
        return name, mode


def add_parser(sub: "argparse._SubParsersAction") -> None:
    p = sub.add_parser(
        "fit-params",
        help="fit the physical parameters (global, and per trajectory) through the RK4 simulator",
        description="Re-simulate every trajectory of the data set from its recorded initial state "
        "under its recorded inputs and fit the system's parameters to the mean squared state error "
        "(Gauss-Newton, forward-mode Jacobians). Always fits one global value of each parameter; "
        "with --per-trajectory then fits per-trajectory values, starting from the global ones: the "
        "first parameter (tractor-trailer: mu) per trajectory and the others global unless --mode "
        "says otherwise. Writes a JSON report with the estimates, their spread, the errors against "
        "the true parameters stored in the data set and the number of poorly conditioned trajectories.",
    )
    p.add_argument("--data", required=True, help="data set .npz written by `kbjax generate`")
    p.add_argument("--out", required=True, help="output JSON report")
    p.add_argument("--per-trajectory", action="store_true", help="also fit per-trajectory values")
    p.add_argument("--mode", type=_mode, action="append", default=[], metavar="NAME=MODE",
                   help="mode of one parameter in the per-trajectory fit: global, per-trajectory, or a "
                   "number that fixes it in both fits (e.g. kappa=per-trajectory, kappa=0.94); repeatable")
    p.add_argument("--batch", type=positive_int, default=5000,
                   help="trajectories per chunk (bounds memory; default 5000)")
    p.add_argument("--max-iter", type=positive_int, default=20, help="Gauss-Newton passes over the data (default 20)")
    p.add_argument("--out-npz", help="also write per-trajectory arrays (estimates, information, true values, loss)")
    add_quiet_option(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> None:
    from ..dataset import load_dataset
    from ..fit_params import MODES, GaussNewtonSettings, fit_params, summarize
    from ..io import check_writable, save_npz, write_json
    from ..provenance import versions

    start = time.perf_counter()
    check_distinct_files({"--data": args.data, "--out": args.out, "--out-npz": args.out_npz})
    check_writable(args.out)
    if args.out_npz is not None:
        check_writable(args.out_npz)
    data = load_dataset(args.data)
    names = data.params.keys()
    modes = dict(args.mode)
    unknown = sorted(set(modes) - set(names))
    if unknown:
        raise InvalidInputError(f"--mode names unknown parameters {unknown}; the data set has {list(names)}")
    bad = {name: mode for name, mode in modes.items() if isinstance(mode, str) and mode not in MODES}
    if bad:
        raise UsageError(f"--mode must give one of {list(MODES)} or a number, got {bad}")
    first = next(iter(names))
    per_modes = {name: modes.get(name, "per-trajectory" if name == first else "global") for name in names}
    if args.per_trajectory and "per-trajectory" not in per_modes.values():
        raise UsageError(f"--per-trajectory needs a per-trajectory parameter, but --mode gives {per_modes}")
    global_modes = {name: mode if not isinstance(mode, str) else "global" for name, mode in per_modes.items()}

    progress = not args.quiet
    settings = GaussNewtonSettings(batch=args.batch, max_iter=args.max_iter)
    fit = fit_params(data, global_modes, settings=settings, progress=progress)
    report = {"data": str(args.data), "data_seed": data.seed, "n_trajectories": data.n_trajectories,
              "steps": data.steps, "dt": data.dt, "global": summarize(fit, data.params)}
    if args.per_trajectory:
        init = {n: v for n, v in fit.params.items() if isinstance(per_modes[n], str)}
        fit = fit_params(data, per_modes, init=init, settings=settings, progress=progress)
        report["per_trajectory"] = summarize(fit, data.params)
    report["time_s"] = time.perf_counter() - start
    report["versions"] = versions()
    write_json(args.out, report)
    if args.out_npz is not None:
        arrays = {"loss": fit.loss, "well_conditioned": fit.well_conditioned}
        for name, info in fit.information.items():
            arrays.update({name: fit.params[name], f"{name}_information": info, f"{name}_true": data.params[name]})
        save_npz(args.out_npz, **arrays)
    brief = {"out": str(args.out), "global": {n: e["estimate"] for n, e in report["global"]["params"].items()}}
    if args.per_trajectory:
        per = report["per_trajectory"]
        brief["per_trajectory"] = {n: {k: e[k] for k in ("mean", "std")} | {"mae": e["vs_true"]["mae"]}
                                   for n, e in per["params"].items() if e["mode"] == "per-trajectory"}
        brief["n_poorly_conditioned"] = per["n_poorly_conditioned"]
    brief["time_s"] = report["time_s"]
    line = ", ".join(f"{n} {v:.4f}" for n, v in brief["global"].items())
    if args.per_trajectory:
        line += "; per trajectory " + ", ".join(f"{n} mean {e['mean']:.4f} std {e['std']:.4f} (MAE vs true "
                                                  f"{e['mae']:.2g})" for n, e in brief["per_trajectory"].items())
        line += f", {brief['n_poorly_conditioned']} poorly conditioned"
    emit(args, f"wrote {args.out}: global {line} ({brief['time_s']:.1f} s)", brief)
