"""Open-loop prediction study (paper section V-A, Table II and Fig. 2) and model error vs rho.

Test set: `n` trajectories of `steps` RK4 steps drawn by `generate_dataset` from the data
set's own distribution (random state and input sequence; true plant with its own mu per
trajectory, kappa = 0.94 for the tractor-trailer) but from another seed. Each model predicts the
outputs from the first state and the whole input sequence, never seeing the plant again.

Errors (`kbjax.evaluation`), on steps k = 1..S, in units of 1e-4 (m or rad): `e_x0y0`, `e_x1y1` are Euclidean
distances of the tractor and trailer positions, `e_theta0`, `e_theta1` absolute heading errors.
Table II's numbers are their means over all trajectories and steps; Fig. 2 shows the mean over
trajectories at each step.

Rows: KBM, the re-lifted KBM (`kbjax.relifted.ReliftedKBM`: the KBM lifting its predicted state
again at every step; for systems whose states are all outputs), LKBM, NM, LLNM (see
`kbjax.models`), and the *calibrated nominal* model, RK4 with
the midpoint of the training distribution's parameter ranges (mu = 0.98, kappa = 0.94). It
knows everything but each trajectory's own mu, which the initial state does not reveal, so its
error approximates the floor of any model that predicts from the state and inputs alone.
With `fitted` (`{name: value}`) the study adds the *fitted nominal* row: RK4 with one global
value of each parameter fitted to the training trajectories through the simulator
(`kbjax.fit_params`), the calibrated nominal model without knowledge of the parameter ranges.

Errors by prediction length (`run_by_length`, `by_length_json`, `by_length_table`): KBM, the
re-lifted KBM, NM and the calibrated nominal model on fresh trajectories as long as the longest
length (default `LENGTHS`, 10 to 80 steps: 4 s of the tractor-trailer), the mean and median over
trajectories of the error at each length, and each model's ratio to NM's.

Model error vs derivative order (`order_sweep`): KBMs of order rho identified from one training
set, against the Taylor truncation bound of section III-C. A lifting of order rho holds the time
derivatives of x and h of orders 1..rho+1 (`F^(0..rho)` in the paper's notation, where
`F^(0) = dx/dt`) and the truncated model sets the next one to zero, so over a horizon `t = k Ts`
its error is bounded by the Taylor remainder `t^(rho+2)/(rho+2)! * max |d^(rho+2) y/dt^(rho+2)|`
(`"taylor"`). The bound as printed in the paper, `(k Ts)^(rho+1)/(rho+1)! max |F^(rho+1)|`, is
dimensionally consistent only if F^(n) is read as the n-th derivative; that reading (`"printed"`)
is the remainder of a model one order shorter. The maxima are taken over the test set's states
and inputs along the true plant, the derivatives by nested `jax.jvp` with the input held.
"""

import math
import time
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from kbjax.dataset import Dataset, generate_dataset
from kbjax.evaluation import ERRORS, POSITION_ERRORS, SCALE, OpenLoopResult, check_lengths, compare, error_indices
from kbjax.fit_params import fitted_nominal
from kbjax.identify import identify
from kbjax.models import KBM, LKBM, LLNM, NM, AbstractPredictionModel
from kbjax.relifted import ReliftedKBM, missing_states
from kbjax.systems import get_system

from .report import cell, error_columns, table_head, table_row

if TYPE_CHECKING:
    from kbjax.systems.base import ControlAffineSystem

__all__ = ["FITTED", "LENGTHS", "LENGTH_MODELS", "MODEL_ORDER", "PAPER_TABLE_II", "RELIFTED", "by_length_json",
           "by_length_table", "calibrated_params", "default_models", "derivative_maxima", "openloop_json",
           "openloop_table", "order_sweep", "output_derivatives", "run_by_length", "run_openloop", "sweep_table",
           "target_checks", "truncation_bounds"]

