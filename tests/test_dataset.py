"""The identification data set: its distribution, determinism, file format and failure modes."""

import math
import zipfile

import numpy as np
import pytest
from helpers import SMALL_CHUNK, SMALL_DT, SMALL_N, SMALL_STEPS

import kbjax.io
from kbjax import DataFileError, InvalidInputError
from kbjax.dataset import Dataset, generate_dataset, load_dataset, save_dataset
from kbjax.systems import TractorTrailer


def generate_small(tractor, **change):
    args = dict(n=SMALL_N, steps=SMALL_STEPS, dt=SMALL_DT, seed=0, chunk=SMALL_CHUNK) | change
    return generate_dataset(tractor, **args)


def assert_same_data(a, b):
    for field in ("x", "u", "state_low", "state_high", "input_low", "input_high"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert a.params.keys() == b.params.keys()
    for name in a.params:
        np.testing.assert_array_equal(a.params[name], b.params[name], err_msg=name)
    assert (a.dt, a.seed, a.system) == (b.dt, b.seed, b.system)
    assert {k: tuple(v) for k, v in a.param_ranges.items()} == {
        k: tuple(v) for k, v in b.param_ranges.items()
    }


# --- distribution ----------------------------------------------------------------------------
def test_shapes_and_metadata(small_dataset, tractor):
    d = small_dataset
    assert d.x.shape == (SMALL_N, SMALL_STEPS + 1, 6) and d.u.shape == (SMALL_N, SMALL_STEPS, 2)
    assert d.x.dtype == d.u.dtype == np.float64
    assert (d.n_trajectories, d.steps, d.dt, d.seed, d.system) == (
        SMALL_N,
        SMALL_STEPS,
        SMALL_DT,
        0,
        "tractor_trailer",
    )
    assert set(d.params) == {"mu", "kappa"} and all(
        p.shape == (SMALL_N,) for p in d.params.values()
    )
    np.testing.assert_array_equal(d.state_low, tractor.state_box()[0])
    np.testing.assert_array_equal(d.input_high, [2.0, 2.0])


def test_initial_states_follow_table_I(small_dataset):
    x0 = small_dataset.x[:, 0]
    jk = x0[:, 2] - x0[:, 3]
    assert np.all(np.abs(jk) <= math.pi / 3) and np.max(np.abs(jk)) > 0.9 * math.pi / 3
    assert np.all(np.abs(x0[:, :2]) <= 10) and np.max(np.abs(x0[:, :2])) > 9
    assert np.all(np.abs(x0[:, 2]) <= math.pi) and np.max(np.abs(x0[:, 2])) > 0.9 * math.pi
    assert np.all(np.abs(x0[:, 4]) <= math.tan(0.6)) and np.max(np.abs(x0[:, 4])) > 0.9 * math.tan(
        0.6
    )
    assert np.all(np.abs(x0[:, 5]) <= 1) and np.max(np.abs(x0[:, 5])) > 0.9
    # Independent coordinates (a shared random stream would correlate them).
    corr = np.corrcoef(np.column_stack([x0[:, [0, 1, 2, 4, 5]], jk]).T)
    assert np.max(np.abs(corr - np.eye(6))) < 0.25


def test_parameters_and_inputs_follow_table_I(small_dataset):
    mu, kappa, u = small_dataset.params["mu"], small_dataset.params["kappa"], small_dataset.u
    assert np.all((mu >= 0.97) & (mu <= 0.99)) and mu.min() < 0.972 and mu.max() > 0.988
    np.testing.assert_array_equal(kappa, 0.94)
    assert np.all(np.abs(u) <= 2.0) and np.max(np.abs(u)) > 1.99
    # Inputs are drawn afresh every step, not held over the trajectory.
    assert np.all(np.std(u, axis=1) > 0.3)
    assert small_dataset.param_ranges == {"mu": (0.97, 0.99), "kappa": (0.94, 0.94)}


def test_trajectories_are_the_rk4_solution_of_their_inputs(small_dataset, numpy_reference):
    rhs_np, rk4_np = numpy_reference
    d = small_dataset
    mu, kappa = d.params["mu"][:, None], d.params["kappa"][:, None]
    want = rk4_np(lambda x, u: rhs_np(x, u, mu[..., 0], kappa[..., 0]), d.x[:, 0], d.u, d.dt)
    np.testing.assert_allclose(d.x, want, rtol=0, atol=1e-12)


# --- determinism ---------------------------------------------------------------------------------
def test_same_seed_gives_the_same_data(small_dataset, tractor):
    assert_same_data(generate_small(tractor), small_dataset)


def test_another_seed_gives_other_data(small_dataset, tractor):
    other = generate_small(tractor, seed=1)
    assert other.seed == 1
    assert not np.any(np.all(other.x[:, 0] == small_dataset.x[:, 0], axis=1))
    assert not np.any(np.all(other.u == small_dataset.u, axis=(1, 2)))
    assert not np.any(other.params["mu"] == small_dataset.params["mu"])


def test_chunk_size_does_not_change_the_data(small_dataset, tractor):
    one_chunk = generate_small(tractor, chunk=SMALL_N)
    np.testing.assert_array_equal(one_chunk.x[:, 0], small_dataset.x[:, 0])
    np.testing.assert_array_equal(one_chunk.u, small_dataset.u)
    np.testing.assert_array_equal(one_chunk.params["mu"], small_dataset.params["mu"])
    # The simulation may round differently at another batch width, never more than that.
    np.testing.assert_allclose(one_chunk.x, small_dataset.x, rtol=0, atol=1e-13)


def test_a_smaller_set_is_a_prefix_of_a_larger_one(small_dataset, tractor):
    # Trajectory i depends only on (seed, i). One chunk of the session set's size: no compile.
    head = generate_small(tractor, n=SMALL_CHUNK)
    np.testing.assert_array_equal(head.u, small_dataset.u[:SMALL_CHUNK])
    np.testing.assert_array_equal(head.x, small_dataset.x[:SMALL_CHUNK])


def test_param_ranges_override(tractor):
    d = generate_dataset(tractor, 4, 2, 0.1, param_ranges={"mu": (1.2, 1.2), "kappa": (0.5, 0.6)})
    np.testing.assert_array_equal(d.params["mu"], 1.2)
    assert np.all((d.params["kappa"] >= 0.5) & (d.params["kappa"] <= 0.6))


def test_second_system(pendulum, tmp_path):
    d = generate_dataset(pendulum, 6, 5, 0.02, seed=3)
    assert d.x.shape == (6, 6, 2) and d.u.shape == (6, 5, 1) and d.system == "pendulum"
    assert np.all((d.params["mass"] >= 0.9) & (d.params["mass"] <= 1.1))
    save_dataset(tmp_path / "p.npz", d)
    assert_same_data(load_dataset(tmp_path / "p.npz"), d)


# --- bad arguments -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "change, match",
    [
        (dict(n=0), r"n must be a positive integer, got 0"),
        (dict(n=2.5), r"n must be a positive integer"),
        (dict(n=True), r"n must be a positive integer"),
        (dict(steps=0), r"steps must be a positive integer"),
        (dict(dt=-1.0), r"dt must be a positive finite number, got -1.0"),
        (dict(dt=float("nan")), r"dt must be a positive"),
        (dict(chunk=0), r"chunk must be a positive integer"),
        (dict(seed=-1), r"seed must be a non-negative integer, got -1"),
        (dict(seed=1.5), r"seed must be a non-negative integer"),
        (dict(param_ranges={"mu": (0.97, 0.99)}), r"param_ranges must give a range for each of"),
        (
            dict(param_ranges={"mu": (0.99, 0.97), "kappa": (1, 1)}),
            r"param_ranges\['mu'\] must have low <= high",
        ),
        (
            dict(param_ranges={"mu": (0.0, 1.0), "kappa": (1, 1)}),
            r"mu must lie in \(0.0, 2.0\], got 0.0",
        ),
        (dict(param_ranges={"mu": (1.0, 1.0), "kappa": (1, 2.5)}), r"kappa must lie in"),
    ],
)
def test_bad_arguments_raise_value_error_naming_them(tractor, change, match):
    args = dict(n=3, steps=2, dt=0.05, seed=0) | change
    with pytest.raises(ValueError, match=match):
        generate_dataset(tractor, **args)


