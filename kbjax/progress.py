"""Progress of long loops: a tqdm bar on a terminal, one line every few seconds elsewhere.

On a terminal (stderr a TTY) the display is tqdm's bar. Off a terminal (under `nohup`, a batch
scheduler, a pipe) it is one line to stderr every `interval` seconds (`$KBJAX_PROGRESS_INTERVAL`,
default 10):

    kbmpc (jax): 1200/4000 step (30 %), 95.2 step/s, ETA 29 s

and a last line when the loop ends if lines came before and it advanced since the last one
(a loop shorter than `interval` prints nothing). The rate is measured from the second update
on, so neither what the first one counts (a first item's compilation, or the part a resumed
run found done, counted at once) nor the time before it is in the rate. `enabled=False` (the
commands' `--quiet`) shows nothing at all.
"""

import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import TYPE_CHECKING, TextIO, TypeVar

if TYPE_CHECKING:
    import argparse

__all__ = ["DEFAULT_INTERVAL", "INTERVAL_ENV", "default_interval", "Progress", "iterate", "add_quiet_option"]

_T = TypeVar("_T")
DEFAULT_INTERVAL = 10.0
INTERVAL_ENV = "KBJAX_PROGRESS_INTERVAL"


def default_interval() -> float:
    """The seconds between lines off a terminal: `$KBJAX_PROGRESS_INTERVAL` or 10."""
    value = os.environ.get(INTERVAL_ENV, "")
    try:
        seconds = float(value) if value else DEFAULT_INTERVAL
    except ValueError:
        return DEFAULT_INTERVAL
    return seconds if seconds > 0 else DEFAULT_INTERVAL


def _duration(seconds):
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds} s"
    hours, rest = divmod(seconds, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}" if hours else f"{rest // 60}:{rest % 60:02d}"


class Progress:
    """A display of `done / total` `unit`s; `update(n)` counts `n` more.

    **Arguments:** `total` (or `None` if unknown), `desc` (what runs), `unit`, `enabled`
    (`False`: nothing is shown), `interval` (seconds between lines off a terminal;
    `default_interval()` if omitted), `stream` (stderr if omitted), `clock` (seconds,
    `time.monotonic` if omitted; a test passes a fake one), `terminal` (tqdm's bar; by default
    when `stream` is a TTY).
    """

    def __init__(self, total: int | None, desc: str = "", unit: str = "it", enabled: bool = True,
                 interval: float | None = None, stream: TextIO | None = None,
                 clock: Callable[[], float] | None = None, terminal: bool | None = None) -> None:
        self.total, self.desc, self.unit, self.done = total, desc, unit, 0
        self.enabled = enabled
        self._stream = sys.stderr if stream is None else stream
        self._clock = time.monotonic if clock is None else clock
        self._interval = default_interval() if interval is None else float(interval)
        self._bar = None
        if enabled and (self._stream.isatty() if terminal is None else terminal):
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, desc=desc, unit=unit, unit_scale=True, file=self._stream)
        self._last = self._clock()
        self._updates, self._since = 0, None  # the rate's start: (time, done) at the second update
        self._printed = None  # done at the last line

    def update(self, n: int = 1) -> None:
        """Count `n` more units; off a terminal, write a line if `interval` s passed since the last."""
        self.done += n
        if self._bar is not None:
            self._bar.update(n)
        elif self.enabled:
            now = self._clock()
            self._updates += 1
            if self._updates == 2:
                self._since = (now, self.done)
            if now - self._last >= self._interval:
                self._last = now
                self._write(now)

    def set_description(self, desc: str) -> None:
        """Name what runs now (the bar's label; the lines' prefix)."""
        self.desc = desc
        if self._bar is not None:
            self._bar.set_description(desc)

    def line(self, now: float | None = None) -> str:
        """The line off a terminal: `desc: done/total unit (pct), rate unit/s, ETA`."""
        now = self._clock() if now is None else now
        since, done_then = (now, self.done) if self._since is None else self._since
        rate = (self.done - done_then) / (now - since) if now > since else 0.0
        text = f"{self.desc}: " if self.desc else ""
        if self.total:
            text += f"{self.done}/{self.total} {self.unit} ({100 * self.done / self.total:.0f} %)"
        else:
            text += f"{self.done} {self.unit}"
        if rate > 0:
            text += f", {rate:.3g} {self.unit}/s"
            if self.total:
                text += f", ETA {_duration(max(self.total - self.done, 0) / rate)}"
        return text

    def _write(self, now):
        print(self.line(now), file=self._stream, flush=True)
        self._printed = self.done

    def close(self) -> None:
        """End the display (the bar's last state; off a terminal, a last line if any came before)."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.enabled and self._printed is not None and self._printed != self.done:
            self._write(self._clock())

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def iterate(iterable: Iterable[_T], desc: str = "", unit: str = "it", enabled: bool = True,
            total: int | None = None) -> Iterator[_T]:
    """Yield the items of `iterable`, counting each in a `Progress` (`total`: `len(iterable)` if
    it has one)."""
    if total is None and hasattr(iterable, "__len__"):
        total = len(iterable)
    with Progress(total, desc, unit, enabled) as progress:
        for item in iterable:
            yield item
            progress.update(1)


def add_quiet_option(parser: "argparse.ArgumentParser") -> None:
    """The commands' `--quiet`: no progress display."""
    parser.add_argument("--quiet", action="store_true", help="show no progress (bar or lines on stderr)")
