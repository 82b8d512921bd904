"""The package as a user meets it: start-up without jax, `--version`, the shipped model found
from any directory, float64 however kbjax and jax are imported, and versions in the outputs."""

import importlib
import json
import os
import subprocess
import sys
import tomllib
import types
from pathlib import Path

import pytest

import kbjax
from kbjax.cli import main

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("jax", "jaxlib", "numpy", "equinox", "optax", "orbax", "scipy", "matplotlib", "osqp", "daqp", "tqdm")


def _python(code, cwd=None):
    """Run `code` in a fresh interpreter that imports this checkout's kbjax; returns its stdout."""
    done = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, check=False,
                          env={**_environ_without_x64(), "PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stderr
    return done.stdout


def _environ_without_x64():
    """This environment less `JAX_ENABLE_X64`, which importing kbjax here may have set."""
    return {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}


def test_help_of_every_command_imports_no_numerical_library():
    code = f"""
import contextlib, io, sys
from kbjax.cli import COMMANDS, build_parser
names = [m.__name__.rsplit(".", 1)[1].replace("_", "-") for m in COMMANDS]
for argv in (["--help"], ["--version"], *([name, "--help"] for name in names)):
    with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):
        build_parser().parse_args(argv)
print(sorted({{m.split(".")[0] for m in sys.modules}} & set({HEAVY!r})))
"""
    assert _python(code).strip() == "[]"


def test_version(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out == f"kbjax {kbjax.__version__}\n"
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert pyproject["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "kbjax.__version__"}


def test_float64_when_kbjax_is_imported_before_jax():
    """kbjax first: float64 through JAX_ENABLE_X64 (jax first is conftest.py's order, and its
    `_float64` fixture checks that case)."""
    assert _python("import kbjax.simulate; import jax; print(jax.numpy.zeros(1).dtype)").strip() == "float64"


def test_float64_is_set_once_and_can_be_turned_off():
    """What `help(kbjax)` says: with jax imported first, kbjax sets the flag at once (the
    environment untouched); `jax.config.update("jax_enable_x64", False)` after `import kbjax`
    turns it off, and importing more of kbjax does not turn it on again."""
    code = """
import os, jax, kbjax
print(jax.numpy.zeros(1).dtype, os.environ.get("JAX_ENABLE_X64"))
jax.config.update("jax_enable_x64", False)
import kbjax.identify, kbjax.mpc
print(jax.numpy.zeros(1).dtype)
"""
    assert _python(code).split() == ["float64", "None", "float32"]


@pytest.mark.parametrize("imports", ["import jax, kbjax", "import kbjax.mpc, jax", "import kbjax, jax, kbjax.mpc"])
def test_cpu_programs_run_inline_unless_the_user_chose(imports):
    """What `help(kbjax)` says: importing kbjax after jax, or kbjax.mpc, turns off jax's
    asynchronous CPU dispatch; `KBJAX_ASYNC_DISPATCH=1` keeps it."""
    code = f"{imports}; print(jax.config.read('jax_cpu_enable_async_dispatch'))"
    env = {k: v for k, v in os.environ.items() if k != "KBJAX_ASYNC_DISPATCH"}
    for chosen, expected in ((None, "False"), ("1", "True")):
        run_env = {**env, "PYTHONPATH": str(ROOT), **({} if chosen is None else {"KBJAX_ASYNC_DISPATCH": chosen})}
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False, env=run_env)
        assert done.returncode == 0, done.stderr
        assert done.stdout.strip() == expected, (chosen, done.stdout)


ENTRY_POINTS = {"simulate": "kbjax.simulate", "generate_dataset": "kbjax.dataset", "identify": "kbjax.identify",
                "KBM": "kbjax.models", "plan": "kbjax.planning", "kbmpc": "kbjax.mpc",
                "run_closed_loop": "kbjax.closed_loop"}


def test_main_entry_points_are_top_level_names():
    for name, module in ENTRY_POINTS.items():
        assert getattr(kbjax, name) is getattr(importlib.import_module(module), name), name
    assert kbjax.montecarlo is importlib.import_module("kbjax.montecarlo")
    assert {*ENTRY_POINTS, "montecarlo"} <= set(kbjax.__all__) <= set(dir(kbjax))
    # the submodules first, in a fresh process: `kbjax.identify` is still the function
    code = "import kbjax.identify, kbjax.simulate, kbjax; print(kbjax.identify.__name__, kbjax.simulate.__name__)"
    assert _python(code).split() == ["identify", "simulate"]


def test_simulate_stays_the_function_after_its_module_is_imported():
    import kbjax.closed_loop  # noqa: F401  (imports the submodule kbjax.simulate)

    assert not isinstance(kbjax.simulate, types.ModuleType)
    assert kbjax.simulate is sys.modules["kbjax.simulate"].simulate
    with pytest.raises(AttributeError, match="no attribute 'nonesuch'"):
        kbjax.nonesuch  # noqa: B018


def test_shipped_model_from_another_directory(tmp_path, monkeypatch):
    from kbjax.checkpoint import load_model
    from kbjax.studies.reproduce import DEFAULT_MODEL

    path = kbjax.shipped_model_path()
    assert path == ROOT / "checkpoints" / kbjax.SHIPPED_MODEL == DEFAULT_MODEL
    monkeypatch.chdir(tmp_path)
    model, _ = load_model(kbjax.shipped_model_path())
    assert model.lifting.rho == 2
    defaults = {cmd: build(cmd).get_default("model") for cmd in ("tracking-study", "robustness")}
    assert defaults == {"tracking-study": str(path), "robustness": str(path)}


def build(command):
    """The subparser of `command`."""
    from kbjax.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return sub.choices[command]


def test_shipped_model_is_package_data_of_the_wheel(tmp_path):
    """setup.py's build step (what a wheel holds) puts every file of the top-level checkpoints/
    in kbjax/checkpoints/, and the PEP 561 marker kbjax/py.typed; .ci/run checks the wheel end
    to end (`kbjax reproduce --quick`)."""
    done = subprocess.run([sys.executable, "setup.py", "-q", "build_py", "-d", str(tmp_path)], cwd=ROOT,
                          capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    source = ROOT / "checkpoints"
    files = [p.relative_to(source) for p in source.rglob("*") if p.is_file()]
    assert Path(kbjax.SHIPPED_MODEL, "kbjax.json") in files
    for name in files:
        assert (tmp_path / "kbjax" / "checkpoints" / name).read_bytes() == (source / name).read_bytes(), name
    assert (tmp_path / "kbjax" / "py.typed").is_file()


def test_lower_bounds_are_the_versions_ci_installs():
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    bounds = dict(d.split(">=") for d in pyproject["project"]["dependencies"])
    lines = (ROOT / ".ci" / "lower-bounds.txt").read_text().splitlines()
    pins = dict(line.split("==") for line in lines if line and not line.startswith("#"))
    assert bounds == pins


def test_parser_names_match_the_library():
    from kbjax.cli import _names
    from kbjax.planning import SCENARIOS
    from kbjax.studies.robustness import CONDITIONS, CONTROLLERS
    from kbjax.systems import SYSTEMS

    assert _names.SYSTEM_NAMES == tuple(sorted(SYSTEMS))
    assert _names.SCENARIO_NAMES == tuple(sorted(SCENARIOS))
    assert _names.CONDITION_NAMES == tuple(CONDITIONS)
    assert _names.ROBUSTNESS_CONTROLLERS == tuple(CONTROLLERS)


def test_written_json_records_the_versions(tmp_path, capsys, pendulum):
    import jax
    import numpy as np

    from kbjax.dataset import generate_dataset, save_dataset

    save_dataset(tmp_path / "d.npz", generate_dataset(pendulum, 2, 2, 0.05))
    assert main(["identify", "--data", str(tmp_path / "d.npz"), "--order", "0", "--ridge", "1e-8",
                 "--out", str(tmp_path / "m"), "--json"]) == 0
    versions = json.loads(capsys.readouterr().out)["versions"]
    assert json.loads((tmp_path / "m" / "kbjax.json").read_text())["info"]["versions"] == versions
    assert set(versions) == {"kbjax", "jax", "jaxlib", "numpy", "osqp", "python", "platform", "device"}
    assert versions["kbjax"] == kbjax.__version__ and versions["jax"] == jax.__version__
    assert versions["numpy"] == np.__version__ and versions["device"].startswith(jax.default_backend())
