"""`kbjax robustness`: K-BMPC, LMPC and NMPC under pose noise, input delay, dead zone, initial-pose
error and slip outside the training range (`kbjax.studies.robustness`)."""

import argparse
from pathlib import Path

from ..errors import InvalidInputError
from ..progress import Progress, add_quiet_option
from ..resources import MAX_HORIZON
from ..shipped import shipped_model_path
from ._config import CONFIG_HELP, command_horizon, command_mpc_config, read_config
from ._names import CONDITION_NAMES, ROBUSTNESS_CONTROLLERS
from ._output import emit
from ._types import (
    MOVES_HELP,
    add_relift_option,
    check_relift,
    horizon,
    moves,
    nonnegative_int,
    positive_int,
)


def add_parser(sub: "argparse._SubParsersAction") -> None:
    p = sub.add_parser(
        "robustness",
        help="seeded closed-loop episodes of K-BMPC, LMPC and NMPC under measurement noise, input delay, "
        "dead zone, initial-pose error and slip",
        description="Track a reference written by `kbjax plan` in seeded Monte Carlo episodes (as `kbjax "
        "montecarlo`) under each robustness condition and write robustness.md (one table row per condition "
        "and controller: success rate, mean and p95 errors, QP failures, non-finite inputs, input-bound "
        "violations) and robustness.json into --out. K-BMPC and LMPC run --episodes episodes on --backend; "
        "NMPC, on the OSQP backend only and slow, runs the first --nmpc-episodes of them. Conditions "
        "(each described in robustness.md): "
        + ", ".join(CONDITION_NAMES) + ".",
    )
    p.add_argument("--reference", required=True, help="reference .npz written by `kbjax plan`")
    p.add_argument("--model", default=str(shipped_model_path()),
                   help="checkpoint directory of K-BMPC's KBM (default: the shipped tractor_trailer_rho2)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--episodes", type=positive_int, default=20,
                   help="episodes per condition of K-BMPC and LMPC (default 20)")
    p.add_argument("--nmpc-episodes", type=positive_int, default=2,
                   help="episodes per condition of NMPC (default 2; about 5 ms per step, sequential)")
    p.add_argument("--conditions", nargs="+", choices=CONDITION_NAMES, metavar="NAME",
                   help="conditions to run (default all): " + ", ".join(CONDITION_NAMES))
    p.add_argument("--controllers", nargs="+", choices=ROBUSTNESS_CONTROLLERS, default=list(ROBUSTNESS_CONTROLLERS),
                   metavar="NAME",
                   help="controllers to run (default kbmpc lmpc nmpc)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the episodes (default 0)")
    p.add_argument("--backend", choices=("jax", "osqp"), default="jax",
                   help="K-BMPC's and LMPC's backend: jax (batched, default) or osqp (sequential)")
    p.add_argument("--steps", type=positive_int, help="run only the first STEPS steps of the reference")
    p.add_argument("--horizon", type=horizon,
                   help=f"prediction horizon N_p (default: --config's, else 20, the paper's; at most {MAX_HORIZON})")
    p.add_argument("--moves", type=moves, help=MOVES_HELP)
    p.add_argument("--config", metavar="FILE.json", help=CONFIG_HELP + " (the tractor-trailer's 8 outputs, 2 inputs)")
    add_relift_option(p)
    p.add_argument("--resume", action="store_true",
                   help="continue the interrupted study in --out (its finished chunks, OUT/partial): the same "
                   "results as an uninterrupted one; refused if the options say another study")
    add_quiet_option(p)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> None:
    from ..io import check_output_dir, file_digest

    args.tuning = {} if args.config is None else read_config(args.config)
    check_relift(args.relift, command_horizon(args), "kbmpc" in args.controllers)
    out = check_output_dir(args.out)
    from ..montecarlo.partial import PartialRun
    from ..planning import load_reference
    from ..studies.robustness import CONDITIONS, RobustnessConfig, run_robustness, write_robustness
    from ..systems import TractorTrailer

    ref = load_reference(args.reference)
    steps = len(ref.y) - 1 if args.steps is None else args.steps
    if steps > len(ref.y) - 1:
        raise InvalidInputError(f"--steps must be at most {len(ref.y) - 1} for this reference, got {steps}")
    model, model_digest = None, None
    if "kbmpc" in args.controllers:
        from ..checkpoint import load_model

        model, meta = load_model(args.model, TractorTrailer())
        model_digest = meta.get("sha256")
    config = command_mpc_config(args, TractorTrailer() if model is None else model.lifting.system)
    controllers = list(dict.fromkeys(args.controllers))
    conditions = list(CONDITIONS) if args.conditions is None else list(dict.fromkeys(args.conditions))
    per_condition = sum(args.nmpc_episodes if c == "nmpc" else args.episodes for c in controllers)
    import jax

    description = {"command": "robustness", "reference": file_digest(args.reference), "model": model_digest,
                   "conditions": conditions, "controllers": controllers, "episodes": args.episodes,
                   "nmpc_episodes": args.nmpc_episodes, "seed": args.seed, "backend": args.backend, "steps": steps,
                   "horizon": command_horizon(args), "moves": "auto" if args.moves is None else args.moves,
                   "relift": args.relift, "devices": jax.device_count(),
                   **({} if args.config is None else {"config": args.tuning})}
    partial = PartialRun(Path(out) / "partial", description, args.resume)
    bar = Progress(len(conditions) * per_condition * steps, "robustness", "step", not args.quiet)
    try:
        settings = RobustnessConfig(tuple(conditions), tuple(controllers), args.episodes, args.nmpc_episodes,
                                    args.seed, args.backend, steps, relift=args.relift)
        study = run_robustness(ref, model, settings, config, progress=bar.update,
                               on_run=lambda cond, name: bar.set_description(f"{cond}: {name}"), partial=partial)
    except KeyboardInterrupt as err:  # reported by `kbjax.cli.main`, with this note
        bar.close()
        err.add_note(f"{partial.episodes_kept()} of {len(conditions) * per_condition} episodes kept in "
                     f"{partial.directory}, continue with --resume")
        raise
    bar.close()
    study["info"].update(reference=str(args.reference), model=args.model if model is not None else None)
    write_robustness(study, Path(out))
    partial.remove()
    rates = ", ".join(f"{r['condition']}/{r['controller']} {r['successes']}/{r['episodes']}" for r in study["rows"])
    emit(args, f"wrote {args.out}/ (robustness.md, robustness.json): {len(conditions)} conditions x "
         f"{len(controllers)} controllers on {ref.scenario} ({steps} steps), {study['info']['wall_s']:.0f} s; "
         f"successes {rates}", {"out": args.out, **{k: study[k] for k in ("rows", "checks", "info")}})