# --- the file format ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def saved(small_dataset, tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "train.npz"
    save_dataset(path, small_dataset)
    return path


def test_save_load_round_trip(saved, small_dataset):
    assert_same_data(load_dataset(saved), small_dataset)
    assert load_dataset(str(saved)).n_trajectories == SMALL_N
    with np.load(saved, allow_pickle=False) as f:  # a plain .npz, readable without kbjax
        assert {"x", "u", "mu", "kappa", "dt", "seed", "system", "meta"} <= set(f.files)
        assert "U[0.97, 0.99]" in str(f["meta"])


def test_save_leaves_only_the_file(saved):
    assert sorted(p.name for p in saved.parent.iterdir()) == ["train.npz"]


def test_save_to_a_missing_directory_fails_cleanly(small_dataset, tmp_path):
    with pytest.raises(ValueError, match="output directory .* does not exist"):
        save_dataset(tmp_path / "missing" / "d.npz", small_dataset)
    with pytest.raises(ValueError, match="is a directory"):
        save_dataset(tmp_path, small_dataset)
    assert list(tmp_path.iterdir()) == []


def test_failed_write_leaves_no_file(small_dataset, tmp_path, monkeypatch):
    def half_written(fh, **arrays):
        fh.write(b"PK\x03\x04 partial")
        raise OSError("disk full")

    monkeypatch.setattr(kbjax.io.np, "savez", half_written)
    with pytest.raises(OSError, match="disk full"):
        save_dataset(tmp_path / "d.npz", small_dataset)
    assert list(tmp_path.iterdir()) == []


