"""`kbjax.progress`: the lines off a terminal, at their interval, driven by a fake clock."""

import io

import pytest

from kbjax.cli import build_parser
from kbjax.progress import Progress, default_interval, iterate


class FakeClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_lines_at_the_interval_with_rate_and_eta():
    clock, stream = FakeClock(), io.StringIO()
    bar = Progress(200, "montecarlo", "step", interval=10, stream=stream, clock=clock)
    for _ in range(9):  # 10 steps a second; the second update starts the rate's clock
        clock.now += 1.0
        bar.update(10)
    assert stream.getvalue() == ""  # 9 s since the start: before the interval
    clock.now += 1.0
    bar.update(10)
    assert stream.getvalue() == "montecarlo: 100/200 step (50 %), 10 step/s, ETA 10 s\n"
    clock.now += 1.0
    bar.update(10)
    bar.close()
    assert stream.getvalue().splitlines()[1:] == ["montecarlo: 110/200 step (55 %), 10 step/s, ETA 9 s"]


def test_one_line_per_interval_not_per_update():
    clock, stream = FakeClock(), io.StringIO()
    bar = Progress(1001, "generate", "chunk", interval=5, stream=stream, clock=clock)
    bar.update(1)
    for _ in range(30):  # 2 chunks a second for 15 s
        clock.now += 0.5
        bar.update(1)
    bar.close()  # nothing new since the last line
    assert stream.getvalue().splitlines() == ["generate: 11/1001 chunk (1 %), 2 chunk/s, ETA 8:15",
                                              "generate: 21/1001 chunk (2 %), 2 chunk/s, ETA 8:10",
                                              "generate: 31/1001 chunk (3 %), 2 chunk/s, ETA 8:05"]


def test_the_rate_leaves_out_the_first_update_and_the_time_before_the_second():
    """A resumed run counts what it found done at once, then compiles (5 s), then runs 1 step/s."""
    clock, stream = FakeClock(), io.StringIO()
    bar = Progress(2000, "resumed", "step", interval=10, stream=stream, clock=clock)
    bar.update(1000)
    clock.now += 5.0
    bar.update(1)
    for _ in range(5):
        clock.now += 1.0
        bar.update(1)
    assert stream.getvalue() == "resumed: 1006/2000 step (50 %), 1 step/s, ETA 16:34\n"


def test_short_loops_quiet_and_unknown_totals_print_no_rate_they_cannot_know():
    clock, stream = FakeClock(), io.StringIO()
    with Progress(10, "short", interval=10, stream=stream, clock=clock) as bar:
        bar.update(10)
    assert stream.getvalue() == ""  # ended before the first interval: nothing
    with Progress(10, "quiet", enabled=False, interval=1, stream=stream, clock=clock) as bar:
        for _ in range(5):
            clock.now += 2
            bar.update(1)
    assert stream.getvalue() == ""
    bar = Progress(None, "open", "it", interval=1, stream=stream, clock=clock)
    clock.now += 2
    bar.update(3)  # the first update: no rate yet
    assert stream.getvalue() == "open: 3 it\n"


def test_interval_from_the_environment(monkeypatch):
    monkeypatch.setenv("KBJAX_PROGRESS_INTERVAL", "0.25")
    assert default_interval() == 0.25
    for bad in ("", "soon", "-1"):
        monkeypatch.setenv("KBJAX_PROGRESS_INTERVAL", bad)
        assert default_interval() == 10.0


def test_iterate_yields_everything_and_reports_off_a_terminal(monkeypatch, capsys):
    monkeypatch.setenv("KBJAX_PROGRESS_INTERVAL", "1e-9")  # every update writes a line
    assert list(iterate(range(3), desc="loop", unit="chunk")) == [0, 1, 2]
    err = capsys.readouterr().err.splitlines()
    assert err[0] == "loop: 1/3 chunk (33 %)" and err[-1].startswith("loop: 3/3 chunk (100 %), ")
    assert list(iterate(range(3), desc="loop", enabled=False)) == [0, 1, 2]
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("command", ["generate", "identify", "track", "tracking-study", "reproduce",
                                     "fit-params", "openloop-study", "montecarlo", "robustness",
                                     "adaptation-study"])
def test_every_command_with_progress_takes_quiet(command):
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert "--quiet" in sub.choices[command]._option_string_actions
