"""Benchmark: episode-steps per second of the Monte Carlo backends of `kbjax montecarlo`.

K-BMPC with the shipped model (`checkpoints/tractor_trailer_rho2`, N_p = 20) along a planned
reference (`--reference`, default the parking one cached at /tmp/parking.npz), the episodes
randomized as `kbjax montecarlo` does (seed 0), in one run:

- `jax[B]`: the batched closed loop (`kbjax.montecarlo.run_batched`) with `B` episodes per
  call (`--batches`, default 1 16 64 256 1024) over all local devices, `--steps` samples;
  `compile_s` is the compilation of its scan (apart from the rate), `episode_steps_per_second`
  the rate after it. `--processes N` runs it as N processes on this machine (a jax.distributed
  run on localhost, `B / N` episodes each; one XLA CPU process keeps about one core busy);
- `osqp`: the episodes one after another with the controller solving with OSQP (`run_sequential`,
  `qp_backend=OSQPBackend`: the algorithm the batched engine's JAX ADMM reproduces),
  `--osqp-episodes` of them for `--steps` samples (its compilation apart too).

`--precision` (default `float64`; several allowed) sets the batched controller's arithmetic
(`BatchedMPC.precision`): the rates are then keyed `jax[PRECISION]` by batch size. With
`--agreement K`, the first K episodes also run with every precision and with OSQP for `--steps`
samples, and `agreement` reports, per precision, the largest relative difference of each
per-episode metric from the OSQP run and from the float64 batched run (`episode_metrics`),
the largest state difference, and the success flags that differ.

With `--horizons H ...` (e.g. `--horizons 20 80`) the run times instead the batched engine at
each look-ahead N_p = H with `kbmpc`'s default parametrization there (the lifted KBM at full
resolution up to 20 steps, the re-lifted KBM with `DEFAULT_MOVES` (12) input moves beyond),
`--horizon-episodes` episodes (default 32, one batch) for `--steps` samples: `horizons[H]` holds its
episode-steps/s, compilation, `prediction` and `moves`, and `episode_steps_ratio_LAST_over_FIRST`
the rate at the last horizon over the first's (issue 21: at least 0.3 for 80 over 20).

Prints one JSON object (also `--out`). Run: `python experiments/bench_montecarlo.py` (about
10 minutes on 2 CPU cores: each batch size compiles its own scan).
"""

import argparse
import json
import platform
import sys
import time
from typing import Any


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", default="/tmp/parking.npz")
    parser.add_argument("--model", default="checkpoints/tractor_trailer_rho2")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256, 1024])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--segment", type=int, default=100)
    parser.add_argument("--osqp-episodes", type=int, default=4)
    parser.add_argument("--precision", nargs="+", choices=("float64", "float32"), default=["float64"])
    parser.add_argument("--agreement", type=int, default=0, metavar="K")
    parser.add_argument("--processes", type=int, default=1)
    parser.add_argument("--horizons", type=int, nargs="+", help="time the batched engine at these N_p instead")
    parser.add_argument("--horizon-episodes", type=int, default=32)
    parser.add_argument("--out")
    parser.add_argument("--coordinator")  # set for the worker processes of --processes
    parser.add_argument("--num-processes", type=int)
    parser.add_argument("--process-id", type=int)
    args = parser.parse_args()
    if args.processes > 1:
        from kbjax.cli._workers import local_workers, without_option

        cmd = [sys.executable, __file__] + without_option(sys.argv[1:], "--processes")
        with local_workers(cmd, args.processes) as coordinator:
            bench(args, (coordinator, args.processes, 0))
    else:
        bench(args, None if args.coordinator is None else (args.coordinator, args.num_processes, args.process_id))