RELIFTED = "KBM (re-lifted)"
MODEL_ORDER = ("KBM", RELIFTED, "LKBM", "NM", "LLNM", "calibrated nominal")
FITTED = "fitted nominal"
LENGTHS = (10, 20, 40, 60, 80)
LENGTH_MODELS = ("KBM", RELIFTED, "NM", "calibrated nominal")
PAPER_TABLE_II = {
    "KBM": {"e_x0y0": 6.12, "e_x1y1": 6.94, "e_theta0": 7.18, "e_theta1": 1.24},
    "LKBM": {"e_x0y0": 9.48, "e_x1y1": 12.18, "e_theta0": 16.35, "e_theta1": 2.78},
    "NM": {"e_x0y0": 50.44, "e_x1y1": 42.45, "e_theta0": 21.31, "e_theta1": 4.90},
    "LLNM": {"e_x0y0": 53.90, "e_x1y1": 47.63, "e_theta0": 29.57, "e_theta1": 6.33},
}


def calibrated_params(system: "ControlAffineSystem", param_ranges: Mapping[str, tuple[float, float]] | None = None
                      ) -> Any:
    """Parameters at the midpoint of `param_ranges` (the training distribution's by default)."""
    ranges = system.training_param_ranges() if param_ranges is None else param_ranges
    return system.make_params(**{k: 0.5 * (float(lo) + float(hi)) for k, (lo, hi) in ranges.items()})


def default_models(kbm: KBM, param_ranges: Mapping[str, tuple[float, float]] | None = None,
                   fitted: Mapping[str, float] | None = None) -> dict[str, AbstractPredictionModel]:
    """The study's rows `{name: model}` (`MODEL_ORDER`): KBM, the re-lifted KBM (where the
    system's states are all outputs, `kbjax.relifted.missing_states`), LKBM, NM, LLNM, the calibrated
    nominal model and, given `fitted` (`{name: value}` of every parameter, e.g.
    `fit_params(...).global_params()`), the fitted nominal model."""
    system, dt = kbm.lifting.system, kbm.dt
    nm = NM(system, dt)
    models = {"KBM": kbm}
    if not missing_states(system):
        models[RELIFTED] = ReliftedKBM(kbm)
    models |= {"LKBM": LKBM(kbm), "NM": nm, "LLNM": LLNM(nm),
               "calibrated nominal": NM(system, dt, calibrated_params(system, param_ranges))}
    if fitted is not None:
        models[FITTED] = fitted_nominal(system, dt, fitted)
    return models


def run_openloop(kbm: KBM, n: int = 1000, steps: int = 20, seed: int = 1,
                 param_ranges: Mapping[str, tuple[float, float]] | None = None,
                 fitted: Mapping[str, float] | None = None) -> OpenLoopResult:
    """Table II / Fig. 2 for the identified model `kbm` on `n` fresh trajectories of `steps` steps.

    `param_ranges` is the training distribution of the plant parameters (the system's default
    if None); it draws the test plants and sets the calibrated nominal model. `fitted` adds the
    fitted nominal row (`default_models`).
    """
    system = kbm.lifting.system
    data = generate_dataset(system, n, steps, kbm.dt, seed, param_ranges=param_ranges)
    return compare(system, default_models(kbm, param_ranges, fitted), data)


def run_by_length(kbm: KBM, lengths: Sequence[int] = LENGTHS, n: int = 200, seed: int = 1,
                  param_ranges: Mapping[str, tuple[float, float]] | None = None) -> OpenLoopResult:
    """The `LENGTH_MODELS` rows of `default_models` on `n` fresh trajectories of `max(lengths)`
    steps (drawn like `run_openloop`'s); `InvalidInputError` for a length < 1."""
    lengths = check_lengths(lengths)
    system = kbm.lifting.system
    data = generate_dataset(system, n, lengths[-1], kbm.dt, seed, param_ranges=param_ranges)
    models = default_models(kbm, param_ranges)
    return compare(system, {name: models[name] for name in LENGTH_MODELS if name in models}, data)


