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

A reference file needs only `y (T, n_y)` and `t (T,)` (or `dt`); `kbjax plan` writes every
field below, other planners may write the minimum (see `load_reference`).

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
    from jax.typing import ArrayLike

    from ..systems.base import ControlAffineSystem

__all__ = [
    "REPORT_KEYS", "Reference", "steps_per_node", "resample", "dynamic_defect", "save_reference", "load_reference",
    "initial_state",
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
    """A reference sampled every `dt` s: `t (T,)` and outputs `y (T, n_y)`, the rest optional.

    `x0 (n_x,)`: the state the closed loop starts from (`None` if neither the file nor its
    outputs say: `load_reference`);
    states `x (T, n_x)` and inputs `u (T-1, m)` if known; what `kbjax plan` adds, used only for
    plots and reports: `scenario` (a name, `"reference"` if none), the walls `(n, 4, 2)` (none:
    `(0, 4, 2)`) and vehicle `footprint (5,)`, the plan's nodes `x_plan (N+1, 6)`, `u_plan
    (N, 2)` every `dt_plan` s, and `report` (`REPORT_KEYS` -> float, empty if none)."""

    t: np.ndarray
    y: np.ndarray
    dt: float
    x0: np.ndarray | None = None
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    scenario: str = "reference"
    walls: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 4, 2)))
    footprint: np.ndarray | None = None
    x_plan: np.ndarray | None = None
    u_plan: np.ndarray | None = None
    dt_plan: float | None = None
    report: dict = dataclasses.field(default_factory=dict)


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
    """Write `ref`, a planned reference (every field given), to the `.npz` file `path`
    atomically (see the module docstring)."""
    save_npz(path, t=ref.t, x=ref.x, y=ref.y, u=ref.u, x0=ref.x0, dt=np.float64(ref.dt),
             scenario=np.array(ref.scenario), walls=ref.walls, footprint=ref.footprint,
             x_plan=ref.x_plan, u_plan=ref.u_plan, dt_plan=np.float64(ref.dt_plan),
             **{k: np.float64(ref.report[k]) for k in REPORT_KEYS})


_PLAN_ARRAYS = ("footprint", "x_plan", "u_plan", "dt_plan") + REPORT_KEYS


