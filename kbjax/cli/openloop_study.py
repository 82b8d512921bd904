"""`kbjax openloop-study`: the open-loop prediction study (paper Table II, Fig. 2) of a checkpoint."""

import argparse
import json
import time
from pathlib import Path

from ..errors import InvalidInputError
from ..progress import add_quiet_option
from ..resources import MAX_ORDER
from ._models import add_allow_import_option, load_checkpoint
from ._output import emit
from ._types import nonnegative_int, positive_int, prediction_length


def _orders(text):
    try:
        orders = sorted({int(t) for t in text.split(",")})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated orders such as 0,1,2,3, got {text!r}") from None
    if orders[0] < 0 or orders[-1] > MAX_ORDER:
        raise argparse.ArgumentTypeError(f"orders must lie in [0, {MAX_ORDER}], got {text!r}")
    return orders


def add_parser(sub: "argparse._SubParsersAction") -> None:
    p = sub.add_parser(
        "openloop-study",
        help="open-loop prediction study of a model (paper Table II and Fig. 2)",
        description="Predict N fresh random trajectories of STEPS steps (the training distribution, "
        "another seed) with KBM, LKBM, NM, LLNM, the calibrated nominal model and the fitted nominal "
        "model (RK4 with the global mu, kappa fitted through the simulator to the first --fit-n "
        "trajectories of the checkpoint's training set, regenerated from its recorded seed, or read "
        "from a `kbjax fit-params` report with --fitted), and write table.md, "
        "openloop.json and error_propagation.png to DIR; table.md and openloop.json also hold the errors "
        "after each of --lengths prediction steps of KBM, the re-lifted KBM, NM and the calibrated nominal "
        "model, and their ratios to NM's, on --lengths-n fresh trajectories (same seed) as long as the "
        "longest length. With --orders, also identify KBMs of those "
        "derivative orders from --train-n trajectories drawn like the checkpoint's training set (its "
        "recorded seed and steps) and write order_sweep.md and order_sweep.png.",
    )
    p.add_argument("--model", required=True, help="checkpoint directory written by `kbjax identify`")
    add_allow_import_option(p)
    p.add_argument("--n", type=positive_int, default=1000, help="test trajectories (default 1000)")
    p.add_argument("--steps", type=positive_int, default=20, help="prediction steps (default 20)")
    p.add_argument("--seed", type=nonnegative_int, default=1, help="test-set seed, not the training seed (default 1)")
    p.add_argument("--lengths", type=prediction_length, nargs="+", default=None, metavar="STEPS",
                   help="prediction lengths of the by-length errors (default 10 20 40 60 80)")
    p.add_argument("--lengths-n", type=positive_int, default=200,
                   help="test trajectories of the by-length errors (default 200)")
    p.add_argument("--orders", type=_orders, default=None,
                   help=f"derivative orders to sweep, e.g. 0,1,2,3 (each at most {MAX_ORDER})")
    p.add_argument("--train-n", type=positive_int, default=10_000,
                   help="training trajectories for the order sweep (default 10000)")
    p.add_argument("--fit-n", type=positive_int, default=1000,
                   help="training trajectories the fitted nominal model is fitted to (default 1000)")
    p.add_argument("--fitted", help="JSON report of `kbjax fit-params`: take the fitted nominal model's "
                   "parameters from its global fit instead of fitting them")
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    add_quiet_option(p)
    p.set_defaults(run=run)


def _fitted_params(args, system, train):
    """`({name: value}, source)` of the fitted nominal model: from `--fitted`, else fitted to the
    first `--fit-n` trajectories of `train(n)` (the regenerated training set)."""
    if args.fitted is None:
        from ..fit_params import fit_params

        data = train(args.fit_n)
        fit = fit_params(data, progress=not args.quiet)
        return fit.global_params(), f"{args.fit_n} training trajectories, seed {data.seed}"
    try:
        params = json.loads(Path(args.fitted).read_text())["global"]["params"]
        values = {name: float(params[name]["estimate"]) for name in system.param_names}
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise InvalidInputError(f"--fitted {args.fitted!r} is not a readable `kbjax fit-params` report "
                                f"with global estimates of {list(system.param_names)} ({type(err).__name__}: {err})"
                                ) from None
    return values, f"`kbjax fit-params` report {args.fitted}"


