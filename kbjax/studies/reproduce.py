"""`reproduce`: the paper's whole study in one call (what `kbjax reproduce` runs).

Stages, each timed:

1. `generate`: the identification data set (`kbjax.dataset`, 50000 trajectories x 40 steps of
   0.05 s from `seed`), kept in memory, not written;
2. `identify`: the KBM of order rho = 2 (`kbjax.identify`), saved to `out_dir/model`;
3. `openloop`: the open-loop study (Table II, Fig. 2; `kbjax.studies.openloop`) on 1000 fresh
   trajectories x 20 steps from the seed `seed + 1`, and the tractor position errors after 10 to
   80 steps (`kbjax.studies.openloop.LENGTHS`) on as many fresh trajectories of 80 steps;
4. `plan`: the perpendicular-parking reference (80 s, `kbjax.planning`);
5. `tracking`: the tracking study (Table III, Fig. 3-4; `kbjax.studies.tracking`): K-BMPC, NMPC,
   LMPC and the oracle NMPC against the plant with mu = 0.98, kappa = 0.94.

With `quick`, stages 1-2 become `load` (the shipped checkpoint), the open-loop set is 200
trajectories and the tracking runs the first `QUICK_TRACK_STEPS` steps (20 s) of the reference:
the controllers' prediction windows still read the whole reference beyond that step, so the
run, its metrics (over those steps) and figures are those of the first 20 s of the full
manoeuvre, with no end-of-reference braking.

Files in `out_dir`: `summary.md` (Tables II and III, ours beside the paper's, then the solve and
stage times), `reproduce.json` (every figure behind them), `model/` (without `quick`),
`openloop/` (`table.md`, `openloop.json`, `error_propagation.png`), `parking.npz` and
`parking.png` (the reference), `tracking/` (`table.md`, `tracking.json`, `path.png`,
`errors.png`, `inputs.png`, `cost_time.png`).

Determinism: every stage is deterministic for a seed, so `result["tables"]` (the part of
`summary.md` above its timing section) is identical between runs with the same seed and sizes;
solve and stage times, and the versions and device (`kbjax.provenance`), live only in the
timing section and the JSON.
"""

import contextlib
import os
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from kbjax.checkpoint import load_model, save_model
from kbjax.dataset import generate_dataset
from kbjax.errors import InvalidInputError, KbjaxError
from kbjax.evaluation import ERRORS
from kbjax.identify import identify
from kbjax.io import write_text
from kbjax.planning import plan, save_reference
from kbjax.shipped import shipped_model_path
from kbjax.systems import TractorTrailer
from kbjax.validation import check_positive

from .figures import plot_error_propagation, plot_reference, save_figure
from .openloop import (
    LENGTHS,
    MODEL_ORDER,
    PAPER_TABLE_II,
    RELIFTED,
    by_length_json,
    by_length_table,
    calibrated_params,
    openloop_json,
    openloop_table,
    run_by_length,
    run_openloop,
)
from .report import cell, error_columns, table_head, table_row, with_versions, write_json_report, write_markdown
from .tracking import PAPER_TABLE_III, run_tracking_study, write_study

if TYPE_CHECKING:
    from kbjax.planning import Reference

__all__ = ["COST_COLUMNS", "DEFAULT_MODEL", "DT", "FULL_SIZES", "LMPC_IS_NMPC", "QUICK_SIZES", "QUICK_TRACK_STEPS",
           "RHO", "SCENARIO", "TRACKING_COLUMNS", "reproduce", "summary_tables"]

DEFAULT_MODEL = shipped_model_path()
FULL_SIZES = {"n_train": 50_000, "train_steps": 40, "n_test": 1000, "test_steps": 20, "track_steps": None}
QUICK_TRACK_STEPS = 400
QUICK_SIZES = {"n_test": 200, "test_steps": 20, "track_steps": QUICK_TRACK_STEPS}
RHO, DT, SCENARIO = 2, 0.05, "parking"
TRACKING_COLUMNS = (("e_x0y0", "e_x0y0 (m)"), ("e_x1y1", "e_x1y1 (m)"), ("e_th0", "e_theta0 (rad)"),
                    ("e_th1", "e_theta1 (rad)"))
