"""How jax runs kbjax's programs on the CPU: inline dispatch, the compilation cache, and one
core for the batched engine.

`configure()` runs once when kbjax is imported, and again when `kbjax.mpc` is imported (in case
jax was imported in between). It imports nothing itself, so `import kbjax` stays free of jax:
if jax is already imported it updates jax's configuration, otherwise it puts the setting in the
environment, which jax reads when it is first imported (and which processes started from this
one inherit). Each setting below is the user's to override.

- **Inline CPU dispatch.** A sequential controller waits for each of its small jitted calls;
  handing each call to a worker thread, which is what jax's asynchronous CPU dispatch does,
  costs more than some of the calls themselves. `jax_cpu_enable_async_dispatch` is turned off
  unless `KBJAX_ASYNC_DISPATCH=1`, once jax is imported (importing `kbjax.mpc` imports it). jax
  reads it when it creates its CPU client (at its first computation), so it has no effect after
  that.
- **The persistent compilation cache.** XLA's compiled programs are kept in `cache_dir()`
  (`$KBJAX_CACHE_DIR`; by default `$XDG_CACHE_HOME/kbjax/xla`, i.e. `~/.cache/kbjax/xla`), so a
  second process (a new Jupyter kernel, the next CLI command) loads them instead of compiling
  again. `KBJAX_CACHE_DIR=` (empty) turns kbjax's cache off; a cache the user configured for
  jax already (`JAX_COMPILATION_CACHE_DIR` or `jax.config`) is left as it is. A folder that
  cannot be created leaves the cache off. The results do not depend on it: a program loaded
  from the cache is the one the compiler made.
- **One core for a batched run** (`on_one_core`). XLA's CPU runtime hands the small operations
  of the batched closed loop between its threads (the caller and its intra-op pool, one thread
  per core). When a core is taken by another process, every hand-off to the thread on that core
  waits for the scheduler to give it a time slice, and the run stalls: on 2 cores with busy
  processes on the other core, 40 times slower than the same run on one core. The batched
  engine (`kbjax.montecarlo.Batched`, `one_core=True`) therefore runs its compiled programs with
  every thread of the process confined to one core, the idlest when each chunk starts, and
  gives the threads their cores back after; the hand-offs then cost a context switch. The
  compilation runs before, on every core. `experiments/bench_contention.py` measures it.
"""

import contextlib
import os
import sys
import time
from collections.abc import Iterator

__all__ = ["ASYNC_DISPATCH", "CACHE_DIR", "cache_dir", "configure", "idlest_core", "on_one_core"]

# "1" in the environment keeps jax's asynchronous CPU dispatch.
ASYNC_DISPATCH = "KBJAX_ASYNC_DISPATCH"
# The compilation cache's folder; empty: no cache.
CACHE_DIR = "KBJAX_CACHE_DIR"
# Programs that took less than this to compile are not written to the cache (seconds).
_MIN_COMPILE_SECONDS = 0.0


def cache_dir() -> str | None:
    """The folder kbjax keeps compiled programs in, or `None` (`KBJAX_CACHE_DIR=` empty)."""
    path = os.environ.get(CACHE_DIR)
    if path is None:
        home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        path = os.path.join(home, "kbjax", "xla")
    return path or None


def _set(jax, name: str, value) -> None:
    """Set jax's option `name` (jax imported) or its environment variable (jax not yet imported)."""
    if jax is not None:
        jax.config.update(name, value)
    else:
        os.environ[name.upper()] = str(value)


def _users_cache(jax) -> bool:
    """Whether the user configured jax's compilation cache themselves."""
    if jax is not None:
        return jax.config.jax_compilation_cache_dir is not None
    return bool(os.environ.get("JAX_COMPILATION_CACHE_DIR"))


def configure() -> None:
    """Apply the module docstring's settings to jax (now if imported, else through the
    environment)."""
    jax = sys.modules.get("jax")
    if jax is not None and os.environ.get(ASYNC_DISPATCH) != "1":
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    if CACHE_DIR not in os.environ and _users_cache(jax):
        return
    path = cache_dir()
    if path is None:
        return
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return
    _set(jax, "jax_compilation_cache_dir", path)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        _set(jax, "jax_persistent_cache_min_compile_time_secs", _MIN_COMPILE_SECONDS)


def _idle_ticks() -> dict[int, int]:
    """`{core: idle + iowait ticks}` since boot, from `/proc/stat`."""
    ticks = {}
    with open("/proc/stat") as f:
        for line in f:
            name, *fields = line.split()
            if name.startswith("cpu") and name[3:].isdigit():
                ticks[int(name[3:])] = int(fields[3]) + int(fields[4])
    return ticks


def idlest_core(cores: set[int], sample_s: float = 0.03) -> int:
    """The core of `cores` that was idle longest over the next `sample_s` seconds (the lowest
    numbered among equals)."""
    before = _idle_ticks()
    time.sleep(sample_s)
    after = _idle_ticks()
    return max(sorted(cores), key=lambda c: after.get(c, 0) - before.get(c, 0))


def _threads() -> list[int]:
    return [int(tid) for tid in os.listdir("/proc/self/task")]


@contextlib.contextmanager
def on_one_core() -> Iterator[int | None]:
    """Run the block with every thread of this process on one CPU core, the idlest of those the
    process may use (module docstring); yields the core, or `None` where there is nothing to do
    (one core allowed, or no Linux affinity). Each thread gets its cores back at the end, and a
    thread started inside the block those of the process."""
    if not (hasattr(os, "sched_setaffinity") and os.path.isdir("/proc/self/task")):
        yield None
        return
    allowed = os.sched_getaffinity(0)
    if len(allowed) == 1:
        yield None
        return
    core, saved = idlest_core(allowed), {}
    for tid in _threads():
        with contextlib.suppress(OSError):  # a thread that ended meanwhile
            saved[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, {core})
    try:
        yield core
    finally:
        for tid in _threads():
            with contextlib.suppress(OSError):
                os.sched_setaffinity(tid, saved.get(tid, allowed))
