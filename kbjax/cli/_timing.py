"""A command's wall time in parts, in the order they run: start-up (imports, `jax.distributed`,
loading the model and the reference), compiling, stepping (or whatever the command's main work
is), and writing results and figures.

`kbjax.cli.main` starts a command's `Timings` (`args.timings`) when it is called, the command's
first moment in kbjax's code (the interpreter's own start-up, before it, is not counted; it is
about 0.1 s). Each `Timings.mark(name)` gives the time
since the previous mark to `name`; `carve` splits a measured part of that into its own parts,
so the parts always add up to `wall_s`, and what a part holds is what was measured around it.
"""

import time

__all__ = ["Timings"]


class Timings:
    """The parts of a command's wall time (module docstring), in seconds."""

    def __init__(self) -> None:
        self.start = self._last = time.perf_counter()
        self.parts: dict[str, float] = {}

    def mark(self, name: str) -> None:
        """The time since the previous mark (or the start) goes to part `name`."""
        now = time.perf_counter()
        self.parts[name] = self.parts.get(name, 0.0) + now - self._last
        self._last = now

    def carve(self, name: str, **parts: float) -> None:
        """Split part `name` into `parts` (seconds, measured inside it); what they leave of it
        stays `name`. A part measured longer than what it is carved from is cut to it."""
        left = self.parts.pop(name, 0.0)
        for key, seconds in parts.items():
            seconds = min(max(float(seconds), 0.0), left)
            self.parts[key] = self.parts.get(key, 0.0) + seconds
            left -= seconds
        self.parts[name] = left

    def as_dict(self) -> dict[str, float]:
        """`{"wall_s": ..., "<part>_s": ...}`: the wall time up to the last mark and its parts."""
        return {"wall_s": self._last - self.start, **{f"{k}_s": v for k, v in self.parts.items()}}

    def line(self) -> str:
        """`wall 41.7 s: start-up 20.1 s, compiling 5.4 s, ...` for a command's output line."""
        d = self.as_dict()
        parts = ", ".join(f"{k.removesuffix('_s').replace('_', '-')} {v:.1f} s" for k, v in d.items() if k != "wall_s")
        return f"wall {d['wall_s']:.1f} s: {parts}"
