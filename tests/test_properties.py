"""Properties, checked on examples drawn by hypothesis against independent references:

- the lifting acts on each sample alone (permuting a batch permutes its lifts) and is
  2 pi-periodic in an angle up to the angle itself;
- EDMD does not depend on the order of the samples nor on the chunk size (numpy least squares);
  `identify` does not depend on its chunk size either;
- the condensed QP equals the stacked (numpy) form in cost and constraint rows;
- K-BMPC on the shipped model returns finite inputs within the limits from any state inside
  the constraint set, and with soft output constraints solves every QP from states beyond it;
- a failure in the middle of writing leaves no partial file and keeps the previous one;
- the public entry points (`generate_dataset`, `identify`, `KBM.predict`, `run_closed_loop`,
  `load_reference`, `load_model`) give a result or a `KbjaxError` for arbitrary arguments.

Example counts are small and deadlines off: the shapes are fixed, so each property compiles
once and the file runs in a few tens of seconds.
"""

import contextlib
import dataclasses
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CONDENSE_M as M
from helpers import CONDENSE_N_P as N_P
from helpers import (
    X0,
    bilinear_step,
    condense_jit,
    lifted_pairs,
    lstsq_reference,
    planner_like_reference,
    random_bilinear,
    random_problem,
    row_offsets,
    sensitivities_jit,
    stacked_cost_and_rows,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import kbjax.checkpoint
import kbjax.io
from kbjax import KbjaxError
from kbjax.checkpoint import load_model, save_model
from kbjax.cli import main
from kbjax.closed_loop import run_closed_loop
from kbjax.dataset import generate_dataset
from kbjax.edmd import fit_bilinear
from kbjax.identify import identify
from kbjax.lifting import Observable, build_lifting
from kbjax.mpc import MPCConfig, OutOfDomainWarning, kbmpc, lmpc
from kbjax.planning import load_reference, save_reference
from kbjax.systems import Pendulum, TractorTrailer

SHIPPED = Path(__file__).parent.parent / "checkpoints" / "tractor_trailer_rho2"
FEW = settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
CONTROL = settings(max_examples=5, deadline=None, suppress_health_check=[HealthCheck.too_slow])
seeds = st.integers(0, 2**31 - 1)


# --- lifting and EDMD ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def pendulum_lifting():
    return build_lifting(Pendulum(), rho=2, n_samples=200)


@FEW
@given(seed=seeds)
def test_lifting_permutes_with_its_samples(pendulum_lifting, seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-3, 3, size=(2, 16))
    perm = rng.permutation(16)
    lift = jax.jit(pendulum_lifting.lift)
    np.testing.assert_array_equal(np.asarray(lift(x[:, perm])), np.asarray(lift(x))[:, perm])


@FEW
@given(seed=seeds, turns=st.integers(-3, 3))
def test_pendulum_lifting_is_periodic_in_the_angle(pendulum_lifting, seed, turns):
    """`z(theta + 2 pi k) - z(theta)` is 2 pi k on the observables that are theta itself and 0
    on every other (each is a function of sin, cos and omega)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-3, 3, size=(2, 16))
    shift = np.array([[2 * np.pi * turns], [0.0]])
    lift = jax.jit(pendulum_lifting.lift)
    diff = np.asarray(lift(x + shift)) - np.asarray(lift(x))
    is_theta = np.array([o == Observable(0, ()) for o in pendulum_lifting.observables])  # the output theta
    np.testing.assert_allclose(diff[is_theta], 2 * np.pi * turns, rtol=1e-12)
    np.testing.assert_allclose(diff[~is_theta], 0.0, atol=1e-9 * (1 + abs(turns)))


@FEW
@given(seed=seeds, chunk=st.integers(1, 120))
def test_edmd_ignores_sample_order_and_chunk_size(seed, chunk):
    rng = np.random.default_rng(seed)
    A, B, H = random_bilinear(rng, n=4, m=2)
    z = rng.normal(size=(120, 4))
    u = rng.uniform(-1, 1, (120, 2))
    z_next = bilinear_step(A, B, H, z, u) + 0.05 * np.sin(2 * z)
    perm = rng.permutation(120)
    fit = fit_bilinear(z[perm], u[perm], z_next[perm], chunk=chunk)
    for got, want in zip((fit.A, fit.B, fit.H), lstsq_reference(z, u, z_next)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * np.max(np.abs(want)))


@pytest.fixture(scope="module")
def pendulum_data():
    return generate_dataset(Pendulum(), 9, 4, 0.05, seed=3)


@settings(max_examples=3, deadline=None)
@given(chunk=st.integers(1, 9))
def test_identify_ignores_the_chunk_size(pendulum_data, chunk):
    model, _ = identify(pendulum_data, rho=1, chunk=chunk)
    fit = fit_bilinear(*lifted_pairs(model.lifting, pendulum_data.x, pendulum_data.u))
    for name in ("A", "B", "H"):
        want = getattr(fit, name)
        np.testing.assert_allclose(getattr(model, name), want, rtol=0, atol=1e-9 * np.max(np.abs(want)))


# --- condensing ---------------------------------------------------------------------------------

@FEW
@given(seed=seeds, du_seed=seeds, linear_output=st.booleans())
def test_condensed_qp_equals_the_stacked_form(seed, du_seed, linear_output):
    args = random_problem(seed % 1000, linear_output)
    lin, cons = args[0], args[-1]
    qp, J0 = condense_jit(lin, sensitivities_jit(lin), *args[1:])
    du = np.random.default_rng(du_seed).normal(size=(N_P, M))
    cost, rows = stacked_cost_and_rows(*args, du)
    np.testing.assert_allclose(float(qp.objective(jnp.asarray(du.reshape(-1))) + J0), cost, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(qp.A) @ du.reshape(-1) + row_offsets(qp, cons), rows,
                               rtol=1e-10, atol=1e-10)


# --- controller outputs --------------------------------------------------------------------------

HORIZON = 5


@pytest.fixture(scope="module")
def shipped_controllers():
    if not (SHIPPED / "kbjax.json").is_file():
        pytest.skip("the shipped checkpoint is not in this checkout")
    from kbjax.checkpoint import load_model

    model, _ = load_model(SHIPPED)
    return {soft: kbmpc(model, MPCConfig(horizon=HORIZON, soft_output_weight=soft), domain=None)
            for soft in (None, 1e3)}


def tractor_state(draw, scale):
    """A state with position, heading, jack-knife angle, tan phi and v drawn in `scale` times
    the constraint set (`scale = 1`: inside it)."""
    t = TractorTrailer()
    unit = st.floats(-1.0, 1.0)
    x0, y0 = draw(st.floats(-50, 50)), draw(st.floats(-50, 50))
    th0 = draw(st.floats(-np.pi, np.pi))
    jk, tan_phi, v = (scale * b * draw(unit) for b in (t.jackknife_max, np.tan(t.phi_max), t.v_max))
    return np.array([x0, y0, th0, th0 - jk, tan_phi, v])


@st.composite
def problems(draw, scale):
    """A state and a reference window: the state's output moved by a random offset per stage."""
    x = tractor_state(draw, scale)
    y = np.asarray(TractorTrailer().output(jnp.asarray(x)))
    seed = draw(seeds)
    offsets = np.random.default_rng(seed).normal(size=(HORIZON, 8)) * [1, 1, 0.3, 0.3, 0.2, 0.5, 1, 1]
    return x, y + np.cumsum(0.2 * offsets, axis=0)


@CONTROL
@given(problem=problems(scale=1.0))
def test_kbmpc_inputs_are_finite_and_within_the_limits(shipped_controllers, problem):
    x, y_ref = problem
    ctrl = shipped_controllers[None]
    u_min, u_max = ctrl.system.input_bounds
    state = ctrl.init(x)
    for _ in range(2):  # a cold and a warm-started step
        u, state, info = ctrl.step(state, x, y_ref)
        assert np.all(np.isfinite(u)) and np.all(u >= u_min) and np.all(u <= u_max)
        assert np.isfinite(info.cost)


@CONTROL
@given(problem=problems(scale=1.3))
def test_soft_kbmpc_solves_every_qp_from_beyond_the_constraints(shipped_controllers, problem):
    x, y_ref = problem
    ctrl = shipped_controllers[1e3]
    u_min, u_max = ctrl.system.input_bounds
    u, _, info = ctrl.step(ctrl.init(x), x, y_ref)
    assert info.qp_failures == 0 and info.slack >= 0.0
    assert np.all(np.isfinite(u)) and np.all(u >= u_min) and np.all(u <= u_max)


# --- atomic writes -------------------------------------------------------------------------------

def failing_after(n_bytes):
    """A stand-in for `np.savez` that writes `n_bytes` of the archive and then fails."""
    def savez(fh, **arrays):
        fh.write(b"PK\x03\x04" + b"\0" * n_bytes)
        raise OSError(28, "No space left on device")

    return savez


@contextlib.contextmanager
def patched(obj, name, value):
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


@settings(max_examples=6, deadline=None)
@given(n_bytes=st.integers(0, 4096), old=st.booleans())
def test_cli_never_leaves_a_partial_file(n_bytes, old):
    """`kbjax generate` failing half-way through writing: exit 1, no temporary file left, and
    the previous output (if any) unchanged."""
    with tempfile.TemporaryDirectory() as d, patched(kbjax.io.np, "savez", failing_after(n_bytes)):
        out = Path(d) / "data.npz"
        if old:
            out.write_bytes(b"previous")
        assert main(["generate", "--n", "6", "--steps", "4", "--out", str(out)]) == 1
        assert sorted(os.listdir(d)) == (["data.npz"] if old else [])
        if old:
            assert out.read_bytes() == b"previous"


@settings(max_examples=4, deadline=None)
@given(stage=st.sampled_from(["arrays", "meta", "rename"]))
def test_checkpoint_write_failures_leave_the_old_checkpoint(stage):
    """`save_model` failing while writing the arrays, the metadata or at the final rename
    leaves the old checkpoint as it was and no temporary directory."""
    from kbjax.checkpoint import load_model, save_model

    model = load_model(SHIPPED)[0] if (SHIPPED / "kbjax.json").is_file() else None
    if model is None:
        pytest.skip("the shipped checkpoint is not in this checkout")

    def fail(*args, **kwargs):
        raise OSError(28, "No space left on device")

    replace = os.replace

    def fail_into_place(src, dst):  # moving the old checkpoint aside works, the new one fails
        if str(src).endswith(".tmp"):
            fail()
        replace(src, dst)

    target = {"arrays": (kbjax.checkpoint.ocp.StandardCheckpointer, "save", fail),
              "meta": (kbjax.checkpoint.Path, "write_text", fail),
              "rename": (kbjax.checkpoint.os, "replace", fail_into_place)}[stage]
    with tempfile.TemporaryDirectory() as d:
        path = Path(shutil.copytree(SHIPPED, Path(d) / "ckpt"))
        old = (path / "kbjax.json").read_text()
        with patched(*target), pytest.raises(OSError, match="[Nn]o space"):
            save_model(path, model)
        assert sorted(os.listdir(d)) == ["ckpt"] and (path / "kbjax.json").read_text() == old



# --- the public entry points refuse bad input with a KbjaxError -----------------------------------
# Each property feeds one entry point arbitrary arguments (shapes, dtypes, NaN/inf, huge and
# wrong-typed values): the outcome is a result or a `KbjaxError`, never another exception (pytest
# turns warnings into errors, so a stray RuntimeWarning fails too; the out-of-domain warning is
# the one expected). Arguments that pass the checks keep the fixed shapes, so nothing
# recompiles per example.

ENTRY = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                         HealthCheck.function_scoped_fixture])
DTYPES = (np.float64, np.float32, np.int64, np.bool_, np.complex128, np.dtype("<U3"), np.uint8)


