"""Benchmark: grey-box fitting of the slip parameters on the paper's data set (50,000
tractor-trailer trajectories x 40 RK4 steps of 0.05 s; `data/train.npz` if it is that data set,
else generated with seed 0).

Prints one JSON object (times in seconds, compilation included):

- `cli_wall_s`, `cli_peak_rss_mb`: the whole command `kbjax fit-params --data <npz> --out <tmp>
  --per-trajectory` in a subprocess (import, load, global fit, per-trajectory fit, write), with
  the persistent compilation cache off (`KBJAX_CACHE_DIR=`), so it compiles from scratch;
- `global`: the global fit of (mu, kappa): estimates, passes, time;
- `per_trajectory`: mu per trajectory with kappa global, started from the global fit: time,
  passes, the spread of the estimates and their errors against the true mu (MAE, max, corr),
  the number of poorly conditioned trajectories;
- `per_trajectory_kappa`: mu and kappa both per trajectory (kappa is unobservable on
  trajectories that barely steer: see their count);
- `noisy`: mu per trajectory (kappa global) on the first `N_NOISY` trajectories with Gaussian
  noise of `NOISE` added to the recorded positions (m) and angles (rad), once after x_0 only
  and once on x_0 too, with the standard error predicted from the information. The
  noise-free figures above are a consistency check (the data come from the model); these say
  how the estimates degrade. Noise on x_0 biases them: the simulation starts from it.

Run: `python experiments/bench_fit_params.py`.
"""

import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import kbjax
from kbjax.dataset import generate_dataset, load_dataset, save_dataset
from kbjax.fit_params import GaussNewtonSettings, fit_params, summarize
from kbjax.systems import TractorTrailer

N, STEPS, DT, SEED, BATCH, NOISE, N_NOISY = 50_000, 40, 0.05, 0, 5000, 0.01, 5000
SETTINGS = GaussNewtonSettings(batch=BATCH)
DATA = Path(__file__).resolve().parents[1] / "data" / "train.npz"


def load_or_generate():
    if DATA.exists():
        data = load_dataset(DATA)
        if data.x.shape == (N, STEPS + 1, 6) and data.seed == SEED and data.dt == DT:
            return data, str(DATA)
    return generate_dataset(TractorTrailer(), N, STEPS, DT, seed=SEED), None


def per_trajectory_entry(report, name="mu"):
    entry = report["params"][name]
    return {"mode": entry["mode"], **{k: entry[k] for k in ("mean", "std", "min", "max")},
            "vs_true": entry["vs_true"], "vs_true_all": entry["vs_true_all"],
            "n_poorly_conditioned": entry["n_poorly_conditioned"], "information": entry["information"]}


def run_fits(data, kappa_mode="global"):
    glob = fit_params(data, settings=SETTINGS)
    per = fit_params(data, {"mu": "per-trajectory", "kappa": kappa_mode}, init=glob.params, settings=SETTINGS)
    g, p = summarize(glob, data.params), summarize(per, data.params)
    out = {
        "global": {"estimates": {n: e["estimate"] for n, e in g["params"].items()},
                   "passes": g["iterations"], "converged": g["converged"], "time_s": g["time_s"],
                   "loss_final": g["loss_final"]},
        "per_trajectory": {"time_s": p["time_s"], "passes": p["iterations"], "converged": p["converged"],
                           "loss_final": p["loss_final"], "n_poorly_conditioned": p["n_poorly_conditioned"],
                           "mu": per_trajectory_entry(p)},
        "total_time_s": g["time_s"] + p["time_s"],
    }
    if kappa_mode == "global":
        out["per_trajectory"]["kappa"] = p["params"]["kappa"]["estimate"]
    else:
        out["per_trajectory"]["kappa"] = per_trajectory_entry(p, "kappa")
    return out


def main():
    data, path = load_or_generate()
    result = {"n": N, "steps": STEPS, "dt": DT, "batch": BATCH, "data": path or "generated (seed 0)",
              "true_mu": {"mean": float(data.params["mu"].mean()), "std": float(data.params["mu"].std())}}

    with tempfile.TemporaryDirectory() as tmp:
        if path is None:
            path = os.path.join(tmp, "train.npz")
            save_dataset(path, data)
        start = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-c", "import resource, sys; from kbjax.cli import main; rc = main(sys.argv[1:]); "
             "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr); sys.exit(rc)",
             "fit-params", "--data", path, "--out", os.path.join(tmp, "fit.json"), "--per-trajectory"],
            capture_output=True, text=True, check=True, env={**os.environ, "KBJAX_CACHE_DIR": ""})
        result["cli_wall_s"] = time.perf_counter() - start
        result["cli_peak_rss_mb"] = int(proc.stderr.strip().splitlines()[-1]) / 1024
        result["cli_stdout"] = json.loads(proc.stdout)

    result.update(run_fits(data))
    result["per_trajectory_kappa"] = run_fits(data, "per-trajectory")["per_trajectory"]

    # Noise: the first N_NOISY trajectories, noise on the recorded states after x_0, then on all.
    rng = np.random.default_rng(0)
    sub = dataclasses.replace(data, x=data.x[:N_NOISY], u=data.u[:N_NOISY],
                              params={k: v[:N_NOISY] for k, v in data.params.items()})
    result["noisy"] = {"noise_std": NOISE, "n": N_NOISY}
    for label, first in (("after_x0", 1), ("including_x0", 0)):
        noise = np.zeros(sub.x.shape)
        noise[:, first:, :4] = NOISE * rng.standard_normal((N_NOISY, STEPS + 1 - first, 4))
        fit = fit_params(dataclasses.replace(sub, x=sub.x + noise), {"mu": "per-trajectory"},
                         init={"mu": 1.0, "kappa": 0.94}, settings=SETTINGS)
        report = summarize(fit, sub.params)
        # Standard error predicted from the information: sigma / sqrt(S n_x information).
        se = NOISE / np.sqrt(STEPS * 6 * fit.information["mu"])
        result["noisy"][label] = {"passes": fit.iterations, "converged": fit.converged,
                                  "kappa": fit.params["kappa"], "mu": per_trajectory_entry(report),
                                  "predicted_standard_error": {"median": float(np.median(se)),
                                                               "mean": float(se.mean())},
                                  "time_s": fit.time_s}

    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result["machine"] = {"platform": platform.platform(), "cpus": os.cpu_count(), "jax": jax.__version__,
                         "kbjax": kbjax.__version__, "device": str(jax.devices()[0])}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
