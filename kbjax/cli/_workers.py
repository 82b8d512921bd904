"""Worker processes for a `jax.distributed` run on this machine (`kbjax montecarlo --local-processes`)."""

import contextlib
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time

from ..errors import KbjaxError

PARENT_ENV = "KBJAX_PARENT_PID"
_running = {}  # the workers this process has started and not yet stopped: Popen -> (index, n, log)


class WorkerError(KbjaxError):
    """A worker process of a local multi-process run failed."""


def _worker_error(proc, i, n, log):
    """`WorkerError` for worker `i` of `n`, which has exited, with the end of its stderr."""
    tail = []
    with contextlib.suppress(OSError, ValueError):  # ValueError: the log is closed already
        log.seek(0)
        tail = log.read().decode(errors="replace").strip().splitlines()[-3:]
    return WorkerError(f"worker process {i} of {n} exited with status {proc.returncode}: " + " | ".join(tail))


def failed_worker():
    """A `WorkerError` for a running local worker that has exited non-zero, or None. Safe
    to call from any thread."""
    for proc, (i, n, log) in list(_running.items()):
        if proc.poll() not in (None, 0):
            return _worker_error(proc, i, n, log)
    return None


def stop_workers(wait_s=1.0):
    """Terminate every worker this process started (SIGTERM, then SIGKILL after `wait_s` s)
    and reap them. Safe to call from any thread, more than once."""
    procs = list(_running)
    for proc in procs:
        with contextlib.suppress(OSError):
            proc.terminate()
    deadline = time.monotonic() + wait_s
    for proc in procs:
        try:
            proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(OSError):
                proc.kill()
            proc.wait()
        _running.pop(proc, None)


def exit_with_parent(poll_s=0.5):
    """In a worker started by `local_workers`: a daemon thread that ends this process (status
    1) as soon as its parent is gone, so that no worker outlives a killed parent. Does nothing
    in a process that `local_workers` did not start."""
    parent = os.environ.get(PARENT_ENV)
    if parent is None:
        return

    def watch():
        while os.getppid() == int(parent):
            time.sleep(poll_s)
        print(f"kbjax: error: the parent process {parent} is gone", file=sys.stderr, flush=True)
        os._exit(1)

    threading.Thread(target=watch, name="kbjax-parent-watch", daemon=True).start()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def without_option(argv, option):
    """`argv` without `option VALUE` / `option=VALUE`."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == option:
            skip = True
        elif not a.startswith(option + "="):
            out.append(a)
    return out


def core_groups(n):
    """This process's CPU cores split into `n` groups of consecutive ones (`n` sets; cores are
    shared round-robin if there are fewer than `n`)."""
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < n:
        return [{cores[i % len(cores)]} for i in range(n)]
    return [set(part) for part in (cores[len(cores) * i // n: len(cores) * (i + 1) // n] for i in range(n))]


@contextlib.contextmanager
def local_workers(cmd, n):
    """Start processes `1 .. n-1` of an `n`-process `jax.distributed` run of CPU processes on
    localhost, each `cmd + ["--coordinator", ADDRESS, "--num-processes", n, "--process-id", i]`;
    yields `ADDRESS` for this process, process 0. Call it before JAX starts its backend: every
    process runs on the CPU (`JAX_PLATFORMS=cpu`), pinned to its own group of cores
    (`core_groups`), because XLA's CPU thread pools of processes that share cores spin against
    each other (two unpinned processes on 2 cores ran 5x slower than two pinned ones). On
    leaving, shuts `jax.distributed` down here, waits for the workers and restores this
    process's cores; a worker that fails raises `WorkerError` with the end of its stderr, and an
    exception here (an interrupt included) terminates them without that shutdown, which would
    wait for them; an exception here while a worker has failed becomes that worker's
    `WorkerError`. The workers are listed for `stop_workers` and end themselves when this
    process is gone (`exit_with_parent`, through `$KBJAX_PARENT_PID`)."""
    import jax

    coordinator = f"127.0.0.1:{_free_port()}"
    groups, own = core_groups(n), os.sched_getaffinity(0)
    env = {**os.environ, "JAX_PLATFORMS": "cpu", PARENT_ENV: str(os.getpid())}
    workers = []
    try:
        for i in range(1, n):
            log = tempfile.TemporaryFile()
            args = ["--coordinator", coordinator, "--num-processes", str(n), "--process-id", str(i)]
            os.sched_setaffinity(0, groups[i])  # inherited by the child (no preexec_fn: no fork here)
            proc = subprocess.Popen(cmd + args, stdout=subprocess.DEVNULL, stderr=log, env=env)
            _running[proc] = (i, n, log)
            workers.append((proc, log))
        jax.config.update("jax_platforms", "cpu")
        os.sched_setaffinity(0, groups[0])
        yield coordinator
        jax.distributed.shutdown()  # the workers wait for this process at the shutdown barrier
        for i, (proc, log) in enumerate(workers, start=1):
            if proc.wait() != 0:
                raise _worker_error(proc, i, n, log)
    except Exception as err:  # e.g. a collective that failed because a worker is gone: say which
        failed = None if isinstance(err, KbjaxError) else failed_worker()
        if failed is not None:
            raise failed from err
        raise
    finally:
        stop_workers()
        for _, log in workers:
            log.close()
        os.sched_setaffinity(0, own)