def rewrite(saved, path, drop=(), **replace):
    """Copy the saved data set to `path` without the arrays `drop` and with `replace`."""
    with np.load(saved, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files if k not in drop}
    np.savez(path, **(arrays | replace))
    return path


@pytest.mark.parametrize(
    "missing", ["x", "u", "mu", "kappa", "dt", "system", "meta", "state_low", "input_high"]
)
def test_load_rejects_a_missing_array(saved, tmp_path, missing):
    with pytest.raises(DataFileError, match=f"'{missing}'|{missing!r}|missing"):
        load_dataset(rewrite(saved, tmp_path / "bad.npz", drop=[missing]))


@pytest.mark.parametrize(
    "replace, match",
    [
        (dict(u=np.zeros((SMALL_N, SMALL_STEPS + 1, 2))), r"do not fit"),
        (dict(x=np.zeros((SMALL_N, SMALL_STEPS + 1, 5))), r"do not fit"),
        (dict(mu=np.ones(SMALL_N - 1)), r"parameter array 'mu'"),
        (dict(x=np.full((SMALL_N, SMALL_STEPS + 1, 6), np.nan)), r"NaN"),
        (dict(system=np.array("car")), r"car"),
        (dict(meta=np.array("{not json")), r"meta"),
    ],
)
def test_load_rejects_inconsistent_contents(saved, tmp_path, replace, match):
    with pytest.raises(DataFileError, match=match):
        load_dataset(rewrite(saved, tmp_path / "bad.npz", **replace))


def test_load_rejects_truncated_and_foreign_files(saved, tmp_path):
    raw = saved.read_bytes()
    (tmp_path / "truncated.npz").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "text.npz").write_text("x,y\n1,2\n")
    (tmp_path / "empty.npz").write_bytes(b"")
    with zipfile.ZipFile(tmp_path / "zip.npz", "w") as z:
        z.writestr("x.npy", b"not an array")
    np.save(tmp_path / "array.npy", np.zeros(3))
    for name in ("truncated.npz", "text.npz", "empty.npz", "zip.npz", "array.npy"):
        with pytest.raises(DataFileError, match="data file"):
            load_dataset(tmp_path / name)
    with pytest.raises(DataFileError, match="does not exist"):
        load_dataset(tmp_path / "nothing.npz")


# --- measured data -----------------------------------------------------------------------------
def test_from_arrays_refuses_a_nan_naming_trajectory_and_step(small_dataset):
    x, u = small_dataset.x[:4].copy(), small_dataset.u[:4].copy()
    x[2, 3, 1] = np.nan
    with pytest.raises(InvalidInputError, match="x contains 1 NaN/inf .* trajectory 2, step 3, component 1"):
        Dataset.from_arrays(x, u, 0.05)
    mask = np.ones(x.shape[:2], bool)
    mask[2, 3:] = False  # the NaN lies outside the measured states: ignored
    d = Dataset.from_arrays(x, u, 0.05, mask=mask)
    assert d.n_pairs == 4 * u.shape[1] - (u.shape[1] - 2) and np.all(np.isfinite(d.x))
    us = [u[0], u[1].copy()]
    us[1][1, 0] = np.inf
    with pytest.raises(InvalidInputError, match="u contains 1 NaN/inf .* trajectory 1, step 1, component 0"):
        Dataset.from_arrays([x[0], x[1]], us, 0.05)


@pytest.mark.parametrize("args, match", [
    (lambda x, u: ([x[0]], [u[0], u[1]]), "same number of episodes"),
    (lambda x, u: ([x[0]], [u[0][:-1]]), r"episode 0: x \(.*\) and u \(.*\) do not fit"),
    (lambda x, u: (x, u[:, :-1]), "do not fit"),
    (lambda x, u: (x, u, np.ones(3, bool)), "mask must be a bool array of shape"),
    (lambda x, u: (x, u, np.zeros(x.shape[:2], bool)), "no measured state"),
])
def test_from_arrays_refuses_arrays_that_do_not_fit(small_dataset, args, match):
    x, u, *mask = args(small_dataset.x[:3], small_dataset.u[:3])
    with pytest.raises(InvalidInputError, match=match):
        Dataset.from_arrays(x, u, 0.05, mask=mask[0] if mask else None)


def test_measured_data_round_trip_through_npz(small_dataset, tmp_path):
    lengths = [5, 2, small_dataset.steps]
    d = Dataset.from_arrays([small_dataset.x[i, : s + 1] for i, s in enumerate(lengths)],
                            [small_dataset.u[i, :s] for i, s in enumerate(lengths)], 0.05, system="tractor_trailer")
    assert d.n_pairs == sum(lengths) and d.own_system() == TractorTrailer()
    save_dataset(tmp_path / "m.npz", d)
    back = load_dataset(tmp_path / "m.npz")
    assert_same_data(back, d)
    np.testing.assert_array_equal(back.valid, d.valid)
    with pytest.raises(DataFileError, match=r"missing arrays \['dt'\]"):
        load_dataset(rewrite(tmp_path / "m.npz", tmp_path / "bad.npz", drop=["dt"]))
