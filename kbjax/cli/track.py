"""`kbjax track`: closed-loop tracking of a reference by K-BMPC, LMPC or NMPC (`kbjax.closed_loop`)."""

import argparse
from pathlib import Path

from ..errors import RunFailedError
from ..progress import add_quiet_option
from ..resources import MAX_HORIZON
from ..shipped import shipped_model_path
from ._config import CONFIG_HELP, command_horizon, command_mpc_config, read_config
from ._models import KBM_CONTROLLERS, load_run
from ._output import emit
from ._systems import SYSTEM_HELP, system_spec
from ._types import (
    MOVES_HELP,
    UsageError,
    add_relift_option,
    check_distinct_files,
    check_plot_path,
    check_relift,
    horizon,
    moves,
    nonnegative_int,
    positive_float,
    positive_int,
)

CONTROLLER_NAMES = ("kbmpc", "kbmpc-adaptive", "lmpc", "nmpc")
# The tractor-trailer's tracking errors the summary line prints, with their units; any other
# system's line prints e_max (the largest output error, in the outputs' own units).
TRACTOR_ERRORS = (("e_x0y0", "m"), ("e_x1y1", "m"), ("e_th0", "rad"), ("e_th1", "rad"))


def add_parser(sub: "argparse._SubParsersAction") -> None:
    p = sub.add_parser(
        "track",
        help="track a reference in closed loop with K-BMPC, LMPC or NMPC and write the metrics",
        description="Run a controller against the RK4 plant of --system (default: the system of --model's "
        "checkpoint, else the tractor-trailer, with slip mu, kappa) along a reference (written by `kbjax plan`, or "
        "any file of the system's outputs), every 0.05 s, and write the tracking metrics (the tractor-trailer's "
        "e_x0y0, e_x1y1 in m, e_th0, e_th1 in rad; for every system e_max, mean_cost, solve_ms_median/p95/max, "
        "qp_failures, max_constraint_violation, steps, ...) and `status` as JSON (standard JSON: a NaN/inf metric "
        "is written as null and listed under non_finite_written_as_null). A run in which every step's QP failed "
        "writes the file and then exits with an error.",
    )
    p.add_argument("--reference", required=True, help="reference .npz: written by `kbjax plan`, or any with y (T, n_y) "
                   "of the system's outputs and t or dt, optionally x0 (see kbjax.planning.load_reference)")
    p.add_argument("--system", type=system_spec, metavar="NAME|module:Class",
                   help=f"the plant and nominal model: {SYSTEM_HELP} (default: the system --model's checkpoint "
                   "records, else tractor_trailer)")
    p.add_argument("--controller", required=True, choices=CONTROLLER_NAMES,
                   help="kbmpc: the identified KBM (needs --model); kbmpc-adaptive: K-BMPC with a parametric "
                   "KBM family over the model's lifting at an online estimate of mu, kappa (needs --model); "
                   "lmpc, nmpc: the nominal model")
    p.add_argument("--model", help="checkpoint directory of the KBM (written by `kbjax identify`)")
    p.add_argument("--mu", type=positive_float, help="tractor-trailer: plant's longitudinal slip (default: drawn "
                   "from U[0.97, 0.99])")
    p.add_argument("--kappa", type=positive_float, help="tractor-trailer: plant's side slip (default 0.94)")
    p.add_argument("--seed", type=nonnegative_int, default=0,
                   help="seed of the plant's drawn parameters (the tractor-trailer's mu; any other system's from its "
                   "training_param_ranges(); default 0)")
    p.add_argument("--oracle", action="store_true",
                   help="lmpc/nmpc predict with the plant's true mu, kappa (a lower bound)")
    p.add_argument("--steps", type=positive_int, help="track only the first STEPS steps of the reference")
    p.add_argument("--horizon", type=horizon,
                   help=f"prediction horizon N_p in steps (default: --config's, else 20, the paper's; at most "
                   f"{MAX_HORIZON})")
    p.add_argument("--moves", type=moves, help=MOVES_HELP)
    p.add_argument("--config", metavar="FILE.json", help=CONFIG_HELP)
    p.add_argument("--precision", choices=("float64", "float32"), default="float64",
                   help="kbmpc: the arithmetic of its jitted linearization, condensing and update (default "
                   "float64; float32 is faster on a CPU, see kbjax.mpc.precision); OSQP solves in float64")
    add_relift_option(p)
    p.add_argument("--family-n", type=positive_int, default=5000,
                   help="kbmpc-adaptive: trajectories its parametric family is identified on (default 5000)")
    p.add_argument("--out", required=True, help="output .json file")
    p.add_argument("--plot", help="tractor-trailer: also draw paths, errors, inputs, cost and solve time to this "
                   "image file")
    add_quiet_option(p)
    p.set_defaults(run=run)


