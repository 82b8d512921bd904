"""The robustness study: K-BMPC, LMPC and NMPC under the causes the paper gives for its
real-vehicle degradation.

Each condition is a `montecarlo.Randomization` (the Monte Carlo episodes: per-episode slip,
initial-pose offset and measurement noise, seeded per episode, plus the plant-side input delay
and dead zone of `montecarlo.disturbances`) that changes one thing from `nominal` (the Monte
Carlo defaults: mu ~ U[0.97, 0.99], kappa ~ U[0.92, 0.96], initial offsets up to 0.1 m and
0.02 rad, no noise, delay or dead zone), except `noise_2cm_1deg_delay_1`, which combines two.
Pose noise is on `x0, y0` (m) and `theta0, theta1` (rad), none on `tan_phi, v` (the paper's
vehicle measures its pose; steering and speed come from the vehicle's own sensors). The dead
zone's width (0.01 per input, half a percent of the bounds) is about a quarter of the median
command along the parking reference (|omega| 0.036 1/s, |a| 0.039 m/s^2): the small
corrections of the feedback are lost.

Every controller of a condition runs the same episodes (same seed: the same draws, scaled to
the condition's ranges); NMPC runs the first `nmpc_episodes` of them. Success is the Monte
Carlo's (`montecarlo.runner`: the final tractor and trailer poses within 0.3 m and 0.1 rad of
the reference's end). Besides the errors, each row counts the non-finite inputs and the largest
violation of `system.input_bounds` over both the controller's inputs and the inputs the plant
applied, computed from the arrays (not trusting the controller's clipping).
"""

import dataclasses
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import jax
import numpy as np
from jax.typing import ArrayLike

from kbjax.errors import InvalidInputError
from kbjax.montecarlo import Batched, Sequential, Track, run
from kbjax.montecarlo.episodes import Randomization
from kbjax.mpc import OSQPBackend, kbmpc, lmpc, nmpc, nmpc_config
from kbjax.mpc.problem import MPCConfig
from kbjax.systems import TractorTrailer

from .report import write_json_report, write_markdown

if TYPE_CHECKING:
    from kbjax.models import KBM
    from kbjax.montecarlo import MonteCarloResult
    from kbjax.montecarlo.partial import PartialRun
    from kbjax.planning import Reference
    from kbjax.systems.base import ControlAffineSystem

__all__ = ["BACKENDS", "COMBINED", "CONDITIONS", "CONTROLLERS", "ERRORS", "SUCCESS_TARGET", "checks", "Condition",
           "condition_row", "input_checks", "robustness_markdown", "RobustnessConfig", "run_robustness",
           "write_robustness"]

BACKENDS = ("jax", "osqp")

_DEG = math.pi / 180.0


