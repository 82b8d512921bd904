"""Benchmark: what a user waits for in a fresh Jupyter kernel, with a cold and a warm cache.

Each round starts a fresh Python process (a kernel's situation) that runs, as cells, timing
each (wall and CPU seconds):

- `import`: `import kbjax` and the modules a notebook imports;
- `load_model`: the shipped model (`kbjax.shipped_model_path()`);
- `closed_loop_first` / `closed_loop_second`: `run_closed_loop(kbmpc(kbm), ...)` of `--steps`
  samples of the reference (first call and the same call again);
- `new_weights`: the same with `MPCConfig(Q=2 * Q)` (weights are traced: no compilation);
- `horizon_30`: the same with `MPCConfig(horizon=30)` (a new program);
- `montecarlo_first` / `montecarlo_second`: `montecarlo.run` of `--episodes` x `--steps`.

The compilation cache is kbjax's own default (`KBJAX_CACHE_DIR`, set by this script to a fresh
temporary folder): the `cold` round starts with it empty, the `warm` round is a second process
on the same folder. `--no-cache` adds a round with `KBJAX_CACHE_DIR=` (the cache off). Prints one
JSON object (also `--out`). Run: `python experiments/bench_notebook.py --reference rp.npz`
(`kbjax plan --scenario reverse_parking --out rp.npz`).
"""

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile

CELLS = r"""
import json, sys, time
times = {}
def cell(name, fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    times[name] = {"wall_s": time.perf_counter() - w, "cpu_s": time.process_time() - c}
    return out

def imports():
    global kbjax, np, load_model, run_closed_loop, kbmpc, MPCConfig, load_reference, montecarlo, TractorTrailer
    import numpy as np
    import kbjax
    from kbjax import montecarlo
    from kbjax.checkpoint import load_model
    from kbjax.closed_loop import run_closed_loop
    from kbjax.mpc import MPCConfig, kbmpc
    from kbjax.planning import load_reference
    from kbjax.systems import TractorTrailer

cell("import", imports)
reference, steps, episodes = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
ref = load_reference(reference)
kbm = cell("load_model", lambda: load_model(kbjax.shipped_model_path())[0])
system = TractorTrailer()
plant = system.make_params(mu=0.98, kappa=0.94)
y = ref.y[: steps + 1]
loop = lambda config: run_closed_loop(kbmpc(kbm, config), system, y, ref.x0, params=plant, dt=ref.dt)
cell("closed_loop_first", lambda: loop(MPCConfig()))
cell("closed_loop_second", lambda: loop(MPCConfig()))
cell("new_weights", lambda: loop(MPCConfig(Q=2 * kbmpc(kbm).config.Q)))
cell("horizon_30", lambda: loop(MPCConfig(horizon=30)))
track = montecarlo.Track(ref.y, ref.x0, ref.dt, steps)
mc = lambda: montecarlo.run(kbmpc(kbm), track, episodes=episodes, engine=montecarlo.Batched(chunk=episodes))
cell("montecarlo_first", mc)
cell("montecarlo_second", mc)
print("CELLS " + json.dumps(times))
"""


def kernel(reference: str, steps: int, episodes: int, cache: str) -> dict:
    """One fresh process running `CELLS` with `KBJAX_CACHE_DIR=cache`: the cells' times."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION_CACHE")}
    env["KBJAX_CACHE_DIR"] = cache
    out = subprocess.run([sys.executable, "-c", CELLS, reference, str(steps), str(episodes)], env=env,
                         capture_output=True, text=True, check=True)
    line = next(line for line in out.stdout.splitlines() if line.startswith("CELLS "))
    return json.loads(line[len("CELLS "):])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference", required=True)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--no-cache", action="store_true", help="also a round with the cache off")
    parser.add_argument("--out")
    args = parser.parse_args()
    folder = tempfile.mkdtemp(prefix="kbjax-bench-cache-")
    try:
        rounds = {"cold": kernel(args.reference, args.steps, args.episodes, folder)}
        rounds["warm"] = kernel(args.reference, args.steps, args.episodes, folder)
        if args.no_cache:
            rounds["no_cache"] = kernel(args.reference, args.steps, args.episodes, "")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    result = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
              "reference": args.reference, "steps": args.steps, "episodes": args.episodes, "rounds": rounds}
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
