"""Benchmark: the paper's identification data set (50,000 tractor-trailer trajectories x 40 RK4
steps of 0.05 s) with kbjax against plain numpy RK4 of the same trajectories, and the CLI.

Prints one JSON object (times in seconds, memory in MB):

- `compile_s`: first `generate_dataset` call minus the steady state; `generate_s`: best of 3
  after it; `simulate_s`: `simulate` alone on the same initial states, inputs and parameters;
- `numpy_s`: numpy RK4 written the natural way over the data layout (`x: (K, 6)`, columns
  `x[:, i]`), `ratio = numpy_s / generate_s`; `numpy_components_first_s`: the same over `(6, K)`
  rows, and `ratio_components_first`; `max_abs_diff`: largest |numpy - kbjax| state difference;
- `peak_rss_mb` of this process (it also holds the numpy results); `cli_wall_s` and
  `cli_peak_rss_mb` of the whole command `kbjax generate --n 50000 --steps 40 --dt 0.05
  --seed 0 --out <tmp>` in a subprocess (import, compilation, simulation and the write).

Run: `python experiments/bench_simulate.py`.
"""

import json
import os
import platform
import resource
import subprocess
import sysconfig
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import kbjax
from kbjax.dataset import generate_dataset
from kbjax.systems import TractorTrailer

N, STEPS, DT, SEED = 50_000, 40, 0.05, 0


def best_of(fn, repeats=3):
    """(best wall time, last result) of `repeats` calls of `fn`."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return min(times), result


def rhs_numpy(system, x, u, mu, kappa, axis):
    """Eq. (1) in numpy; the state components lie along `axis` of `x` (1: (K, 6), 0: (6, K))."""
    _, _, th0, th1, tan_phi, v = np.moveaxis(x, axis, 0)
    tan_kphi = np.tan(kappa * np.arctan(tan_phi))
    mv, d = mu * v, th0 - th1
    omega, a = np.moveaxis(u, axis, 0)
    return np.stack(
        [
            mv * np.cos(th0),
            mv * np.sin(th0),
            mv * tan_kphi / system.l0,
            mv * (np.sin(d) - tan_kphi * np.cos(d) * system.lH / system.l0) / system.l1,
            omega,
            a,
        ],
        axis=axis,
    )


def rk4_numpy(system, x0, us, mu, kappa, dt, axis):
    """States `(S+1, *x0.shape)` from `x0` under `us: (S, *u.shape)`, component axis `axis`."""
    xs = np.empty((len(us) + 1, *x0.shape))
    xs[0] = x = x0
    f = lambda x, u: rhs_numpy(system, x, u, mu, kappa, axis)  # noqa: E731
    for k, u in enumerate(us):
        k1 = f(x, u)
        k2 = f(x + 0.5 * dt * k1, u)
        k3 = f(x + 0.5 * dt * k2, u)
        k4 = f(x + dt * k3, u)
        xs[k + 1] = x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return xs


def run_cli(out):
    """(wall time, peak RSS in MB) of the `kbjax generate` console script in a subprocess.

    The memory comes from GNU time (None without it): RUSAGE_CHILDREN would not do, since a
    child forked from this process keeps this process's RSS high-water mark through exec.
    """
    script = Path(sysconfig.get_path("scripts")) / "kbjax"
    args = f"generate --n {N} --steps {STEPS} --dt {DT} --seed {SEED} --out".split()
    gnu_time = ["/usr/bin/time", "-f", "%M"] if os.path.exists("/usr/bin/time") else []
    start = time.perf_counter()
    proc = subprocess.run(
        [*gnu_time, script, *args, out], check=True, capture_output=True, text=True
    )
    wall = time.perf_counter() - start
    return wall, int(proc.stderr.splitlines()[-1]) / 1024 if gnu_time else None


def main():
    system = TractorTrailer()
    generate = lambda: generate_dataset(system, N, STEPS, DT, seed=SEED)  # noqa: E731
    first, data = best_of(generate, repeats=1)
    generate_s, data = best_of(generate)

    x0, us = data.x[:, 0], data.u
    mu, kappa = data.params["mu"], data.params["kappa"]
    params = system.make_params(mu=mu, kappa=kappa)
    kbjax.simulate(system, x0, us, params, DT)  # compile for this batch size
    simulate_s, _ = best_of(lambda: np.asarray(kbjax.simulate(system, x0, us, params, DT)))

    us_rows = np.ascontiguousarray(np.moveaxis(us, 1, 0))  # (S, K, 2): step k is us[:, k]
    numpy_s, xs_rows = best_of(lambda: rk4_numpy(system, x0, us_rows, mu, kappa, DT, axis=1))
    us_cols = np.ascontiguousarray(np.transpose(us, (1, 2, 0)))  # (S, 2, K)
    x0_cols = np.ascontiguousarray(x0.T)
    numpy_cf_s, xs_cols = best_of(
        lambda: rk4_numpy(system, x0_cols, us_cols, mu, kappa, DT, axis=0)
    )
    diff = np.max(np.abs(np.moveaxis(xs_rows, 0, 1) - data.x))
    diff_layouts = np.max(np.abs(np.transpose(xs_cols, (2, 0, 1)) - np.moveaxis(xs_rows, 0, 1)))
    peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "train.npz")
        cli_wall_s, cli_peak_rss_mb = run_cli(out)
        cli_file_mb = os.path.getsize(out) / 2**20

    print(
        json.dumps(
            {
                "n": N,
                "steps": STEPS,
                "dt": DT,
                "generate_s": round(generate_s, 4),
                "compile_s": round(first - generate_s, 4),
                "simulate_s": round(simulate_s, 4),
                "numpy_s": round(numpy_s, 4),
                "ratio": round(numpy_s / generate_s, 2),
                "numpy_components_first_s": round(numpy_cf_s, 4),
                "ratio_components_first": round(numpy_cf_s / generate_s, 2),
                "max_abs_diff": float(diff),
                "max_abs_diff_numpy_layouts": float(diff_layouts),
                "peak_rss_mb": round(peak_rss_mb, 1),
                "cli_wall_s": round(cli_wall_s, 3),
                "cli_peak_rss_mb": cli_peak_rss_mb and round(cli_peak_rss_mb, 1),
                "cli_file_mb": round(cli_file_mb, 1),
                "jax": jax.__version__,
                "numpy": np.__version__,
                "device": str(jax.devices()[0]),
                "cpus": os.cpu_count(),
                "load_avg_1min": round(os.getloadavg()[0], 2),
                "machine": platform.processor() or platform.machine(),
            }
        )
    )


if __name__ == "__main__":
    main()
