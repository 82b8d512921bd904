"""SIGINT and SIGTERM for the `kbjax` program: one line, exit 130 or 143, within seconds.

`handle_interrupts()` turns both signals into `Interrupted` (a `KeyboardInterrupt`, so every
`except BaseException` cleanup, e.g. of an atomic write's temporary file, runs) raised in the
main thread, and makes sure the process ends even where that exception cannot end it:

- The main thread may sit for minutes in C++ (a `jax.distributed` barrier or a gloo
  collective waiting for a process that is gone or interrupted too), where Python runs no
  signal handler at all. A watcher thread learns of the signal at once through
  `signal.set_wakeup_fd`, stops the local worker processes (`_workers.stop_workers`), and
  ends the process itself with `os._exit` after `GRACE_S` seconds. It also ends it (status
  1) when a local worker fails, which would leave this process waiting for it.
- The exception can be swallowed: raised inside a garbage-collector callback (jax's
  `_xla_gc_callback`) or a `__del__`, it is printed as "Exception ignored" and the command
  runs on. The watcher raises it again every `RETRY_S` seconds (`_thread.interrupt_main`),
  and the report of a swallowed one is not printed.
- Leaving through the interpreter's normal exit runs jax's atexit `clean_up`, which clears
  the XLA backends (it segfaulted, exit 139, in some runs interrupted while `kbjax
  montecarlo`'s scan was compiling, likely under XLA threads still at work) and calls
  `jax.distributed.shutdown()`, which waits up to 5 minutes for processes that will not
  arrive. So an interrupted program leaves with `os._exit` once its own cleanup has run
  (`exit_now`), after flushing stdout and stderr; nothing that atexit would do is ours.
"""

import _thread
import contextlib
import os
import select
import signal
import sys
import threading
import time

GRACE_S = 3.0
RETRY_S = 1.0
STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}
MESSAGE = {signal.SIGINT: "kbjax: interrupted", signal.SIGTERM: "kbjax: terminated"}


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM (`signum`) arrived; the program exits with `STATUS[signum]`."""

    def __init__(self, signum=signal.SIGINT):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def status_of(err):
    """The exit status of an interrupt `err`: 143 for SIGTERM, else 130."""
    return STATUS.get(getattr(err, "signum", signal.SIGINT), 130)


def message_of(err):
    """The line that reports an interrupt `err`, its notes (`add_note`, e.g. how to resume)
    after a semicolon."""
    line = MESSAGE.get(getattr(err, "signum", signal.SIGINT), MESSAGE[signal.SIGINT])
    return "; ".join([line, *getattr(err, "__notes__", ())])


_said = threading.Lock()
_exiting = threading.Event()


def begin_exit():
    """From here on the process is ending: signals raise nothing more and the watcher stops
    re-raising (an `Interrupted` raised in the exit path would escape it)."""
    _exiting.set()


def exit_now(status, line):
    """Print `line` (if not None) on stderr (once per process, whoever comes first), flush,
    and end the process with `status` without the interpreter's teardown (see the module
    docstring). An interrupt arriving meanwhile cannot stop it (`begin_exit`, `finally`)."""
    try:
        begin_exit()
        if _said.acquire(blocking=False) and line is not None:
            print(line, file=sys.stderr)
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
    finally:
        os._exit(status)


def _handler(signum, frame):
    current = sys.exc_info()[1]
    if _exiting.is_set() or isinstance(current, Interrupted):  # ending, or unwinding it: let that finish
        return
    raise Interrupted(signum)


def _unraisable(hook):
    def report(unraisable):
        if not isinstance(unraisable.exc_value, Interrupted):
            hook(unraisable)
    return report


def _watch(read_fd, main_done):
    """The watcher thread: on the first signal stop the workers and keep re-raising it in
    the main thread; after `GRACE_S` s, or on a second signal, end the process. Before any
    signal, a local worker that fails ends the process (status 1, its `WorkerError`)."""
    from ._workers import failed_worker, stop_workers

    first, deadline, echoes = None, None, 0  # echoes: the wake-up bytes of our `interrupt_main`
    while True:
        wait_s = RETRY_S if deadline is None else max(0.0, min(RETRY_S, deadline - time.monotonic()))
        ready, _, _ = select.select([read_fd], [], [], wait_s)
        if main_done.is_set():
            os.close(read_fd)
            return
        signums = [s for s in (os.read(read_fd, 64) if ready else b"") if s in STATUS]
        while echoes and first in signums:
            signums.remove(first)
            echoes -= 1
        if first is None and not signums:
            failed = failed_worker()  # the main thread may wait for it in a collective forever
            if failed is not None and not select.select([read_fd], [], [], RETRY_S / 2)[0]:  # not a signal
                stop_workers()
                exit_now(1, f"kbjax: error: {failed}")
        elif first is None:
            first, deadline = signums[0], time.monotonic() + GRACE_S
            stop_workers()
        elif first is not None and (signums or time.monotonic() >= deadline):
            exit_now(STATUS[first], MESSAGE[first])
        elif first is not None and not _exiting.is_set():
            echoes += 1
            _thread.interrupt_main(first)


@contextlib.contextmanager
def handle_interrupts():
    """Within it, SIGINT and SIGTERM raise `Interrupted` in the main thread and the watcher
    thread ends the process if that does not within `GRACE_S` s. For the `kbjax` program's
    main thread only: it takes over the process's signal handlers and may `os._exit`."""
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)
    previous = {s: signal.signal(s, _handler) for s in STATUS}
    previous_fd = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    previous_hook, sys.unraisablehook = sys.unraisablehook, _unraisable(sys.unraisablehook)
    main_done = threading.Event()
    threading.Thread(target=_watch, args=(read_fd, main_done), name="kbjax-interrupts", daemon=True).start()
    try:
        yield
    finally:
        main_done.set()
        signal.set_wakeup_fd(previous_fd)
        os.close(write_fd)
        for s, h in previous.items():
            signal.signal(s, h)
        sys.unraisablehook = previous_hook
