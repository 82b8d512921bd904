"""Figures of the studies, written atomically as PNG.

Matplotlib (the `plot` extra) is imported only when a figure is drawn, and only its
object-oriented API is used (`Figure` + the Agg canvas, no `pyplot`), so drawing touches no
global backend state.
"""

import io

import numpy as np

from .io import atomic_path
from .openloop import ERRORS


def _figure():
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 7), layout="constrained")
    return fig, fig.subplots(2, 2, sharex=True).ravel()


def _save(fig, path):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return path


def plot_error_propagation(per_step, dt, path, title="Open-loop prediction error propagation"):
    """Fig. 2: mean error at each step of each model, one panel per error, log scale.

    `per_step`: `{model: {key: (S,)}}` in 1e-4 units (`OpenLoopResult.per_step`); `dt` in s.
    """
    fig, axes = _figure()
    for ax, (key, _, label, unit) in zip(axes, ERRORS):
        for model, errs in per_step.items():
            e = np.asarray(errs[key])
            style = "--" if model == "calibrated nominal" else "-"
            ax.semilogy(dt * np.arange(1, len(e) + 1), e, style, marker=".", label=model)
        ax.set_title(f"{label} {key}")
        ax.set_ylabel(f"mean error (1e-4 {unit})")
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[2:]:
        ax.set_xlabel("prediction time (s)")
    axes[0].legend()
    fig.suptitle(title)
    return _save(fig, path)


def plot_order_sweep(sweep, dt, path, floor=None):
    """KBM error per step for each derivative order (solid) against its Taylor truncation bound
    (dashed), one panel per error, log scale. `sweep` from `kbjax.openloop.order_sweep`;
    `floor`: `{key: (S,)}`, the calibrated nominal model's errors, drawn in black."""
    fig, axes = _figure()
    for ax, (key, _, label, unit) in zip(axes, ERRORS):
        for i, (rho, r) in enumerate(sweep["orders"].items()):
            e = np.asarray(r["per_step"][key])
            t = dt * np.arange(1, len(e) + 1)
            ax.semilogy(t, e, "-", marker=".", color=f"C{i}", label=f"KBM rho = {rho}")
            ax.semilogy(t, r["bound_per_step"]["taylor"][key], "--", color=f"C{i}",
                        label=f"Taylor bound rho = {rho}")
        if floor is not None:
            ax.semilogy(t, floor[key], "k:", label="calibrated nominal")
        ax.set_title(f"{label} {key}")
        ax.set_ylabel(f"mean error (1e-4 {unit})")
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[2:]:
        ax.set_xlabel("prediction time (s)")
    axes[0].legend(fontsize="small", ncol=2)
    fig.suptitle("KBM error vs derivative order, and the truncation bound of section III-C")
    return _save(fig, path)
