"""Benchmark: per-step time of K-BMPC, LMPC, NMPC and CasADi + IPOPT / fatrop NMPCs in closed loop.

    taskset -c 0 python experiments/bench_control.py [--horizons 20 40 80] [--scenario reverse_parking]
        [--reference REF.npz] [--steps S] [--split-steps 400] [--adaptive] [--controllers kbmpc lmpc ...]
        [--full-resolution] [--rounds R]

Run it pinned to one core (`taskset -c 0`): every controller here is sequential, and pinning
keeps jax, the QP solvers and the CasADi solvers from spreading over cores differently.

At each `--horizons` N_p (default 20), each controller tracks the reference (the planned
`--scenario`, `reverse_parking` by default, or the `--reference` file) against the RK4 plant
with mu = 0.98, kappa = 0.94, as `kbjax track` does. The controllers: `kbmpc` (the shipped
model, `kbmpc`'s default at each horizon: the lifted KBM up to 20 steps, the re-lifted one
beyond, `kbjax.relifted`), `kbmpc_lifted` (horizons beyond 20 only: `relift=False`, the lifted
KBM, for comparison), `kbmpc_float32` (the lifted KBM in float32: the re-lifted one runs in
float64 only), `lmpc`, `nmpc` (ours, SQP), `ipopt_nmpc` and `fatrop_nmpc` (the same
multiple-shooting NLP by CasADi + IPOPT and by CasADi + fatrop with structure detection,
`kbjax.mpc.ipopt_nmpc`), all warm-started from the previous step's shifted plan. The step time is the wall
time of the whole controller step (`closed_loop.run_closed_loop`), compilation excluded, and
its process CPU time (`step_cpu_ms`, less sensitive to other jobs on a shared machine). For
K-BMPC and LMPC a second, instrumented run of `--split-steps` steps splits each step into

- `qp_build`: the jitted linearization and condensing, lifting included;
- `lifting`: the lifting alone, timed separately on the same states (a part of `qp_build`; the
  re-lifted K-BMPC lifts at every stage of the horizon, this is one lifting);
- `qp_solve`: the QP solves by the controller's backend (`qp_backend` in each entry: DAQP by
  default; OSQP's include the update of its numbers, the refactorization and the ADMM);
- `update`: the jitted increment, defect, cost and shift;
- `python`: the rest of the step (the driver's Python, argument checks, conversions).

With `--rounds R` every closed loop runs R times, round after round over all horizons and
controllers, every other round in reverse order, and each entry's step times are those of all
rounds (`time_rounds`): the machine's speed drifts within minutes, and the ratios between
horizons and controllers should not depend on which of them ran in a slow minute.

The instrumented calls wait for their results, so the split's total is a little above the
plain run's. With `--adaptive` the adaptive K-BMPC (`kbjax.mpc.adaptive`, its parametric
family built from 5000 trajectories first, as `kbjax track` does) is timed as well.
K-BMPC, LMPC and NMPC use `MPCConfig`'s default input parametrization at each horizon (full
resolution up to 20 steps, move blocking beyond: `kbjax.mpc.problem`; `moves` in each entry and
in each controller's, with its `prediction`: `"lifted"`/`"re-lifted"` for K-BMPC, the model's
class for the others); with `--full-resolution` also `kbmpc_full` (its default prediction:
re-lifted beyond 20 steps) and `lmpc_full` (full resolution at every horizon), and
`*_blocked_vs_full` gives the relative differences of their tracking errors (the default's over
full resolution's, minus 1). `--controllers` runs only those named (the ratios that need an
absent one are left out).
K-BMPC with the lifted KBM runs in float64 and with `precision="float32"` (`kbjax.mpc.precision`);
`kbmpc_float32_vs_float64` gives the relative differences of the two closed loops' metrics and
the largest differences of their states and inputs (against `kbmpc` up to 20 steps, against
`kbmpc_lifted` beyond). Prints one JSON object with one entry
per horizon under `horizons` (`"20"`, ...); `kbmpc*_speedup_vs_*` are ratios of the medians,
and `kbmpc_step_ratio_*` (`fatrop_nmpc_step_ratio_*`) the median step at each horizon over
the first one's.
"""

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from kbjax.checkpoint import load_model
from kbjax.closed_loop import run_closed_loop
from kbjax.mpc import MPCConfig, kbmpc, lmpc, nmpc, nmpc_config
from kbjax.mpc.adaptive import kbmpc_adaptive
from kbjax.mpc.controllers import LONG_HORIZON
from kbjax.mpc.ipopt_nmpc import IpoptNMPC
from kbjax.planning import SCENARIOS, load_reference, plan
from kbjax.systems import TractorTrailer

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "tractor_trailer_rho2"
PARTS = ("qp_build", "qp_solve", "update")
ACCURACY = ("e_x0y0", "e_x1y1", "e_th0", "e_th1", "mean_cost", "mean_stage_cost", "max_constraint_violation",
            "mean_iterations", "qp_failures")


