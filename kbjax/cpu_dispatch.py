"""Run jax's CPU programs inline, without its asynchronous dispatch (the `kbjax` docstring).

A sequential controller waits for each of its small jitted calls; handing each call to a worker
thread, which is what jax's asynchronous CPU dispatch does, costs more than some of the calls
themselves (about 30 us a call on one pinned core). jax reads its flag
`jax_cpu_enable_async_dispatch` once, when it creates its CPU client (at the first computation),
so `run_cpu_programs_inline` is called when kbjax is imported after jax and when `kbjax.mpc` is
imported, and has no effect after that first computation. This module imports nothing itself:
`import kbjax` stays free of jax.
"""

import os
import sys

__all__ = ["run_cpu_programs_inline", "KEEP_ASYNC_DISPATCH"]

# Set to "1" in the environment to keep jax's asynchronous CPU dispatch.
KEEP_ASYNC_DISPATCH = "KBJAX_ASYNC_DISPATCH"


def run_cpu_programs_inline() -> None:
    """Turn off jax's asynchronous CPU dispatch if jax is imported and `KBJAX_ASYNC_DISPATCH`
    is not `"1"`; nothing otherwise."""
    jax = sys.modules.get("jax")
    if jax is not None and os.environ.get(KEEP_ASYNC_DISPATCH) != "1":
        jax.config.update("jax_cpu_enable_async_dispatch", False)
