"""Benchmark: kbjax's speed in a user's situation, with other work on the machine.

Each workload runs in a fresh process (compiled programs from a warm cache, which a first
round fills), under each condition, and reports its rate; `ratio` is the rate over that of the
same workload pinned to an idle core, in the same run:

- workloads: `montecarlo` (the batched closed loop, K-BMPC float32 and float64, 64 episodes x
  `--steps` of the reference, one process: episode-steps/s stepping), `generate` (2000
  tractor-trailer trajectories of 40 steps: trajectories/s), `identify` (the KBM, rho = 2, of
  them: 1 / seconds) and `kbmpc_step` (the sequential K-BMPC, `--steps` steps of the reference:
  1 / median solve seconds);
- conditions: `pinned_idle` (`taskset -c 0`, nothing else running), `unpinned_idle`,
  `busy_1` (beside one busy process the benchmark starts, unpinned) and `busy_3_other` (three
  busy processes pinned to core 1; the run unpinned, core 0 free).

The busy processes are started and stopped by the benchmark. Prints one JSON object (also
`--out`). Run: `python experiments/bench_contention.py --reference rp.npz` (`kbjax plan --scenario
reverse_parking --out rp.npz`; about 10 minutes on 2 cores). Run nothing else meanwhile.
"""

import argparse
import contextlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time

WORKER = r"""
import json, sys, time
import numpy as np
import kbjax
from kbjax.checkpoint import load_model
from kbjax.systems import TractorTrailer
workload, reference, steps = sys.argv[1], sys.argv[2], int(sys.argv[3])
system = TractorTrailer()
if workload.startswith("montecarlo"):
    from kbjax.montecarlo import Batched, BatchedMPC, draw_episodes, run_batched
    from kbjax.mpc import kbmpc
    from kbjax.planning import load_reference
    ref = load_reference(reference)
    kbm, _ = load_model(kbjax.shipped_model_path())
    mpc = BatchedMPC.from_controller(kbmpc(kbm), precision=workload.split(":")[1])
    r = run_batched(mpc, system, ref.y, ref.dt, draw_episodes(system, ref.x0, 64, seed=0), steps, Batched(chunk=64))
    rate = 64 * steps / (r.wall_s - r.compile_s)
elif workload in ("generate", "identify"):
    from kbjax.dataset import generate_dataset
    make = lambda: generate_dataset(system, 2000, 40, 0.05, seed=0)
    data = make()
    if workload == "generate":
        tic = time.perf_counter(); make(); rate = 2000 / (time.perf_counter() - tic)
    else:
        from kbjax.identify import identify
        identify(data, rho=2)
        tic = time.perf_counter(); identify(data, rho=2); rate = 1 / (time.perf_counter() - tic)
else:
    from kbjax.closed_loop import run_closed_loop
    from kbjax.mpc import kbmpc
    from kbjax.planning import load_reference
    ref = load_reference(reference)
    kbm, _ = load_model(kbjax.shipped_model_path())
    r = run_closed_loop(kbmpc(kbm), system, ref.y[: steps + 1], ref.x0, params=system.make_params(mu=0.98, kappa=0.94),
                        dt=ref.dt)
    rate = 1e3 / r.metrics["solve_ms_median"]
print("RATE " + json.dumps(rate))
"""

CONDITIONS = {"pinned_idle": (["taskset", "-c", "0"], 0, None), "unpinned_idle": ([], 0, None),
              "busy_1": ([], 1, None), "busy_3_other": ([], 3, "1")}


@contextlib.contextmanager
def busy(n: int, core: str | None):
    """`n` busy single-threaded processes (pinned to `core` if given) for the block."""
    pin = ["taskset", "-c", core] if core is not None else []
    procs = [subprocess.Popen([*pin, sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    time.sleep(0.5)
    try:
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def measure(workload: str, args, prefix: list[str], env: dict) -> float:
    out = subprocess.run([*prefix, sys.executable, "-c", WORKER, workload, args.reference, str(args.steps)],
                         env=env, capture_output=True, text=True, timeout=args.timeout)
    if out.returncode != 0:
        return float("nan")
    return json.loads(next(x for x in out.stdout.splitlines() if x.startswith("RATE "))[5:])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", required=True)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--workloads", nargs="+",
                        default=["montecarlo:float32", "montecarlo:float64", "generate", "identify", "kbmpc_step"])
    parser.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    parser.add_argument("--timeout", type=float, default=300, help="seconds a run may take (then NaN)")
    parser.add_argument("--out")
    args = parser.parse_args()
    env = {**os.environ, "KBJAX_CACHE_DIR": tempfile.mkdtemp(prefix="kbjax-bench-contention-")}
    result = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
              "reference": args.reference, "steps": args.steps, "rates": {}, "ratios": {}}
    for workload in args.workloads:
        measure(workload, args, [], env)  # fills the cache
        rates = {}
        for name in args.conditions:
            prefix, n_busy, core = CONDITIONS[name]
            with busy(n_busy, core):
                rates[name] = measure(workload, args, prefix, env)
            print(workload, name, rates[name], file=sys.stderr, flush=True)
        result["rates"][workload] = rates
        if "pinned_idle" in rates:
            result["ratios"][workload] = {k: v / rates["pinned_idle"] for k, v in rates.items()}
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