# `kbjax.mpc.controllers`: `lmpc` and `nmpc` share the model `NM(system, dt)` and `nmpc_config` keeps
# the horizon, weights and constraints; they differ only in the iteration limits and OSQP's tolerances.
LMPC_IS_NMPC = ("LMPC's and NMPC's tracking errors agree to the printed digits (within one unit of the last) "
                "because they solve the same problem: both predict with the nominal RK4 model (mu = kappa = 1) "
                "under the same cost and constraints, and LMPC's iterative linearization (at most 3 QPs a step, "
                "from the shifted previous plan) is the Gauss-Newton iteration that NMPC runs to convergence, so "
                "it ends at NMPC's solution up to its looser stopping and QP tolerances.")
COST_COLUMNS = (("mean_cost", "MPC cost (plans)"), ("plan_true_cost", "plans' cost on the plant"),
                ("realized_cost", "realized cost"))


class _Stages:
    """Times named stages and, with `progress`, prints `[i/n] name: what` and the time to stderr."""

    def __init__(self, names, progress):
        self.names, self.progress, self.seconds = list(names), progress, {}

    @contextlib.contextmanager
    def __call__(self, name, what):
        i = self.names.index(name) + 1
        if self.progress:
            print(f"kbjax reproduce [{i}/{len(self.names)}] {name}: {what} ...", file=sys.stderr, flush=True)
        start = time.perf_counter()
        yield
        self.seconds[name] = time.perf_counter() - start
        if self.progress:
            print(f"kbjax reproduce [{i}/{len(self.names)}] {name}: done in {self.seconds[name]:.1f} s",
                  file=sys.stderr, flush=True)


def _sizes(quick, overrides):
    sizes = dict(FULL_SIZES) | (QUICK_SIZES if quick else {})
    unknown = set(overrides) - set(FULL_SIZES)
    if unknown:
        raise InvalidInputError(f"unknown sizes {sorted(unknown)}; choose from {sorted(FULL_SIZES)}")
    for name, value in overrides.items():
        if value is not None:
            sizes[name] = check_positive(name, value, integer=True)
    return sizes


