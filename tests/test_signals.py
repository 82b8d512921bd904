"""SIGINT and SIGTERM end every `kbjax` command within seconds, with one line and exit 130 / 143.

Each test runs the program in a subprocess (its own session, so a group signal reaches only
it) and signals it at the hardest moment: while XLA compiles `kbjax montecarlo`'s scan. The
moment is found from jax's compile log (`JAX_LOG_COMPILES`), with the compilation cache off
so that the scan is compiled. Before the fix, SIGTERM killed a single process without cleanup
and was ignored by a `jax.distributed` one (jax's preemption handler), `--local-processes 2`
hung for minutes in `jax.distributed`'s barriers, and a worker outlived its killed parent.
The rest (cleanup of atomic writes, a swallowed interrupt) is checked on a short script
around `handle_interrupts`.
"""

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from helpers import CHECKPOINT, X0, planner_like_reference

from kbjax.planning import save_reference

ROOT = Path(__file__).parent.parent
COMPILING_THE_SCAN = "Compiling jit(segment)"
STOP_S = 5.0


def _ours(lines):
    """`lines` of stderr without jax's compile log."""
    return [line for line in lines if not line.startswith("WARNING:jax.")]


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT), "KBJAX_CACHE_DIR": "", "JAX_LOG_COMPILES": "1"}


def _children(pid):
    """PIDs of the live processes whose parent is `pid` (from /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit() and _alive(int(entry)):
            try:
                ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError):
                continue
            if ppid == pid:
                out.append(int(entry))
    return out


def _alive(pid):
    """The process exists and is not a zombie."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


class _Program:
    """`python -m kbjax ARGS` in its own session, its stderr read line by line as it comes."""

    def __init__(self, args):
        self.proc = subprocess.Popen([sys.executable, "-m", "kbjax", *args], cwd=ROOT, env=_env(),
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                     start_new_session=True)
        self.lines, self.seen = [], threading.Event()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))
            if COMPILING_THE_SCAN in line:
                self.seen.set()

    def wait_for_the_compilation(self, timeout=300):
        """Until the scan's compilation starts; returns the number of stderr lines so far."""
        deadline = time.monotonic() + timeout
        while not self.seen.wait(0.2):
            assert self.proc.poll() is None, "\n".join(self.lines[-20:])
            assert time.monotonic() < deadline, "the scan's compilation did not start"
        return len(self.lines)

    def wait(self, timeout):
        """(exit status or None if still running after `timeout` s, seconds waited)."""
        tic = time.monotonic()
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None, time.monotonic() - tic
        waited = time.monotonic() - tic
        self.reader.join(5)
        return self.proc.returncode, waited

    def kill(self, pids=()):
        for pid in [self.proc.pid, *pids]:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        self.proc.wait()


@pytest.fixture(scope="module")
def montecarlo_args(tmp_path_factory, tractor):
    if not (CHECKPOINT / "kbjax.json").is_file():
        pytest.skip("the default checkpoint is not in this checkout")
    tmp = tmp_path_factory.mktemp("signals")
    save_reference(tmp / "ref.npz", planner_like_reference(tractor, X0, 2))
    return ["montecarlo", "--reference", str(tmp / "ref.npz"), "--controller", "kbmpc", "--model", str(CHECKPOINT),
            "--episodes", "2", "--steps", "4", "--chunk", "1", "--segment", "2", "--no-plots",
            "--out", str(tmp / "mc")]


@pytest.mark.slow
@pytest.mark.parametrize("signum, status, line", [(signal.SIGINT, 130, "kbjax: interrupted"),
                                                  (signal.SIGTERM, 143, "kbjax: terminated")])
def test_a_signal_during_compilation_ends_the_program(montecarlo_args, signum, status, line):
    """One line and 130 / 143 within `STOP_S` s. Before: SIGTERM killed the process
    (status -15, no cleanup); SIGINT ended in a segfault in jax's atexit teardown under the
    compiling thread in some runs only (1 of 6 here, 2 of 3 in the issue), which one run of
    this test may not catch."""
    program = _Program(montecarlo_args)
    try:
        before = program.wait_for_the_compilation()
        program.proc.send_signal(signum)
        rc, waited = program.wait(60)
        assert rc == status, f"exit {rc} after {waited:.1f} s: " + "\n".join(program.lines[before:][-20:])
        assert waited < STOP_S, waited
        ours = _ours(program.lines[before:])  # the line may go on to say how to resume
        assert len(ours) == 1 and ours[0].startswith(line), ours
    finally:
        program.kill()