def by_length_json(result: OpenLoopResult, lengths: Sequence[int] = LENGTHS, reference: str = "NM"
                   ) -> dict[str, Any]:
    """JSON-ready errors of `result` at each prediction length (`OpenLoopResult.at_lengths`, 1e-4
    units, keyed by the length in steps) and their ratios to the `reference` model's:
    `{"lengths", "n", "steps", "dt", "mean", "median", "ratio_to_<reference>": {"mean", "median"}}`."""
    lengths = check_lengths(lengths)
    stats = result.at_lengths(lengths)
    ratios = {name: {m: {key: {k: v / by[reference][key][k] for k, v in per_k.items()} for key, per_k in errs.items()}
                     for m, errs in by.items()}
              for name, by in stats.items()}
    return {"lengths": list(lengths), "n": result.y_true.shape[0], "steps": result.y_true.shape[1] - 1,
            "dt": float(result.data.dt), **stats, f"ratio_to_{reference}": ratios}


def by_length_table(report: Mapping[str, Any], key: str = "e_x0y0", reference: str = "NM") -> str:
    """Markdown of `by_length_json`'s `report`: the mean error `key` after each length, each
    model's ratio to `reference`'s in parentheses (no heading)."""
    lengths, dt = report["lengths"], report["dt"]
    ratios = report[f"ratio_to_{reference}"]["mean"]
    label = next(f"{what} {k} (1e-4 {unit})" for k, _, what, unit in ERRORS if k == key)
    lines = [f"{label}: mean over {report['n']} fresh trajectories of {report['steps']} steps of the error "
             f"after each prediction length; in parentheses the ratio to {reference}'s.", "",
             table_head(["model", *(f"{k} steps ({k * dt:g} s)" for k in lengths)])]
    for model, errs in report["mean"].items():
        lines.append(table_row([model, *(f"{errs[key][k]:.2f} ({ratios[model][key][k]:.3f})" for k in lengths)]))
    return "\n".join(lines) + "\n"


def target_checks(mean: Mapping[str, Mapping[str, float]]) -> dict[str, Any]:
    """The issue's targets on `mean` (`{model: {key: float}}`)."""
    keys = [k for k, *_ in ERRORS]
    order = ("KBM", "LKBM", "NM", "LLNM")
    ordering = {k: all(mean[a][k] < mean[b][k] for a, b in zip(order, order[1:])) for k in keys}
    vs_nm = {k: mean["KBM"][k] / mean["NM"][k] for k in POSITION_ERRORS}
    vs_floor = {k: mean["KBM"][k] / mean["calibrated nominal"][k] for k in POSITION_ERRORS}
    return {
        "ordering_KBM<LKBM<NM<LLNM": ordering,
        "KBM/NM_position": vs_nm,
        "KBM/calibrated_position": vs_floor,
        "pass": {"ordering": all(ordering.values()), "KBM<=0.4NM": all(r <= 0.4 for r in vs_nm.values()),
                 "KBM<=1.5calibrated": all(r <= 1.5 for r in vs_floor.values())},
    }


# --- model error vs derivative order -----------------------------------------------------------


@eqx.filter_jit
def output_derivatives(system: "ControlAffineSystem", x: ArrayLike, u: ArrayLike, params: Any, order: int
                       ) -> jax.Array:
    """`(order+1, n_y, *batch)`: d^n h/dt^n along dx/dt = F(x, u; p) with `u` held, n = 0..order."""
    field = lambda x: system.dynamics(x, u, params)  # noqa: E731
    levels = lambda x: system.output(x)[None]  # noqa: E731
    for _ in range(order):
        # One chain: the primal of each jvp already holds the lower orders.
        def levels(x, lower=levels):
            value, tangent = jax.jvp(lower, (x,), (field(x),))
            return jnp.concatenate([value, tangent[-1:]])

    return levels(x)


def derivative_maxima(system: "ControlAffineSystem", data: Dataset, order: int) -> dict[str, np.ndarray]:
    """`{key: (order+1,)}`: the largest norm of d^n/dt^n of each error's outputs, n = 0..order,
    over the states and applied inputs of `data` (the true plant, each trajectory its params)."""
    K, S = data.u.shape[:2]
    x = jnp.asarray(data.x[:, :-1].reshape(-1, system.n_x).T)
    u = jnp.asarray(data.u.reshape(-1, system.n_u).T)
    params = system.make_params(**{k: jnp.asarray(np.repeat(v, S)) for k, v in data.params.items()})
    d = np.asarray(output_derivatives(system, x, u, params, order))  # (order+1, n_y, K*S)
    return {key: np.linalg.norm(d[:, idx], axis=1).max(axis=-1) for key, idx in error_indices(system).items()}