def reproduce(out_dir: str | os.PathLike, seed: int = 0, quick: bool = False, progress: bool = True, *,
              model: str | os.PathLike | None = None, reference: "Reference | None" = None, **sizes: int | None
              ) -> dict[str, Any]:
    """Run the study (module docstring) and write its files to `out_dir`.

    **Arguments:**
    - `seed`: the training data's seed (without `quick`); the open-loop test set uses `seed + 1`
      (`seed + 2` if that is the model's training seed).
    - `quick`: use the checkpoint `model` (default `DEFAULT_MODEL`, the shipped one) instead of
      generating data and identifying, and the smaller `QUICK_SIZES`.
    - `progress`: print the stages to stderr (and the inner loops' progress, `kbjax.progress`).
    - `reference`: a `kbjax.planning.Reference` to track instead of planning the parking one.
    - `sizes`: override `n_train`, `train_steps`, `n_test`, `test_steps` (trajectories and their
      steps) or `track_steps` (track the reference's first `track_steps` steps, the windows seeing the
      reference beyond; None: all).

    **Returns:** a dict: `tables` (Markdown, deterministic), `timing` (Markdown, ending with the versions), `stage_s`
    (`{stage: s}`), `openloop` (`{model: {error: mean, 1e-4 m or rad}}`), `tracking`
    (`{controller: metrics}`), `files` (the paths written), `sizes`, `config`.
    """
    if model is not None and not quick:
        raise InvalidInputError("model applies to quick=True only (the full run identifies its own)")
    seed = int(seed)
    if seed < 0:
        raise InvalidInputError(f"seed must be a non-negative integer, got {seed}")
    sizes = _sizes(quick, sizes)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InvalidInputError(f"out_dir {str(out)!r} exists and is not a directory")
    names = (["load"] if quick else ["generate", "identify"]) + ["openloop", "plan", "tracking"]
    stage = _Stages(names, progress)
    system = TractorTrailer()
    files = []

    if quick:
        model_path = Path(DEFAULT_MODEL if model is None else model)
        with stage("load", f"the checkpoint {model_path}"):
            kbm, meta = load_model(model_path, system)
        info = meta.get("info", {})
        ranges = info.get("data_param_ranges") or system.training_param_ranges()
        train_seed, model_name = info.get("data_seed"), model_path.name
        out.mkdir(parents=True, exist_ok=True)
    else:
        out.mkdir(parents=True, exist_ok=True)
        with stage("generate", f"{sizes['n_train']} trajectories x {sizes['train_steps']} steps, seed {seed}"):
            data = generate_dataset(system, sizes["n_train"], sizes["train_steps"], DT, seed, progress=progress)
        with stage("identify", f"KBM of order rho = {RHO}"):
            kbm, report = identify(data, RHO, progress=progress)
            info = {"data_seed": seed, "data_trajectories": data.n_trajectories, "data_steps": data.steps,
                    "data_param_ranges": data.param_ranges, "report": report}
            files.append(save_model(out / "model", kbm, info))
        ranges, train_seed, model_name = data.param_ranges, seed, "model"
        del data
    ranges = {k: tuple(v) for k, v in ranges.items()}
    test_seed = seed + 1 if seed + 1 != train_seed else seed + 2

    with stage("openloop", f"{sizes['n_test']} trajectories x {sizes['test_steps']} and x {LENGTHS[-1]} steps, "
               f"seed {test_seed}"):
        openloop, by_length, config = _openloop(kbm, sizes, test_seed, ranges, model_name, train_seed, out / "openloop")
        files += [out / "openloop" / f for f in ("table.md", "openloop.json", "error_propagation.png")]

    with stage("plan", f"the {SCENARIO} reference" if reference is None else "skipped: reference given"):
        if reference is None:
            reference = _plan(out)
            files += [out / f"{SCENARIO}.npz", out / f"{SCENARIO}.png"]
    full_steps = len(reference.t) - 1
    steps = min(full_steps, sizes["track_steps"] or full_steps)

    with stage("tracking", f"4 controllers x {steps} steps of {reference.scenario}"):
        results = run_tracking_study(reference, kbm, system, progress=progress, steps=steps)
        write_study(results, out / "tracking", walls=reference.walls, footprint=reference.footprint)
        files += [out / "tracking" / f for f in ("table.md", "tracking.json", "path.png", "errors.png",
                                                 "inputs.png", "cost_time.png")]

    scope = (f"all {steps} steps ({reference.t[-1]:.0f} s)" if steps == full_steps else
             f"the first {steps} of its {full_steps} steps ({reference.t[steps]:.0f} of {reference.t[-1]:.0f} s; "
             "the controllers see the reference beyond)")
    config |= {"mode": "quick" if quick else "full", "tracking": {
        "scenario": reference.scenario, "steps": steps, "reference_steps": full_steps,
        "plant": next(iter(results.values())).params, "plan_report": reference.report}}
    tracking = {row: r.metrics for row, r in results.items()}
    tables = summary_tables(openloop, tracking, config, scope, by_length)
    timing = with_versions(_timing(tracking, stage.seconds))
    write_text(out / "summary.md", tables + "\n" + timing)
    payload = {"config": config, "sizes": sizes, "stage_s": stage.seconds,
               "openloop": {"mean": openloop, "paper_table_II": PAPER_TABLE_II, "by_length": by_length},
               "tracking": {"metrics": tracking, "paper_table_III": PAPER_TABLE_III}}
    write_json_report(out / "reproduce.json", payload)
    files += [out / "summary.md", out / "reproduce.json"]
    return {"tables": tables, "timing": timing, "stage_s": stage.seconds, "openloop": openloop,
            "by_length": by_length, "tracking": tracking, "files": [str(f) for f in files], "sizes": sizes,
            "config": config}


def _openloop(kbm, sizes, test_seed, ranges, model_name, train_seed, out):
    """The open-loop stage: its files in `out`; returns the means, the errors by prediction length
    (`by_length_json`) and the study's config."""
    system = kbm.lifting.system
    out.mkdir(parents=True, exist_ok=True)
    result = run_openloop(kbm, sizes["n_test"], sizes["test_steps"], test_seed, ranges)
    cal = calibrated_params(system, ranges)
    config = {"model": model_name, "rho": kbm.lifting.rho, "N": kbm.lifting.N, "dt": kbm.dt,
              "n": sizes["n_test"], "steps": sizes["test_steps"], "seed": test_seed, "train_seed": train_seed,
              "param_ranges": ranges, "calibrated_params": {k: float(getattr(cal, k)) for k in system.param_names}}
    by_length = by_length_json(run_by_length(kbm, LENGTHS, sizes["n_test"], test_seed, ranges))
    write_markdown(out / "table.md", openloop_table(result, config) + "\n## Errors by prediction length\n\n"
                   + by_length_table(by_length))
    write_json_report(out / "openloop.json", openloop_json(result, config) | {"by_length": by_length})
    plot_error_propagation(result.per_step, kbm.dt, out / "error_propagation.png")
    return result.mean, by_length, config


