"""Benchmark: generating and identifying a data set in memory (`.npz`) and as a chunked store.

    python experiments/bench_dataset.py [--n 1000000] [--steps 40] [--order 2] [--skip-identify]

Each case is one `kbjax` command in a subprocess under GNU time (peak RSS; a multi-process run
reports its largest process): `generate --out D.npz` (the in-memory path), `generate --out
D.zarr` in float64 and float32, the float32 store with `--local-processes 2`, and `identify
--data` of the float64 `.npz` and of the float32 store (with 1 and 2 local processes).
Throughput is trajectories per second of the command's own time (`time_s` of its `--json`
output: after the imports, compilation included); `cpu_s` is the user + system time of the
command and its workers; `disk_mb` is what the output occupies. `load_1min` is the machine's
load average when the benchmark started (other jobs on a shared machine slow every case).
Prints one JSON object.
"""

import argparse
import json
import os
import subprocess
import sysconfig
import tempfile
import time
from pathlib import Path

KBJAX = Path(sysconfig.get_path("scripts")) / "kbjax"


def disk_mb(path):
    path = Path(path)
    files = [path] if path.is_file() else [f for f in path.rglob("*") if f.is_file()]
    return sum(f.stat().st_blocks * 512 for f in files) / 2**20


def run(*args):
    """`{wall_s, peak_rss_mb, cpu_s, **the command's --json output}` of `kbjax args --json --quiet`."""
    start = time.perf_counter()
    proc = subprocess.run(["/usr/bin/time", "-f", "%M %U %S", KBJAX, *map(str, args), "--json", "--quiet"],
                          capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"kbjax {' '.join(map(str, args))} failed:\n{proc.stderr[-2000:]}")
    rss_kb, user_s, system_s = proc.stderr.splitlines()[-1].split()
    return {"wall_s": wall, "peak_rss_mb": int(rss_kb) / 1024, "cpu_s": float(user_s) + float(system_s),
            **json.loads(proc.stdout.strip().splitlines()[-1])}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=1_000_000, help="trajectories (default 1000000)")
    ap.add_argument("--steps", type=int, default=40, help="steps per trajectory (default 40)")
    ap.add_argument("--chunk", type=int, default=10_000, help="trajectories per chunk (default 10000)")
    ap.add_argument("--order", type=int, default=2, help="identify's derivative order (default 2)")
    ap.add_argument("--skip-identify", action="store_true", help="time the generation only")
    args = ap.parse_args()
    result = {"n": args.n, "steps": args.steps, "chunk": args.chunk, "cores": len(os.sched_getaffinity(0)),
              "load_1min": os.getloadavg()[0]}
    common = ["--n", args.n, "--steps", args.steps, "--chunk", args.chunk]
    with tempfile.TemporaryDirectory(dir=".") as tmp:
        cases = {"npz": ("d.npz", []), "store_float64": ("d64.zarr", []),
                 "store_float32": ("d32.zarr", ["--dtype", "float32"]),
                 "store_float32_2_processes": ("d32p.zarr", ["--dtype", "float32", "--local-processes", 2])}
        for name, (out, extra) in cases.items():
            r = run("generate", *common, *extra, "--out", Path(tmp) / out)
            result[f"generate_{name}"] = {"trajectories_per_s": args.n / r["time_s"], "time_s": r["time_s"],
                                         "wall_s": r["wall_s"], "cpu_s": r["cpu_s"],
                                         "peak_rss_mb": r["peak_rss_mb"], "disk_mb": disk_mb(Path(tmp) / out)}
        gen = {k: result[f"generate_{k}"]["trajectories_per_s"] for k in cases}
        result["store_float32_vs_npz_throughput"] = gen["store_float32"] / gen["npz"]
        result["two_process_speedup"] = gen["store_float32_2_processes"] / gen["store_float32"]
        if not args.skip_identify:
            for name, data, extra in (("npz", "d.npz", []), ("store_float32", "d32.zarr", []),
                                      ("store_float32_2_processes", "d32.zarr", ["--local-processes", 2])):
                r = run("identify", "--data", Path(tmp) / data, "--order", args.order, *extra,
                        "--out", Path(tmp) / f"m_{name}")
                result[f"identify_{name}"] = {"time_s": r["identify_s"], "wall_s": r["wall_s"], "cpu_s": r["cpu_s"],
                                              "peak_rss_mb": r["peak_rss_mb"], "N": r["N"]}
            result["identify_two_process_speedup"] = (result["identify_store_float32"]["time_s"]
                                                      / result["identify_store_float32_2_processes"]["time_s"])
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
