"""Reference files from any planner (`kbjax.planning.load_reference`): the minimum is `y` with
`t` or `dt`; widths checked against the system; what is wrong is named; `kbjax track` runs on
a minimal file."""

import json

import numpy as np
import pytest

from kbjax.cli import main
from kbjax.errors import DataFileError, InvalidInputError
from kbjax.io import save_npz
from kbjax.montecarlo import Track
from kbjax.planning import load_reference
from kbjax.planning.reference import initial_state
from kbjax.systems import Pendulum, TractorTrailer


def _straight(T=30, dt=0.05, v=0.5):
    """A tractor-trailer driving straight along +x at speed v: states and outputs by hand."""
    t = np.arange(T) * dt
    x = np.zeros((T, 6))
    x[:, 0], x[:, 5] = v * t, v
    y = np.concatenate([x, x[:, :2] - np.array([1.0 + 6.0, 0.0])], axis=1)  # x1 = x0 - lH - l1
    return t, x, y


def test_minimal_file_t_and_y(tmp_path):
    """Without x0 or x the initial state is read off y[0] (the outputs of the states' names), as
    `--help` says x0 is optional; an `x0` given to `initial_state` still wins."""
    t, x, y = _straight()
    x[0, 2:4] = 0.1, -0.05  # the headings and speed are read by name, not by position
    y[0, :6] = x[0]
    save_npz(tmp_path / "r.npz", t=t, y=y)
    ref = load_reference(tmp_path / "r.npz")
    np.testing.assert_array_equal(ref.y, y)
    assert ref.x is None and ref.walls.shape == (0, 4, 2) and ref.report == {}
    np.testing.assert_array_equal(ref.x0, x[0])
    np.testing.assert_array_equal(initial_state(ref), x[0])
    np.testing.assert_array_equal(initial_state(ref, x[1]), x[1])


class _Unnamed(Pendulum):
    """A pendulum whose outputs are named otherwise than its states."""

    output_names = ("angle", "rate")


def test_without_x0_a_system_whose_outputs_are_not_its_states_says_what_to_add(tmp_path):
    t = np.arange(10) * 0.05
    save_npz(tmp_path / "p.npz", t=t, y=np.stack([np.sin(t), np.cos(t)], axis=1))
    ref = load_reference(tmp_path / "p.npz", system=_Unnamed())
    assert ref.x0 is None
    with pytest.raises(InvalidInputError, match=r"neither x0 nor x.*add x0 \(n_x,\) to the file"):
        initial_state(ref)
    with pytest.raises(InvalidInputError, match=r"no initial state x0 .*add x0 \(n_x,\) to its file"):
        Track.of(ref)


def test_a_float32_time_grid_is_uniform_to_its_precision(tmp_path):
    """`t` and `dt` stored as float32 (steps 0.0499992 .. 0.0500002 s) are read; a step off by
    more than float32's rounding is still refused."""
    t, x, y = _straight(T=400)
    t32 = t.astype(np.float32)
    assert np.ptp(np.diff(t32)) > 1e-7  # not uniform to float64 precision
    save_npz(tmp_path / "t32.npz", t=t32, y=y, x0=x[0])
    np.testing.assert_array_equal(load_reference(tmp_path / "t32.npz").t, t32.astype(np.float64))
    save_npz(tmp_path / "dt32.npz", dt=np.float32(0.05), y=y, x0=x[0])
    assert load_reference(tmp_path / "dt32.npz").y.shape == y.shape
    off = t32.copy()
    off[200:] += np.float32(1e-4)
    save_npz(tmp_path / "off.npz", t=off, y=y, x0=x[0])
    with pytest.raises(DataFileError, match="t is not uniform"):
        load_reference(tmp_path / "off.npz")


def test_minimal_file_dt_and_x0(tmp_path):
    _, x, y = _straight()
    save_npz(tmp_path / "r.npz", dt=np.float64(0.05), y=y, x0=x[0])
    ref = load_reference(tmp_path / "r.npz")
    np.testing.assert_array_equal(ref.t, np.arange(len(y)) * 0.05)
    np.testing.assert_array_equal(initial_state(ref), x[0])


def test_x_checked_against_the_outputs(tmp_path):
    t, x, y = _straight()
    save_npz(tmp_path / "ok.npz", t=t, y=y, x=x)
    np.testing.assert_array_equal(load_reference(tmp_path / "ok.npz").x0, x[0])
    y_bad = y.copy()
    y_bad[7, 6] += 0.1
    save_npz(tmp_path / "bad.npz", t=t, y=y_bad, x=x)
    with pytest.raises(DataFileError, match=r"y is not the output h\(x\) of x \(first at sample 7\)"):
        load_reference(tmp_path / "bad.npz")


@pytest.mark.parametrize("arrays, message", [
    (lambda t, y: {"t": t, "y": y[:, :6]}, "y has 6 columns, system 'tractor_trailer' has 8 outputs"),
    (lambda t, y: {"t": t * np.linspace(1, 1.5, len(t)), "y": y}, "t is not uniform"),
    (lambda t, y: {"t": t, "y": np.where(np.arange(len(t))[:, None] == 4, np.nan, y)}, r"\['y'\] contain NaN"),
    (lambda t, y: {"y": y}, r"missing t \(or dt\)"),
    (lambda t, y: {"t": t}, "missing y"),
    (lambda t, y: {"t": t, "y": y, "x0": np.zeros(5)}, r"x0 has shape \(5,\)"),
    (lambda t, y: {"t": t, "y": y, "dt_plan": np.float64(0.5)}, "part of the planner's metadata"),
])
def test_bad_minimal_files_name_the_array(tmp_path, arrays, message):
    t, _, y = _straight()
    save_npz(tmp_path / "r.npz", **arrays(t, y))
    with pytest.raises(DataFileError, match=message):
        load_reference(tmp_path / "r.npz")


def test_widths_follow_the_system(tmp_path):
    t = np.arange(10) * 0.05
    y = np.stack([np.sin(t), np.cos(t)], axis=1)
    save_npz(tmp_path / "p.npz", t=t, y=y)
    assert load_reference(tmp_path / "p.npz", system=Pendulum()).y.shape == (10, 2)
    with pytest.raises(DataFileError, match="2 columns, system 'tractor_trailer' has 8"):
        load_reference(tmp_path / "p.npz", system=TractorTrailer())


@pytest.mark.slow
def test_track_runs_on_a_minimal_reference(tmp_path, capsys):
    t, x, y = _straight(T=12)
    save_npz(tmp_path / "r.npz", t=t, y=y, x0=x[0])
    assert main(["track", "--reference", str(tmp_path / "r.npz"), "--controller", "lmpc", "--horizon", "5",
                 "--out", str(tmp_path / "track.json"), "--quiet"]) == 0
    assert (tmp_path / "track.json").is_file()
    save_npz(tmp_path / "no_x0.npz", t=t, y=y)
    assert main(["track", "--reference", str(tmp_path / "no_x0.npz"), "--controller", "lmpc", "--horizon", "5",
                 "--out", str(tmp_path / "t2.json"), "--quiet"]) == 0
    assert [json.loads((tmp_path / name).read_text())["e_x0y0"] for name in ("t2.json", "track.json")] == [
        json.loads((tmp_path / "track.json").read_text())["e_x0y0"]] * 2