def _plan(out):
    """Plan the parking reference; write it and its drawing to `out`."""
    reference = plan(SCENARIO)
    r = reference.report
    if not r["converged"]:
        raise KbjaxError(f"planning {SCENARIO} did not converge: constraint violation "
                         f"{max(r['node_defect'], r['violation'], r['goal_error']):.2g}")
    save_reference(out / f"{SCENARIO}.npz", reference)
    save_figure(plot_reference(reference), out / f"{SCENARIO}.png")
    return reference


def summary_tables(openloop: Mapping[str, Mapping[str, float]], tracking: Mapping[str, Mapping[str, Any]],
                   config: Mapping[str, Any], scope: str, by_length: Mapping[str, Any] | None = None) -> str:
    """Markdown of Tables II and III (ours, the paper's in parentheses) and, given `by_length`
    (`kbjax.studies.openloop.by_length_json`), the errors by prediction length: no timings."""
    keys = [k for k, *_ in ERRORS]
    lines = [f"# kbjax reproduce ({config['mode']})", "",
             f"Model `{config['model']}`: KBM of order rho = {config['rho']}, N = {config['N']} lifted states, "
             f"Ts = {config['dt']} s, trained on seed {config['train_seed']}.", "",
             "## Table II: open-loop prediction errors", "",
             f"{config['n']} test trajectories x {config['steps']} steps (seed {config['seed']}); mean over "
             "trajectories and steps, in 1e-4 m / 1e-4 rad; ours (paper).", "",
             table_head(["model", *error_columns()])]
    for name in MODEL_ORDER:
        paper = PAPER_TABLE_II.get(name, {})
        lines.append(table_row([name, *(cell(openloop[name][k], paper.get(k), 2) for k in keys)]))
    cal = ", ".join(f"{k} = {v:g}" for k, v in config["calibrated_params"].items())
    lines += ["", f"Calibrated nominal: RK4 with {cal}, the floor of a model that cannot know each "
              "trajectory's mu (not in the paper).", "",
              f"{RELIFTED}: the same KBM lifting its predicted state again at every step (`kbjax.relifted`, "
              "not in the paper).", ""]
    if by_length is not None:
        lines += ["## Open-loop errors by prediction length", "", by_length_table(by_length)]

    track = config["tracking"]
    plant = ", ".join(f"{k} = {v:g}" for k, v in track["plant"].items())
    costs = [(k, label) for k, label in COST_COLUMNS if all(k in m for m in tracking.values())]
    columns = [label for _, label in TRACKING_COLUMNS] + [label for _, label in costs] + ["QP failures"]
    lines += ["## Table III: closed-loop tracking", "",
              f"The {track['scenario']} reference, {scope}, against the RK4 plant with {plant}; mean errors "
              "over the samples in m / rad; ours (paper). Costs: eq. 14's stage cost, of each controller's "
              "own plans under its own model, and realized on the plant.", "",
              table_head(["controller", *columns])]
    for row, m in tracking.items():
        paper = PAPER_TABLE_III.get(row, {})
        cells = [cell(m[k], paper.get(k), 4) for k, _ in TRACKING_COLUMNS]
        cells += [f"{m[k]:.4f}" for k, _ in costs] + [str(m["qp_failures"])]
        lines.append(table_row([row, *cells]))
    if _agree(tracking, ("LMPC", "NMPC"), [k for k, _ in TRACKING_COLUMNS]):
        lines += ["", LMPC_IS_NMPC]
    return "\n".join(lines) + "\n"


def _agree(tracking, rows, keys, digits=4):
    """Whether the `rows` of `tracking` exist and, in every column `keys`, differ by at most one
    unit of the last of the `digits` decimals Table III prints."""
    if not all(row in tracking for row in rows):
        return False
    return all(max(tracking[r][k] for r in rows) - min(tracking[r][k] for r in rows) <= 10.0**-digits
               for k in keys)


def _timing(tracking, stage_s):
    """Markdown of the solve times and the stage times (these vary from run to run)."""
    lines = ["## Timing (varies from run to run)", "",
             "| controller | solve ms median | p95 | max |", "|---|---|---|---|"]
    for row, m in tracking.items():
        lines.append(f"| {row} | {m['solve_ms_median']:.2f} | {m['solve_ms_p95']:.2f} | {m['solve_ms_max']:.2f} |")
    lines += ["", "| stage | s |", "|---|---|"]
    lines += [f"| {name} | {s:.1f} |" for name, s in stage_s.items()]
    lines.append(f"| total | {sum(stage_s.values()):.1f} |")
    return "\n".join(lines) + "\n"
