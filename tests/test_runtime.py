"""`kbjax.runtime`: the compilation cache is on for the library (not only the CLI), its opt-out,
and the same results with and without it. Each case is a fresh process, as a Jupyter kernel is."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

SHOW_CONFIG = """
import sys
if sys.argv[1] == "jax-first":
    import jax
import kbjax, jax, json
print(json.dumps({"dir": jax.config.jax_compilation_cache_dir}))
"""


def fresh_env(**set_vars: str) -> dict[str, str]:
    """This process's environment without any compilation-cache setting, plus `set_vars`."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("JAX_COMPILATION_CACHE", "JAX_PERSISTENT_CACHE", "KBJAX_CACHE", "XDG_CACHE"))}
    return {**env, "PYTHONPATH": str(ROOT), **set_vars}


def show_config(env: dict[str, str], order: str = "kbjax-first") -> dict:
    out = subprocess.run([sys.executable, "-c", SHOW_CONFIG, order], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.splitlines()[-1])


@pytest.mark.parametrize("order", ["kbjax-first", "jax-first"])
def test_importing_kbjax_turns_the_cache_on_in_its_folder(tmp_path, order):
    folder = tmp_path / "cache"
    config = show_config(fresh_env(KBJAX_CACHE_DIR=str(folder)), order)
    assert config["dir"] == str(folder)
    assert folder.is_dir()


def test_the_default_folder_is_under_the_users_cache_home(tmp_path):
    config = show_config(fresh_env(XDG_CACHE_HOME=str(tmp_path)))
    assert config["dir"] == str(tmp_path / "kbjax" / "xla")


def test_an_empty_cache_dir_turns_the_cache_off(tmp_path):
    config = show_config(fresh_env(KBJAX_CACHE_DIR="", XDG_CACHE_HOME=str(tmp_path)))
    assert config["dir"] is None
    assert not (tmp_path / "kbjax").exists()


def test_a_cache_the_user_gave_jax_is_left_alone(tmp_path):
    theirs = tmp_path / "theirs"
    config = show_config(fresh_env(JAX_COMPILATION_CACHE_DIR=str(theirs), XDG_CACHE_HOME=str(tmp_path)))
    assert config["dir"] == str(theirs)
    assert not (tmp_path / "kbjax").exists()


def test_a_folder_that_cannot_be_made_leaves_the_cache_off(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    config = show_config(fresh_env(KBJAX_CACHE_DIR=str(blocker / "xla")))
    assert config["dir"] is None


CLOSED_LOOP = """
import sys
import numpy as np
import kbjax
from kbjax.checkpoint import load_model
from kbjax.closed_loop import run_closed_loop
from kbjax.mpc import kbmpc
from kbjax.simulate import simulate
from kbjax.systems import TractorTrailer
system = TractorTrailer()
kbm, _ = load_model(kbjax.shipped_model_path())
x0 = np.zeros(system.n_x)
x_ref = np.asarray(simulate(system, x0[None], np.tile([0.05, 0.2], (1, 40, 1)), system.make_params(), 0.05))[0]
y_ref = np.asarray(system.output(x_ref.T)).T
r = run_closed_loop(kbmpc(kbm), system, y_ref, x0, params=system.make_params(mu=0.98, kappa=0.94), dt=0.05)
np.savez(sys.argv[1], x=r.x, u=r.u)
"""


@pytest.mark.slow
def test_closed_loops_are_bit_identical_with_and_without_the_cache(tmp_path):
    """A cold cache (compiled and written), a warm one (loaded) and none give the same closed loop."""
    cache = tmp_path / "cache"
    runs = {}
    for name, setting in [("cold", str(cache)), ("warm", str(cache)), ("off", "")]:
        out = tmp_path / f"{name}.npz"
        done = subprocess.run([sys.executable, "-c", CLOSED_LOOP, str(out)], timeout=600,
                              env=fresh_env(KBJAX_CACHE_DIR=setting, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0"),
                              capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        runs[name] = np.load(out)
        if name == "cold":
            assert any(cache.iterdir()), "nothing was written to the cache"
    for name in ("warm", "off"):
        np.testing.assert_array_equal(runs[name]["x"], runs["cold"]["x"])
        np.testing.assert_array_equal(runs[name]["u"], runs["cold"]["u"])


def _masks() -> dict[int, set[int]]:
    return {int(t): os.sched_getaffinity(int(t)) for t in os.listdir("/proc/self/task")}


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux and two cores")
def test_on_one_core_confines_every_thread_and_gives_the_cores_back():
    import threading

    from kbjax.runtime import idlest_core, on_one_core

    cores = os.sched_getaffinity(0)
    assert idlest_core(cores, sample_s=0.01) in cores
    stop = threading.Event()
    before_thread = threading.Thread(target=stop.wait)
    before_thread.start()
    before = _masks()
    inside = []
    try:
        with on_one_core() as core:
            assert core in cores
            assert set(map(frozenset, _masks().values())) == {frozenset({core})}
            inside_thread = threading.Thread(target=stop.wait)  # started confined: it inherits the core
            inside_thread.start()
            inside.append(inside_thread.native_id)
        after = _masks()
    finally:
        stop.set()
    for tid, mask in before.items():
        if tid in after:
            assert after[tid] == mask
    assert after[inside[0]] == cores
