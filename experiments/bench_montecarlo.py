"""Benchmark: episode-steps per second of the Monte Carlo backends of `kbjax montecarlo`.

K-BMPC with the shipped model (`checkpoints/tractor_trailer_rho2`, N_p = 20) along a planned
reference (`--reference`, default the parking one cached at /tmp/parking.npz), the episodes
randomized as `kbjax montecarlo` does (seed 0), in one run:

- `jax[B]`: the batched closed loop (`kbjax.montecarlo.run_batched`) with `B` episodes per
  call (`--batches`, default 1 16 64 256 1024) over all local devices, `--steps` samples;
  `compile_s` is the compilation of its scan (apart from the rate), `episode_steps_per_second`
  the rate after it. `--processes N` runs it as N processes on this machine (a jax.distributed
  run on localhost, `B / N` episodes each; one XLA CPU process keeps about one core busy);
- `osqp`: the episodes one after another with the OSQP controller (`run_sequential`),
  `--osqp-episodes` of them for `--steps` samples (its compilation apart too).

Prints one JSON object (also `--out`). Run: `python experiments/bench_montecarlo.py` (about
10 minutes on 2 CPU cores: each batch size compiles its own scan).
"""

import argparse
import json
import platform
import sys
import time


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", default="/tmp/parking.npz")
    parser.add_argument("--model", default="checkpoints/tractor_trailer_rho2")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16, 64, 256, 1024])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--segment", type=int, default=100)
    parser.add_argument("--osqp-episodes", type=int, default=4)
    parser.add_argument("--processes", type=int, default=1)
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
    from kbjax.montecarlo import BatchedMPC, draw_episodes, run_batched, run_sequential
    from kbjax.mpc import kbmpc
    from kbjax.planning import load_reference
    from kbjax.systems import TractorTrailer

    ref = load_reference(args.reference)
    model, _ = load_model(args.model, TractorTrailer())
    system, controller = model.lifting.system, kbmpc(model)
    mpc = BatchedMPC.from_controller(controller)
    n_dev = len(jax.devices())
    result = {"device": str(jax.devices()[0]), "devices": n_dev, "processes": jax.process_count(),
              "machine": platform.processor() or platform.machine(),
              "reference": args.reference, "steps": args.steps, "jax": {}}
    for batch in args.batches:
        table = draw_episodes(system, ref.x0, batch, seed=0)
        tic = time.perf_counter()
        r = run_batched(mpc, system, ref.y, ref.dt, table, args.steps, chunk=max(batch // n_dev, 1),
                        segment=args.segment)
        wall = time.perf_counter() - tic
        result["jax"][str(batch)] = {
            "episode_steps_per_second": batch * args.steps / (r.wall_s - r.compile_s), "compile_s": r.compile_s,
            "wall_s": wall, "mean_qp_iterations": float(r.qp_iterations.mean()),
            "mean_iterations": float(r.iterations.mean()), "qp_failures": int(r.failures.sum())}
        print(batch, result["jax"][str(batch)], file=sys.stderr, flush=True)
    if jax.process_index() != 0:
        return
    table = draw_episodes(system, ref.x0, args.osqp_episodes, seed=0)
    r = run_sequential(controller, system, ref.y, ref.dt, table, args.steps)
    result["osqp"] = {"episode_steps_per_second": args.osqp_episodes * args.steps / (r.wall_s - r.compile_s),
                      "compile_s": r.compile_s, "mean_qp_iterations": float(r.qp_iterations.mean()),
                      "qp_failures": int(r.failures.sum())}
    best = max(v["episode_steps_per_second"] for v in result["jax"].values())
    result["jax_best_over_osqp"] = best / result["osqp"]["episode_steps_per_second"]
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
