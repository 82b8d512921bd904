"""Studies of the literature systems: the open-loop table and a closed-loop tracking run.

For a system of `SETTINGS` (the planar quadrotor, the cart-pole, the ball and beam)
`run_system_study`:

1. generates `train` training trajectories of `train_steps` RK4 steps of `dt` (seed `seed`;
   each trajectory its own plant parameters, uniform in `system.training_param_ranges()`,
   5-15 % off the nominal model) and identifies a KBM of order `rho` on the nominal model
   (`dt`, `train_steps`, `rho` and the MPC's tuning per system in `SETTINGS`);
2. **open loop** (as Table II): `test` fresh trajectories of `steps` steps from the same
   distribution (seed `seed + 1`), predicted by the KBM, the KBM re-lifted every step
   (`kbjax.relifted.ReliftedKBM`, row "KBM (re-lifted)"), LKBM, NM and LLNM from the first
   state and the whole input sequence; `e_position` is the mean over trajectories and steps
   1..S of the Euclidean distance of the position outputs (quadrotor `x, z`; cart-pole `p`;
   ball and beam `r`; m), `e_theta` of the absolute angle error (rad);
3. **closed loop**: K-BMPC with the identified KBM (lifted or re-lifted prediction:
   `StudySettings.relift`), NMPC and LMPC on the nominal model, all
   with the same horizon and weights (`StudySettings`), track a smooth transfer (`reference`)
   of the plant at the midpoint of the training ranges (the mismatched plant). Per
   controller: `e_position` (mean position error, m), `e_theta` (mean |theta error|, rad),
   `final_e_position` (m, last sample), `mean_stage_cost`, `qp_failures`, `solve_ms_median`;
   K-BMPC's also its `prediction` ("lifted" or "re-lifted").

The references (`reference`): from rest at the origin, a quintic transfer of the positions
(quadrotor `x: 0 -> 1 m`, `z: 0 -> 0.5 m`; cart-pole `p: 0 -> 0.5 m`; ball and beam
`r: 0 -> 0.3 m`) over `transfer_s`, then held for `hold_s`, the angles and angular rates 0 and the
velocities the transfer's own.

Tuning (`SETTINGS`; the terminal weight is `10 Q`, `mpc.problem.TERMINAL_WEIGHT`, at every horizon, and
the input moves `StudySettings.moves`, 10 over the 25 steps: `MPCConfig`'s defaults beyond 20 steps,
`100 Q` and 12 moves, were chosen on the tractor-trailer's 80 steps after these studies were
measured): the quadrotor samples
every 0.02 s with a horizon of 25 steps (0.5 s, the time its thrusts take to tilt it and move it
sideways); the stage cost weighs its thrusts absolutely (`u^T R u`), so `R` is tiny (1e-4) lest the
cost pull them below its weight. The cart-pole samples every 0.02 s with 25 steps (0.5 s, long
enough to bring the cart back without letting the pole fall; at 0.3 s the cart ran to the end of its
track), a KBM of order 4 trained on trajectories as long as the horizon (order 2 on 20 steps
extrapolated badly beyond them and K-BMPC lost the pole; order 3 tracked with 1.6 times NMPC's
error), and weighs the cart's position and the pole's angle 10, their rates 1, the force 1e-2 per
N^2. The ball and beam samples every 0.02 s with 25 steps (0.5 s), a KBM of order 2 (18
observables) on 20-step trajectories (0.4 s: under random torques the ball's weight tips the
beam, so longer ones run off it; even so, at seed 0, 18 % of them roll past the beam's end,
`|r| > 0.5 m`, where the model has no end stop, and 38 % tilt the beam beyond 0.5 rad, at most
1.16), and weighs the ball's position 10, the beam's angle and the ball's speed 1, the beam's rate
0.1 and the torque 1e-3 per (N m)^2 (absolutely, `u^T R u`, as the quadrotor's thrusts; the hold
at 0.3 m takes 0.16 N m).

K-BMPC's prediction (`relift`, passed to `kbmpc`; both horizons exceed `LONG_HORIZON` = 20, where
`kbmpc` would re-lift by default) is chosen per system by the closed-loop error, measured with
`experiments/systems_study.py` (2000 training trajectories, seed 0). Cart-pole, horizon 25:
K-BMPC/NMPC position error 0.99 lifted, 1.08 re-lifted (and a 10 times slower step), so lifted;
with seeds 0 / 1 / 2 the lifted one gives 0.991 / 1.008 / 1.016: on the cart-pole K-BMPC ties
NMPC, it does not beat it (below: why).
Quadrotor, horizon 25: 0.52 lifted, 0.48 re-lifted (the same median step), so re-lifted.
Ball and beam, horizon 25: 6.47 lifted, 0.778 re-lifted, so re-lifted.

Measured and not shipped, for the cart-pole (K-BMPC/NMPC position error, lifted / re-lifted;
NMPC and LMPC always with the same horizon and weights): a horizon of 50 steps, with which NMPC
settles the cart (its error 0.027 -> 0.005 m): 11 / 1.48; a viscous cart friction the nominal
model lacks (training plants 0.5-1 N s/m; open-loop KBM/NM 0.20): 1.62 / 1.62 at horizon 25,
20 / 3.9 at 50; training data nearer the tracking regime (forces within 2 N, |theta| <= 0.4
rad, rates within 1): 5.8 / 1.09 at 25, diverged / 1.11 at 50 (with friction 3.3 / 1.18 and
153 / 2.2). The KBM's open-loop gain over the nominal model did not carry over to tracking on
the cart-pole in any of these.

Why the cart-pole's K-BMPC cannot beat NMPC on the position error here: a more accurate model tracks
the cart *worse*. The oracle, NMPC on the plant's true parameters (what a perfect identification
would give), has 1.11 times nominal NMPC's position error with the shipped settings (plant at the
midpoint; 1.17 at the upper end of the training ranges, 0.23 kg and 0.46 m), and 1.02-1.69 in all
134 runs without QP failures over these variants: horizons 10-50; the terminal weight 10 Q or the
nominal model's LQR cost-to-go at the upright (NMPC's error 0.027 -> 0.0075 m; at horizon 40 the
oracle's 1.02-1.11); Q's angle weight 0.1-100, rate weights 0.1-10, R 1e-3-1; transfers of 0.5 or 1
m over 0.75-3 s, to and back; sinusoids of 0.1-0.3 m at 0.5-1.5 Hz. Its realized stage cost is above
NMPC's too in 50 of the 74 where it was recorded (0.92-3.4 times). The oracle wins only where NMPC
fails QPs (a 1 Hz sinusoid with rate weights 0.1: 0.17-0.31, 16-110 failures) or where Q weighs the
position alone and the pole falls (0.72-0.78, mean angle error 3 rad). The sign is the pole
length's: with the plant's pole longer than the nominal one nominal NMPC tracks better (length +50
%: oracle 1.51; mass +50 %: 1.06; 15 % lighter and shorter: 0.86). Along the oracle's tracking run,
the re-lifted KBM predicts the cart over 25 steps 7 times closer to the plant than the nominal model
(1.8e-4 vs 1.2e-3 m; the lifted KBM 2.1e-3, better up to 10 steps) and its K-BMPC tracks like the
oracle (1.08 vs 1.11).

Measured for issue 20's closed-loop figure and not shipped (K-BMPC/NMPC position error, seeds
0 / 1 / 2 where three are given, else seed 0; lifted unless said; LMPC/NMPC 1.000 in every one): full
resolution (`moves="full"`) 0.989 / 0.950 / 0.993; full resolution re-lifted 1.076; 10 moves
re-lifted 1.077; lifted at horizons 30 / 35 / 40: 3.24 / 7.05 / 15.3 (the oracle 1.14 / 1.16 /
1.15), re-lifted at 35 1.116; the plant at the upper end of the training ranges 1.003 / 1.024 /
1.021 (oracle 1.17); training plants 5-15 % lighter and shorter (the sign on which the oracle wins,
0.90): open-loop KBM/NM 2.31 (re-lifted 2.05), K-BMPC 1.57; a cart friction of 0.5-1 N s/m the
nominal model lacks (oracle 0.78, 0.77 with the LQR terminal cost): K-BMPC 1.62 (3.09 with it),
re-lifted 1.615 (2.43). With the friction, along the oracle's run the KBM's 25-step cart prediction
is 10 times closer than the nominal model's, its pole angle's 0.047 rad off (the run's largest angle
is 0.03 rad).

The ball and beam meets both of issue 20's figures (`experiments/systems_study.py --system
ball_beam`, 2000 training and 200 test trajectories, seeds 0 / 1 / 2): open loop, the re-lifted
KBM's position error is 0.435 / 0.456 / 0.416 times the nominal model's (the lifted KBM's 0.791 /
0.882 / 0.877); closed loop, K-BMPC's 0.778 / 0.783 / 0.787 times nominal NMPC's (NMPC 1.48 mm,
LMPC 1.002 times NMPC's; no QP failures). Model accuracy matters here, as it does not on the
cart-pole: the oracle, NMPC on the plant's true parameters, tracks with 0.761 times nominal NMPC's
error. Where the gain comes from (seed 0, the hold lengthened to 4 s): holding the ball takes
`tau = M G r`, and nominal NMPC, which believes the lighter ball, settles 1.69 mm beyond the goal,
K-BMPC 0.41 mm short of it, the oracle within 0.01 mm; over the 3 s transfer nominal NMPC tracks
best (mean 1.13 mm; K-BMPC 1.29, the oracle 1.21). Measured and not shipped (seed 0, K-BMPC/NMPC
with the oracle's in parentheses): horizons 40 / 50: 0.890 (0.823) / 0.871 (0.789); at 50, the
beam's rate weighed 1: 0.772 (0.779), training trajectories of 10 steps: 0.867; the plant at the
upper end of the training ranges (0.0575 kg, 0.023 kg m^2): 0.711 (0.659). Sampled every 0.05 s
(horizon 25, 1.25 s; a data-set box of 0.3 rad and 0.5 m/s or rad/s) K-BMPC/NMPC was 0.776 /
0.822 / 0.818 (the oracle 0.27, the lifted K-BMPC 17.1), but its 1 s training trajectories were
not a ball on a beam: 89 % ran off the beam, the beam turned up to 3.3 rad.
"""

