"""Tests of kbjax.resources: the memory estimates against the real sizes of small allocations, the
refusal of jobs that do not fit (with the available memory made small, never by allocating), the
caps on order, horizon and dt, and the strict JSON writer of kbjax.io."""

import importlib
import json
import math
import subprocess
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kbjax import resources
from kbjax.cli import main
from kbjax.errors import InvalidInputError, KbjaxError, ResourceError
from kbjax.io import NON_FINITE_KEY, strict_json, write_json
from kbjax.lifting import build_lifting, raw_observables
from kbjax.mpc import MPCConfig, lmpc
from kbjax.mpc.controllers import step_qp


@pytest.fixture
def small_memory(monkeypatch):
    """Make `available_memory` report `limit` bytes (set `small_memory.limit`; 1 kB by default)."""
    state = types.SimpleNamespace(limit=1000)
    monkeypatch.setattr(resources, "available_memory", lambda: state.limit)
    return state


def _strict_loads(text):
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


def _mem_available():
    with open("/proc/meminfo") as fh:
        return next(int(line.split()[1]) * 1024 for line in fh if line.startswith("MemAvailable:"))


def test_available_memory_is_at_most_memavailable_and_the_address_space_limit():
    # MemAvailable moves while other processes run: compare with the largest of a read before
    # and one after (the estimate read it in between).
    before = _mem_available()
    available = resources.available_memory()
    assert available is not None and available > 0
    assert available <= max(before, _mem_available())
    code = ("import resource; resource.setrlimit(resource.RLIMIT_AS, (3 * 10**9, resource.getrlimit("
            "resource.RLIMIT_AS)[1])); from kbjax.resources import available_memory; print(available_memory())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert 0 < int(out.stdout) < 3 * 10**9


def test_check_fits_refuses_with_the_estimate_and_the_available_memory(small_memory):
    resources.check_fits("a small job", 999)
    with pytest.raises(ResourceError, match=r"a big job needs about 2\.5 MB of memory, but only 1 kB is available"):
        resources.check_fits("a big job", 2.5e6)
    assert issubclass(ResourceError, KbjaxError) and issubclass(ResourceError, MemoryError)


def test_dataset_estimate_is_the_size_of_the_generated_arrays(small_dataset):
    d = small_dataset
    real = d.x.nbytes + d.u.nbytes + sum(p.nbytes for p in d.params.values())
    n, steps, n_x = d.x.shape[0], d.steps, d.x.shape[2]
    assert resources.dataset_bytes(n, steps, n_x, d.u.shape[2], len(d.params)) == real


def test_generate_dataset_refuses_a_data_set_larger_than_memory(tractor, small_memory):
    from kbjax.dataset import generate_dataset

    small_memory.limit = resources.dataset_bytes(10, 5, tractor.n_x, tractor.n_u, len(tractor.param_names)) - 1
    with pytest.raises(ResourceError, match=r"generate_dataset\(n=10, steps=5\) needs about .* available"):
        generate_dataset(tractor, 10, 5, 0.05)


def test_generate_dataset_bounds_dt(tractor):
    from kbjax.dataset import generate_dataset

    for dt in (1e-300, 11.0):
        with pytest.raises(InvalidInputError, match=r"dt must lie in \[1e-06, 10\] s"):
            generate_dataset(tractor, 2, 2, dt)


@pytest.mark.parametrize("rho", [0, 1, 2, 3])
def test_raw_lifting_size_counts_the_raw_observables(tractor, pendulum, rho):
    for system in (tractor, pendulum):
        count = resources.raw_lifting_size(system.n_x, system.n_y, system.n_u, rho)
        assert count == len(raw_observables(system, rho))
    assert resources.raw_lifting_size(6, 8, 2, 99) > 10**48  # counted, not listed


def test_lifted_dimension_is_bounded_by_the_raw_count(pendulum):
    for rho in (0, 1, 2):
        lifting = build_lifting(pendulum, rho, n_samples=200)
        assert lifting.n_raw == resources.raw_lifting_size(pendulum.n_x, pendulum.n_y, pendulum.n_u, rho)
        assert lifting.N <= lifting.n_raw
        # the pruning's values of every raw observable on the samples fit in the estimate
        assert resources.lifting_bytes(pendulum.n_x, pendulum.n_y, pendulum.n_u, rho, 200) >= 8 * 200 * lifting.n_raw


def test_build_lifting_caps_the_order_and_refuses_what_does_not_fit(tractor, small_memory):
    with pytest.raises(InvalidInputError, match=r"rho must be a non-negative integer at most 10"):
        build_lifting(tractor, 99)
    with pytest.raises(ResourceError, match=r"derivative lifting of order 2 \(554 raw observables on 2000 states\)"):
        build_lifting(tractor, 2)


def test_identify_refuses_an_edmd_that_does_not_fit(monkeypatch, small_dataset, small_memory):
    identify_module = importlib.import_module("kbjax.identify")  # `kbjax.identify` is the function

    huge = types.SimpleNamespace(N=10**6)
    monkeypatch.setattr(identify_module, "build_lifting", lambda *args, **kwargs: huge)
    with pytest.raises(ResourceError, match=r"identify's EDMD \(N = 1000000, chunks of 256 trajectories"):
        identify_module.identify(small_dataset, 2)


def test_condensed_qp_estimate_covers_the_arrays_of_a_step(tractor):
    """The estimate against the shapes `step_qp` returns (the packed QP, the sensitivities)."""
    horizon = 4
    controller = lmpc(tractor, config=MPCConfig(horizon=horizon))
    c, m = controller.problem.constraints, tractor.n_u
    N = tractor.n_x
    shapes = jax.eval_shape(step_qp, controller.problem, jnp.zeros(tractor.n_x), jnp.zeros((horizon, tractor.n_y)),
                            jnp.zeros((horizon + 1, N)), jnp.zeros((horizon, m)))
    real = sum(math.prod(a.shape) * a.dtype.itemsize for a in jax.tree.leaves(shapes))
    estimate = resources.condensed_qp_bytes(horizon, N, m, c.n_input_rows, c.n_output_rows)
    assert real <= estimate <= 20 * real


def test_controllers_cap_the_horizon_and_refuse_a_qp_that_does_not_fit(tractor, small_memory):
    with pytest.raises(InvalidInputError, match=r"horizon must be an integer in \[1, 1000\]"):
        MPCConfig(horizon=100_000)
    with pytest.raises(ResourceError, match=r"lmpc's condensed QP \(horizon 5, lifted dimension 6, 2 inputs\)"):
        lmpc(tractor, config=MPCConfig(horizon=5))


def test_montecarlo_refuses_a_study_that_does_not_fit(tractor, small_memory):
    from kbjax.montecarlo import Sequential, Track, run

    small_memory.limit = 10**9
    controller = lmpc(tractor, config=MPCConfig(horizon=3))
    small_memory.limit = resources.montecarlo_bytes(10, 5, tractor.n_x, tractor.n_y, tractor.n_u) - 1
    y_ref, x0 = np.zeros((41, tractor.n_y)), np.zeros(tractor.n_x)
    with pytest.raises(ResourceError, match=r"Monte Carlo study of 10 episodes x 5 steps needs about"):
        run(controller, Track(y_ref, x0, 0.05, steps=5), 10, engine=Sequential())


@pytest.mark.parametrize(("argv", "words"), [
    (["generate", "--n", str(10**12), "--out", "{tmp}/d.npz"], "generate_dataset(n=1000000000000, steps=40) needs"),
    (["generate", "--n", "10", "--dt", "1e-300", "--out", "{tmp}/d.npz"], "a positive sampling time in [1e-06, 10] s"),
    (["identify", "--data", "{tmp}/d.npz", "--order", "99", "--out", "{tmp}/ckpt"], "an integer order in [0, 10]"),
    (["openloop-study", "--model", "{tmp}/ckpt", "--orders", "0,99", "--out", "{tmp}/ev"],
     "orders must lie in [0, 10]"),
    (["track", "--reference", "{tmp}/r.npz", "--controller", "lmpc", "--horizon", "100000", "--out",
      "{tmp}/t.json"], "a horizon in [1, 1000] steps"),
    (["robustness", "--reference", "{tmp}/r.npz", "--horizon", "1001", "--out", "{tmp}/rob"],
     "a horizon in [1, 1000] steps"),
])
def test_cli_refuses_absurd_sizes_in_one_line(tmp_path, capsys, argv, words):
    argv = [a.format(tmp=tmp_path) for a in argv]
    try:
        status = main(argv)
    except SystemExit as exit_:
        status = exit_.code
    err = capsys.readouterr().err
    assert status != 0 and words in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_cli_help_states_the_caps(capsys):
    for command, words in (("identify", "at most 10"), ("track", "at most 1000"), ("generate", "[1e-06, 10]")):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        assert words in " ".join(capsys.readouterr().out.split())


def test_strict_json_writes_non_finite_values_as_null_and_says_where(tmp_path):
    obj = {"e": float("nan"), "m": {"cost": np.float64(np.inf), "ok": np.float32(0.5)}, "v": [1.0, -np.inf],
           "a": np.array([1, 2]), "flag": np.bool_(True), "x": 0.1}
    text = strict_json(obj)
    data = _strict_loads(text)
    assert data == {"e": None, "m": {"cost": None, "ok": 0.5}, "v": [1.0, None], "a": [1, 2], "flag": True,
                    "x": 0.1, NON_FINITE_KEY: ["e", "m.cost", "v[1]"]}
    assert NON_FINITE_KEY not in _strict_loads(strict_json({"x": 1.5}))
    assert strict_json({"x": 1.5, "y": [1, 2]}, indent=1) == json.dumps({"x": 1.5, "y": [1, 2]}, indent=1)
    write_json(tmp_path / "r.json", obj)
    assert _strict_loads((tmp_path / "r.json").read_text()) == data


def test_every_output_json_goes_through_the_strict_writer():
    """No module writes a JSON file or JSON on stdout with `json.dumps` of its own (the checkpoint's
    digest and its `kbjax.json`, read back by kbjax itself, excepted)."""
    from pathlib import Path

    import kbjax

    root = Path(kbjax.__file__).parent
    users = sorted(str(p.relative_to(root)) for p in root.rglob("*.py") if "json.dumps(" in p.read_text()
                   and p.name not in ("io.py", "checkpoint.py", "dataset.py"))
    assert users == []
