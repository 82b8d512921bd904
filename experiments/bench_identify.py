"""Benchmark of `kbjax identify` on the full 50,000 x 40 data set against a naive approach.

Prints one JSON object:
- `identify_s`: lifting (pruning included) + streamed EDMD on the full set, in this process,
  compilation included (a cold start); `lifting_s`, `edmd_accumulate_s`, `solve_s` split it;
- `peak_rss_mb`: this process's peak resident memory;
- `N`, `n_raw`;
- `naive_s`: a straightforward approach on a subset, extrapolated to the full set: every raw
  observable by nested `jax.jacfwd` (one function per observable, `vmap`ped, jitted), then
  the materialized design matrix of all raw observables solved with `numpy.linalg.lstsq`;
  `naive_compile_s` is its compile time (not extrapolated), `naive_eval_us_per_sample` and
  `naive_lstsq_s_per_1k_rows` the measured rates;
- `ratio` = naive_s / identify_s.

Usage: python experiments/bench_identify.py [--data data/train.npz] [--naive-samples 512]
(the data set is generated if the file does not exist).

    python experiments/bench_identify.py --stages data.zarr [--trajectories 20000] [--chunk 1000]

prints instead the CPU time (process time: other jobs on a shared machine do not count) per
trajectory of each stage of `identify` on the first trajectories of a data set, after
compilation: `read_us` (the chunks read, decompressed and cast to float64: `blocks`), `lift_us`
(the lifting of every state of a chunk), `chunk_sums_us` (lift + regressors + Gram, as
`identify` does it: `LIFT_BATCH` trajectories at a time) and `chunk_sums_whole_us` (the same
with the whole chunk at once).
"""

import argparse
import importlib
import json
import os
import resource
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import kbjax  # noqa: F401  (float64)
from kbjax.dataset import generate_dataset, load_dataset, save_dataset
from kbjax.identify import identify
from kbjax.lifting import build_lifting, raw_observables
from kbjax.systems import TractorTrailer

identify_module = importlib.import_module("kbjax.identify")  # the name `kbjax.identify` is the function


def naive_functions(system, observables):
    """Each raw observable as a function of one state, by nested `jax.jacfwd`."""
    p = system.nominal_params()
    fields = [lambda x: system.drift(x, p)] + [
        (lambda x, j=j: jnp.asarray(system.input_matrix(x, p))[:, j]) for j in range(system.n_u)
    ]
    bases = [(lambda x, i=i: system.output(x)[i]) for i in range(system.n_y)]
    bases += [(lambda x, i=i: x[i]) for i in range(system.n_x)]

    def build(base, word):
        fn = bases[base]
        for j in word:
            fn = (lambda prev, v: (lambda x: jax.jacfwd(prev)(x) @ v(x)))(fn, fields[j])
        return fn

    return [build(o.base, o.word) for o in observables]


def cpu_us_per_trajectory(work: Callable[[], object], n: int) -> float:
    """Process CPU time of `work()` in microseconds per trajectory of `n`."""
    start = time.process_time()
    work()
    return round(1e6 * (time.process_time() - start) / n, 1)


def stage_profile(path: str, trajectories: int, chunk: int) -> dict[str, float]:
    """`{stage: CPU us per trajectory}` of `identify`'s stages on the first `trajectories` of `path`."""
    data = load_dataset(path)
    system = identify_module.nominal_system(data)
    lifting = build_lifting(system, 2, samples=identify_module._pruning_samples(data, 2000))
    n = min(trajectories, data.n_trajectories) // chunk * chunk
    blocks = []
    read_us = cpu_us_per_trajectory(lambda: blocks.extend(b for b, _ in zip(data.blocks(chunk), range(n // chunk))), n)
    valid, mask = jnp.ones((chunk, data.steps)), jnp.ones(chunk)
    lift = jax.jit(lambda x: lifting.lift(x.reshape(-1, x.shape[-1]).T))

    def sums(batch):
        return lambda x, u: identify_module._chunk_sums(lifting, x, u, valid, mask, batch)

    stages = {"lift_us": lambda x, u: lift(x), "chunk_sums_us": sums(identify_module.LIFT_BATCH),
              "chunk_sums_whole_us": sums(chunk)}
    result = {"trajectories": n, "chunk": chunk, "steps": data.steps, "N": lifting.N,
              "lift_batch": identify_module.LIFT_BATCH, "read_us": read_us}
    for name, fn in stages.items():
        jax.block_until_ready(fn(*blocks[0]))  # compiled before it is timed
        result[name] = cpu_us_per_trajectory(lambda fn=fn: [jax.block_until_ready(fn(x, u)) for x, u in blocks], n)
    return result


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default="data/train.npz")
    ap.add_argument("--naive-samples", type=int, default=512)
    ap.add_argument("--stages", metavar="DATA", help="profile identify's stages on this data set instead")
    ap.add_argument("--trajectories", type=int, default=20_000, help="trajectories --stages profiles")
    ap.add_argument("--chunk", type=int, default=1000, help="trajectories per chunk for --stages")
    args = ap.parse_args()
    if args.stages:
        print(json.dumps(stage_profile(args.stages, args.trajectories, args.chunk)))
        return
    system = TractorTrailer()
    if not os.path.exists(args.data):
        os.makedirs(os.path.dirname(args.data) or ".", exist_ok=True)
        save_dataset(args.data, generate_dataset(system, 50_000, 40, 0.05, seed=0))
    data = load_dataset(args.data)

    t0 = time.perf_counter()
    model, report = identify(data, rho=2)
    identify_s = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    raw = raw_observables(system, 2)
    fns = naive_functions(system, raw)
    naive = jax.jit(jax.vmap(lambda x: jnp.stack([f(x) for f in fns])))
    xs = jnp.asarray(data.x[: args.naive_samples, 0])
    t0 = time.perf_counter()
    naive(xs).block_until_ready()
    naive_compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    values = np.asarray(naive(xs).block_until_ready())
    eval_per_sample = (time.perf_counter() - t0) / len(xs)
    n_states = data.x.shape[0] * data.x.shape[1]
    # Materialized design matrix [psi, u (x) [psi, 1]] of all raw observables on a subset.
    rows = 2000
    rng = np.random.default_rng(0)
    psi = values[rng.integers(0, len(values), rows)]
    u = rng.uniform(-2, 2, (rows, 2))
    design = np.concatenate([psi] + [u[:, [j]] * np.column_stack([psi, np.ones(rows)]) for j in range(2)], 1)
    t0 = time.perf_counter()
    np.linalg.lstsq(design, psi, rcond=None)
    lstsq_per_row = (time.perf_counter() - t0) / rows
    n_pairs = data.x.shape[0] * data.steps
    naive_s = eval_per_sample * n_states + lstsq_per_row * n_pairs
    print(json.dumps({
        "identify_s": round(identify_s, 2), "lifting_s": round(report["lifting_s"], 2),
        "edmd_accumulate_s": round(report["edmd_accumulate_s"], 2), "solve_s": round(report["solve_s"], 3),
        "peak_rss_mb": round(peak, 1), "N": report["N"], "n_raw": report["n_raw"],
        "naive_s": round(naive_s, 1), "naive_compile_s": round(naive_compile_s, 1),
        "naive_eval_us_per_sample": round(eval_per_sample * 1e6, 1),
        "naive_lstsq_s_per_1k_rows": round(lstsq_per_row * 1e3, 4),
        "naive_samples": int(len(xs)), "ratio": round(naive_s / identify_s, 1),
        "design_columns_naive": int(design.shape[1]), "jax": jax.__version__,
    }))


if __name__ == "__main__":
    main()
