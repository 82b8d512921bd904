"""The adaptation study: K-BMPC against adaptive K-BMPC, NMPC, LMPC and the oracle NMPC when
each vehicle's slip differs from the training mean.

Episode `i` draws its plant `mu ~ U[mu_range]`, `kappa ~ U[kappa_range]` (default [0.95, 1.0]
and [0.9, 0.98]: partly outside the offline KBM's training range mu in [0.97, 0.99], kappa =
0.94) from `np.random.default_rng([seed, i])`; every controller tracks the same reference from
its first state against that plant (`closed_loop.run_closed_loop`, one episode after another).
Rows:

- `K-BMPC`: the offline KBM (`kbmpc`);
- `K-BMPC (family at prior)`: the parametric family at the prior, never adapted: the adaptive
  controller's offline model, separating what the family's data give from what adaptation gives;
- `adaptive K-BMPC` (`kbmpc_adaptive`); `NMPC`, `LMPC`: the nominal model (mu = kappa = 1);
- `oracle NMPC`: NMPC with the plant's true parameters.

Summary: the mean and standard deviation over episodes of each metric. Targets: the adaptive
K-BMPC's mean `e_x0y0` and `e_x1y1` within 1.2x of the oracle NMPC's, at a median step time under
2 ms (the median over episodes of each episode's median), reported beside plain K-BMPC's from
the same run, since other load on the machine moves both alike. The adaptive row also records
the estimate at the end of each episode and how many steps each parameter spent on the prior.
"""

import dataclasses
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from kbjax.closed_loop import LoopOptions, run_closed_loop
from kbjax.errors import InvalidInputError
from kbjax.mpc.adaptive import kbmpc_adaptive
from kbjax.mpc.controllers import kbmpc, lmpc, nmpc, nmpc_config
from kbjax.mpc.problem import MPCConfig
from kbjax.validation import check_positive

from .report import table_head, table_row, write_json_report, write_markdown

if TYPE_CHECKING:
    from kbjax.models import KBM
    from kbjax.parametric import ParametricKBM
    from kbjax.planning import Reference

__all__ = ["METRICS", "RATIO_TARGET", "ROWS", "STEP_MS_TARGET", "adaptation_table", "AdaptationConfig",
           "episode_params", "run_adaptation_study", "target_checks", "write_adaptation_study"]

ROWS = ("K-BMPC", "K-BMPC (family at prior)", "adaptive K-BMPC", "NMPC", "LMPC", "oracle NMPC")
METRICS = ("e_x0y0", "e_x1y1", "e_th0", "e_th1", "mean_stage_cost", "solve_ms_median", "solve_ms_p95",
           "qp_failures", "max_constraint_violation")
RATIO_TARGET, STEP_MS_TARGET = 1.2, 2.0


@dataclasses.dataclass(frozen=True)
class AdaptationConfig:
    """What the study runs: `episodes` seeded plants (`seed`) with `mu ~ U[mu_range]`, `kappa ~
    U[kappa_range]`, the `rows` (a non-empty subset of `ROWS`), each episode the first `steps`
    steps of the reference (all if None). Checked at construction (`InvalidInputError`)."""

    episodes: int = 5
    seed: int = 0
    mu_range: tuple[float, float] = (0.95, 1.0)
    kappa_range: tuple[float, float] = (0.9, 0.98)
    rows: tuple[str, ...] = ROWS
    steps: int | None = None

    def __post_init__(self):
        unknown = [r for r in self.rows if r not in ROWS]
        if unknown or not self.rows:
            raise InvalidInputError(f"rows must be a non-empty subset of {list(ROWS)}, got {list(self.rows)}")


