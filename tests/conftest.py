"""Shared fixtures: the systems, a numpy reference of eq. (1), and one small data set per session.

The numpy reference is written from the paper's equations with `np.sin`/`np.tan`, independently
of `kbjax.systems` and `kbjax.fastmath`, so tests that compare against it check both.
"""

import atexit
import os
import shutil
import tempfile

import jax
import pytest
from helpers import SMALL_CHUNK, SMALL_DT, SMALL_N, SMALL_STEPS, rk4_np, tractor_rhs_np

import kbjax  # noqa: F401  (turns on float64)
from kbjax.dataset import generate_dataset
from kbjax.systems import Pendulum, TractorTrailer


def pytest_configure(config):
    """One XLA compilation cache for the session, shared with the CLI and the notebook kernels
    the tests start: most of the suite's time is compiling, and many tests compile the same
    programs (the lifting, the controllers) in separate jit wrappers or processes. It starts
    empty, so a test never depends on an earlier run. The pytest-xdist workers (`-n 2` in
    pyproject.toml) inherit the controller's environment, so they share its cache."""
    path = os.environ.get("KBJAX_TEST_SESSION_CACHE")
    if path is None:  # the controller, or a run without workers
        path = tempfile.mkdtemp(prefix="kbjax-test-xla-")
        atexit.register(shutil.rmtree, path, ignore_errors=True)
        os.environ["KBJAX_TEST_SESSION_CACHE"] = path
    os.environ["KBJAX_CACHE_DIR"] = path  # the CLI, in-process and in subprocesses
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path  # other subprocesses (notebook kernels)
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.5"
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    # No progress lines in the commands' stderr, which tests read (tests/test_progress.py sets its own).
    os.environ.setdefault("KBJAX_PROGRESS_INTERVAL", "1e9")


@pytest.fixture(scope="session", autouse=True)
def _float64():
    assert jax.config.jax_enable_x64, "importing kbjax must turn on float64"


@pytest.fixture(scope="session")
def tractor():
    return TractorTrailer()


@pytest.fixture(scope="session")
def pendulum():
    return Pendulum()


@pytest.fixture(scope="session")
def numpy_reference():
    """`(tractor_rhs_np, rk4_np)`: the independent numpy model and integrator."""
    return tractor_rhs_np, rk4_np


@pytest.fixture(scope="session")
def small_dataset(tractor):
    """A 256-trajectory, 40-step tractor-trailer data set (seed 0, two chunks)."""
    return generate_dataset(tractor, SMALL_N, SMALL_STEPS, SMALL_DT, seed=0, chunk=SMALL_CHUNK)


@pytest.fixture(scope="session")
def tractor_kbm(small_dataset):
    """`(model, report)`: the rho = 2 KBM identified from `small_dataset`, built once (~30 s)."""
    from kbjax.identify import identify

    return identify(small_dataset, rho=2)


@pytest.fixture(scope="session")
def tractor_test_set(tractor):
    """Held-out trajectories of the true plant (seed 1; mu ~ U[0.97, 0.99], kappa = 0.94), with
    the shapes of `small_dataset` so nothing recompiles."""
    return generate_dataset(tractor, SMALL_N, SMALL_STEPS, SMALL_DT, seed=1, chunk=SMALL_CHUNK)


@pytest.fixture(scope="session")
def kbm_rollout():
    """`f(model, x0: (M, n_x), us: (M, S, m)) -> zs: (M, S+1, N)`, the lifted trajectories
    `rollout(lift(x0), us)` (a KBM's outputs are `zs[..., :n_y]`); one jitted function for the
    session, so tests that share a lifting compile it once."""
    import equinox as eqx

    @eqx.filter_jit
    def f(model, x0, us):
        return jax.vmap(lambda x, u: model.rollout(model.lift(x), u))(x0, us)

    return f


@pytest.fixture(scope="session")
def tractor_family(tractor, small_dataset):
    """A parametric KBM family over a rho = 1 lifting: `build_family(lifting, 0.05, n=300)`, as
    `kbjax track --family-n 300` builds it (the same shapes, so the CLI tests reuse its compilation)."""
    from kbjax.lifting import build_lifting
    from kbjax.parametric import build_family

    return build_family(build_lifting(tractor, 1, samples=small_dataset.x[:, 0]), SMALL_DT, n=300)[0]
