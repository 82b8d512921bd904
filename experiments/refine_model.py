"""Refine the tractor-trailer KBM on the multi-step prediction error and measure it (issue 21 item 0).

Steps: the EDMD model (`identify` on `--edmd-trajectories` x `--edmd-steps` trajectories of
seed 0, the shipped model's data), then `kbjax.refine.refine` on `--train-trajectories` fresh
trajectories of `--train-steps` steps (seed 10) with `--val-trajectories` validation
trajectories (seed 11). Prints ONE JSON object:

- `by_length`: tractor position error (m) of the EDMD KBM, the refined KBM, NM and the
  calibrated nominal model on 200 trajectories of 80 steps (seed 1, plant mu ~ U[0.97, 0.99],
  kappa = 0.94), at prediction lengths 10, 20, 40, 60, 80 steps: `at_step` the mean over
  trajectories of the error at that step, `mean_to_step` its mean over steps 1..k; and the
  ratios KBM/NM;
- `table_ii`: the four Table II errors (1e-4 m / rad) on 200 trajectories of 20 steps, seed 1;
- `fit_s`: seconds of the EDMD fit and of the refinement; the configuration.

The refined model is saved with `kbjax.checkpoint.save_model` to `--out`.

    nice -n 10 python experiments/refine_model.py --out /tmp/kbjax_refined

Measured (2026-12-17, shared 2-core machine; tractor position error of KBM/NM at step 80 on the
80-step test set, and Table II e_x1y1 / e_theta0 in 1e-4): the EDMD model 1.204, 12.95 / 7.87;
the defaults (2000 x 80-step training trajectories, horizons 20 40 80, 20 L-BFGS steps each,
one_step_weight 1e5; refine 464 s) 1.198, 16.26 / 7.88. The issue's targets (<= 0.5 at step 80,
theta0 <= 3e-4 rad) are not reached by this refinement; the calibrated nominal model reaches 0.19.
"""

import argparse
import json
import time

import numpy as np

from kbjax.checkpoint import save_model
from kbjax.dataset import generate_dataset
from kbjax.evaluation import compare
from kbjax.identify import identify
from kbjax.models import NM
from kbjax.refine import refine
from kbjax.studies.openloop import calibrated_params
from kbjax.systems import get_system

LENGTHS = (10, 20, 40, 60, 80)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rho", type=int, default=2)
    p.add_argument("--edmd-trajectories", type=int, default=50_000)
    p.add_argument("--edmd-steps", type=int, default=40)
    p.add_argument("--train-trajectories", type=int, default=2000)
    p.add_argument("--train-steps", type=int, default=80)
    p.add_argument("--val-trajectories", type=int, default=200)
    p.add_argument("--horizons", type=int, nargs="+", default=[20, 40, 80])
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--one-step-weight", type=float, default=1e5)
    p.add_argument("--output-weights", type=float, nargs="+", default=None,
                   help="one weight per output (x0 y0 theta0 theta1 tan_phi v x1 y1 for the tractor-trailer)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="/tmp/kbjax_refined")
    args = p.parse_args(argv)

    system = get_system("tractor_trailer")
    dt = 0.05
    t0 = time.perf_counter()
    edmd_data = generate_dataset(system, args.edmd_trajectories, args.edmd_steps, dt, seed=0)
    kbm, _ = identify(edmd_data, rho=args.rho)
    del edmd_data
    t1 = time.perf_counter()
    train = generate_dataset(system, args.train_trajectories, args.train_steps, dt, seed=10)
    validation = generate_dataset(system, args.val_trajectories, max(args.horizons), dt, seed=11)
    refined = refine(kbm, train, validation, horizons=args.horizons, iterations=args.iterations,
                     one_step_weight=args.one_step_weight, output_weights=args.output_weights,
                     seed=args.seed)
    t2 = time.perf_counter()

    models = {"KBM_edmd": kbm, "KBM_refined": refined, "NM": NM(system, dt),
              "calibrated_nominal": NM(system, dt, calibrated_params(system))}
    long = compare(system, models, generate_dataset(system, 200, max(LENGTHS), dt, seed=1))
    by_length = {}
    for name, errs in long.errors.items():
        e = errs["e_x0y0"] / 1e4  # (M, S) in m
        by_length[name] = {"at_step": {k: float(e[:, k - 1].mean()) for k in LENGTHS},
                           "mean_to_step": {k: float(e[:, :k].mean()) for k in LENGTHS}}
    for name in ("KBM_edmd", "KBM_refined"):
        by_length[f"{name}/NM"] = {kind: {k: by_length[name][kind][k] / by_length["NM"][kind][k] for k in LENGTHS}
                                   for kind in ("at_step", "mean_to_step")}
    table = compare(system, models, generate_dataset(system, 200, 20, dt, seed=1)).mean

    save_model(args.out, refined, info={"refine": vars(args)})
    print(json.dumps({
        "by_length_e_x0y0_m": by_length,
        "table_ii_1e-4": {name: {k: round(v, 3) for k, v in table[name].items()} for name in models},
        "fit_s": {"edmd": round(t1 - t0, 1), "refine": round(t2 - t1, 1)},
        "config": vars(args),
        "checkpoint": args.out,
    }, indent=1, default=lambda o: o.tolist() if isinstance(o, np.ndarray) else str(o)))


if __name__ == "__main__":
    main()
