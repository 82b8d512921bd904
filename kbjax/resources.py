"""Memory: what a job will need, what this machine has, and refusing a job that cannot fit.

The big jobs of kbjax allocate arrays whose sizes follow from their arguments: a data set
`x: (n, S+1, n_x)`, the raw derivative lifting (`n_raw` observables on `M` sample states), the
condensed QP of a horizon `N_p` (`Z: (N_p+1, N, N_p m)`, `P: (N_p m, N_p m)`, ...) and the
compiled step that builds it, a Monte Carlo study's per-episode tables. The `*_bytes` functions
estimate those sizes (the arrays that dominate, in float64; the interpreter and jax's own few
hundred MB are not counted), and the entry points call `check_fits`
before allocating, so an absurd request ends in one `ResourceError` naming the estimate and the
memory available instead of an OOM kill or a `MemoryError` traceback half way.

Caps on what no user can mean (checked as `InvalidInputError`): the derivative order
`rho <= MAX_ORDER` (the raw lifting has `n_y + (n_y + n_x) sum_{k=1}^{rho+1} (m+1)^k`
observables: tractor-trailer 554 at rho = 2, 4e48 at rho = 99; the memory check refuses its
rho = 9 on a 24 GB machine), the horizon
`N_p <= MAX_HORIZON` steps, and the sampling time `DT_RANGE` (s).

This module imports no jax, so the CLI can use its constants in `--help`.
"""

import os
import resource

from .errors import InvalidInputError, ResourceError

__all__ = [
    "MAX_ORDER", "MAX_HORIZON", "DT_RANGE", "available_memory", "format_bytes", "check_fits", "check_order",
    "check_horizon", "check_dt", "dataset_bytes", "raw_lifting_size", "lifting_bytes", "edmd_bytes",
    "condensed_qp_bytes", "step_program_bytes", "montecarlo_bytes",
]

MAX_ORDER = 10
MAX_HORIZON = 1000
DT_RANGE = (1e-6, 10.0)

_FLOAT = 8  # bytes of a float64
# Python objects per Monte Carlo episode outside the arrays, measured with `tracemalloc`: its row
# of the drawn table (about 0.3 kB) and its dict of about twenty metrics (about 2.7 kB).
_EPISODE_OBJECTS = 3000


def _meminfo_available():
    """`MemAvailable` of `/proc/meminfo` in bytes, or None where there is none."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _read_int(path):
    try:
        with open(path) as fh:
            text = fh.read().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None  # cgroup v2 writes "max" for no limit


def _cgroup_available():
    """Room left under this process's cgroup memory limit (v2 or v1), or None if unlimited."""
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        limit = _read_int(limit_file)
        if limit is not None and limit < 2**60:  # v1 reports "no limit" as a huge number
            return max(limit - (_read_int(usage_file) or 0), 0)
    return None


def _address_space_available():
    """Room left under `RLIMIT_AS` (`ulimit -v`) above this process's current size, or None."""
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return None
    used = 0
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmSize:"):
                    used = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return max(soft - used, 0)


def available_memory() -> int | None:
    """Bytes this process can still allocate: the least of `/proc/meminfo`'s `MemAvailable`,
    the room under the cgroup's memory limit and the room under `RLIMIT_AS`; None if none of
    them can be read (then nothing is refused)."""
    known = [b for b in (_meminfo_available(), _cgroup_available(), _address_space_available()) if b is not None]
    return min(known) if known else None


def format_bytes(n: float) -> str:
    """`n` bytes as a short human-readable string (`"2.6 TB"`)."""
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1000
    raise AssertionError("unreachable")


def check_fits(what: str, need_bytes: float) -> None:
    """Raise `ResourceError` if `need_bytes` (an estimate) exceeds `available_memory()`;
    `what` names the job in the message ("generate_dataset(n=1000000000, steps=40)")."""
    available = available_memory()
    if available is not None and need_bytes > available:
        raise ResourceError(f"{what} needs about {format_bytes(need_bytes)} of memory, but only "
                            f"{format_bytes(available)} is available; ask for less")


def check_order(rho: int) -> int:
    """Return `rho` after checking `0 <= rho <= MAX_ORDER` (an integer)."""
    if isinstance(rho, bool) or not hasattr(rho, "__index__") or not 0 <= int(rho) <= MAX_ORDER:
        raise InvalidInputError(f"rho must be a non-negative integer at most {MAX_ORDER} (the lifting grows "
                                f"like (m+1)^(rho+1)), got {rho!r}")
    return int(rho)


def check_horizon(horizon: int) -> int:
    """Return `horizon` after checking `1 <= horizon <= MAX_HORIZON` (an integer)."""
    if isinstance(horizon, bool) or not hasattr(horizon, "__index__") or not 1 <= int(horizon) <= MAX_HORIZON:
        raise InvalidInputError(f"horizon must be an integer in [1, {MAX_HORIZON}] steps, got {horizon!r}")
    return int(horizon)