def distribution(ms):
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(np.max(ms)),
            "mean": float(np.mean(ms))}


def record_cpu_time(controller):
    """Make `controller.step` append the process CPU time of each call (ms) to the returned list."""
    step, cpu_ms = controller.step, []

    def timed_step(state, x, y_ref):
        start = time.process_time()
        out = step(state, x, y_ref)
        cpu_ms.append(1e3 * (time.process_time() - start))
        return out

    controller.step = timed_step
    return cpu_ms


def split(controller, system, ref, params, steps):
    """Median per-step milliseconds of each part (module docstring) over `steps` steps, timed
    through the controller's public hook (`IterativeMPC.with_timings`)."""
    per_step = {key: [] for key in (*PARTS, "total")}
    totals = dict.fromkeys(PARTS, 0.0)
    stage_part = {"qp_build": "qp_build", "solve": "qp_solve", "update": "update"}

    def timings(stage, seconds):
        totals[stage_part[stage]] += seconds

    timed = controller.with_timings(timings)
    step = timed.step

    def timed_step(state, x, y_ref):
        for key in PARTS:
            totals[key] = 0.0
        start = time.perf_counter()
        out = step(state, x, y_ref)
        per_step["total"].append(time.perf_counter() - start)
        for key in PARTS:
            per_step[key].append(totals[key])
        return out

    timed.step = timed_step
    result = run_closed_loop(timed, system, ref.y, ref.x0, params, ref.dt, steps=steps)
    ms = {key: 1e3 * np.asarray(v[1:]) for key, v in per_step.items()}  # [0]: the compiling call
    ms["python"] = ms["total"] - sum(ms[key] for key in PARTS)
    model = controller.problem.model
    model = model if model.identified_model() is None else model.identified_model()  # a ReliftedKBM's KBM
    lift = jax.jit(lambda model, x: model.lift(x))
    lift(model, result.x[0]).block_until_ready()
    lift_ms = []
    for x in result.x[:steps]:
        start = time.perf_counter()
        lift(model, x).block_until_ready()
        lift_ms.append(1e3 * (time.perf_counter() - start))
    out = {key: float(np.median(v)) for key, v in ms.items()}
    out["lifting"] = float(np.median(lift_ms))
    return out


def controllers_at(horizon, system, ref, kbm, args):
    """`{name: build}`: the controllers timed at look-ahead `horizon` (module docstring)."""
    config = MPCConfig(horizon=horizon)
    full = MPCConfig(horizon=horizon, moves="full")
    make = {
        "kbmpc": lambda: kbmpc(kbm, config),
        **({"kbmpc_lifted": lambda: kbmpc(kbm, config, relift=False)} if horizon > LONG_HORIZON else {}),
        "kbmpc_float32": lambda: kbmpc(kbm, config, precision="float32", relift=False),
        "lmpc": lambda: lmpc(system, ref.dt, config),
        "nmpc": lambda: nmpc(system, ref.dt, nmpc_config(config)),
        "ipopt_nmpc": lambda: IpoptNMPC(system, ref.dt, config),
        "fatrop_nmpc": lambda: IpoptNMPC(system, ref.dt, config, solver="fatrop"),
    }
    if args.full_resolution:
        make["kbmpc_full"] = lambda: kbmpc(kbm, full)
        make["lmpc_full"] = lambda: lmpc(system, ref.dt, full)
    if args.adaptive:
        from kbjax.parametric import build_family

        family = build_family(kbm.lifting, ref.dt)[0]
        make["kbmpc_adaptive"] = lambda: kbmpc_adaptive(family, config)
    if args.controllers:
        make = {name: build for name, build in make.items() if name in args.controllers}
    return make