import dataclasses
import os
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from kbjax.closed_loop import ClosedLoopResult, run_closed_loop
from kbjax.dataset import generate_dataset
from kbjax.evaluation import predict_batch
from kbjax.identify import identify
from kbjax.models import KBM, LKBM, LLNM, NM
from kbjax.mpc import MPCConfig, kbmpc, lmpc, nmpc
from kbjax.mpc.controllers import nmpc_config
from kbjax.mpc.problem import TERMINAL_WEIGHT
from kbjax.relifted import ReliftedKBM
from kbjax.systems import get_system

from .openloop import calibrated_params

if TYPE_CHECKING:
    from kbjax.systems.base import ControlAffineSystem

__all__ = ["SETTINGS", "StudySettings", "SystemStudyResult", "closed_loop_table", "open_loop_table", "reference",
           "run_system_study", "write_system_study"]


@dataclasses.dataclass(frozen=True)
class StudySettings:
    """One system's study: `positions` (the output names of the position error), the sampling
    time `dt` (s), the transfer `goal` (`{output name: final value}`), `transfer_s` and `hold_s`
    (s), the MPC `horizon` (samples), the diagonals of `Q: (n_y,)` and `R: (m,)`, the KBM's
    order `rho`, the training trajectories' length `train_steps` (samples), `relift`: whether
    K-BMPC predicts with the re-lifted KBM (`kbjax.relifted.ReliftedKBM`, `kbmpc(relift=...)`)
    or with the lifted one, chosen per system by measurement (module docstring), and `moves`,
    the three controllers' input parametrization (`MPCConfig.moves`)."""

    positions: tuple[str, ...]
    dt: float
    goal: dict
    transfer_s: float
    hold_s: float
    horizon: int
    Q: tuple[float, ...]
    R: tuple[float, ...]
    rho: int = 2
    train_steps: int = 20
    relift: bool = False
    moves: str | int = 10