def check_dt(dt: float) -> float:
    """Return `dt` as a float after checking it lies in `DT_RANGE` (s)."""
    low, high = DT_RANGE
    try:
        value = float(dt)
    except (TypeError, ValueError):
        raise InvalidInputError(f"dt must be a number of seconds in [{low:g}, {high:g}], got {dt!r}") from None
    if not low <= value <= high:  # also refuses NaN
        raise InvalidInputError(f"dt must lie in [{low:g}, {high:g}] s, got {dt!r}")
    return value


def dataset_bytes(n: int, steps: int, n_x: int, m: int, n_params: int) -> int:
    """Bytes of a data set's arrays: `x: (n, steps+1, n_x)`, `u: (n, steps, m)` and `n_params`
    parameter arrays `(n,)`, float64."""
    return _FLOAT * n * ((steps + 1) * n_x + steps * m + n_params)


def raw_lifting_size(n_x: int, n_y: int, m: int, rho: int) -> int:
    """The number of raw observables of the derivative lifting of order `rho`
    (`lifting.raw_observables`), counted without listing them: the `n_y` outputs, and for each of
    the `n_y + n_x` base functions one word over the `m + 1` vector fields of each length
    `1 .. rho + 1`. An upper bound of the lifted dimension `N`, which pruning keeps far lower."""
    fields = m + 1
    return n_y + (n_y + n_x) * sum(fields**k for k in range(1, rho + 2))


def lifting_bytes(n_x: int, n_y: int, m: int, rho: int, n_samples: int) -> int:
    """Working memory of `lifting.build_lifting`: the values of every raw observable on the
    `n_samples` states (kept for the pruning) and those of the deepest level once more (the
    level being differentiated). Tractor-trailer, 2000 states: 136 MB and 408 MB at rho = 4, 5,
    where the peak RSS grew by 120 MB and 290 MB."""
    raw = raw_lifting_size(n_x, n_y, m, rho)
    deepest = (n_y + n_x) * (m + 1) ** (rho + 1)
    return _FLOAT * n_samples * (raw + deepest)


def edmd_bytes(N: int, m: int, chunk: int, steps: int) -> int:
    """Working memory of one chunk of `identify`'s streamed EDMD with lifted dimension `N`:
    the lifted chunk `z: (N, chunk (steps+1))` and its two shifted copies, the regressors
    `phi: (p, chunk steps)` (`p = N (m+1) + m`) and the normal equations (`p x p`, `p x N`)."""
    p = N * (m + 1) + m
    samples = chunk * steps
    return _FLOAT * (3 * N * chunk * (steps + 1) + p * samples + 2 * (p * p + p * N + N * N))


def condensed_qp_bytes(horizon: int, N: int, m: int, n_input_rows: int, n_output_rows: int,
                       soft: bool = False, moves: int | None = None) -> int:
    """Memory of one controller's condensed QP (`mpc.condense`) for horizon `N_p` and lifted
    dimension `N`: the state sensitivities `Z: (N_p+1, N, N_p m)` (built, then sliced: twice),
    `P: (n, n)` with `n = N_p m` (plus its slack block if `soft`), `A: (n_c N_p, n)` (the
    condensed matrices, the packed copy handed to OSQP and its CSC form: three times), their
    boolean sparsity patterns, and OSQP's factorization of the KKT matrix, dense for a dense `P`
    (`(n + rows)^2 / 2`). With move blocking (`moves` `n_b`, `None` for `N_p`) the columns are
    the moves', `n = n_b m`."""
    n = (horizon if moves is None else moves) * m
    n_s = n_output_rows * horizon if soft else 0
    cols, rows = n + 2 * n_s, (n_input_rows + n_output_rows) * horizon + 2 * n_s
    floats = 2 * (horizon + 1) * N * n + 3 * (cols * cols + rows * cols) + (cols + rows) ** 2 // 2
    return _FLOAT * floats + cols * cols + rows * cols


def step_program_bytes(horizon: int, N: int, m: int, moves: int | None = None) -> int:
    """Memory XLA takes to compile and run a controller's jitted step, which unrolls the
    condensing over the horizon: 3 MB per stage and 300 B per `N m` stage^2, fitted to the
    tractor-trailer KBM (`N = 48`, `m = 2`), whose first step grew the peak RSS by 423, 780 and
    1070 MB at `N_p = 50, 100, 150` (this gives 222, 588 and 1098 MB, beyond the first 200 MB
    that any horizon takes). With move blocking (`moves` `n_b`) the sensitivities are
    `n_b m` wide: `N_p n_b` in place of `N_p^2`."""
    return int(3e6 * horizon + 300 * N * m * horizon * (horizon if moves is None else moves))


def montecarlo_bytes(episodes: int, steps: int, n_x: int, n_y: int, m: int) -> int:
    """Memory of a Monte Carlo study's results: per episode the plant states `(steps+1, n_x)`
    and outputs `(steps+1, n_y)`, the controller's and the plant's inputs `(steps, m)` each,
    five per-step records, the drawn table row (gathered from the batches: states, inputs and
    records twice), and its Python objects (table row, metrics)."""
    arrays = 2 * ((steps + 1) * n_x + steps * (2 * m + 5)) + (steps + 1) * n_y + 2 * n_x + 2
    return episodes * (_FLOAT * arrays + _EPISODE_OBJECTS)