@dataclasses.dataclass
class ClosedLoops:
    """One controller's closed loops over the rounds (`time_rounds`): the metrics are the last
    round's `result`, the times those of all rounds."""

    controller: Any
    result: Any = None
    step_ms: list[float] = dataclasses.field(default_factory=list)
    cpu_ms: list[float] = dataclasses.field(default_factory=list)
    loads: list[float] = dataclasses.field(default_factory=list)


def time_rounds(runs, system, ref, params, args):
    """Run every closed loop of `runs` (`{(horizon, name): build}`) `args.rounds` times, the
    rounds in alternating order (the second one backwards); returns `{(horizon, name):
    ClosedLoops}`.

    On a shared machine whose speed drifts within minutes, one closed loop after the other
    would give each horizon and controller a different share of the slow and the fast periods;
    alternating rounds give them about the same. Every round is the same closed loop (the
    controllers are deterministic), so the metrics are the last round's."""
    timed = {key: ClosedLoops(build()) for key, build in runs.items()}
    order = list(timed)
    for round_ in range(args.rounds):
        for key in order if round_ % 2 == 0 else order[::-1]:
            loops = timed[key]
            cpu_ms = record_cpu_time(loops.controller)
            loops.loads.append(os.getloadavg()[0])
            loops.result = run_closed_loop(loops.controller, system, ref.y, ref.x0, params, ref.dt, steps=args.steps)
            del loops.controller.step  # the instance attribute `record_cpu_time` set
            loops.step_ms.extend(loops.result.solve_ms)
            loops.cpu_ms.extend(cpu_ms[2:])
    return timed


def horizon_entry(horizon, timed, make, system, ref, params, args):
    """The JSON entry of one horizon N_p (module docstring) from its closed loops `timed`
    (`time_rounds`, keyed by controller name)."""
    config = MPCConfig(horizon=horizon)
    loads = [load for loops in timed.values() for load in loops.loads]
    out, results = {"load_avg_1min_start": loads[0], "moves": config.n_moves}, {}
    for name, loops in timed.items():
        m = loops.result.metrics
        out[name] = {"step_ms": distribution(loops.step_ms), "step_cpu_ms": distribution(loops.cpu_ms),
                     **parametrization(loops.controller), **{key: m[key] for key in ACCURACY}}
        results[name] = loops.result
    for name in ("kbmpc", "lmpc"):
        if name in results and f"{name}_full" in results:
            out[f"{name}_blocked_vs_full"] = {key: results[name].metrics[key] / results[f"{name}_full"].metrics[key] - 1
                                              for key in ACCURACY[:4]}
    # float32 K-BMPC against float64 (`kbjax.mpc.precision`): the metrics' relative differences
    # and the largest difference of the closed loops' states and inputs.
    lifted = "kbmpc_lifted" if horizon > LONG_HORIZON else "kbmpc"
    if lifted in results and "kbmpc_float32" in results:
        out["kbmpc_float32_vs_float64"] = float32_vs_float64(results[lifted], results["kbmpc_float32"])
    if args.split_steps > 0:
        steps = min(args.split_steps, args.steps or len(ref.y) - 1)
        for name in ("kbmpc", "kbmpc_lifted", "kbmpc_float32", "lmpc"):
            if name in make:
                out[name]["split_median_ms"] = split(make[name](), system, ref, params, steps)
    for clock in ("step_ms", "step_cpu_ms"):
        for kb in ("kbmpc", "kbmpc_float32"):
            for other in ("fatrop_nmpc", "ipopt_nmpc", "nmpc"):
                if kb in out and other in out:
                    out[f"{kb}_speedup_vs_{other}_{clock}"] = out[other][clock]["median"] / out[kb][clock]["median"]
    out["load_avg_1min_end"] = os.getloadavg()[0]
    return out


