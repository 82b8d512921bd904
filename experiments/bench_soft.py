"""Benchmark: the K-BMPC step with soft output constraints against the same controller with them hard.

    taskset -c 0 python experiments/bench_soft.py [--rounds 2] [--softened-steps 10] [--weight 1e3]
        [--train 300] [--lifted] [--out bench_soft.json]

The setting of issue 33's peer task (Folkestad & Burdick's planar quadrotor, `kbjax.systems.
PlanarQuadrotor`): `dt` 0.01 s, horizon 50 at full resolution (`moves="full"`), `Q = diag(1e3,
1e3, 1e3, 1e2, 1e2, 1e2)`, `R = I`, every state boxed at `+-(2, 2, pi/3, 2, 2, 2)`, soft with
`soft_output_weight` rho (`--weight`; `soft_output_quadratic` its default, `100 rho`), one QP a
step (`iter_max = 1`). The KBM (order 2) is identified by `kbjax.identify` from `--train`
generated trajectories of 20 steps (seed 0), the plant is the heavier one of the middle of the
training ranges (`kbjax.studies.openloop.calibrated_params`). Two references
(`kbjax.studies.systems.reference`): `transfer`, the systems study's (x 0 -> 1 m, z 0 -> 0.5 m
over 3 s, held 1 s: the box is never reached, and the soft closed loop is the hard one), and
`fast`, x 0 -> 1.9 m over 1.5 s, held 1 s (its speed, up to 2.4 m/s, is beyond the box's 2 m/s:
the soft rows are active and violated, and some of the hard controller's QPs are infeasible,
`qp_failures`, so its closed loop is another one). Over 1 s (up to 3.6 m/s) both closed loops
leave the box by more than 1 m/s and the hard one fails most of its QPs.

Controllers, each K-BMPC's default prediction at this horizon (re-lifted; `--lifted`: the
lifted KBM): `hard` (the box hard), `soft` (soft, the default backend: DAQP through
`qp.ExactPenaltyBackend`), `soft_osqp` (soft, OSQP on the softened QP: the reference of the
closed-loop cost) and `soft_daqp_softened` (soft, DAQP on the softened QP of 100 increments and
600 slacks: what the default was; `--softened-steps` steps only, it is slow). With `--rounds R`
every closed loop runs R times, the rounds in alternating order, and the step times pool them.

Prints (and writes to `--out`) one JSON object: per reference and controller the step times
(ms; the first step, which compiles, left out), `mean_stage_cost`, the largest violation of the
box by the plant, and for `soft` how its QPs were solved (`certified_first`: the first hard QP
certified; `rounds_mean`; `fallbacks`); and the ratios: `soft_over_hard_step` (medians),
`soft_daqp_softened_over_hard_step` (medians over the same first steps), `soft_cost_vs_osqp`
(`mean_stage_cost` over OSQP's, minus 1).
"""

import argparse
import dataclasses
import json
import os
import time

import numpy as np

from kbjax.closed_loop import run_closed_loop
from kbjax.dataset import generate_dataset
from kbjax.identify import identify
from kbjax.mpc import DAQPBackend, MPCConfig, OSQPBackend, constraints_from_system, kbmpc
from kbjax.studies.openloop import calibrated_params
from kbjax.studies.systems import SETTINGS, reference
from kbjax.systems import PlanarQuadrotor
from kbjax.systems.base import LinearConstraints

DT, HORIZON = 0.01, 50
Q = np.diag([1e3, 1e3, 1e3, 1e2, 1e2, 1e2])
BOX = np.array([2.0, 2.0, np.pi / 3, 2.0, 2.0, 2.0])


def references(system):
    """`{name: (T, n_y)}`: the two references of the module docstring."""
    study = dataclasses.replace(SETTINGS["planar_quadrotor"], dt=DT)
    fast = dataclasses.replace(study, goal={"x": 1.9, "z": 0.5}, transfer_s=1.5, hold_s=1.0)
    return {"transfer": reference(system, study), "fast": reference(system, fast)}


def softened_daqp(*args, **settings):
    """DAQP on the softened QP: a factory, which does not declare `exact_penalty`."""
    return DAQPBackend(*args, **settings)


def controllers(kbm, constraints, weight, relift):
    """`{name: build}` (module docstring)."""
    hard = MPCConfig(horizon=HORIZON, Q=Q, R=np.eye(2), moves="full", iter_max=1)
    soft = MPCConfig(horizon=HORIZON, Q=Q, R=np.eye(2), moves="full", iter_max=1, soft_output_weight=weight)
    return {"hard": lambda: kbmpc(kbm, hard, constraints, relift=relift),
            "soft": lambda: kbmpc(kbm, soft, constraints, relift=relift),
            "soft_osqp": lambda: kbmpc(kbm, soft, constraints, relift=relift, qp_backend=OSQPBackend),
            "soft_daqp_softened": lambda: kbmpc(kbm, soft, constraints, relift=relift, qp_backend=softened_daqp)}


