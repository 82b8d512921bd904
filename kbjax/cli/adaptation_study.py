"""`kbjax adaptation-study`: K-BMPC, adaptive K-BMPC, NMPC, LMPC and the oracle NMPC over seeded plants."""

import argparse
import time
from pathlib import Path

from ..progress import add_quiet_option
from ._models import load_run
from ._output import emit
from ._types import UsageError, nonnegative_int, positive_float, positive_int


def add_parser(sub: "argparse._SubParsersAction") -> None:
    p = sub.add_parser(
        "adaptation-study",
        help="adaptive K-BMPC against K-BMPC, NMPC, LMPC and the oracle NMPC over seeded plants",
        description="Identify the parametric KBM family of the adaptive K-BMPC over the model's lifting "
        "(--family-n trajectories with mu, kappa spread over the family's box), then run every "
        "controller on the reference against EPISODES plants with mu ~ U[--mu-range] and kappa ~ "
        "U[--kappa-range], and write adapt_study.md and adapt_study.json to DIR.",
    )
    p.add_argument("--reference", required=True, help="reference .npz written by `kbjax plan`")
    p.add_argument("--model", required=True, help="checkpoint directory of the offline KBM (`kbjax identify`)")
    p.add_argument("--episodes", type=positive_int, default=5, help="seeded plants (default 5)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the plants (default 0)")
    p.add_argument("--mu-range", type=positive_float, nargs=2, default=(0.95, 1.0), metavar=("LOW", "HIGH"),
                   help="plants' mu ~ U[LOW, HIGH] (default 0.95 1.0; the old form LOW,HIGH is still read)")
    p.add_argument("--kappa-range", type=positive_float, nargs=2, default=(0.9, 0.98), metavar=("LOW", "HIGH"),
                   help="plants' kappa ~ U[LOW, HIGH] (default 0.9 0.98)")
    p.add_argument("--horizon", type=positive_int, default=20, help="prediction horizon N_p (default 20)")
    p.add_argument("--steps", type=positive_int, help="track only the first STEPS steps of the reference")
    p.add_argument("--family-n", type=positive_int, default=5000,
                   help="trajectories the parametric family is identified on (default 5000)")
    p.add_argument("--out", required=True, help="output directory (created if missing)")
    add_quiet_option(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> None:
    from ..errors import InvalidInputError
    from ..mpc import MPCConfig
    from ..parametric import build_family
    from ..studies.adaptation import AdaptationConfig, run_adaptation_study, write_adaptation_study

    start = time.perf_counter()
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise InvalidInputError(f"--out {args.out!r} exists and is not a directory")
    for name in ("mu_range", "kappa_range"):
        low, high = getattr(args, name)
        if low > high:
            raise UsageError(f"--{name.replace('_', '-')}: LOW must not exceed HIGH, got {low} {high}")
    _, kbm, ref = load_run("tractor_trailer", args.model, args.reference)  # the study's plants are slips
    if args.steps is not None and args.steps > len(ref.y) - 1:
        raise InvalidInputError(f"--steps must be at most {len(ref.y) - 1} for this reference, got {args.steps}")
    family, report = build_family(kbm.lifting, kbm.dt, n=args.family_n, progress=not args.quiet)
    settings = AdaptationConfig(args.episodes, args.seed, tuple(args.mu_range), tuple(args.kappa_range),
                                steps=args.steps)
    study = run_adaptation_study(ref, kbm, family, settings, MPCConfig(horizon=args.horizon), progress=not args.quiet)
    study["config"].update(reference=str(args.reference), model=str(args.model), family_n=args.family_n,
                           family_report=report, time_s=time.perf_counter() - start)
    write_adaptation_study(study, args.out)
    seconds = time.perf_counter() - start
    errors = ", ".join(f"{row} {m['e_x0y0']['mean']:.4f}" for row, m in study["summary"].items())
    emit(args, f"wrote {args.out}/ (adapt_study.md, adapt_study.json): {args.episodes} episodes, mean e_x0y0 (m) "
         f"{errors} ({seconds:.0f} s)",
         {"out": args.out, "time_s": seconds} | {k: study[k] for k in ("config", "summary", "targets")})