def parametrization(controller: Any) -> dict[str, Any]:
    """`prediction` (`IterativeMPC.prediction`; `"nominal"` for the CasADi NMPCs), `moves`
    (input moves over the horizon) and `qp_backend` (the class of an `IterativeMPC`'s QP
    backend; `"casadi"` for the CasADi NMPCs) of `controller`."""
    backend = getattr(controller, "backend", None)
    return {"prediction": getattr(controller, "prediction", "nominal"),
            "moves": getattr(controller, "n_moves", controller.horizon),
            "qp_backend": "casadi" if backend is None else type(backend).__name__}


def float32_vs_float64(ref64: Any, ref32: Any) -> dict[str, Any]:
    """The relative differences of the float32 and float64 K-BMPC closed loops' metrics and the
    largest differences of their states and inputs."""
    return {
        **{key: abs(ref32.metrics[key] - ref64.metrics[key]) / abs(ref64.metrics[key]) for key in ACCURACY[:6]},
        "max_state_difference": float(np.max(np.abs(ref32.x - ref64.x))),
        "max_input_difference": float(np.max(np.abs(ref32.u - ref64.u))),
        **{key: (ref64.metrics[key], ref32.metrics[key]) for key in ACCURACY[6:]}}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--horizons", type=int, nargs="+", default=[20], help="look-aheads N_p (default 20)")
    parser.add_argument("--scenario", default="reverse_parking", choices=sorted(SCENARIOS),
                        help="scenario to plan when no --reference is given (default reverse_parking)")
    parser.add_argument("--reference", help="reference .npz from `kbjax plan` (default: plan --scenario)")
    parser.add_argument("--steps", type=int, help="steps of the closed loop (default: the whole reference)")
    parser.add_argument("--split-steps", type=int, default=400, help="steps of the instrumented runs (0: none)")
    parser.add_argument("--adaptive", action="store_true", help="also time the adaptive K-BMPC")
    parser.add_argument("--full-resolution", action="store_true",
                        help="also run K-BMPC and LMPC at full resolution (kbmpc_full, lmpc_full)")
    parser.add_argument("--controllers", nargs="+", help="run only these controllers (default: all)")
    parser.add_argument("--rounds", type=int, default=1,
                        help="times each closed loop runs, in alternating order over all horizons and controllers "
                             "(default 1; the step times of all rounds are pooled)")
    args = parser.parse_args()
    if min(args.horizons) < 1:
        parser.error(f"--horizons must be >= 1, got {args.horizons}")
    if len(set(args.horizons)) < len(args.horizons):
        parser.error(f"--horizons must differ, got {args.horizons}")
    if args.rounds < 1:
        parser.error(f"--rounds must be >= 1, got {args.rounds}")
    system = TractorTrailer()
    start = time.perf_counter()
    ref = load_reference(args.reference) if args.reference else plan(SCENARIOS[args.scenario])
    plan_s = time.perf_counter() - start
    params = system.make_params(mu=0.98, kappa=0.94)
    kbm, _ = load_model(CHECKPOINT, system)
    out = {"reference": args.reference or f"planned {args.scenario}", "plan_s": round(plan_s, 2),
           "steps": args.steps or len(ref.y) - 1, "rounds": args.rounds, "affinity": sorted(os.sched_getaffinity(0)),
           "horizons": {}}
    makes = {horizon: controllers_at(horizon, system, ref, kbm, args) for horizon in args.horizons}
    timed = time_rounds({(horizon, name): build for horizon, make in makes.items() for name, build in make.items()},
                        system, ref, params, args)
    for horizon, make in makes.items():
        entry = {name: timed[horizon, name] for name in make}
        out["horizons"][str(horizon)] = horizon_entry(horizon, entry, make, system, ref, params, args)
    first = out["horizons"][str(args.horizons[0])]
    for horizon in args.horizons[1:]:
        entry = out["horizons"][str(horizon)]
        for name in ("kbmpc", "kbmpc_full", "lmpc", "fatrop_nmpc"):
            if name not in entry or name not in first:
                continue
            out[f"{name}_step_ratio_{horizon}_over_{args.horizons[0]}"] = (
                entry[name]["step_ms"]["median"] / first[name]["step_ms"]["median"])
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
