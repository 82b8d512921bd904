"""The closed-loop tracking study (paper V-B, Table III, Fig. 3-4).

K-BMPC (the identified KBM), nominal NMPC, LMPC, and an *oracle* NMPC that knows the plant's
true mu and kappa (the lower bound), each tracking the same reference with the same plant
(RK4, true mu and kappa, Ts = 0.05 s). Besides the paper's figures (mean tracking errors, the
mean MPC cost of each controller's own plans, solve times) the study reports the *realized*
cost, eq. 14's stage cost evaluated on the plant's actual outputs and inputs,
`mean_t (y_t - y_ref_t)' Q (y_t - y_ref_t) + u_t' R u_t`: a controller's planned cost is measured
with its own model (a nominal model believes it tracks perfectly), the realized one is not.
"""

import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from jax.typing import ArrayLike

from kbjax.closed_loop import ClosedLoopResult, LoopOptions, run_closed_loop
from kbjax.mpc.controllers import kbmpc, lmpc, nmpc, nmpc_config
from kbjax.mpc.problem import MPCConfig

from .figures import plot_tracking
from .report import cell, table_head, table_row, write_json_report, write_markdown

if TYPE_CHECKING:
    from kbjax.models import KBM
    from kbjax.planning import Reference
    from kbjax.systems.base import ControlAffineSystem

__all__ = ["COLUMNS", "PAPER_TABLE_III", "ROWS", "realized_cost", "realized_stage_costs", "run_tracking_study",
           "target_checks", "tracking_table", "write_study"]

PAPER_TABLE_III = {
    "K-BMPC": {"e_x0y0": 0.0861, "e_x1y1": 0.1783, "e_th0": 0.0347, "e_th1": 0.0213},
    "NMPC": {"e_x0y0": 0.0627, "e_x1y1": 0.1903, "e_th0": 0.0281, "e_th1": 0.0223},
    "LMPC": {"e_x0y0": 0.614, "e_x1y1": 0.2389, "e_th0": 0.0283, "e_th1": 0.0303},
}
ROWS = ("K-BMPC", "NMPC", "LMPC", "oracle NMPC")
COLUMNS = ("e_x0y0", "e_x1y1", "e_th0", "e_th1")


def realized_stage_costs(result: ClosedLoopResult, config: MPCConfig) -> np.ndarray:
    """`(T-1,)`: `(y - y_ref)' Q (y - y_ref) + u' R u` at each step of the plant's trajectory."""
    err = result.y[1:] - result.y_ref[1:]
    Q, R = np.asarray(config.Q), np.asarray(config.R)
    return np.einsum("ti,ij,tj->t", err, Q, err) + np.einsum("ti,ij,tj->t", result.u, R, result.u)


def realized_cost(result: ClosedLoopResult, config: MPCConfig) -> float:
    """The mean of `realized_stage_costs`."""
    return float(np.mean(realized_stage_costs(result, config)))


def run_tracking_study(reference: "Reference", kbm: "KBM", system: "ControlAffineSystem", mu: float = 0.98,
                       kappa: float = 0.94, config: MPCConfig | None = None, progress: bool = False,
                       steps: int | None = None) -> dict[str, ClosedLoopResult]:
    """Run the four controllers on `reference` (a `kbjax.planning.Reference`) against the plant
    with `mu`, `kappa`; `config` (the paper's if omitted) for K-BMPC and LMPC, its horizon and
    weights iterated to convergence (`nmpc_config`) for the two NMPCs. `steps`: run only the
    first `steps` steps (all if omitted); the controllers' windows still see the reference
    beyond, so the run ends as it would inside the whole manoeuvre.
    Returns `{row: ClosedLoopResult}` with `realized_cost` added to each
    result's metrics."""
    config = (MPCConfig() if config is None else config).for_system(system)
    true = system.make_params(mu=mu, kappa=kappa)
    controllers = {
        "K-BMPC": kbmpc(kbm, config=config),
        "NMPC": nmpc(system, dt=reference.dt, config=nmpc_config(config)),
        "LMPC": lmpc(system, dt=reference.dt, config=config),
        "oracle NMPC": nmpc(system, dt=reference.dt, config=nmpc_config(config), params=true),
    }
    results = {}
    for name, controller in controllers.items():
        result = run_closed_loop(controller, system, reference.y, reference.x0, params=true, dt=reference.dt,
                                 steps=steps, options=LoopOptions(progress=progress))
        result.metrics["realized_cost"] = realized_cost(result, config)
        results[name] = result
    return results


def tracking_table(results: Mapping[str, ClosedLoopResult], title: str = "Closed-loop tracking (paper Table III)"
                   ) -> str:
    """Markdown: Table III's columns (ours, paper's in parentheses), then cost and solve time."""
    lines = [f"# {title}", "",
             table_head(["controller", "e_x0y0 (m)", "e_x1y1 (m)", "e_theta0 (rad)", "e_theta1 (rad)",
                         "MPC cost (plans)", "realized cost", "solve ms median / p95 / max", "QP failures"])]
    for row in ROWS:
        m = results[row].metrics
        paper = PAPER_TABLE_III.get(row, {})
        cells = [cell(m[c], paper.get(c), 4) for c in COLUMNS]
        cells += [f"{m['mean_cost']:.4f}", f"{m['realized_cost']:.4f}",
                  f"{m['solve_ms_median']:.2f} / {m['solve_ms_p95']:.2f} / {m['solve_ms_max']:.2f}",
                  str(m["qp_failures"])]
        lines.append(table_row([row, *cells]))
    return "\n".join(lines) + "\n"


def target_checks(results: Mapping[str, ClosedLoopResult]) -> dict[str, Any]:
    """The issue's closed-loop targets, as booleans with the numbers behind them."""
    kb, nm, lm = (results[r].metrics for r in ("K-BMPC", "NMPC", "LMPC"))
    return {
        "kbmpc_beats_nmpc_and_lmpc_on_positions": all(kb[c] < min(nm[c], lm[c]) for c in ("e_x0y0", "e_x1y1")),
        "lmpc_cost_above_kbmpc_planned": lm["mean_cost"] > kb["mean_cost"],
        "lmpc_cost_above_kbmpc_realized": lm["realized_cost"] > kb["realized_cost"],
        "kbmpc_solve_ms_median": kb["solve_ms_median"],
        "max_input_violation": max(r.metrics["max_input_violation"] for r in results.values()),
        "max_output_violation": max(r.metrics["max_constraint_violation"] for r in results.values()),
    }


def write_study(results: Mapping[str, ClosedLoopResult], out_dir: str | os.PathLike, walls: ArrayLike | None = None,
                footprint: ArrayLike | None = None) -> str:
    """Write `table.md`, `tracking.json` and the figures `path.png`, `errors.png`, `inputs.png`,
    `cost_time.png` into `out_dir` (each atomically)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    checks = target_checks(results)
    text = tracking_table(results) + "\n## Targets\n\n" + "\n".join(f"- {k}: {v}" for k, v in checks.items()) + "\n"
    text = write_markdown(out / "table.md", text)
    payload = {row: {"params": r.params, "metrics": r.metrics} for row, r in results.items()}
    payload["paper"] = PAPER_TABLE_III
    payload["targets"] = checks
    write_json_report(out / "tracking.json", payload)
    plot_tracking(results, out, walls=walls, footprint=footprint)
    return text