def _pose_noise(position, heading_deg):
    return (position, position, heading_deg * _DEG, heading_deg * _DEG, 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class Condition:
    """A named `randomization` of the study with a one-line `description`."""

    name: str
    description: str
    randomization: Randomization


def _conditions():
    c = [
        ("nominal", "Monte Carlo defaults", {}),
        ("noise_1cm_0.5deg", "pose noise 1 cm / 0.5 deg", {"noise_std": _pose_noise(0.01, 0.5)}),
        ("noise_2cm_1deg", "pose noise 2 cm / 1 deg", {"noise_std": _pose_noise(0.02, 1.0)}),
        ("noise_5cm_1deg", "pose noise 5 cm / 1 deg", {"noise_std": _pose_noise(0.05, 1.0)}),
        ("delay_1", "input delay 1 step (0.05 s)", {"input_delay": 1}),
        ("delay_2", "input delay 2 steps (0.1 s)", {"input_delay": 2}),
        ("dead_zone", "actuator dead zone 0.01 on omega and a", {"dead_zone": (0.01, 0.01)}),
        ("pose_error", "initial pose error up to 0.3 m / 0.05 rad",
         {"position_offset": 0.3, "heading_offset": 0.05}),
        ("slip_mu", "mu ~ U[0.90, 0.97] (identification data: [0.97, 0.99])", {"mu_range": (0.90, 0.97)}),
        ("slip_kappa", "kappa ~ U[0.85, 1.0] (identification data: 0.94)", {"kappa_range": (0.85, 1.0)}),
        ("noise_2cm_1deg_delay_1", "pose noise 2 cm / 1 deg and input delay 1 step",
         {"noise_std": _pose_noise(0.02, 1.0), "input_delay": 1}),
    ]
    return {name: Condition(name, text, Randomization(**kw)) for name, text, kw in c}


CONDITIONS = _conditions()
# The condition of the study's headline figure: K-BMPC completes the reference in >= 95 %.
COMBINED = "noise_2cm_1deg_delay_1"
SUCCESS_TARGET = 0.95
CONTROLLERS = ("kbmpc", "lmpc", "nmpc")
ERRORS = ("e_x0y0", "e_x1y1", "e_th0", "e_th1")


def input_checks(system: "ControlAffineSystem", *inputs: ArrayLike) -> tuple[int, float]:
    """`(non-finite entries, largest violation of system.input_bounds over the finite ones)`
    of the input arrays `inputs` (`(..., m)` each)."""
    u_min, u_max = (np.asarray(b, np.float64) for b in system.input_bounds)
    nonfinite, violation = 0, 0.0
    for u in inputs:
        u = np.asarray(u, np.float64)
        finite = np.isfinite(u)
        nonfinite += int(np.sum(~finite))
        excess = np.where(finite, np.maximum(u - u_max, u_min - u), 0.0)
        violation = max(violation, float(np.max(excess, initial=0.0)))
    return nonfinite, violation


def condition_row(condition: str, controller: str, mc: "MonteCarloResult", system: "ControlAffineSystem"
                  ) -> dict[str, Any]:
    """One row of the study (JSON-ready) from a `MonteCarloResult`."""
    r, m = mc.result, mc.metrics
    nonfinite, violation = input_checks(system, r.u, r.u_plant)
    row = {"condition": condition, "controller": controller, "backend": mc.info["backend"],
           "episodes": int(len(mc.success)), "successes": int(np.sum(mc.success)),
           "success_rate": float(np.mean(mc.success))}
    for key in ERRORS + ("final_e_x0y0", "final_e_x1y1", "final_e_th0", "final_e_th1"):
        row[key] = {"mean": float(np.mean(m[key])), "p95": float(np.percentile(m[key], 95)),
                    "max": float(np.max(m[key]))}
    row.update(qp_failures=int(np.sum(r.failures)), nonfinite_inputs=nonfinite, max_input_violation=violation,
               max_constraint_violation=float(np.max(m["max_constraint_violation"])),
               wall_s=float(r.wall_s), compile_s=float(r.compile_s))
    return row


def _controllers(names, model, system, dt, config, relift, backend):
    """The controllers `names`; with the `"osqp"` backend K-BMPC and LMPC solve with OSQP (else
    with their default, DAQP: the batched engine does not use it)."""
    qp = OSQPBackend if backend == "osqp" else None
    make = {"kbmpc": lambda: kbmpc(model, config, relift=relift, qp_backend=qp),
            "lmpc": lambda: lmpc(system, dt, config, qp_backend=qp),
            "nmpc": lambda: nmpc(system, dt, nmpc_config(config))}
    return {name: make[name]() for name in names}


@dataclasses.dataclass(frozen=True)
class RobustnessConfig:
    """What the study runs: the `conditions` (names of `CONDITIONS`, all if None) with each of
    `controllers` (of `CONTROLLERS`); K-BMPC and LMPC on the `backend` (`"jax"`: batched, with
    `chunk` and `segment` of `montecarlo.Batched`; `"osqp"`: `montecarlo.Sequential`) for `episodes`
    episodes, NMPC on the sequential OSQP backend for `nmpc_episodes`; the first `steps` samples
    of the reference (all if None); episodes seeded by `seed`; K-BMPC's prediction `relift`
    (`kbmpc`'s: None the rule by horizon). Checked at construction (`InvalidInputError`)."""

    conditions: tuple[str, ...] | None = None
    controllers: tuple[str, ...] = CONTROLLERS
    episodes: int = 20
    nmpc_episodes: int = 2
    seed: int = 0
    backend: str = "jax"
    steps: int | None = None
    chunk: int = 64
    segment: int = 100
    relift: bool | None = None

    def __post_init__(self):
        for name in [] if self.conditions is None else self.conditions:
            if name not in CONDITIONS:
                raise InvalidInputError(f"conditions: unknown condition {name!r}; choose from {list(CONDITIONS)}")
        for name in self.controllers:
            if name not in CONTROLLERS:
                raise InvalidInputError(f"controllers: unknown controller {name!r}; choose from {list(CONTROLLERS)}")
        if self.backend not in BACKENDS:
            raise InvalidInputError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        for name in ("episodes", "nmpc_episodes"):
            k = getattr(self, name)
            if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
                raise InvalidInputError(f"{name} must be a positive integer, got {k!r}")


def run_robustness(reference: "Reference", model: "KBM | None", settings: RobustnessConfig = RobustnessConfig(),
                   config: MPCConfig | None = None, progress: Callable[[int], object] | None = None,
                   on_run: Callable[[str, str], object] | None = None, partial: "PartialRun | None" = None) -> dict:
    """Run the study `settings` (a `RobustnessConfig`) on `reference` (a `planning.Reference`),
    K-BMPC with the `KBM` `model` (None if K-BMPC does not run); `config` (`MPCConfig`, the
    paper's if omitted; NMPC iterates it to convergence, `nmpc_config`); the chunk is capped at
    the episodes per device (a chunk is padded to its size). `progress(n)` is called with the
    episode-steps done, `on_run(condition, controller)` before each run. `partial`
    (`montecarlo.partial.PartialRun`): each run keeps its finished chunks in its `child`
    `"CONDITION.CONTROLLER"` and takes those an interrupted study left. Returns the study
    as a JSON-ready dict: `rows` (`condition_row`s), `conditions`, `checks` (the figures the
    study must reach), `info`."""
    names = list(CONDITIONS) if settings.conditions is None else list(settings.conditions)
    controllers, episodes, nmpc_episodes = settings.controllers, settings.episodes, settings.nmpc_episodes
    seed, backend, steps = settings.seed, settings.backend, settings.steps
    if "kbmpc" in controllers and model is None:
        raise InvalidInputError("model: K-BMPC needs the identified KBM")
    if model is not None and abs(model.dt - reference.dt) > 1e-12:
        raise InvalidInputError(f"model: its dt {model.dt} s differs from the reference's {reference.dt} s")
    system = model.lifting.system if model is not None else TractorTrailer()
    made = _controllers(controllers, model, system, reference.dt, config, settings.relift, backend)
    chunk = max(1, min(int(settings.chunk), -(-int(episodes) // len(jax.devices()))))
    start = time.perf_counter()
    rows = []
    for cond in names:
        for name, controller in made.items():
            if on_run is not None:
                on_run(cond, name)
            nmpc = name == "nmpc"
            engine = Batched(chunk, settings.segment) if backend == "jax" and not nmpc else Sequential(chunk)
            mc = run(controller, Track.of(reference, steps), nmpc_episodes if nmpc else episodes, seed,
                     CONDITIONS[cond].randomization, engine, progress,
                     None if partial is None else partial.child(f"{cond}.{name}"))
            rows.append(condition_row(cond, name, mc, system))
    return {"rows": rows, "checks": checks(rows),
            "conditions": {n: {"description": CONDITIONS[n].description,
                               "randomization": CONDITIONS[n].randomization.as_dict()} for n in names},
            "info": {"scenario": reference.scenario, "steps": int(len(reference.y) - 1 if steps is None else steps),
                     "dt": float(reference.dt), "seed": int(seed), "backend": backend, "episodes": int(episodes),
                     "nmpc_episodes": int(nmpc_episodes), "wall_s": time.perf_counter() - start,
                     **({"prediction": made["kbmpc"].prediction, "moves": made["kbmpc"].n_moves}
                        if "kbmpc" in made else {})}}


def checks(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The study's figures: no non-finite input and no input-bound violation in any episode;
    K-BMPC's success rate in `COMBINED` (if it ran) against `SUCCESS_TARGET`."""
    out = {"nonfinite_inputs": int(sum(r["nonfinite_inputs"] for r in rows)),
           "max_input_violation": float(max((r["max_input_violation"] for r in rows), default=0.0))}
    out["inputs_ok"] = out["nonfinite_inputs"] == 0 and out["max_input_violation"] == 0.0
    combined = [r for r in rows if r["condition"] == COMBINED and r["controller"] == "kbmpc"]
    if combined:
        r = combined[0]
        out.update(combined_kbmpc_successes=r["successes"], combined_kbmpc_episodes=r["episodes"],
                   combined_kbmpc_success_rate=r["success_rate"],
                   combined_kbmpc_ok=r["success_rate"] >= SUCCESS_TARGET)
    return out


def robustness_markdown(study: Mapping[str, Any]) -> str:
    """The study as Markdown: one table row per condition and controller (mean errors with
    their p95 over the episodes in parentheses), then the checks."""
    info, c = study["info"], study["checks"]
    lines = [f"# Robustness: {info['scenario']}, {info['steps']} steps, seed {info['seed']}",
             "",
             f"K-BMPC and LMPC on the {info['backend']} backend, NMPC on the OSQP backend; success: final "
             "tractor and trailer poses within 0.3 m and 0.1 rad. Errors: mean over the episodes of the "
             "per-episode mean error (p95 over the episodes).",
             "",
             "| condition | controller | success | e_x0y0 (m) | e_x1y1 (m) | e_th0 (rad) | e_th1 (rad) "
             "| QP failures | non-finite u | max u violation | wall (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in study["rows"]:
        errors = " | ".join(f"{r[k]['mean']:.4f} ({r[k]['p95']:.4f})" for k in ERRORS)
        lines.append(f"| {r['condition']} | {r['controller']} | {r['successes']}/{r['episodes']} | {errors} "
                     f"| {r['qp_failures']} | {r['nonfinite_inputs']} | {r['max_input_violation']:.3g} "
                     f"| {r['wall_s']:.0f} |")
    lines += ["", f"Non-finite inputs over every episode: {c['nonfinite_inputs']}; largest input-bound "
              f"violation: {c['max_input_violation']:.3g}."]
    if "combined_kbmpc_episodes" in c:
        lines.append(f"K-BMPC in {COMBINED}: {c['combined_kbmpc_successes']}/{c['combined_kbmpc_episodes']} "
                     f"episodes completed ({100 * c['combined_kbmpc_success_rate']:.0f} %; target "
                     f"{100 * SUCCESS_TARGET:.0f} %: {'met' if c['combined_kbmpc_ok'] else 'NOT met'}).")
    lines += ["", "Conditions:", ""]
    lines += [f"- `{n}`: {d['description']}" for n, d in study["conditions"].items()]
    return "\n".join(lines) + "\n"


def write_robustness(study: Mapping[str, Any], out_dir: str | os.PathLike) -> None:
    """Write `robustness.json` and `robustness.md` into `out_dir` (created), atomically."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json_report(out / "robustness.json", study, indent=2)
    write_markdown(out / "robustness.md", robustness_markdown(study))