def episode_params(episodes: int, seed: int = 0, mu_range: tuple[float, float] = (0.95, 1.0),
                   kappa_range: tuple[float, float] = (0.9, 0.98)) -> list[dict[str, float]]:
    """`[{mu, kappa}]`, one per episode (module docstring)."""
    episodes = check_positive("episodes", episodes, integer=True)
    for name, (low, high) in (("mu_range", mu_range), ("kappa_range", kappa_range)):
        if not 0 < low <= high:
            raise InvalidInputError(f"{name} must be (low, high) with 0 < low <= high, got {(low, high)}")
    out = []
    for i in range(episodes):
        rng = np.random.default_rng([seed, i])
        out.append({"mu": float(rng.uniform(*mu_range)), "kappa": float(rng.uniform(*kappa_range))})
    return out


def _controller(row, kbm, family, offline, system, dt, config, true):
    if row == "K-BMPC":
        return kbmpc(kbm, config)
    if row == "K-BMPC (family at prior)":
        return kbmpc(offline, config)
    if row == "adaptive K-BMPC":
        return kbmpc_adaptive(family, config)
    if row == "LMPC":
        return lmpc(system, dt, config)
    return nmpc(system, dt, nmpc_config(config), params=true if row == "oracle NMPC" else None)


def _estimate_record(controller, result):
    """The adaptive controller's estimate after the episode and the steps on the prior."""
    estimator = controller.estimator
    states = estimator.run(result.x, result.u)
    on_prior = np.asarray(estimator.data_information(states) < estimator.min_information).sum(axis=0)
    final = np.asarray(states.theta[-1])
    return {"estimate": dict(zip(estimator.names, final.tolist(), strict=True)),
            "abs_error": {n: abs(v - result.params[n]) for n, v in zip(estimator.names, final.tolist(), strict=True)},
            "steps_on_prior": dict(zip(estimator.names, on_prior.tolist(), strict=True))}


def run_adaptation_study(reference: "Reference", kbm: "KBM", family: "ParametricKBM",
                         settings: AdaptationConfig = AdaptationConfig(),
                         config: MPCConfig | None = None, progress: bool = False) -> dict:
    """Run the rows of `settings` (an `AdaptationConfig`) on `reference` (a
    `kbjax.planning.Reference`) over its seeded plants; `kbm` the offline KBM, `family` the
    `ParametricKBM` of the adaptive controller, `config` the `MPCConfig` (the paper's if omitted;
    the NMPCs iterate it to convergence, `nmpc_config`). Returns a JSON-ready dict: `config`,
    `episodes` (plant, metrics per row, the adaptive row's estimate), `summary` (`{row: {metric:
    {mean, std}}}`) and `targets`."""
    episodes, seed, mu_range, kappa_range, rows, steps = (settings.episodes, settings.seed, settings.mu_range,
                                                          settings.kappa_range, settings.rows, settings.steps)
    config = MPCConfig() if config is None else config
    system = kbm.lifting.system
    plants = episode_params(episodes, seed, mu_range, kappa_range)
    offline = kbmpc_adaptive(family, config).offline
    records = []
    for values in plants:
        true = system.make_params(**values)
        record = {"params": values, "rows": {}}
        for row in rows:
            controller = _controller(row, kbm, family, offline, system, reference.dt, config, true)
            result = run_closed_loop(controller, system, reference.y, reference.x0, true, reference.dt,
                                     steps=steps, options=LoopOptions(progress=progress))
            record["rows"][row] = {k: result.metrics[k] for k in METRICS}
            if row == "adaptive K-BMPC":
                record.update(_estimate_record(controller, result))
        records.append(record)
    summary = {row: {k: {"mean": float(np.mean([r["rows"][row][k] for r in records])),
                         "std": float(np.std([r["rows"][row][k] for r in records]))} for k in METRICS}
               for row in rows}
    study = {"config": {"scenario": reference.scenario, "steps": steps or len(reference.y) - 1,
                        "horizon": config.horizon, "episodes": episodes, "seed": seed, "mu_range": list(mu_range),
                        "kappa_range": list(kappa_range), "rows": list(rows),
                        "family": {"names": list(family.names), "box": [list(b) for b in family.box]}},
             "episodes": records, "summary": summary}
    study["targets"] = target_checks(study)
    return study


