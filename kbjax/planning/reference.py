"""Reference trajectories at the controllers' step: resampling, dynamic defect, file format.

The planner's nodes are `dt_plan = 0.5 s` apart; the controllers run at `dt = 0.05 s`. The
reference between nodes is the linear interpolation of the node states, with each interval's
input held (`u` at 0.05 s is the planned input of the enclosing 0.5 s interval). Linear
interpolation is exact for tan(phi) and v, which integrate the held inputs, and approximate
for the positions and headings, which are interpolated along chords. So, as in the paper, the
reference does not satisfy the dynamics at 0.05 s; the *dynamic defect*

    d_k = || y_{k+1} - h(RK4(x_k, u_k, dt)) ||_2,   k = 0 .. T-2,

with the nominal model (mu = kappa = 1) and the output `y` (8 components, m and rad mixed)
measures by how much.

File (`.npz`, written atomically): `t (T,)`, `x (T, 6)`, `y (T, 8)`, `u (T-1, 2)`, `x0 (6,)`
(= `x[0]`), `dt`, `scenario`, `walls (n, 4, 2)` (counter-clockwise wall polygons), `footprint
(5,)` (`Footprint.extents`), the planner's nodes `x_plan (N+1, 6)`, `u_plan (N, 2)`, `dt_plan`,
and the scalars of `REPORT_KEYS`.
"""

import dataclasses
import os
from typing import TYPE_CHECKING

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..errors import DataFileError, InvalidInputError
from ..io import load_npz, save_npz
from ..simulate import rk4_step
from ..systems import TractorTrailer
from ..validation import as_real_array, as_real_scalar, check_positive

if TYPE_CHECKING:
    from ..systems.base import ControlAffineSystem

__all__ = [
    "REPORT_KEYS", "Reference", "steps_per_node", "resample", "dynamic_defect", "save_reference", "load_reference",
]

# defect_max, defect_mean: of d_k above; node_defect: max |x_{k+1} - RK4(x_k, u_k, dt_plan)|
# over the plan's intervals; violation: the plan's largest limit or collision violation at the
# nodes (m or rad, 0 if none); goal_error: max |x_N - goal|; clearance: the smallest distance
# from a footprint disc to a wall over the samples every dt (m, negative where a disc
# overlaps a wall); plan_time: s, compilation included; converged: 1.0 or 0.0.
REPORT_KEYS = ("defect_max", "defect_mean", "node_defect", "violation", "goal_error", "clearance",
               "plan_time", "converged")


@dataclasses.dataclass(frozen=True)
class Reference:
    """A reference sampled every `dt` s: `t (T,)`, states `x (T, 6)`, outputs `y (T, 8)`,
    inputs `u (T-1, 2)`; the plan it came from (`x_plan (N+1, 6)`, `u_plan (N, 2)` every
    `dt_plan` s); the scenario's `walls (n, 4, 2)` and vehicle `footprint (5,)`; `report`
    (`REPORT_KEYS` -> float)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    u: np.ndarray
    dt: float
    scenario: str
    walls: np.ndarray
    footprint: np.ndarray
    x_plan: np.ndarray
    u_plan: np.ndarray
    dt_plan: float
    report: dict

    @property
    def x0(self) -> np.ndarray:
        """The initial state `(6,)`, the first reference state."""
        return self.x[0]


def steps_per_node(dt_plan: float, dt: float) -> int:
    """`dt_plan / dt` as an int; raises `InvalidInputError` unless it is a positive integer."""
    r = int(round(dt_plan / dt))
    if r < 1 or abs(r * dt - dt_plan) > 1e-9 * dt_plan:
        raise InvalidInputError(f"dt_plan / dt must be a positive integer, got {dt_plan} / {dt}")
    return r


def resample(system: "ControlAffineSystem", x_plan: np.ndarray, u_plan: np.ndarray, dt_plan: float,
             dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Interpolate nodes `x_plan (N+1, 6)` every `dt_plan` s, inputs `u_plan (N, 2)` held, to
    every `dt` s (`dt_plan / dt` must be an integer `r`). Returns `t (rN+1,)`, `x (rN+1, 6)`,
    `u (rN, 2)` and `y = h(x) (rN+1, 8)`."""
    r = steps_per_node(dt_plan, dt)
    n = len(u_plan)
    w = (np.arange(r) / r)[None, :, None]
    x = ((1 - w) * x_plan[:-1, None] + w * x_plan[1:, None]).reshape(n * r, -1)
    x = np.concatenate([x, x_plan[-1:]])
    u = np.repeat(u_plan, r, axis=0)
    y = np.asarray(_output(system, jnp.asarray(x))).T
    return np.arange(n * r + 1) * dt, x, u, y


@eqx.filter_jit
def _output(system, x):
    return system.output(x.T)


