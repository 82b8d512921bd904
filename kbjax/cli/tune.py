"""`kbjax tune`: tune K-BMPC's weights on a batch of Monte Carlo closed loops (`kbjax.design`)."""

import argparse
from typing import TYPE_CHECKING

from ._models import load_run
from ._output import emit
from ._types import MOVES_HELP, UsageError, horizon, moves, mpc_config, nonnegative_int, positive_float, positive_int

if TYPE_CHECKING:
    from ..design import TuneResult

TUNE_DEFAULT = "Q,R,Q_N"


def add_parser(sub: "argparse._SubParsersAction") -> None:
    p = sub.add_parser(
        "tune",
        help="tune K-BMPC's weights by gradient on the batched Monte Carlo closed loop",
        description="Tune the log-diagonals of K-BMPC's Q, R and Q_N on randomized closed loops (the batched "
        "Monte Carlo engine, training seed) by Adam with forward-mode derivatives through the closed loop, and "
        "write DIR/config.json: the tuned weights as Q, R, Q_N (diagonals), horizon and moves, the objective "
        "(mean tractor + trailer position error, input rate, a penalty for ending outside the success "
        "tolerances) before and after on the training and the held-out episodes (another seed), and the "
        "optimizer's trace. The file is written atomically, and only when the tuning has run.",
    )
    p.add_argument("--reference", required=True, help="reference .npz (written by `kbjax plan`)")
    p.add_argument("--model", required=True, help="checkpoint directory of the KBM (written by `kbjax identify`)")
    p.add_argument("--out", required=True, help="output directory (created if missing); writes DIR/config.json")
    p.add_argument("--horizon", type=horizon, default=20, help="prediction horizon N_p in steps (default 20)")
    p.add_argument("--moves", type=moves, default="auto", help=MOVES_HELP)
    p.add_argument("--steps", type=positive_int, help="run only the first STEPS steps of the reference")
    p.add_argument("--episodes", type=positive_int, default=16, help="training episodes (default 16)")
    p.add_argument("--held-out", type=positive_int, default=16, help="held-out episodes (default 16)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the training episodes (default 0)")
    p.add_argument("--held-out-seed", type=nonnegative_int, default=1,
                   help="seed of the held-out episodes, never used in tuning (default 1)")
    p.add_argument("--iterations", type=positive_int, default=5, help="optimizer steps (default 5)")
    p.add_argument("--learning-rate", type=positive_float, default=0.1,
                   help="Adam's step on the log-weights (default 0.1)")
    p.add_argument("--tune", default=TUNE_DEFAULT,
                   help=f"comma-separated weights to tune, each nonzero diagonal entry on its own (default "
                   f"{TUNE_DEFAULT}); anything else (horizon, moves, ...) is an error")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> None:
    from pathlib import Path

    from ..design import ClosedLoopDesign, LogWeights, tune
    from ..errors import InvalidInputError
    from ..io import check_output_dir, write_json
    from ..montecarlo import Track, draw_episodes
    from ..mpc import kbmpc

    out = check_output_dir(args.out)
    if args.seed == args.held_out_seed:
        raise UsageError(f"--held-out-seed must differ from --seed ({args.seed}): held-out episodes are "
                                "never used in tuning")
    system, model, ref = load_run(None, args.model, args.reference)
    config = mpc_config(args.horizon, args.moves).for_system(system)
    parameters = LogWeights.of(config, [name.strip() for name in args.tune.split(",") if name.strip()])
    if args.steps is not None and args.steps > len(ref.y) - 1:
        raise InvalidInputError(f"--steps {args.steps}: the reference has {len(ref.y) - 1} steps")
    design = ClosedLoopDesign.of(kbmpc(model, config), Track.of(ref, steps=args.steps), parameters)
    train = draw_episodes(system, ref.x0, args.episodes, args.seed)
    held_out = draw_episodes(system, ref.x0, args.held_out, args.held_out_seed)
    result = tune(design, train, held_out, args.iterations, learning_rate=args.learning_rate)
    document = config_document(result, system.name, design.steps,
                               {"train": [args.seed, args.episodes], "held_out": [args.held_out_seed, args.held_out]},
                               args.learning_rate)
    out.mkdir(parents=True, exist_ok=True)
    path = Path(out) / "config.json"
    write_json(path, document)
    before, after = result.before["held_out"], result.after["held_out"]
    emit(args, f"wrote {path}: held-out objective {before.objective:.4g} -> {after.objective:.4g} "
         f"(success {before.success_rate:.0%} -> {after.success_rate:.0%}; training "
         f"{result.before['train'].objective:.4g} -> {result.after['train'].objective:.4g}) after "
         f"{len(result.trace) - 1} steps", {"out": str(path), **document})


def config_document(result: "TuneResult", system: str, steps: int, seeds: dict, learning_rate: float) -> dict:
    """The JSON of a tuning: `Q`, `R`, `Q_N` (diagonals), `horizon`, `moves` (`"full"` or the
    block lengths) of the tuned `MPCConfig`, and the sections `system`, `controller` (the other
    settings), `objective` (before/after on train/held_out) and `tuning` (the parameters, the
    optimizer's trace)."""
    import numpy as np

    c = result.config
    return {
        "Q": np.diag(c.Q).tolist(), "R": np.diag(c.R).tolist(), "Q_N": np.diag(c.Q_N).tolist(),
        "horizon": c.horizon, "moves": c.moves if isinstance(c.moves, str) else list(c.moves),
        "system": system,
        "controller": {"iter_max": c.iter_max, "tol": c.tol, "defect_tol": c.defect_tol},
        "objective": {when: {split: ev._asdict() for split, ev in evals.items()}
                      for when, evals in (("before", result.before), ("after", result.after))},
        "tuning": {"parameters": list(result.names), "theta": result.theta, "trace": result.trace,
                   "gradients": result.gradients, "optimizer": "adam", "learning_rate": learning_rate,
                   "steps": steps, "episodes": {k: {"seed": s, "episodes": n} for k, (s, n) in seeds.items()}},
    }