@pytest.mark.slow
@pytest.mark.parametrize("name, target, status, line", [
    ("SIGINT", "group", 130, "kbjax: interrupted"),
    ("SIGTERM", "parent", 143, "kbjax: terminated"),
    ("SIGKILL", "worker", 1, "kbjax: error: worker process 1 of 2 exited with status -9"),
])
def test_local_processes_stop_together(montecarlo_args, name, target, status, line):
    """`--local-processes 2`, signalled while both processes compile: the parent and its
    worker are gone within `STOP_S` s, the parent with one line and 130 / 143, or 1 when
    its worker was killed (before: it waited for the worker in a collective)."""
    program = _Program([*montecarlo_args, "--local-processes", "2"])
    workers = []
    try:
        before = program.wait_for_the_compilation()
        workers = _children(program.proc.pid)
        assert len(workers) == 1, workers
        tic = time.monotonic()
        if target == "group":
            os.killpg(program.proc.pid, getattr(signal, name))
        else:
            os.kill(program.proc.pid if target == "parent" else workers[0], getattr(signal, name))
        rc, _ = program.wait(60)
        while _alive(workers[0]) and time.monotonic() - tic < 60:
            time.sleep(0.05)
        waited = time.monotonic() - tic
        assert rc == status, f"exit {rc}: " + "\n".join(program.lines[before:][-20:])
        assert not _alive(workers[0]) and waited < STOP_S, f"worker alive: {_alive(workers[0])}, {waited:.1f} s"
        ours = _ours(program.lines[before:])
        assert len(ours) == 1 and ours[0].startswith(line), ours
    finally:
        program.kill(workers)


@pytest.mark.slow
def test_a_killed_parent_takes_its_worker_with_it(montecarlo_args):
    """SIGKILL to the parent as soon as it has started its worker: the worker ends on its own
    (before: it waited for the coordinator, which was in the dead parent, for minutes). It
    may still be importing kbjax, hence the longer limit."""
    program = _Program([*montecarlo_args, "--local-processes", "2"])
    workers = []
    try:
        deadline = time.monotonic() + 300
        while not workers and program.proc.poll() is None and time.monotonic() < deadline:
            workers = _children(program.proc.pid)
            time.sleep(0.05)
        assert len(workers) == 1, workers
        program.proc.kill()
        tic = time.monotonic()
        while _alive(workers[0]) and time.monotonic() - tic < 30:
            time.sleep(0.1)
        assert not _alive(workers[0]), "the worker outlived its parent by 30 s"
    finally:
        program.kill(workers)


_SCRIPT = textwrap.dedent("""
    import gc, os, signal, sys, time
    from pathlib import Path
    from kbjax.cli._interrupts import exit_now, handle_interrupts, message_of, status_of
    from kbjax.io import atomic_path

    def swallow(phase, info):  # a signal handled in a gc callback: its exception is "ignored"
        if phase == "start" and not swallowed:
            swallowed.append(1)
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):
                pass

    swallowed = []
    target = Path(sys.argv[2])
    with handle_interrupts():
        try:
            if sys.argv[1] == "gc":
                gc.callbacks.append(swallow)
                gc.collect()
                assert swallowed
            with atomic_path(target) as tmp:
                tmp.write_text("partial")
                if sys.argv[1] == "term":
                    os.kill(os.getpid(), signal.SIGTERM)
                for _ in range(200):
                    time.sleep(0.05)
            print("not interrupted", file=sys.stderr)
        except KeyboardInterrupt as err:
            exit_now(status_of(err), message_of(err))
""")


@pytest.mark.parametrize("case, status, line", [("term", 143, "kbjax: terminated"),
                                                ("gc", 130, "kbjax: interrupted")])
def test_an_interrupt_runs_the_cleanup_and_is_not_swallowed(tmp_path, case, status, line):
    """SIGTERM raises through an atomic write, which removes its temporary file, and exits 143
    with one line; an interrupt raised inside a gc callback (where Python drops the exception)
    is raised again."""
    script = tmp_path / "script.py"
    script.write_text(_SCRIPT)
    target = tmp_path / "out" / "file.txt"
    target.parent.mkdir()
    done = subprocess.run([sys.executable, str(script), case, str(target)], env=_env(), stderr=subprocess.PIPE,
                          text=True, timeout=120)
    assert (done.returncode, done.stderr.strip().splitlines()) == (status, [line]), done.stderr
    assert list(target.parent.iterdir()) == []
