"""kbjax: differentiable batch simulation, Koopman bilinear identification and K-BMPC in JAX.

The main entry points, in the order of a study: `simulate` (batched RK4 of a system),
`generate_dataset` (random trajectories), `identify` (the Koopman bilinear model, `KBM`, of a
data set), `plan` (a parking manoeuvre to track), `kbmpc` (the K-BMPC controller of a model),
`run_closed_loop` (a controller against a plant) and `montecarlo` (the subpackage of closed-loop
Monte Carlo studies); the systems are in `kbjax.systems`, the errors kbjax raises in
`kbjax.errors`. Each name loads on first use (PEP 562), so `import kbjax` and `kbjax --help`
start without jax. `kbjax.simulate` and `kbjax.identify` are the functions, also after their
modules are imported; reach the modules with `from kbjax.identify import ...` or
`importlib.import_module("kbjax.identify")` (`import kbjax.identify as m` binds the function).

Notation, used throughout the package (paper: Wang, Zhang, Wang, "K-BMPC"):

- `x: (n_x,)` state, `u: (m,)` input, `y: (n_y,)` output `y = h(x)`, `p` physical parameters;
- `z: (N,)` lifted state `z = psi_x(x)`, `rho` the derivative order of the lifting, `N` its
  dimension; the Koopman bilinear model is `z+ = A z + B u + sum_j u_j H_j z`, `y = C z`;
- `Ts` (`dt` in code) the sampling step in seconds, `S` the number of steps of a trajectory,
  `K` the number of trajectories in a batch, `N_p` the MPC horizon.

float64: importing kbjax (or any of its modules) turns on float64 in JAX (`jax_enable_x64`) for
the whole process, on purpose: identification (normal equations of lifted states) and control
(iterated QPs) lose their accuracy in float32. If jax is already imported, the flag is set at
once; otherwise `JAX_ENABLE_X64=1` is put in the environment, which jax reads when it is first
imported (by kbjax's modules or by you), and which processes started from this one inherit.
kbjax sets it at that one moment only, so you can opt out after `import kbjax` with
`jax.config.update("jax_enable_x64", False)` (or for a block, `with jax.enable_x64(False):`)
and `os.environ.pop("JAX_ENABLE_X64")` for child processes; kbjax's results are then not
supported (its tests and tables are float64).

CPU programs run inline: importing kbjax with jax already imported, or importing `kbjax.mpc`,
turns off JAX's asynchronous dispatch on the CPU (`jax_cpu_enable_async_dispatch = False`)
unless `KBJAX_ASYNC_DISPATCH=1` is in the environment. A controller step waits for each of its
small jitted calls, and handing each to a worker thread costs more than the call itself: about
30 us a call on one pinned core, 6 % of a K-BMPC step (`experiments/bench_control.py`). JAX reads
the flag when it creates its CPU client (its first computation), so it applies only if that is
later; import `kbjax.mpc` before computing to have it (`kbjax.runtime`).

Compiled programs are kept across processes: importing kbjax turns on JAX's persistent
compilation cache in `~/.cache/kbjax/xla` (`KBJAX_CACHE_DIR`; empty: off; a cache you configured
for JAX yourself is left alone), so a new Jupyter kernel or the next command loads what an
earlier one compiled (`kbjax.runtime`).

The shipped model, `shipped_model_path()`, is package data: found the same way from any
working directory, in an editable install and in an installed wheel.
"""

import os
import sys
import types
from importlib import import_module

from . import runtime as _runtime

__version__ = "0.1.0"


def _enable_x64() -> None:
    jax = sys.modules.get("jax")
    if jax is not None:
        jax.config.update("jax_enable_x64", True)
    else:
        os.environ["JAX_ENABLE_X64"] = "1"


_enable_x64()
_runtime.configure()

# name -> the module that defines it (or that it is: `_MODULES`); each loads on first access.
_LAZY = {
    "simulate": ".simulate",
    "generate_dataset": ".dataset",
    "identify": ".identify",
    "KBM": ".models",
    "plan": ".planning",
    "kbmpc": ".mpc",
    "run_closed_loop": ".closed_loop",
    "montecarlo": ".montecarlo",
    "systems": ".systems",
    "CheckpointError": ".errors",
    "DataFileError": ".errors",
    "InvalidInputError": ".errors",
    "KbjaxError": ".errors",
    "rk4_step": ".simulate",
    "rollout": ".simulate",
    "shipped_model_path": ".shipped",
    "SHIPPED_MODEL": ".shipped",
}

_MODULES = frozenset({"montecarlo", "systems"})
# Functions named like the module that defines them: the import system must not rebind them.
_SHADOWED_MODULES = frozenset({"identify", "simulate"})

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> object:
    if name not in _LAZY:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module = import_module(_LAZY[name], __name__)
    value = module if name in _MODULES else getattr(module, name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


class _Package(types.ModuleType):
    """kbjax's module type: `kbjax.simulate` stays the function `simulate.simulate` (and
    `kbjax.identify` the function `identify.identify`).

    Importing the submodule `kbjax.simulate` would otherwise bind the package attribute
    `simulate` to the submodule (the import system sets it), hiding the re-exported function."""

    def __setattr__(self, name: str, value: object) -> None:
        if name in _SHADOWED_MODULES and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