def counting_solves(controller):
    """Record, after each QP of `controller`'s `ExactPenaltyBackend`, `(rounds, fell_back)`."""
    backend, record = controller.backend, []
    solve = backend.solve

    def counted(y_warm):
        sol = solve(y_warm)
        record.append((backend.rounds, backend.fell_back))
        return sol

    backend.solve = counted
    return record


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2, help="closed loops per controller (default 2)")
    parser.add_argument("--softened-steps", type=int, default=10,
                        help="steps of soft_daqp_softened (default 10; 0: leave it out)")
    parser.add_argument("--weight", type=float, default=1e3, help="soft_output_weight rho (default 1e3)")
    parser.add_argument("--train", type=int, default=300, help="training trajectories (default 300)")
    parser.add_argument("--lifted", action="store_true", help="K-BMPC with the lifted KBM (default: re-lifted)")
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args()
    if args.rounds < 1 or args.softened_steps < 0 or args.train < 1 or not args.weight > 0:
        parser.error("--rounds and --train must be >= 1, --softened-steps >= 0 and --weight > 0")
    system = PlanarQuadrotor()
    start = time.perf_counter()
    kbm, report = identify(generate_dataset(system, args.train, 20, DT, seed=0), 2)
    out = {"identify_s": round(time.perf_counter() - start, 2), "N": report["N"], "horizon": HORIZON, "dt": DT,
           "weight": args.weight, "rounds": args.rounds, "affinity": sorted(os.sched_getaffinity(0)),
           "load_avg_1min_start": os.getloadavg()[0], "references": {}}
    box = LinearConstraints(np.eye(6), -BOX, BOX, system.state_names)
    constraints = constraints_from_system(system, output_constraints=box)
    params = calibrated_params(system)
    make = controllers(kbm, constraints, args.weight, False if args.lifted else None)
    if args.softened_steps == 0:
        del make["soft_daqp_softened"]
    for ref_name, y_ref in references(system).items():
        built = {name: build() for name, build in make.items()}
        record = counting_solves(built["soft"])
        step_ms = {name: [] for name in built}
        results = {}
        order = list(built)
        for round_ in range(args.rounds):
            for name in order if round_ % 2 == 0 else order[::-1]:
                steps = args.softened_steps if name == "soft_daqp_softened" else None
                result = run_closed_loop(built[name], system, y_ref, y_ref[0], params, DT, steps=steps)
                step_ms[name].append(np.asarray(result.solve_ms)[1:])
                results[name] = result
        entry = {}
        for name, result in results.items():
            ms = np.concatenate(step_ms[name])
            entry[name] = {"step_ms_median": float(np.median(ms)), "step_ms_mean": float(np.mean(ms)),
                           "step_ms_p95": float(np.percentile(ms, 95)), "steps": len(result.solve_ms),
                           "mean_stage_cost": result.metrics["mean_stage_cost"],
                           "box_violation": constraints.violation(result.y),
                           "qp_failures": result.metrics["qp_failures"], "qp_backend": repr(built[name].backend),
                           "prediction": built[name].prediction}
        rounds, fell_back = (np.array(column) for column in zip(*record, strict=True))
        entry["soft"].update(certified_first=float(np.mean((rounds == 1) & ~fell_back)),
                             rounds_mean=float(np.mean(rounds)), rounds_max=int(rounds.max()),
                             fallbacks=int(fell_back.sum()))
        entry["soft_over_hard_step"] = entry["soft"]["step_ms_median"] / entry["hard"]["step_ms_median"]
        if "soft_daqp_softened" in results:
            first = args.softened_steps - 1
            hard_first = np.concatenate([ms[:first] for ms in step_ms["hard"]])
            softened = np.concatenate(step_ms["soft_daqp_softened"])
            entry["soft_daqp_softened_over_hard_step"] = float(np.median(softened) / np.median(hard_first))
        entry["soft_cost_vs_osqp"] = entry["soft"]["mean_stage_cost"] / entry["soft_osqp"]["mean_stage_cost"] - 1
        entry["soft_osqp_over_hard_step"] = entry["soft_osqp"]["step_ms_median"] / entry["hard"]["step_ms_median"]
        out["references"][ref_name] = entry
    out["load_avg_1min_end"] = os.getloadavg()[0]
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