def target_checks(study: Mapping[str, Any]) -> dict[str, Any]:
    """The targets of the module docstring, from the rows the study ran."""
    s, out = study["summary"], {}
    if "adaptive K-BMPC" in s and "oracle NMPC" in s:
        for k in ("e_x0y0", "e_x1y1"):
            out[f"adaptive/oracle {k}"] = s["adaptive K-BMPC"][k]["mean"] / s["oracle NMPC"][k]["mean"]
        out["adaptive within 1.2x of the oracle"] = all(out[f"adaptive/oracle {k}"] <= RATIO_TARGET
                                                        for k in ("e_x0y0", "e_x1y1"))
    for row in ("adaptive K-BMPC", "K-BMPC"):
        if row in s:
            out[f"{row} median step ms"] = float(np.median([r["rows"][row]["solve_ms_median"]
                                                            for r in study["episodes"]]))
    if "adaptive K-BMPC" in s:
        out["adaptive median step < 2 ms"] = out["adaptive K-BMPC median step ms"] < STEP_MS_TARGET
    return out


def adaptation_table(study: Mapping[str, Any]) -> str:
    """Markdown: the summary table, the episodes, the targets."""
    cfg, s = study["config"], study["summary"]
    lines = [f"# Adaptation study: {cfg['scenario']}", "",
             f"{cfg['episodes']} episodes (seed {cfg['seed']}) of {cfg['steps']} steps, horizon {cfg['horizon']}; "
             f"plants mu ~ U{cfg['mu_range']}, kappa ~ U{cfg['kappa_range']}. Mean (std) over episodes.", "",
             table_head(["controller", "e_x0y0 (m)", "e_x1y1 (m)", "e_theta0 (rad)", "e_theta1 (rad)",
                         "realized cost", "step ms median", "step ms p95", "QP failures", "max violation"])]
    for row, m in s.items():
        cells = [f"{m[k]['mean']:.4f} ({m[k]['std']:.4f})" for k in ("e_x0y0", "e_x1y1", "e_th0", "e_th1")]
        cells += [f"{m['mean_stage_cost']['mean']:.4g}", f"{m['solve_ms_median']['mean']:.2f}",
                  f"{m['solve_ms_p95']['mean']:.2f}", f"{m['qp_failures']['mean']:.1f}",
                  f"{m['max_constraint_violation']['mean']:.2g}"]
        lines.append(table_row([row, *cells]))
    lines += ["", "## Episodes", ""]
    rows = list(s)
    lines.append("| mu | kappa | " + " | ".join(f"{r} e_x0y0 / e_x1y1" for r in rows) + " | estimate |")
    lines.append("|---|---|" + "---|" * len(rows) + "---|")
    for ep in study["episodes"]:
        cells = [f"{ep['rows'][r]['e_x0y0']:.4f} / {ep['rows'][r]['e_x1y1']:.4f}" for r in rows]
        est = ", ".join(f"{n} {v:.4f}" for n, v in ep.get("estimate", {}).items()) or "-"
        lines.append(f"| {ep['params']['mu']:.4f} | {ep['params']['kappa']:.4f} | " + " | ".join(cells) + f" | {est} |")
    lines += ["", "## Targets", ""]
    lines += [f"- {k}: {v:.3f}" if isinstance(v, float) else f"- {k}: {v}" for k, v in study["targets"].items()]
    return "\n".join(lines) + "\n"


def write_adaptation_study(study: Mapping[str, Any], out_dir: str | os.PathLike) -> str:
    """Write `adapt_study.md` and `adapt_study.json` into `out_dir` (created); returns the table."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InvalidInputError(f"out_dir {str(out)!r} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    text = write_markdown(out / "adapt_study.md", adaptation_table(study))
    write_json_report(out / "adapt_study.json", study)
    return text
