"""A KBM good for 4 s (issue 21 item 0): the re-lifted KBM against the KBM, NM and the calibrated model.

The KBM is the shipped checkpoint (`--edmd-trajectories 0`, the default) or one identified on
`--edmd-trajectories` x `--edmd-steps` trajectories of seed 0 (the shipped model's data is
50000 x 40) with the derivative lifting of order `--rho` built on the nominal model at
`--nominal-mu`, `--nominal-kappa` (`kbjax.systems.with_nominal`; 1, 1 is the paper's lifting),
or with `--fit-nominal` at the values `kbjax.fit_params` fits globally to that data set.
`kbjax.relifted.ReliftedKBM` predicts with it, lifting the predicted state again at every step.
NM is always the paper's nominal model (mu = kappa = 1). Prints ONE JSON object:

- `by_length_1e-4`: the errors (1e-4 m / rad) on 200 trajectories of 80 steps (seed 1, plant
  mu ~ U[0.97, 0.99], kappa = 0.94) after 10, 20, 40, 60, 80 steps, `mean` and `median` over the
  trajectories and their ratios to NM's (`kbjax.studies.openloop.by_length_json`, what
  `kbjax openloop-study` reports for a checkpoint);
- `table_ii_1e-4`: the four Table II errors (1e-4 m / rad) on 200 trajectories of 20 steps,
  seed 1 (the data of `kbjax.studies.openloop.run_openloop(kbm, n=200, steps=20, seed=1)`);
- `targets`: issue 21's figures for the re-lifted KBM (ratio at 80 steps <= 0.5, each Table II
  error <= the shipped KBM's, theta0 <= 3e-4 rad) and whether each is met.

The KBM is saved with `kbjax.checkpoint.save_model` to `--out`.

    nice -n 10 python experiments/relifted_model.py --out /tmp/kbjax_relifted

Measured (2026-12-17, shared 2-core machine; tractor error at 80 steps / NM's, mean over the 200
trajectories, and Table II e_x0y0, e_x1y1, e_theta0, e_theta1 in 1e-4; issue 21's targets <= 0.5
and <= 15.00, 12.95, 7.87, 1.88 with theta0 <= 3):

| model | 80 steps / NM | Table II |
|---|---|---|
| shipped KBM (EDMD, lifting at mu = kappa = 1) | 1.204 | 15.00, 12.95, 7.87, 1.88 |
| shipped KBM, re-lifted (the default run) | 0.202 | 14.20, 11.69, 2.25, 1.33 |
| 50000 x 40, lifting at mu = 0.98, kappa = 0.94, KBM | 1.175 | 14.97, 13.09, 7.74, 1.74 |
| the same, re-lifted (the best: command below) | 0.187 | 14.18, 11.63, 1.35, 1.17 |
| the same with `--fit-nominal` (fitted mu = 0.97996, kappa = 0.94004), re-lifted | 0.187 | 14.18, 11.63, 1.35, 1.17 |
| calibrated nominal model (RK4 at mu = 0.98, kappa = 0.94: the floor) | 0.186 | 14.12, 11.58, 1.23, 1.15 |

Tried without re-lifting (5000 x 40 trajectories of seed 0, KBM only): the lifting at the
calibrated parameters 1.196 (paper's lifting 1.221); EDMD on 2500 x 80-step trajectories 1.93;
ridge 1e-12 .. 1e-8 no change, 1e-6 and above worse; rho = 3 (lifting at the calibrated
parameters, N = 107) 0.564, theta0 7.77.
The KBM's error at 80 steps is not a few diverging windows: its median ratio is 1.1 too.
The best: `--edmd-trajectories 50000 --nominal-mu 0.98 --nominal-kappa 0.94` (fit 48 s).
"""

import argparse
import json
import time

from kbjax.checkpoint import load_model, save_model
from kbjax.dataset import generate_dataset
from kbjax.evaluation import compare
from kbjax.fit_params import fit_params
from kbjax.identify import identify
from kbjax.models import NM
from kbjax.relifted import ReliftedKBM
from kbjax.shipped import shipped_model_path
from kbjax.studies.openloop import LENGTHS, RELIFTED, by_length_json, calibrated_params
from kbjax.systems import get_system, with_nominal

SHIPPED_TABLE_II = {"e_x0y0": 15.00, "e_x1y1": 12.95, "e_theta0": 7.87, "e_theta1": 1.88}  # 1e-4, issue 21


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--edmd-trajectories", type=int, default=0, help="0: the shipped checkpoint")
    p.add_argument("--edmd-steps", type=int, default=40)
    p.add_argument("--rho", type=int, default=2)
    p.add_argument("--ridge", type=float, default=0.0)
    p.add_argument("--nominal-mu", type=float, default=1.0)
    p.add_argument("--nominal-kappa", type=float, default=1.0)
    p.add_argument("--fit-nominal", action="store_true", help="the nominal parameters fitted to the data")
    p.add_argument("--out", default="/tmp/kbjax_relifted")
    args = p.parse_args(argv)

    system = get_system("tractor_trailer")
    dt = 0.05
    t0 = time.perf_counter()
    if args.edmd_trajectories == 0:
        kbm, _ = load_model(shipped_model_path())
    else:
        data = generate_dataset(system, args.edmd_trajectories, args.edmd_steps, dt, seed=0)
        values = {"mu": args.nominal_mu, "kappa": args.nominal_kappa}
        if args.fit_nominal:
            values = fit_params(data).global_params()
        nominal = with_nominal(system, **values)
        kbm, _ = identify(data, rho=args.rho, ridge=args.ridge, nominal=nominal)
        del data
    fit_s = time.perf_counter() - t0

    # NM is the paper's nominal model even where the lifting was built on another one.
    models = {"KBM": kbm, RELIFTED: ReliftedKBM(kbm), "NM": NM(system, dt),
              "calibrated nominal": NM(system, dt, calibrated_params(system))}
    lengths = by_length_json(compare(system, models, generate_dataset(system, 200, max(LENGTHS), dt, seed=1)))
    table = compare(system, models, generate_dataset(system, 200, 20, dt, seed=1)).mean
    relifted = table[RELIFTED]
    ratio80 = lengths["ratio_to_NM"]["mean"][RELIFTED]["e_x0y0"][80]
    targets = {"ratio_at_80<=0.5": [ratio80, ratio80 <= 0.5],
               "theta0<=3e-4": [relifted["e_theta0"], relifted["e_theta0"] <= 3.0],
               **{f"{k}<=shipped": [relifted[k], relifted[k] <= v] for k, v in SHIPPED_TABLE_II.items()}}

    save_model(args.out, kbm, info={"relifted_model": vars(args)})
    print(json.dumps({
        "by_length_1e-4": lengths,
        "table_ii_1e-4": {name: {k: round(v, 3) for k, v in errs.items()} for name, errs in table.items()},
        "targets": targets,
        "all_targets_met": all(ok for _, ok in targets.values()),
        "fit_s": round(fit_s, 1),
        "nominal_params": {k: float(getattr(kbm.system.nominal_params(), k)) for k in system.param_names},
        "config": vars(args),
        "checkpoint": args.out,
    }, indent=1))


if __name__ == "__main__":
    main()