def bench(args, distributed):
    if distributed is not None:
        from kbjax.montecarlo import init_distributed

        init_distributed(*distributed)
    import jax

    import kbjax  # noqa: F401  (float64)
    from kbjax.checkpoint import load_model
    from kbjax.montecarlo import Batched, BatchedMPC, draw_episodes, run_batched, run_sequential
    from kbjax.mpc import OSQPBackend, kbmpc
    from kbjax.planning import load_reference
    from kbjax.systems import TractorTrailer

    ref = load_reference(args.reference)
    model, _ = load_model(args.model, TractorTrailer())
    system, controller = model.lifting.system, kbmpc(model, qp_backend=OSQPBackend)
    n_dev = len(jax.devices())
    result = {"device": str(jax.devices()[0]), "devices": n_dev, "processes": jax.process_count(),
              "machine": platform.processor() or platform.machine(),
              "reference": args.reference, "steps": args.steps}
    if args.horizons:
        result.update(by_horizon(args, model, ref, n_dev))
        return report(args, result)
    for precision in args.precision:
        mpc = BatchedMPC.from_controller(controller, precision=precision)
        key = "jax" if args.precision == ["float64"] else f"jax[{precision}]"
        result[key] = {}
        for batch in args.batches:
            table = draw_episodes(system, ref.x0, batch, seed=0)
            tic = time.perf_counter()
            r = run_batched(mpc, system, ref.y, ref.dt, table, args.steps,
                            Batched(chunk=max(batch // n_dev, 1), segment=args.segment))
            wall = time.perf_counter() - tic
            result[key][str(batch)] = {
                "episode_steps_per_second": batch * args.steps / (r.wall_s - r.compile_s),
                "compile_s": r.compile_s, "wall_s": wall, "mean_qp_iterations": float(r.qp_iterations.mean()),
                "mean_iterations": float(r.iterations.mean()), "qp_failures": int(r.failures.sum())}
            print(key, batch, result[key][str(batch)], file=sys.stderr, flush=True)
    if args.agreement:
        result["agreement"] = agreement(args, controller, system, ref, n_dev)
    if jax.process_index() != 0:
        return
    table = draw_episodes(system, ref.x0, args.osqp_episodes, seed=0)
    r = run_sequential(controller, system, ref.y, ref.dt, table, args.steps)
    result["osqp"] = {"episode_steps_per_second": args.osqp_episodes * args.steps / (r.wall_s - r.compile_s),
                      "compile_s": r.compile_s, "mean_qp_iterations": float(r.qp_iterations.mean()),
                      "qp_failures": int(r.failures.sum())}
    best = max(v["episode_steps_per_second"] for k in result if k.startswith("jax") for v in result[k].values())
    result["jax_best_over_osqp"] = best / result["osqp"]["episode_steps_per_second"]
    report(args, result)


def report(args: argparse.Namespace, result: dict[str, Any]) -> None:
    """Print `result` as JSON (process 0 only), and write it to `--out`."""
    import jax

    if jax.process_index() != 0:
        return
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


def by_horizon(args: argparse.Namespace, model: Any, ref: Any, n_dev: int) -> dict[str, Any]:
    """The batched engine's rate at each `--horizons` N_p with `kbmpc`'s default there (module
    docstring): `{"horizons": {H: ...}, "episode_steps_ratio_LAST_over_FIRST": ...}`."""
    from kbjax.montecarlo import Batched, BatchedMPC, draw_episodes, run_batched
    from kbjax.mpc import MPCConfig, kbmpc

    system, episodes = model.lifting.system, args.horizon_episodes
    table = draw_episodes(system, ref.x0, episodes, seed=0)
    out = {"horizon_episodes": episodes, "horizons": {}}
    for horizon in args.horizons:
        controller = kbmpc(model, MPCConfig(horizon=horizon))
        r = run_batched(BatchedMPC.from_controller(controller), system, ref.y, ref.dt, table, args.steps,
                        Batched(chunk=max(episodes // n_dev, 1), segment=args.segment))
        out["horizons"][str(horizon)] = {
            "episode_steps_per_second": episodes * args.steps / (r.wall_s - r.compile_s), "compile_s": r.compile_s,
            "prediction": controller.prediction, "moves": controller.n_moves,
            "mean_iterations": float(r.iterations.mean()), "mean_qp_iterations": float(r.qp_iterations.mean()),
            "qp_failures": int(r.failures.sum())}
        print("horizon", horizon, out["horizons"][str(horizon)], file=sys.stderr, flush=True)
    first, last = (out["horizons"][str(h)]["episode_steps_per_second"] for h in (args.horizons[0], args.horizons[-1]))
    out[f"episode_steps_ratio_{args.horizons[-1]}_over_{args.horizons[0]}"] = last / first
    return out


def agreement(args, controller, system, ref, n_dev):
    """The first `args.agreement` episodes with OSQP and with the batched loop in every
    precision (module docstring)."""
    import numpy as np

    from kbjax.montecarlo import Batched, BatchedMPC, draw_episodes, episode_metrics, run_batched, run_sequential

    table = draw_episodes(system, ref.x0, args.agreement, seed=0)
    y_ref, Q, R = ref.y[: args.steps + 1], controller.config.Q, controller.config.R
    runs = {"osqp": run_sequential(controller, system, ref.y, ref.dt, table, args.steps)}
    for precision in dict.fromkeys(["float64", *args.precision]):
        mpc = BatchedMPC.from_controller(controller, precision=precision)
        runs[precision] = run_batched(mpc, system, ref.y, ref.dt, table, args.steps,
                                      Batched(chunk=-(-args.agreement // n_dev), segment=args.segment))
    metrics = {k: episode_metrics(system, r, y_ref, Q, R)[1:] for k, r in runs.items()}
    out = {"episodes": args.agreement, "steps": args.steps}
    for precision in args.precision:
        m, ok = metrics[precision]
        for base in ("osqp", "float64"):
            if base == precision:
                continue
            m_base, ok_base = metrics[base]
            out[f"{precision}_vs_{base}"] = {
                "max_relative_metric_difference": {
                    k: float(np.max(np.abs(m[k] - m_base[k]) / np.abs(m_base[k])))
                    for k in ("e_x0y0", "e_x1y1", "e_th0", "e_th1", "mean_cost", "mean_stage_cost")},
                "max_state_difference": float(np.max(np.abs(runs[precision].x - runs[base].x))),
                "success_flags_differing": int(np.sum(ok != ok_base)),
                "qp_failures": int(runs[precision].failures.sum())}
    return out


if __name__ == "__main__":
    main()