def truncation_bounds(maxima: Mapping[str, np.ndarray], rho: int, steps: int, dt: float
                      ) -> dict[str, dict[str, np.ndarray]]:
    """Bounds `{"taylor"|"printed": {key: (steps,)}}` (1e-4 units) at k = 1..steps for order `rho`.

    `maxima` from `derivative_maxima` with order >= rho + 2 (see the module docstring).
    """
    t = dt * np.arange(1, steps + 1)
    return {name: {k: SCALE * t**p / math.factorial(p) * m[p] for k, m in maxima.items()}
            for name, p in (("taylor", rho + 2), ("printed", rho + 1))}


def order_sweep(train: Dataset, test: Dataset, orders: Sequence[int] = (0, 1, 2, 3), progress: bool = False
                ) -> dict[str, Any]:
    """KBMs of each order in `orders` identified from `train`, evaluated on `test` (`Dataset`s).

    Returns a JSON-ready dict: per order `N`, identification time, mean and per-step errors of
    the KBM, and the truncation bounds (per step and their means over the steps).
    """
    system = get_system(train.system)
    orders = sorted({int(r) for r in orders})
    maxima = derivative_maxima(system, test, max(orders) + 2)
    out = {"train_trajectories": train.n_trajectories, "train_steps": train.steps, "train_seed": train.seed,
           "test_trajectories": test.n_trajectories, "test_steps": test.steps,
           "derivative_maxima": {k: v.tolist() for k, v in maxima.items()}, "orders": {}}
    for rho in orders:
        start = time.perf_counter()
        kbm, report = identify(train, rho, progress=progress)
        identify_s = time.perf_counter() - start
        res = compare(system, {"KBM": kbm}, test)
        bounds = truncation_bounds(maxima, rho, test.steps, test.dt)
        out["orders"][str(rho)] = {
            "N": report["N"], "identify_s": identify_s, "condition_number": report["condition_number"],
            "mean": res.mean["KBM"], "per_step": {k: v.tolist() for k, v in res.per_step["KBM"].items()},
            "bound_per_step": {b: {k: v.tolist() for k, v in d.items()} for b, d in bounds.items()},
            "bound_mean": {b: {k: float(v.mean()) for k, v in d.items()} for b, d in bounds.items()},
        }
    return out


# --- reports -----------------------------------------------------------------------------------


def openloop_table(result: OpenLoopResult, config: Mapping[str, Any]) -> str:
    """Markdown report: Table II layout, ours beside the paper's, and the targets."""
    mean, checks = result.mean, target_checks(result.mean)
    lines = [
        "# Open-loop prediction errors (paper Table II)\n\n",
        f"{config['n']} trajectories x {config['steps']} steps of {result.data.dt} s, test seed {config['seed']}; "
        f"model `{config['model']}` (rho = {config['rho']}, N = {config['N']}). Mean over all trajectories and "
        "steps 1..S; each cell: ours (paper).\n\n",
        table_head(["model", *error_columns()]) + "\n",
    ]
    for name in mean:
        paper = PAPER_TABLE_II.get(name, {})
        lines.append(table_row([name, *(cell(mean[name][key], paper.get(key), 2) for key, *_ in ERRORS)]) + "\n")
    if RELIFTED in mean:
        lines.append(f"\n{RELIFTED}: the KBM lifting its predicted state again at every step (`kbjax.relifted`).\n")
    cal = config["calibrated_params"]
    lines.append(f"\nCalibrated nominal: RK4 with {', '.join(f'{k} = {v:g}' for k, v in cal.items())} "
                 "(training distribution's midpoint): the floor of a model that does not know each "
                 "trajectory's mu.\n")
    if FITTED in mean:
        fit = config["fitted_params"]
        lines.append(f"Fitted nominal: RK4 with {', '.join(f'{k} = {v:.5g}' for k, v in fit.items())}, fitted "
                     f"globally through the simulator ({config['fitted_source']}).\n")
    lines.append("\n## Targets\n\n")
    order = checks["ordering_KBM<LKBM<NM<LLNM"]
    lines.append("- ordering KBM < LKBM < NM < LLNM: "
                 + ", ".join(f"{k} {'yes' if v else 'NO'}" for k, v in order.items()) + "\n")
    lines.append("- KBM / NM (position, target <= 0.4): "
                 + ", ".join(f"{k} {v:.2f}" for k, v in checks["KBM/NM_position"].items()) + "\n")
    lines.append("- KBM / calibrated nominal (position, target <= 1.5): "
                 + ", ".join(f"{k} {v:.2f}" for k, v in checks["KBM/calibrated_position"].items()) + "\n")
    return "".join(lines)


