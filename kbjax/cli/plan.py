"""`kbjax plan`: plan a reference trajectory (see `kbjax.planning`) and save it as .npz."""

import argparse
from pathlib import Path

from ..errors import KbjaxError
from ._names import SCENARIO_NAMES
from ._output import emit
from ._systems import SYSTEM_HELP, system_spec
from ._types import UsageError, check_distinct_files, check_plot_path

# What a reference needs when no planner exists for the system (`kbjax.planning.load_reference`).
MINIMAL_REFERENCE = ("an .npz with y (T, n_y), the system's outputs every 0.05 s, and t (T,) or the scalar dt = 0.05, "
                     "optionally x0 (n_x,), the initial state (kbjax.planning.load_reference)")


def add_parser(sub: "argparse._SubParsersAction") -> None:
    p = sub.add_parser(
        "plan",
        help="plan a reference trajectory (multiple shooting at 0.5 s, resampled to 0.05 s)",
        description="Plan the reference of a scenario with the nominal tractor-trailer (RK4 at "
        "0.5 s nodes, limits at 90%, footprints clear of the walls), interpolate it to 0.05 s and "
        "save it as .npz (t, x, y, u, x0, dt, scenario, walls, the plan's nodes and its report). "
        "Prints the planning time and the reference's dynamic defect at 0.05 s.",
    )
    p.add_argument("--scenario", choices=SCENARIO_NAMES, default="parking",
                   help="scenario (default parking)")
    p.add_argument("--system", type=system_spec, default="tractor_trailer", metavar="NAME|module:Class",
                   help=f"the system to plan for: {SYSTEM_HELP}; the scenarios' planner exists for tractor_trailer "
                   f"(the default) only; for any other system write the reference yourself: {MINIMAL_REFERENCE}")
    p.add_argument("--out", required=True, help="output .npz file")
    p.add_argument("--plot", help="also draw the reference to this image file (needs matplotlib)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> None:
    from ..io import atomic_path, check_writable
    from ..planning import plan, save_reference
    from ..systems import TractorTrailer
    from ._systems import resolve_system

    system = resolve_system(args.system)
    if not isinstance(system, TractorTrailer):  # `plan` plans with the tractor-trailer's model and footprint
        raise UsageError(f"no planner for system {system.name!r} (the scenarios are the tractor-trailer's); "
                         f"write its reference yourself: {MINIMAL_REFERENCE}")
    check_distinct_files({"--out": args.out, "--plot": args.plot})
    check_writable(args.out)
    if args.plot is not None:
        check_plot_path(args.plot)
    ref = plan(args.scenario, system)
    r = ref.report
    if not r["converged"]:
        raise KbjaxError(f"planning {args.scenario} did not converge: constraint violation "
                         f"{max(r['node_defect'], r['violation'], r['goal_error']):.2g}")
    save_reference(args.out, ref)
    if args.plot is not None:
        from ..studies.figures import plot_reference

        fig = plot_reference(ref)
        with atomic_path(args.plot) as tmp:
            fig.savefig(tmp, format=Path(args.plot).suffix.lstrip(".").lower(), dpi=150)
    emit(args, f"wrote {args.out}" + (f" and {args.plot}" if args.plot is not None else "")
         + f": {ref.scenario}, {ref.t[-1]:.1f} s, {len(ref.t)} samples every {ref.dt} s; planned in "
         f"{r['plan_time']:.1f} s (node defect {r['node_defect']:.1e}, constraint violation {r['violation']:.1e}, "
         f"wall clearance {r['clearance']:.2f} m); dynamic defect at {ref.dt} s: max {r['defect_max']:.2e}, "
         f"mean {r['defect_mean']:.2e}",
         {"out": args.out, "plot": args.plot, "scenario": ref.scenario, "duration_s": float(ref.t[-1]),
          "samples": len(ref.t), "dt": ref.dt, "report": r})