def load_reference(path: str | os.PathLike, dt: float = 0.05,
                   system: "ControlAffineSystem | None" = None) -> Reference:
    """Read and check a reference file; it must be sampled every `dt` s.

    The minimum is `y (T, n_y)` with `t (T,)` (uniform: 0, dt, 2 dt, ...; to the precision of
    its dtype, so a float32 `t` is read) or the scalar `dt`; optional are `x0 (n_x,)`, `x (T,
    n_x)`, `u (T-1, m)`, `scenario` and `walls (n, 4, 2)`, and the planner's metadata of
    `save_reference` (`footprint`, `x_plan`, `u_plan`, `dt_plan` and the scalars of
    `REPORT_KEYS`, all or none). Without `x0`, the initial state is `x[0]`; without `x` either,
    it is read off `y[0]` (each state from the output of its name: every system kbjax ships
    outputs its states), and a system whose outputs do not name all its states needs `x0` in the
    file. Widths are checked against `system` (the tractor-trailer by default), and `y` against
    `system.output(x)` when `x` is given. Raises `DataFileError` naming the array that is wrong.
    """
    dt = check_positive("dt", dt)
    system = TractorTrailer() if system is None else system
    name = f"reference file {str(path)!r}"
    a = load_npz(path, "reference file")
    if "y" not in a or ("t" not in a and "dt" not in a):
        missing = [k for k in ("y",) if k not in a] + ([] if "t" in a or "dt" in a else ["t (or dt)"])
        raise DataFileError(f"{name} is missing {', '.join(missing)} (a reference needs y and t or dt)")
    present_plan = [k for k in _PLAN_ARRAYS if k in a]
    if present_plan and len(present_plan) != len(_PLAN_ARRAYS):
        raise DataFileError(f"{name} has part of the planner's metadata: missing "
                            f"{[k for k in _PLAN_ARRAYS if k not in a]}")
    arrays, scalars = {}, {}
    try:
        for k in ("t", "y", "x0", "x", "u", "walls", "footprint", "x_plan", "u_plan"):
            if k in a:
                arrays[k] = as_real_array(k, a[k])
        for k in ("dt", "dt_plan") + REPORT_KEYS:
            if k in a:
                scalars[k] = as_real_scalar(k, a[k])
    except InvalidInputError as err:
        raise DataFileError(f"{name}: {err}") from None
    bad = [k for k, v in arrays.items() if not np.all(np.isfinite(v))]
    bad += [k for k, v in scalars.items() if not np.isfinite(v)]
    if bad:
        raise DataFileError(f"{name}: {sorted(bad)} contain NaN/inf")
    scenario = "reference"
    if "scenario" in a:
        if a["scenario"].shape != () or a["scenario"].dtype.kind != "U":
            raise DataFileError(f"{name}: scenario must be a name (a string), got {a['scenario']!r}")
        scenario = str(a["scenario"])
    y = arrays["y"]
    if y.ndim != 2 or len(y) < 2:
        raise DataFileError(f"{name}: y must be (T, n_y) with T >= 2 samples, got shape {y.shape}")
    big_t = len(y)
    if y.shape[1] != system.n_y:
        raise DataFileError(f"{name}: y has {y.shape[1]} columns, system {system.name!r} has {system.n_y} outputs "
                            f"{list(system.output_names)}")
    if "dt" in scalars and not np.isclose(scalars["dt"], dt, rtol=_resolution(a["dt"]), atol=0.0):
        raise DataFileError(f"{name} is sampled every {scalars['dt']} s, expected dt = {dt} s")
    t = arrays.get("t", np.arange(big_t) * dt)
    if t.shape != (big_t,):
        raise DataFileError(f"{name}: t has shape {t.shape}, expected ({big_t},) like y")
    resolution = _resolution(a["t"]) if "t" in a else 1e-9
    if not np.allclose(t - t[0], np.arange(big_t) * dt, rtol=0.0, atol=resolution * max(1.0, abs(t[-1]))):
        steps = np.diff(t)
        raise DataFileError(f"{name}: t is not uniform with step dt = {dt} s (its steps range over "
                            f"[{steps.min():.6g}, {steps.max():.6g}] s)")
    n_plan = len(arrays["u_plan"]) if arrays.get("u_plan", np.zeros(0)).ndim == 2 else -1
    shapes = {"x": (big_t, system.n_x), "u": (big_t - 1, system.n_u), "x0": (system.n_x,), "footprint": (5,),
              "x_plan": (n_plan + 1, system.n_x), "u_plan": (n_plan, system.n_u)}
    for key, shape in shapes.items():
        if key in arrays and arrays[key].shape != shape:
            raise DataFileError(f"{name}: {key} has shape {arrays[key].shape}, expected {shape} (T = {big_t})")
    walls = arrays.get("walls", np.zeros((0, 4, 2)))
    if walls.ndim != 3 or walls.shape[1:] != (4, 2):
        raise DataFileError(f"{name}: walls has shape {walls.shape}, expected (n, 4, 2)")
    x, x0 = arrays.get("x"), arrays.get("x0")
    if x is not None:
        if x0 is not None and not np.array_equal(x0, x[0]):
            raise DataFileError(f"{name}: x0 must equal x[0]")
        x0 = x[0] if x0 is None else x0
        y_of_x = np.asarray(_output(system, jnp.asarray(x))).T
        if not np.allclose(y, y_of_x, rtol=1e-9, atol=1e-12):
            k = int(np.argmax(np.max(np.abs(y - y_of_x), axis=1)))
            raise DataFileError(f"{name}: y is not the output h(x) of x (first at sample {k})")
    if x0 is None:
        x0 = _state_of_outputs(system, y[0])
    return Reference(t, y, dt, x0=x0, x=x, u=arrays.get("u"), scenario=scenario, walls=walls,
                     footprint=arrays.get("footprint"), x_plan=arrays.get("x_plan"), u_plan=arrays.get("u_plan"),
                     dt_plan=scalars.get("dt_plan"), report={k: scalars[k] for k in REPORT_KEYS if k in scalars})


def _resolution(value: np.ndarray) -> float:
    """The relative tolerance to which a time read from a file of `value`'s dtype is exact:
    1e-9 for float64 and integers, a few units in the last place of a lower precision."""
    return max(1e-9, 4.0 * float(np.finfo(value.dtype).eps)) if value.dtype.kind == "f" else 1e-9


def _state_of_outputs(system: "ControlAffineSystem", y: np.ndarray) -> np.ndarray | None:
    """The state `(n_x,)` whose outputs of the states' names are those of `y: (n_y,)`; `None` if
    `system`'s outputs do not name every state."""
    names = list(system.output_names)
    if not set(system.state_names) <= set(names):
        return None
    return np.array([y[names.index(s)] for s in system.state_names], np.float64)


def initial_state(ref: Reference, x0: "ArrayLike | None" = None) -> np.ndarray:
    """The closed loop's initial state: `x0` if given, else the reference's (`load_reference`
    reads it off the file, or off `y[0]`); `InvalidInputError` saying what to add to the file if
    neither says."""
    if x0 is not None:
        return np.asarray(x0, np.float64)
    if ref.x0 is None:
        raise InvalidInputError("the reference has no initial state: its file has neither x0 nor x, and the "
                                "system's outputs do not name all its states; add x0 (n_x,) to the file")
    return ref.x0