def _weights(name: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The diagonals `(Q, R)` of system `name`'s `mpc_weights`, where each system keeps its study's."""
    return tuple(tuple(float(w) for w in diagonal) for diagonal in get_system(name).mpc_weights())


SETTINGS = {
    "planar_quadrotor": StudySettings(("x", "z"), 0.02, {"x": 1.0, "z": 0.5}, 3.0, 1.0, 25,
                                      *_weights("planar_quadrotor"), relift=True),
    "cart_pole": StudySettings(("p",), 0.02, {"p": 0.5}, 3.0, 1.0, 25,
                               *_weights("cart_pole"), rho=4, train_steps=25, relift=False),
    "ball_beam": StudySettings(("r",), 0.02, {"r": 0.3}, 3.0, 1.0, 25,
                               *_weights("ball_beam"), relift=True),
}
OPENLOOP_MODELS = ("KBM", "KBM (re-lifted)", "LKBM", "NM", "LLNM")
CONTROLLERS = ("kbmpc", "nmpc", "lmpc")


@dataclasses.dataclass(frozen=True)
class SystemStudyResult:
    """`openloop` (`{model: {"e_position", "e_theta"}}`), `closed_loop` (`{controller:
    {metric: value}}`), the closed-loop runs `runs` (`{controller: ClosedLoopResult}`), the
    study's `info` (sizes, plant, times) and both tables as `markdown`."""

    openloop: dict
    closed_loop: dict
    runs: dict
    info: dict
    markdown: str


def reference(system: "ControlAffineSystem", settings: StudySettings) -> np.ndarray:
    """The transfer of the module docstring, `(T, n_y)` sampled every `settings.dt`; each output
    `name` of `settings.goal` has its rate in the output `name + "dot"` (the outputs are the
    state for both systems, so it is also the reference state)."""
    dt, names = settings.dt, list(system.output_names)
    t = np.arange(round((settings.transfer_s + settings.hold_s) / dt) + 1) * dt
    tau = np.clip(t / settings.transfer_s, 0.0, 1.0)
    shape = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    rate = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / settings.transfer_s
    y = np.zeros((len(t), system.n_y))
    for name, goal in settings.goal.items():
        y[:, names.index(name)] = goal * shape
        y[:, names.index(name + "dot")] = goal * rate
    return y


def _errors(system, positions, y_true, y_pred):
    """`{"e_position", "e_theta"}`: means over trajectories and steps 1..S of `y: (M, S+1, n_y)`."""
    names = list(system.output_names)
    diff = (np.asarray(y_pred) - np.asarray(y_true))[:, 1:]
    position = [names.index(n) for n in positions]
    return {"e_position": float(np.linalg.norm(diff[..., position], axis=-1).mean()),
            "e_theta": float(np.abs(diff[..., names.index("theta")]).mean())}


def open_loop_table(kbm: KBM, positions: Sequence[str], n: int = 200, steps: int = 20, seed: int = 1) -> dict:
    """`{model: {"e_position", "e_theta"}}` of the models `OPENLOOP_MODELS` (the KBM, the KBM
    re-lifted every step, LKBM, NM and LLNM) on `n` fresh trajectories of `steps` steps (module
    docstring, item 2)."""
    system, dt = kbm.lifting.system, kbm.dt
    nm = NM(system, dt)
    models = {"KBM": kbm, "KBM (re-lifted)": ReliftedKBM(kbm), "LKBM": LKBM(kbm), "NM": nm, "LLNM": LLNM(nm)}
    test = generate_dataset(system, n, steps, dt, seed=seed)
    y_true = np.asarray(system.output(test.x.reshape(-1, system.n_x).T)).T.reshape(*test.x.shape[:2], -1)
    return {label: _errors(system, positions, y_true, predict_batch(model, test.x[:, 0], test.u))
            for label, model in models.items()}


def closed_loop_table(kbm: KBM, settings: StudySettings, params: Any = None
                      ) -> tuple[dict[str, dict[str, Any]], dict[str, ClosedLoopResult]]:
    """`({controller: metrics}, {controller: ClosedLoopResult})` of K-BMPC (the KBM `kbm`),
    nominal NMPC and nominal LMPC tracking `reference` against the plant `params` (the
    midpoint of the training ranges if omitted); module docstring, item 3."""
    system, dt = kbm.lifting.system, kbm.dt
    params = calibrated_params(system) if params is None else params
    Q = np.diag(np.asarray(settings.Q, np.float64))
    config = MPCConfig(horizon=settings.horizon, Q=Q, R=list(settings.R), Q_N=TERMINAL_WEIGHT * Q,
                       moves=settings.moves)
    controllers = {"kbmpc": kbmpc(kbm, config, relift=settings.relift), "nmpc": nmpc(system, dt, nmpc_config(config)),
                   "lmpc": lmpc(system, dt, config)}
    y_ref = reference(system, settings)
    names = list(system.output_names)
    position = [names.index(n) for n in settings.positions]
    table, runs = {}, {}
    for label, controller in controllers.items():
        run = run_closed_loop(controller, system, y_ref, y_ref[0], params, dt)
        err = run.y - run.y_ref
        distance = np.linalg.norm(err[:, position], axis=-1)
        table[label] = {"e_position": float(distance.mean()),
                        "e_theta": float(np.abs(err[:, names.index("theta")]).mean()),
                        "final_e_position": float(distance[-1]),
                        **{k: run.metrics[k] for k in ("mean_stage_cost", "qp_failures", "solve_ms_median")}}
        runs[label] = run
    table["kbmpc"]["prediction"] = controllers["kbmpc"].prediction
    return table, runs


def _markdown(name, info, openloop, closed_loop):
    lines = [f"## {name}: open loop ({info['test']} trajectories of {info['steps']} steps, dt {info['dt']} s)", "",
             "| model | e_position (m) | e_theta (rad) |", "|---|---|---|"]
    lines += [f"| {k} | {v['e_position']:.4g} | {v['e_theta']:.4g} |" for k, v in openloop.items()]
    lines += ["", f"KBM/NM position: {info['KBM/NM_position']:.3f}; "
              f"KBM (re-lifted)/NM position: {info['KBM (re-lifted)/NM_position']:.3f}", "",
              f"## {name}: closed loop (horizon {info['horizon']}, K-BMPC's prediction {info['kbmpc_prediction']}, "
              f"plant {info['plant']})", "",
              "| controller | e_position (m) | e_theta (rad) | final e_position (m) | stage cost | QP failures "
              "| solve ms (median) |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {k} | {v['e_position']:.4g} | {v['e_theta']:.4g} | {v['final_e_position']:.4g} | "
              f"{v['mean_stage_cost']:.4g} | {v['qp_failures']} | {v['solve_ms_median']:.3g} |"
              for k, v in closed_loop.items()]
    return "\n".join(lines) + "\n"


def run_system_study(name: str, train: int = 2000, test: int = 200, steps: int = 20, seed: int = 0,
                     settings: StudySettings | None = None) -> SystemStudyResult:
    """The study of the module docstring for the registered system `name` (a key of
    `SETTINGS`, or any system with `settings` given). Returns a `SystemStudyResult`."""
    system = get_system(name)
    settings = SETTINGS[name] if settings is None else settings
    rho, train_steps = settings.rho, settings.train_steps
    start = time.perf_counter()
    data = generate_dataset(system, train, train_steps, settings.dt, seed=seed)
    kbm, report = identify(data, rho)
    identify_s = time.perf_counter() - start
    openloop = open_loop_table(kbm, settings.positions, test, steps, seed + 1)
    plant = calibrated_params(system)
    closed_loop, runs = closed_loop_table(kbm, settings, plant)
    info = {"system": name, "train": train, "train_steps": train_steps, "test": test, "steps": steps,
            "dt": settings.dt, "rho": rho, "N": report["N"], "horizon": settings.horizon,
            "Q": list(settings.Q), "R": list(settings.R), "kbmpc_prediction": closed_loop["kbmpc"]["prediction"],
            "seed": seed, "identify_s": identify_s,
            "plant": {k: float(getattr(plant, k)) for k in system.param_names},
            "KBM/NM_position": openloop["KBM"]["e_position"] / openloop["NM"]["e_position"],
            "KBM (re-lifted)/NM_position": openloop["KBM (re-lifted)"]["e_position"] / openloop["NM"]["e_position"],
            "KBMPC/NMPC_position": closed_loop["kbmpc"]["e_position"] / closed_loop["nmpc"]["e_position"]}
    return SystemStudyResult(openloop, closed_loop, runs, info, _markdown(name, info, openloop, closed_loop))


def write_system_study(study: SystemStudyResult, out_dir: str | os.PathLike) -> list:
    """Write `study` to `out_dir`: `summary.md` (both tables) and `systems_study.json`; returns the paths."""
    from pathlib import Path

    from .report import write_json_report, write_markdown

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_markdown(out / "summary.md", study.markdown)
    write_json_report(out / "systems_study.json", {"info": study.info, "openloop": study.openloop,
                                                  "closed_loop": study.closed_loop})
    return [out / "summary.md", out / "systems_study.json"]
