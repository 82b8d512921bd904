"""Does the look-ahead matter on `reverse_parking`? Final errors by controller, horizon and offset.

    taskset -c 0 python experiments/reverse_parking_horizon.py [--horizons 20 80]
        [--controllers lmpc fatrop_nmpc kbmpc] [--offsets 0 0.07] [--reference REF.npz]

Each controller tracks the planned `reverse_parking` reference (issue 21 item 4) against the
RK4 plant with mu = 0.98, kappa = 0.94, as `kbjax track` does, from the reference's start
moved sideways (+y, across the lane: the vehicle starts heading +x) by each `--offsets` value
(m), at each `--horizons` N_p. An episode parks (`success`) when the last sample is within
`kbjax montecarlo`'s tolerances of the reference's last sample (0.3 m for the tractor and the
trailer, 0.1 rad for both headings). Controllers: `kbmpc` (the shipped model in `kbmpc`'s
default parametrization at each N_p: the lifted KBM at full resolution up to 20 steps, the
re-lifted KBM, `kbjax.relifted`, with `DEFAULT_MOVES` (12) input moves beyond), `lmpc`, `nmpc`
(ours, SQP), `ipopt_nmpc`, `fatrop_nmpc` (CasADi); ours in `MPCConfig`'s default parametrization as
well.
Prints one JSON object: `runs[controller][N_p][offset]` with the final errors (m, rad),
`success`, the tracking error `e_x1y1`, QP failures, the median step (ms) and, for ours, the
`prediction` and the input `moves`.
"""

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from kbjax.checkpoint import load_model
from kbjax.closed_loop import run_closed_loop
from kbjax.montecarlo import Track
from kbjax.mpc import MPCConfig, kbmpc, lmpc, nmpc, nmpc_config
from kbjax.mpc.ipopt_nmpc import IpoptNMPC
from kbjax.planning import load_reference, plan
from kbjax.systems import TractorTrailer

# `kbjax montecarlo`'s success test
POSITION_TOL, HEADING_TOL = Track._field_defaults["position_tol"], Track._field_defaults["heading_tol"]
CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "tractor_trailer_rho2"


def build(name, system, dt, horizon):
    config = MPCConfig(horizon=horizon)
    if name == "kbmpc":
        return kbmpc(load_model(CHECKPOINT, system)[0], config)
    if name == "lmpc":
        return lmpc(system, dt, config)
    if name == "nmpc":
        return nmpc(system, dt, nmpc_config(config))
    if name in ("ipopt_nmpc", "fatrop_nmpc"):
        return IpoptNMPC(system, dt, config, solver=name.split("_")[0])
    raise SystemExit(f"unknown controller {name!r}")


def final_errors(y, y_ref):
    e = y[-1] - y_ref[-1]
    wrap = lambda a: float(abs((a + np.pi) % (2 * np.pi) - np.pi))  # noqa: E731
    out = {"final_e_x0y0": float(np.hypot(e[0], e[1])), "final_e_x1y1": float(np.hypot(e[6], e[7])),
           "final_e_th0": wrap(e[2]), "final_e_th1": wrap(e[3])}
    out["success"] = bool(out["final_e_x0y0"] <= POSITION_TOL and out["final_e_x1y1"] <= POSITION_TOL
                          and out["final_e_th0"] <= HEADING_TOL and out["final_e_th1"] <= HEADING_TOL)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", help="reference .npz from `kbjax plan` (default: plan reverse_parking)")
    parser.add_argument("--horizons", type=int, nargs="+", default=[20, 80])
    parser.add_argument("--controllers", nargs="+", default=["lmpc", "fatrop_nmpc"])
    parser.add_argument("--offsets", type=float, nargs="+", default=[0.0, 0.07], help="lateral offsets (m)")
    args = parser.parse_args()
    system = TractorTrailer()
    ref = load_reference(args.reference) if args.reference else plan("reverse_parking")
    params = system.make_params(mu=0.98, kappa=0.94)
    out = {"reference": args.reference or "planned reverse_parking", "steps": len(ref.y) - 1,
           "plant": {"mu": 0.98, "kappa": 0.94}, "load_avg_1min_start": os.getloadavg()[0], "runs": {}}
    for name in args.controllers:
        for horizon in args.horizons:
            controller = build(name, system, ref.dt, horizon)
            for offset in args.offsets:
                x0 = np.array(ref.x0, float)
                x0[1] += offset
                start = time.perf_counter()
                result = run_closed_loop(controller, system, ref.y, x0, params, ref.dt)
                m = result.metrics
                out["runs"].setdefault(name, {}).setdefault(str(horizon), {})[str(offset)] = {
                    **final_errors(result.y, ref.y), "e_x1y1": m["e_x1y1"], "qp_failures": m["qp_failures"],
                    "median_step_ms": float(np.median(result.solve_ms)),
                    **({"prediction": controller.prediction, "moves": controller.n_moves}
                       if hasattr(controller, "prediction") else {}),
                    "wall_s": round(time.perf_counter() - start, 1)}
    out["load_avg_1min_end"] = os.getloadavg()[0]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