def openloop_json(result: OpenLoopResult, config: Mapping[str, Any]) -> dict[str, Any]:
    """JSON-ready dict of every figure of the study."""
    return {
        "config": config,
        "units": {key: f"1e-4 {unit}" for key, _, _, unit in ERRORS},
        "mean": result.mean,
        "per_step": {m: {k: v.tolist() for k, v in d.items()} for m, d in result.per_step.items()},
        "predict_s": result.predict_s,
        "paper_table_II": PAPER_TABLE_II,
        "targets": target_checks(result.mean),
    }


def sweep_table(sweep: Mapping[str, Any], floor: Mapping[str, float] | None = None) -> str:
    """Markdown report of `order_sweep`'s result; `floor` the calibrated nominal's mean errors."""
    keys = [k for k, *_ in ERRORS]
    lines = [
        "# KBM prediction error vs derivative order rho\n\n",
        f"KBMs identified from {sweep['train_trajectories']} training trajectories x {sweep['train_steps']} "
        f"steps drawn with the training seed {sweep['train_seed']} (the training distribution; the data set's first "
        "trajectories if it was generated by this kbjax version), evaluated on the "
        f"{sweep['test_trajectories']} x {sweep['test_steps']}-step test set. Mean errors over steps, "
        "measured / Taylor truncation bound / bound as printed in the paper.\n\n",
        table_head(["rho (N)", *error_columns()]) + "\n",
    ]
    for rho, r in sweep["orders"].items():
        cells = [f"{r['mean'][k]:.2f} / {r['bound_mean']['taylor'][k]:.3g} / {r['bound_mean']['printed'][k]:.3g}"
                 for k in keys]
        lines.append(f"| {rho} ({r['N']}) | " + " | ".join(cells) + " |\n")
    if floor is not None:
        lines.append("| calibrated nominal | " + " | ".join(f"{floor[k]:.2f}" for k in keys) + " |\n")
    lines.append("\nSteps (of the test set's S) on which the measured mean error exceeds the Taylor bound:\n\n")
    lines.append(table_head(["rho", *error_columns(units=False)]) + "\n")
    for rho, r in sweep["orders"].items():
        above = [int(np.sum(np.asarray(r["per_step"][k]) > np.asarray(r["bound_per_step"]["taylor"][k])))
                 for k in keys]
        lines.append(f"| {rho} | " + " | ".join(str(a) for a in above) + " |\n")
    lines.append(
        "\nWhat the bound says: it bounds the error of the *truncated Taylor model* (eq. 13), a model "
        "that knows the plant's derivatives exactly and only drops those above order rho + 1. It is a "
        "worst case (derivative maxima over the sampled states) growing like (k Ts)^(rho+2): at long "
        "horizons it lies far above mean errors, and at a fixed horizon it shrinks with rho. It does not "
        "describe the KBM's error, for two reasons. (1) The lifting is built from the nominal model "
        "(mu = kappa = 1) and each test trajectory has its own mu, which no model predicting from the "
        "state can know: that error grows like k Ts and is outside the bound, so at short horizons the "
        "measured error can sit above the bound, and as rho grows the measured error stops falling at "
        "the calibrated-nominal floor while the bound keeps falling. (2) The KBM is an EDMD least-squares "
        "fit, not the truncated Taylor model: the fit absorbs part of the truncation and of the mean slip "
        "into A, B, H, and keeps a residual where the slipping plant is not in the span of the nominal "
        "observables (kappa enters through tan(kappa phi)), which does not vanish with rho.\n"
    )
    return "".join(lines)
