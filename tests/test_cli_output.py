"""The CLI's conventions: one human-readable line on stdout or, with `--json`, one strict JSON
object, on every command; ranges as `--NAME-range LOW HIGH` (the old `LOW,HIGH` still read)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from kbjax.cli import build_parser, main
from kbjax.cli._names import DEPRECATED_COMMANDS
from kbjax.cli._types import split_comma_ranges
from kbjax.io import NON_FINITE_KEY, strict_json


def test_every_command_takes_json():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert len(sub.choices) >= 12
    for name, parser in sub.choices.items():
        assert any(a.option_strings == ["--json"] for a in parser._actions), name


def _run(capsys, argv):
    try:
        status = main(argv)
    except SystemExit as exit_:  # --help
        status = exit_.code
    out, err = capsys.readouterr()
    return status, out, err


@pytest.mark.parametrize("old", sorted(DEPRECATED_COMMANDS))
@pytest.mark.parametrize("tail", [["--help"], ["--reference", "{tmp}/missing.npz", "--model", "{tmp}/missing",
                                               "--out", "{tmp}/o"]], ids=["help", "bad-input"])
def test_a_deprecated_command_says_so_once_and_runs_the_new_one(old, tail, tmp_path, capsys):
    new = DEPRECATED_COMMANDS[old]
    tail = [a.format(tmp=tmp_path) for a in tail]
    if old == "evaluate":  # the open-loop study reads no reference
        tail = [a for a in tail if a not in ("--reference", f"{tmp_path}/missing.npz")]
    expected = _run(capsys, [new, *tail])
    status, out, err = _run(capsys, [old, *tail])
    assert expected[0] in (0, 1) and "is deprecated, use" not in expected[2]
    assert (status, out) == expected[:2]
    assert err == f"kbjax: {old!r} is deprecated, use {new!r}\n" + expected[2]


def test_strict_json():
    value = {"a": np.float64(np.nan), "b": [np.int64(3), np.inf, 1.5], "c": np.arange(2), 4: (True, None),
             "p": Path("x/y.npz")}
    assert json.loads(strict_json(value)) == {"a": None, "b": [3, None, 1.5], "c": [0, 1], "4": [True, None],
                                              "p": "x/y.npz", NON_FINITE_KEY: ["a", "b[1]"]}
    assert strict_json(-math.inf) == "null"


def test_ranges_low_high_and_the_old_comma_form(capsys):
    parser = build_parser()
    base = ["adaptation-study", "--reference", "r.npz", "--model", "m", "--out", "o"]
    new = parser.parse_args(base + ["--mu-range", "0.9", "1.0", "--kappa-range", "0.8", "0.95"])
    assert capsys.readouterr().err == ""
    old = parser.parse_args(split_comma_ranges(base + ["--mu-range", "0.9,1.0", "--kappa-range=0.8,0.95"]))
    assert (old.mu_range, old.kappa_range) == (new.mu_range, new.kappa_range) == ([0.9, 1.0], [0.8, 0.95])
    notes = capsys.readouterr().err.splitlines()
    assert notes == ["kbjax: note: `--mu-range 0.9,1.0` is deprecated; write `--mu-range 0.9 1.0`",
                     "kbjax: note: `--kappa-range 0.8,0.95` is deprecated; write `--kappa-range 0.8 0.95`"]
    assert split_comma_ranges(["--noise-std", "1,2", "--x-range", "1", "2"]) == ["--noise-std", "1,2", "--x-range",
                                                                                 "1", "2"]
    with pytest.raises(SystemExit):
        parser.parse_args(base + ["--mu-range", "0.9"])
    assert main(base + ["--mu-range", "1.0", "0.9"]) == 2  # a usage error
    assert "--mu-range: LOW must not exceed HIGH" in capsys.readouterr().err


@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    return tmp_path_factory.mktemp("data") / "d.npz"


def test_generate_prints_a_line_or_json(data_file, capsys):
    args = ["generate", "--n", "6", "--steps", "4", "--dt", "0.05", "--seed", "2", "--out", str(data_file)]
    assert main(args) == 0
    line = capsys.readouterr().out
    assert line.startswith(f"wrote {data_file}: 6 trajectories x 4 steps") and line.count("\n") == 1
    assert main(args + ["--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert {k: printed[k] for k in ("out", "n", "steps", "seed")} == {"out": str(data_file), "n": 6, "steps": 4,
                                                                      "seed": 2}


@pytest.mark.slow
def test_identify_prints_a_line_or_json(data_file, tmp_path, capsys):
    data, model = data_file, tmp_path / "m"
    if not data.exists():
        assert main(["generate", "--n", "6", "--steps", "4", "--seed", "2", "--out", str(data)]) == 0
        capsys.readouterr()  # generate's own line (when this test runs without the one that made the file)
    args = ["identify", "--data", str(data), "--order", "0", "--ridge", "1e-8", "--out", str(model)]
    assert main(args) == 0
    line = capsys.readouterr().out
    assert line.startswith(f"wrote {model}: KBM of order rho = 0, N = ") and line.count("\n") == 1
    assert main(args + ["--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["out"] == str(model) and printed["rho"] == 0 and f"N = {printed['N']} " in line


@pytest.mark.parametrize("link", ["same", "symlink", "hardlink", "dotdot"])
def test_two_options_naming_one_file_are_refused_before_any_work(tmp_path, capsys, link):
    """`kbjax track --out same.png --plot same.png` wrote the figure over the metrics: two options
    that name one file (the same path, a symbolic link to it, a hard link of it, a path through
    `..`) are a usage error (exit 2, one line), and nothing is written or read."""
    first = tmp_path / "result.png"
    second = {"same": first, "symlink": tmp_path / "link.png", "hardlink": tmp_path / "hard.png",
              "dotdot": tmp_path / "sub" / ".." / "result.png"}[link]
    (tmp_path / "sub").mkdir()
    if link in ("symlink", "hardlink"):
        first.write_text("an earlier result")
        second.symlink_to(first) if link == "symlink" else second.hardlink_to(first)
    before = sorted(p.name for p in tmp_path.iterdir())
    for argv in (["track", "--reference", tmp_path / "missing.npz", "--controller", "lmpc", "--out", first,
                  "--plot", second],
                 ["plan", "--scenario", "parking", "--out", first, "--plot", second],
                 ["fit-params", "--data", tmp_path / "missing.npz", "--out", first, "--out-npz", second]):
        status, stdout, err = _run(capsys, [str(a) for a in argv])
        assert status == 2 and stdout == "", argv
        assert "name the same file" in err and len(err.strip().splitlines()) == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    if link in ("symlink", "hardlink"):
        assert first.read_text() == "an earlier result"