def run(args: argparse.Namespace) -> None:
    from ..dataset import generate_dataset
    from ..io import check_output_dir
    from ..studies.figures import plot_error_propagation, plot_order_sweep
    from ..studies.openloop import (
        LENGTHS,
        by_length_json,
        by_length_table,
        calibrated_params,
        openloop_json,
        openloop_table,
        order_sweep,
        run_by_length,
        run_openloop,
        sweep_table,
    )
    from ..studies.report import write_json_report, write_markdown

    check_output_dir(args.out)
    start = time.perf_counter()
    kbm, meta = load_checkpoint(args)
    system, info = kbm.lifting.system, meta.get("info", {})
    train_seed = info.get("data_seed")
    if train_seed is not None and args.seed == train_seed:
        raise InvalidInputError(f"--seed {args.seed} is the training data's seed: the test set would "
                                "repeat training trajectories; choose another")
    ranges = info.get("data_param_ranges") or system.training_param_ranges()
    ranges = {k: tuple(v) for k, v in ranges.items()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def train(n):
        return generate_dataset(system, n, info.get("data_steps", 40), kbm.dt,
                                train_seed if train_seed is not None else 0, param_ranges=ranges)

    lengths = sorted(set(LENGTHS if args.lengths is None else args.lengths))
    cal = calibrated_params(system, ranges)
    fitted, fitted_source = _fitted_params(args, system, train)
    result = run_openloop(kbm, args.n, args.steps, args.seed, ranges, fitted)
    config = {"model": str(args.model), "rho": kbm.lifting.rho, "N": kbm.lifting.N, "dt": kbm.dt,
              "n": args.n, "steps": args.steps, "seed": args.seed, "train_seed": train_seed,
              "train_trajectories": info.get("data_trajectories"), "param_ranges": ranges,
              "calibrated_params": {k: float(getattr(cal, k)) for k in system.param_names},
              "fitted_params": fitted, "fitted_source": fitted_source, "lengths": lengths, "lengths_n": args.lengths_n}
    by_length = by_length_json(run_by_length(kbm, lengths, args.lengths_n, args.seed, ranges), lengths)
    report = openloop_json(result, config) | {"by_length": by_length}
    table = openloop_table(result, config) + "\n## Errors by prediction length\n\n" + by_length_table(by_length)
    plot_error_propagation(result.per_step, kbm.dt, out / "error_propagation.png")
    written = ["table.md", "openloop.json", "error_propagation.png"]
    if args.orders is not None:
        sweep = order_sweep(train(args.train_n), result.data, args.orders, progress=not args.quiet)
        floor = result.per_step["calibrated nominal"]
        report["order_sweep"] = sweep
        write_markdown(out / "order_sweep.md", sweep_table(sweep, result.mean["calibrated nominal"]))
        plot_order_sweep(sweep, kbm.dt, out / "order_sweep.png", floor)
        written += ["order_sweep.md", "order_sweep.png"]
    write_markdown(out / "table.md", table)
    write_json_report(out / "openloop.json", report)
    seconds = time.perf_counter() - start
    means = ", ".join(f"{name} {m['e_x0y0']:.2f}" for name, m in result.mean.items())
    longest = lengths[-1]
    ratios = ", ".join(f"{name} {r['e_x0y0'][longest]:.3f}" for name, r in by_length["ratio_to_NM"]["mean"].items())
    emit(args, f"wrote {out}/ ({', '.join(written)}): {args.n} trajectories x {args.steps} steps, mean e_x0y0 "
         f"(1e-4 m): {means}; e_x0y0 after {longest} steps / NM's: {ratios} ({seconds:.1f} s)",
         {"out": str(out), "files": written, "mean": result.mean, "by_length": by_length, "config": config,
          "time_s": seconds})