def _check_args(args):
    from ..io import check_writable

    check_distinct_files({"--reference": args.reference, "--out": args.out, "--plot": args.plot})
    check_writable(args.out)
    if args.controller in KBM_CONTROLLERS and args.model is None:
        raise UsageError(f"--controller {args.controller} needs --model CKPT_DIR "
                         f"(e.g. the shipped model {shipped_model_path()})")
    if args.controller not in KBM_CONTROLLERS and args.model is not None:
        raise UsageError(f"--model applies to --controller kbmpc and kbmpc-adaptive only, not {args.controller}")
    if args.oracle and args.controller in KBM_CONTROLLERS:
        raise UsageError("--oracle applies to lmpc and nmpc only")
    if args.precision == "float32" and args.controller != "kbmpc":
        raise UsageError(f"--precision float32 applies to --controller kbmpc only, not {args.controller}")
    args.tuning = {} if args.config is None else read_config(args.config)
    check_relift(args.relift, command_horizon(args), args.controller == "kbmpc", args.precision)
    if args.plot is not None:
        check_plot_path(args.plot)


def run(args: argparse.Namespace) -> None:
    _check_args(args)
    from ..closed_loop import LoopOptions, draw_params, run_closed_loop
    from ..io import atomic_path, write_json
    from ..mpc import kbmpc, lmpc, nmpc, nmpc_config
    from ..planning.reference import initial_state
    from ..provenance import versions
    from ..systems import TractorTrailer

    system, model, ref = load_run(args.system, args.model, args.reference)
    if args.plot is not None and not isinstance(system, TractorTrailer):
        raise UsageError(f"--plot draws the tractor-trailer's paths; it has no figure for system {system.name!r}")
    given = {k: v for k, v in (("mu", args.mu), ("kappa", args.kappa)) if v is not None}
    params, values = draw_params(system, args.seed, **given)
    config = command_mpc_config(args, system)
    if args.controller == "kbmpc":
        controller = kbmpc(model, config, precision=args.precision, relift=args.relift)
    elif args.controller == "kbmpc-adaptive":
        from ..mpc.adaptive import kbmpc_adaptive
        from ..parametric import build_family

        controller = kbmpc_adaptive(build_family(model.lifting, ref.dt, n=args.family_n)[0], config)
    elif args.controller == "lmpc":
        controller = lmpc(system, ref.dt, config, params=params if args.oracle else None)
    else:
        controller = nmpc(system, ref.dt, nmpc_config(config), params=params if args.oracle else None)
    result = run_closed_loop(controller, system, ref.y, initial_state(ref), params, ref.dt, steps=args.steps,
                             options=LoopOptions(progress=not args.quiet))
    m = result.metrics
    summary = {**m, "controller": args.controller, "oracle": bool(args.oracle), "plant": values,
               "reference": str(args.reference), "scenario": ref.scenario, "model": args.model,
               "horizon": controller.horizon, "moves": controller.n_moves, "prediction": controller.prediction,
               "dt": ref.dt, "precision": args.precision,
               "versions": versions()}
    if args.controller == "kbmpc-adaptive":
        states = controller.estimator.run(result.x, result.u)
        summary["estimate"] = dict(zip(controller.estimator.names, map(float, states.theta[-1]), strict=True))
        summary["family_n"] = args.family_n
    failed = m["steps"] > 0 and m["qp_failures"] == m["steps"]
    summary["status"] = "failed: every step's QP failed" if failed else "ok"
    write_json(args.out, summary, indent=2)
    if failed:
        raise RunFailedError(f"every one of the {m['steps']} steps ended in a failed QP (the controller applied "
                             f"its fallback input throughout); wrote {args.out} with the failures recorded")
    if args.plot is not None:
        from ..studies.figures import plot_closed_loop

        fig = plot_closed_loop(result, walls=ref.walls)
        with atomic_path(args.plot) as tmp:
            fig.savefig(tmp, format=Path(args.plot).suffix.lstrip(".").lower(), dpi=150)
    plant = " ".join(f"{name}={value:.4f}" for name, value in values.items())
    errors = [f"{key} {m[key]:.4f} {unit}" for key, unit in TRACTOR_ERRORS if key in m] or [f"e_max {m['e_max']:.4g}"]
    emit(args, f"wrote {args.out}" + (f" and {args.plot}" if args.plot is not None else "")
         + f": {args.controller} on {ref.scenario} ({m['steps']} steps), plant {plant}: "
         f"{', '.join(errors)}, mean cost {m['mean_cost']:.4g}, "
         f"solve {m['solve_ms_median']:.2f} ms median ({m['solve_ms_p95']:.2f} p95), "
         f"{m['qp_failures']} QP failures", summary | {"out": args.out, "plot": args.plot})
