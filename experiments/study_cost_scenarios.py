"""Study: whose MPC cost is higher, LMPC's or K-BMPC's, on each planned reference?

    python experiments/study_cost_scenarios.py [--reference NAME=REF.npz ...] [--parts 5]

The paper reports LMPC's average MPC cost 59.5 % above K-BMPC's on its parking manoeuvre. This
runs the tracking study (`kbjax.studies.tracking`: K-BMPC with the shipped model, NMPC, LMPC and
the oracle NMPC that knows the plant; mu = 0.98, kappa = 0.94) on every scenario of
`kbjax.planning.SCENARIOS` (planned here unless given with `--reference`) and prints one JSON
object: per scenario and controller the mean cost of its own plans (`mean_cost`, each under its
own model), the realized cost on the plant (`realized_cost`), the mean position errors, the
ratios LMPC / K-BMPC of both costs, and both costs in `--parts` consecutive time windows of equal
length (where along the manoeuvre a cost difference arises).
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np

from kbjax.checkpoint import load_model
from kbjax.mpc.problem import MPCConfig
from kbjax.planning import SCENARIOS, load_reference, plan
from kbjax.studies.tracking import realized_stage_costs, run_tracking_study
from kbjax.systems import TractorTrailer

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "tractor_trailer_rho2"


def window_means(values, parts):
    """The means of `values` over `parts` consecutive windows of (nearly) equal length."""
    return [float(w.mean()) for w in np.array_split(values, parts)]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reference", action="append", default=[], metavar="NAME=REF.npz",
                        help="a reference from `kbjax plan` for scenario NAME (default: plan it)")
    parser.add_argument("--parts", type=int, default=5, help="time windows of the realized cost")
    args = parser.parse_args()
    given = dict(item.split("=", 1) for item in args.reference)
    unknown = set(given) - set(SCENARIOS)
    if unknown:
        parser.error(f"unknown scenario(s) {sorted(unknown)}; known: {sorted(SCENARIOS)}")
    system, config = TractorTrailer(), MPCConfig()
    model, _ = load_model(CHECKPOINT, system)
    out = {}
    for name in SCENARIOS:
        start = time.perf_counter()
        reference = load_reference(given[name]) if name in given else plan(SCENARIOS[name])
        results = run_tracking_study(reference, model, system, config=config)
        rows = {}
        for row, result in results.items():
            m = result.metrics
            rows[row] = {"mean_cost": m["mean_cost"], "realized_cost": m["realized_cost"], "e_x0y0": m["e_x0y0"],
                         "e_x1y1": m["e_x1y1"], "mean_cost_by_window": window_means(result.cost, args.parts),
                         "realized_cost_by_window": window_means(realized_stage_costs(result, config), args.parts)}
        kb, lm = rows["K-BMPC"], rows["LMPC"]
        out[name] = {"steps": len(reference.y) - 1, "controllers": rows,
                     "lmpc_over_kbmpc_mean_cost": lm["mean_cost"] / kb["mean_cost"],
                     "lmpc_over_kbmpc_realized_cost": lm["realized_cost"] / kb["realized_cost"],
                     "wall_s": round(time.perf_counter() - start, 1)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