@eqx.filter_jit
def _one_step(system, x, u, dt):
    return system.output(rk4_step(system, x.T, u.T, system.nominal_params(), dt)).T


def dynamic_defect(system: "ControlAffineSystem", x: np.ndarray, u: np.ndarray, y: np.ndarray,
                   dt: float) -> np.ndarray:
    """`d_k = |y_{k+1} - h(RK4(x_k, u_k, dt))|_2`, `(T-1,)`, with the nominal model."""
    y_next = _one_step(system, jnp.asarray(x[:-1]), jnp.asarray(u), jnp.float64(dt))
    return np.linalg.norm(y[1:] - np.asarray(y_next), axis=1)


def save_reference(path: str | os.PathLike, ref: Reference) -> None:
    """Write `ref` to the `.npz` file `path` atomically (see the module docstring)."""
    save_npz(path, t=ref.t, x=ref.x, y=ref.y, u=ref.u, x0=ref.x0, dt=np.float64(ref.dt),
             scenario=np.array(ref.scenario), walls=ref.walls, footprint=ref.footprint,
             x_plan=ref.x_plan, u_plan=ref.u_plan, dt_plan=np.float64(ref.dt_plan),
             **{k: np.float64(ref.report[k]) for k in REPORT_KEYS})


def load_reference(path: str | os.PathLike, dt: float = 0.05) -> Reference:
    """Read and check a reference written by `save_reference`; it must be sampled every `dt`
    s. Raises `DataFileError` naming what is wrong."""
    dt = check_positive("dt", dt)
    name = f"reference file {str(path)!r}"
    a = load_npz(path, "reference file")
    required = ("t", "x", "y", "u", "x0", "dt", "scenario", "walls", "footprint", "x_plan",
                "u_plan", "dt_plan") + REPORT_KEYS
    missing = [k for k in required if k not in a]
    if missing:
        raise DataFileError(f"{name} is missing arrays {missing}")
    n_x, n_y, n_u = (len(TractorTrailer.state_names), len(TractorTrailer.output_names),
                     len(TractorTrailer.input_names))
    try:
        arrays = {k: as_real_array(k, a[k]) for k in ("t", "x", "y", "u", "x0", "walls", "footprint", "x_plan",
                                                        "u_plan")}
        scalars = {k: as_real_scalar(k, a[k]) for k in ("dt", "dt_plan") + REPORT_KEYS}
    except InvalidInputError as err:
        raise DataFileError(f"{name}: {err}") from None
    if a["scenario"].shape != () or a["scenario"].dtype.kind != "U":
        raise DataFileError(f"{name}: scenario must be a name (a string), got {a['scenario']!r}")
    scenario = str(a["scenario"])
    t = arrays["t"]
    if t.ndim != 1 or len(t) < 2:
        raise DataFileError(f"{name}: a reference needs T >= 2 samples, t has shape {t.shape}")
    big_t = len(t)
    n_plan = len(arrays["u_plan"]) if arrays["u_plan"].ndim == 2 else -1
    shapes = {"x": (big_t, n_x), "y": (big_t, n_y), "u": (big_t - 1, n_u),
              "x0": (n_x,), "footprint": (5,), "x_plan": (n_plan + 1, n_x), "u_plan": (n_plan, n_u)}
    for key, shape in shapes.items():
        if arrays[key].shape != shape:
            raise DataFileError(f"{name}: {key} has shape {arrays[key].shape}, expected {shape} (T = {big_t})")
    if arrays["walls"].ndim != 3 or arrays["walls"].shape[1:] != (4, 2):
        raise DataFileError(f"{name}: walls has shape {arrays['walls'].shape}, expected (n, 4, 2)")
    bad = [k for k, v in arrays.items() if not np.all(np.isfinite(v))]
    bad += [k for k, v in scalars.items() if not np.isfinite(v)]
    if bad:
        raise DataFileError(f"{name}: {sorted(bad)} contain NaN/inf")
    if not np.isclose(scalars["dt"], dt, rtol=1e-9, atol=0.0):
        raise DataFileError(f"{name} is sampled every {scalars['dt']} s, expected dt = {dt} s")
    if not np.allclose(t, np.arange(big_t) * dt, rtol=0.0, atol=1e-9 * max(1.0, t[-1])):
        raise DataFileError(f"{name}: t is not 0, dt, 2 dt, ... with dt = {dt} s")
    x = arrays["x"]
    if not np.array_equal(arrays["x0"], x[0]) or not np.array_equal(arrays["y"][:, :n_x], x):
        raise DataFileError(f"{name}: x0 and y[:, :{n_x}] must equal x[0] and x")
    report = {k: scalars[k] for k in REPORT_KEYS}
    return Reference(t, arrays["x"], arrays["y"], arrays["u"], scalars["dt"], scenario,
                     arrays["walls"], arrays["footprint"], arrays["x_plan"], arrays["u_plan"],
                     scalars["dt_plan"], report)