def any_array(shape):
    """Arrays mostly of `shape` (any dtype of `DTYPES`, any float including NaN, inf and huge
    values), sometimes of another small shape; or a non-array value."""
    values = hnp.arrays(st.sampled_from(DTYPES), st.one_of(st.just(shape), st.just(shape), hnp.array_shapes(
        min_dims=0, max_dims=len(shape) + 1, min_side=0, max_side=4)))
    real = hnp.arrays(np.float64, shape, elements=st.floats(width=64))
    return st.one_of(real, real, values, st.sampled_from([None, "x", [1.0, [2.0]], {"a": 1}]))


def scalars(max_int=2**70):
    """Any scalar-like value; integers up to `max_int` (sizes stay small: a billion trajectories
    is the memory check's case, not this property's)."""
    return st.one_of(st.floats(), st.integers(-3, max_int), st.booleans(), st.none(), st.text(max_size=3),
                     st.complex_numbers(max_magnitude=1.0), st.just(np.array([0.05, 0.05])))


@contextlib.contextmanager
def result_or_kbjax_error():
    """The block may raise a `KbjaxError` (or give the `OutOfDomainWarning`); nothing else."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OutOfDomainWarning)
        try:
            yield
        except KbjaxError:
            pass


@pytest.fixture(scope="module")
def pendulum_kbm(pendulum_data):
    return identify(pendulum_data, rho=1)[0]


@pytest.mark.slow  # about 10 s: an eager predict compiles its scan on every call
@ENTRY
@given(x0=any_array((2,)), us=any_array((3, 1)))
def test_kbm_predict_gives_a_prediction_or_a_kbjax_error(pendulum_kbm, x0, us):
    with result_or_kbjax_error():
        y = pendulum_kbm.predict(x0, us)
        assert y.shape == (np.shape(us)[0] + 1, 2) and np.all(np.isfinite(np.asarray(y)))


@ENTRY
@given(field=st.sampled_from(["x", "u", "mass", "dt", "seed", "state_low", "system", "param_ranges"]),
       data=st.data(), rho=st.sampled_from([0, 0, 1, -1, 1.5, "1", None, True]))
def test_identify_gives_a_model_or_a_kbjax_error(pendulum_data, field, data, rho):
    shapes = {"x": pendulum_data.x.shape, "u": pendulum_data.u.shape, "mass": (9,), "state_low": (2,)}
    if field in shapes:
        value = data.draw(any_array(shapes[field]))
    elif field == "param_ranges":
        value = {"mass": data.draw(any_array((2,))), "damping": (0.1, 0.1)}
    else:
        value = data.draw(scalars() if field != "system" else st.one_of(st.text(max_size=8), scalars()))
    with result_or_kbjax_error():
        if field == "mass":
            changed = dataclasses.replace(pendulum_data, params={**pendulum_data.params, "mass": value})
        else:
            changed = dataclasses.replace(pendulum_data, **{field: value})
        model, _ = identify(changed, rho=rho)
        assert np.all(np.isfinite(np.asarray(model.A)))


@ENTRY
@given(n=st.one_of(st.sampled_from([1, 2]), scalars(3)), steps=st.one_of(st.just(2), scalars(3)),
       dt=st.one_of(st.just(0.05), scalars()), seed=st.one_of(st.just(0), scalars()),
       ranges=st.one_of(st.none(), st.dictionaries(st.sampled_from(["mass", "damping", "mu"]),
                                                   any_array((2,)), max_size=2)))
def test_generate_dataset_gives_a_data_set_or_a_kbjax_error(n, steps, dt, seed, ranges):
    with result_or_kbjax_error():
        data = generate_dataset(Pendulum(), n, steps, dt, seed, param_ranges=ranges)
        assert np.all(np.isfinite(data.x))


@pytest.fixture(scope="module")
def pendulum_loop():
    return lmpc(Pendulum(), 0.05, MPCConfig(horizon=2, Q=np.ones(2), R=np.ones(1)))


@pytest.mark.slow  # about 7 s
@ENTRY
@given(y_ref=any_array((3, 2)), x0=any_array((2,)), dt=st.one_of(st.just(0.05), scalars()),
       steps=st.one_of(st.none(), st.just(1), scalars(3)))
def test_run_closed_loop_gives_a_run_or_a_kbjax_error(pendulum_loop, y_ref, x0, dt, steps):
    with result_or_kbjax_error():
        result = run_closed_loop(pendulum_loop, Pendulum(), y_ref, x0, dt=dt, steps=steps)
        assert result.u.shape[1] == 1


@pytest.fixture(scope="module")
def reference_arrays(tractor):
    with tempfile.TemporaryDirectory() as d:
        save_reference(Path(d) / "ref.npz", planner_like_reference(tractor, X0, 2))
        with np.load(Path(d) / "ref.npz") as f:
            return {k: f[k] for k in f.files}


@ENTRY
@given(key=st.sampled_from(["t", "x", "y", "u", "dt", "walls", "scenario", "x_plan", "defect_max"]), data=st.data())
def test_load_reference_gives_a_reference_or_a_kbjax_error(reference_arrays, key, data):
    value = data.draw(hnp.arrays(st.sampled_from(DTYPES), st.one_of(
        st.just(reference_arrays[key].shape), hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=3))))
    with tempfile.TemporaryDirectory() as d, result_or_kbjax_error():
        kbjax.io.save_npz(Path(d) / "ref.npz", **{**reference_arrays, key: value})
        load_reference(Path(d) / "ref.npz")


json_values = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-3, 3), st.floats(), st.text(max_size=4)),
                           lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=3), inner,
                                                                                      max_size=3), max_leaves=6)


@pytest.fixture(scope="module")
def pendulum_checkpoint(pendulum_kbm, tmp_path_factory):
    return save_model(tmp_path_factory.mktemp("ckpt") / "ckpt", pendulum_kbm)


@ENTRY
@given(key=st.sampled_from(["format_version", "system", "system_constants", "rho", "n_raw", "N", "observables",
                            "dt", "sha256", None]), value=json_values)
def test_load_model_gives_a_model_or_a_kbjax_error(pendulum_checkpoint, key, value):
    """Integers stay small: a `rho` of a million would make any reader enumerate its observables."""
    meta = json.loads((pendulum_checkpoint / "kbjax.json").read_text())
    with tempfile.TemporaryDirectory() as d, result_or_kbjax_error():
        ckpt = Path(d) / "ckpt"
        shutil.copytree(pendulum_checkpoint, ckpt)
        (ckpt / "kbjax.json").write_text(json.dumps(value if key is None else {**meta, key: value}))
        load_model(ckpt)
