"""What produced a result: the versions of kbjax and of the libraries it computes with, and the device.

Every JSON output carries `versions()` under the key `"versions"`, and every Markdown report ends
with `versions_markdown()`, so that a number can be traced to the software and hardware behind it.
"""

import platform

from . import __version__

__all__ = ["versions", "versions_markdown"]


def _device() -> str:
    """`'cpu (2 x cpu)'`: the default backend, then the number and kind of its devices."""
    import jax

    devices = jax.devices()
    kinds = sorted({d.device_kind for d in devices})
    return f"{jax.default_backend()} ({len(devices)} x {', '.join(kinds)})"


def versions() -> dict[str, str]:
    """`{"kbjax", "jax", "jaxlib", "numpy", "osqp", "python", "platform", "device"}`, each a
    string. Imports jax (to name the device)."""
    import jax
    import jaxlib
    import numpy
    import osqp

    return {"kbjax": __version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "numpy": numpy.__version__, "osqp": osqp.__version__, "python": platform.python_version(),
            "platform": platform.platform(), "device": _device()}


def versions_markdown() -> str:
    """`versions()` as one Markdown line (ending in a newline), for the foot of a report."""
    v = versions()
    libraries = ", ".join(f"{name} {v[name]}" for name in ("kbjax", "jax", "jaxlib", "numpy", "osqp"))
    return f"Produced by {libraries}; Python {v['python']} on {v['platform']}; device {v['device']}.\n"
