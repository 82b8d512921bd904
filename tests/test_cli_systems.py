"""`--system package.module:Class` on `kbjax generate` and `kbjax identify`: a user's class,
unregistered, from a module in the working directory; what cannot be imported is one usage
error (exit 2)."""

import textwrap

import pytest

from kbjax.cli import main

MODULE = textwrap.dedent('''
    from typing import ClassVar

    from kbjax.systems import Pendulum


    class LongPendulum(Pendulum):
        length: float = 2.5
        name: ClassVar[str] = "long_pendulum"


    NOT_A_SYSTEM = 3
''')


@pytest.fixture
def user_module(tmp_path, monkeypatch):
    (tmp_path / "my_systems.py").write_text(MODULE)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


@pytest.mark.slow
def test_user_class_generates_and_identifies(user_module, capsys):
    data, model = user_module / "d.npz", user_module / "m"
    assert main(["generate", "--system", "my_systems:LongPendulum", "--n", "20", "--steps", "5", "--out", str(data),
                 "--quiet"]) == 0
    assert main(["identify", "--data", str(data), "--system", "my_systems:LongPendulum", "--order", "1",
                 "--out", str(model), "--quiet"]) == 0
    from kbjax.checkpoint import load_model

    kbm, meta = load_model(model)
    assert type(kbm.lifting.system).__name__ == "LongPendulum" and kbm.lifting.system.length == 2.5
    assert meta["nominal_system"]["class"] == "my_systems:LongPendulum"


@pytest.mark.parametrize("spec, message", [
    ("no_such_package.dynamics:Gone", "cannot import it (ModuleNotFoundError"),
    ("my_systems:Missing", "cannot import it (AttributeError"),
    ("my_systems:NOT_A_SYSTEM", "is not a kbjax ControlAffineSystem class"),
])
def test_bad_system_is_one_usage_error(user_module, capsys, spec, message):
    out = user_module / "d.npz"
    assert main(["generate", "--system", spec, "--n", "2", "--steps", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists()


def test_system_not_a_name_nor_a_class_path_is_refused_by_the_parser(user_module, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["generate", "--system", "not a class path", "--n", "2", "--steps", "2", "--out", "d.npz"])
    assert exit_info.value.code == 2
    assert "or a class of your own as package.module:Class, got 'not a class path'" in capsys.readouterr().err


# --- `--system` on the closed-loop commands: the cart-pole and a user's class ----------------------
USER_PLANT = textwrap.dedent('''
    from typing import ClassVar

    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    from kbjax.systems import ControlAffineSystem


    class OscillatorParams(eqx.Module):
        stiffness: float = 1.0


    class Oscillator(ControlAffineSystem):
        """q' = v, v' = -k q + F, measured as y = [q, v, q + v]: three outputs of two states."""

        name: ClassVar[str] = "user_oscillator"
        state_names: ClassVar[tuple[str, ...]] = ("q", "v")
        input_names: ClassVar[tuple[str, ...]] = ("F",)
        output_names: ClassVar[tuple[str, ...]] = ("q", "v", "q+v")
        param_names: ClassVar[tuple[str, ...]] = ("stiffness",)

        def drift(self, x, params):
            return jnp.stack([x[1], -params.stiffness * x[0]])

        def input_matrix(self, x, params):
            return np.array([[0.0], [1.0]])

        def output(self, x):
            return jnp.stack([x[0], x[1], x[0] + x[1]])

        def make_params(self, stiffness=1.0):
            return OscillatorParams(stiffness=stiffness)

        def training_param_ranges(self):
            return {"stiffness": (1.05, 1.15)}

        @property
        def input_bounds(self):
            return np.array([-4.0]), np.array([4.0])

        def state_box(self):
            return np.array([-1.5, -1.5]), np.array([1.5, 1.5])
''')
DT, SAMPLES, STEPS = 0.05, 11, 3
# Timings differ from run to run; every other metric is compared with the Python API's.
TIMINGS = ("solve_ms_median", "solve_ms_p95", "solve_ms_max")


def _transfer_reference(path, system, position):
    """A minimal reference file (`y`, `dt`, `x0`): the output `position` moves 0 -> 0.2 along a
    quintic over the `SAMPLES` samples, its rate with it when the outputs are the state
    `[p, ..., pdot, ...]` (the cart-pole), every other output 0 but those the system derives."""
    import jax.numpy as jnp
    import numpy as np

    tau = np.linspace(0.0, 1.0, SAMPLES)
    x = np.zeros((SAMPLES, system.n_x))
    x[:, position] = 0.2 * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)
    rate = system.n_x // 2 + position
    x[:, rate] = 0.2 * (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / (DT * (SAMPLES - 1))
    np.savez(path, y=np.asarray(system.output(jnp.asarray(x.T))).T, dt=DT, x0=x[0])
    return path


@pytest.fixture(scope="module")
def shell_runs(tmp_path_factory):
    """A directory with the cart-pole's reference and tiny KBM checkpoint, the user's module
    `my_plant.py` (outside the package) and its reference."""
    import numpy as np

    from kbjax.checkpoint import save_model
    from kbjax.dataset import generate_dataset
    from kbjax.identify import identify
    from kbjax.systems import CartPole

    root = tmp_path_factory.mktemp("every_system")
    (root / "my_plant.py").write_text(USER_PLANT)
    cart_pole = CartPole()
    _transfer_reference(root / "cart_pole_ref.npz", cart_pole, 0)
    kbm, _ = identify(generate_dataset(cart_pole, 100, 8, DT, seed=0), 1)
    save_model(root / "cart_pole_kbm", kbm)
    import sys

    sys.path.insert(0, str(root))
    try:
        from my_plant import Oscillator

        _transfer_reference(root / "user_ref.npz", Oscillator(), 0)
    finally:
        sys.path.remove(str(root))
    assert np.load(root / "user_ref.npz")["y"].shape == (SAMPLES, 3)
    return root


def _shell(cwd, *argv):
    """`(status, stdout, stderr)` of `python -m kbjax argv` run in `cwd`, as a user would."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "kbjax", *map(str, argv)], cwd=cwd, capture_output=True,
                          text=True, timeout=600)
    return done.returncode, done.stdout, done.stderr


def _api_system(root, spec):
    from kbjax.cli._systems import resolve_system

    sys_path = __import__("sys").path
    sys_path.insert(0, str(root))
    try:
        return resolve_system(spec)
    finally:
        sys_path.remove(str(root))


@pytest.mark.parametrize("spec", ["cart_pole", "my_plant:Oscillator"])
def test_plan_without_a_planner_names_the_minimal_reference(shell_runs, capsys, monkeypatch, spec):
    monkeypatch.chdir(shell_runs)
    monkeypatch.syspath_prepend(str(shell_runs))
    out = shell_runs / "planned.npz"
    assert main(["plan", "--system", spec, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "no planner for system" in err and "y (T, n_y)" in err and "t (T,) or the scalar dt" in err
    assert "optionally x0" in err and "load_reference" in err
    assert not out.exists()


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::kbjax.mpc.domain.OutOfDomainWarning")
@pytest.mark.parametrize("spec, controller, tuning", [
    (None, "kbmpc", {"horizon": 5, "Q": [10, 10, 1, 2]}), ("cart_pole", "lmpc", None),
    ("my_plant:Oscillator", "lmpc", None)])
def test_track_any_system_from_the_shell_prints_the_apis_metrics(shell_runs, spec, controller, tuning):
    """`kbjax track` on a minimal reference (cart-pole K-BMPC with the system its checkpoint records
    and a `--config` (the tiny KBM's 20-step predictions leave the track, so 5 steps), cart-pole
    LMPC, a user's class LMPC, both with the defaults): its JSON metrics and its line's digits are
    those of `run_closed_loop` with the same controller, plant and tuning."""
    import json

    from kbjax.checkpoint import load_model
    from kbjax.closed_loop import draw_params, run_closed_loop
    from kbjax.mpc import MPCConfig, kbmpc, lmpc
    from kbjax.planning import load_reference

    reference = "user_ref.npz" if spec == "my_plant:Oscillator" else "cart_pole_ref.npz"
    argv = ["track", "--reference", reference, "--controller", controller, "--steps", STEPS, "--seed", 3,
            "--out", "track.json", "--quiet"]
    argv += ["--model", "cart_pole_kbm"] if controller == "kbmpc" else ["--system", spec]
    if tuning is not None:
        (shell_runs / "tuning.json").write_text(json.dumps(tuning))
        argv += ["--config", "tuning.json"]
    status, line, stderr = _shell(shell_runs, *argv)
    assert status == 0, stderr
    printed = json.loads((shell_runs / "track.json").read_text())
    kbm = load_model(shell_runs / "cart_pole_kbm")[0] if controller == "kbmpc" else None
    system = kbm.lifting.system if kbm is not None else _api_system(shell_runs, spec)
    ref = load_reference(shell_runs / reference, system=system)
    params, values = draw_params(system, 3)
    config = MPCConfig(**(tuning or {}))
    api = run_closed_loop(kbmpc(kbm, config) if kbm is not None else lmpc(system, DT, config), system, ref.y, ref.x0,
                          params, DT, steps=STEPS).metrics
    assert api["qp_failures"] == 0
    assert printed["plant"] == values and "e_x0y0" not in printed
    assert {k: printed[k] for k in api if k not in TIMINGS} == pytest.approx(
        {k: v for k, v in api.items() if k not in TIMINGS}, rel=1e-9, abs=1e-12)
    plant = " ".join(f"{name}={value:.4f}" for name, value in values.items())
    assert f"plant {plant}: e_max {api['e_max']:.4g}, mean cost {api['mean_cost']:.4g}," in line, line
    assert f"{api['qp_failures']} QP failures" in line


@pytest.mark.slow
@pytest.mark.parametrize("spec, reference",
                         [("cart_pole", "cart_pole_ref.npz"), ("my_plant:Oscillator", "user_ref.npz")])
def test_montecarlo_any_system_from_the_shell_prints_the_apis_summary(shell_runs, spec, reference):
    """`kbjax montecarlo --system` (LMPC, OSQP, 2 episodes of 3 steps): its summary is that of
    `montecarlo.run` with the sequential engine, the system's parameter ranges and `--output-tol`."""
    import json

    from kbjax.montecarlo import Randomization, Sequential, Track, run
    from kbjax.mpc import OSQPBackend, lmpc
    from kbjax.planning import load_reference
    from kbjax.studies.montecarlo_study import summarize

    out = shell_runs / f"mc_{spec.replace(':', '_')}"
    status, line, stderr = _shell(shell_runs, "montecarlo", "--system", spec, "--reference", reference,
                                  "--controller", "lmpc", "--backend", "osqp", "--episodes", 2, "--steps", STEPS,
                                  "--output-tol", 0.05, "--no-plots", "--out", out, "--quiet")
    assert status == 0, stderr
    printed = json.loads((out / "summary.json").read_text())
    system = _api_system(shell_runs, spec)
    ref = load_reference(shell_runs / reference, system=system)
    mc = run(lmpc(system, DT, qp_backend=OSQPBackend), Track.of(ref, STEPS, output_tol=0.05), 2, 0, Randomization(),
             Sequential())
    api = summarize(mc)
    assert printed["output_tol"] == 0.05 and "position_tol" not in printed
    assert printed["success_rate"] == api["success_rate"] and printed["qp_failures"] == api["qp_failures"]
    untimed = [k for k in api["metrics"] if k not in TIMINGS]
    assert "mean_e_output" in untimed and "final_e_output" in untimed and "e_x0y0" not in untimed
    assert {k: printed["metrics"][k] for k in untimed} == {k: pytest.approx(api["metrics"][k], rel=1e-9, abs=1e-12)
                                                           for k in untimed}
    m = api["metrics"]
    assert (f"success {100 * api['success_rate']:.1f} %, mean_e_output {m['mean_e_output']['mean']:.4f} (p95 "
            f"{m['mean_e_output']['p95']:.4f}), final_e_output {m['final_e_output']['mean']:.4f}, "
            f"{api['qp_failures']} QP failures") in line, line
    saved = __import__("numpy").load(out / "episodes.npz")
    assert saved["y"].shape == (2, STEPS + 1, system.n_y) and list(saved[system.param_names[0]]) == list(
        mc.table.params[system.param_names[0]])


@pytest.mark.parametrize("tuning, status, message", [
    ({"Q": [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]}, 1,
     "--config tuning.json for system 'cart_pole': Q must be (4, 4) for this system (4 outputs), got (8, 8)"),
    ({"R": [[1.0, 0.0], [0.0, 1.0]]}, 1, "R must be (1, 1) for this system (1 inputs), got (2, 2)"),
    ({"Q": [1, 1, 1, 1], "weights": 3}, 1, "--config tuning.json: unknown key 'weights'; the keys are horizon, moves"),
    ({"horizon": "long"}, 1, "--config tuning.json: horizon must be an integer, got 'long'"),
    ({"Q": [1, 1, 1, "x"]}, 1, "Q must be a list of numbers (the diagonal) or a list of lists"),
    ({"soft_output_weight": -1.0}, 1, "soft_output_weight"),
    ([1, 2], 1, "expected a JSON object"),
])
def test_a_bad_config_is_one_error_line(shell_runs, capsys, monkeypatch, tuning, status, message):
    import json

    monkeypatch.chdir(shell_runs)
    (shell_runs / "tuning.json").write_text(json.dumps(tuning))
    out = shell_runs / "bad_config.json"
    code = main(["track", "--system", "cart_pole", "--reference", "cart_pole_ref.npz", "--controller", "lmpc",
                 "--config", "tuning.json", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == status and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert message in err, err
    assert not out.exists()


@pytest.mark.parametrize("command, options, message", [
    ("track", ["--controller", "lmpc", "--mu", "0.9"], "unknown parameters ['mu']; cart_pole has"),
    ("track", ["--controller", "lmpc", "--plot", "p.png"], "--plot draws the tractor-trailer's paths"),
    ("montecarlo", ["--controller", "lmpc", "--mu-range", "0.9", "1.0"],
     "--mu-range: system 'cart_pole' has no parameter mu (its parameters: pole_mass, pole_length)"),
    ("montecarlo", ["--controller", "lmpc", "--noise-std", "0.1", "0.1"],
     "--noise-std takes one value per state of 'cart_pole' (4: p theta pdot thetadot), got 2"),
    ("track", ["--controller", "kbmpc", "--model", "cart_pole_kbm", "--system", "tractor_trailer"],
     "is for system 'cart_pole', not 'tractor_trailer'"),
])
def test_options_of_another_system_are_one_error_line(shell_runs, capsys, monkeypatch, command, options, message):
    monkeypatch.chdir(shell_runs)
    out = shell_runs / "refused"
    system = [] if "--system" in options else ["--system", "cart_pole"]
    code = main([command, *system, "--reference", "cart_pole_ref.npz", *options, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code in (1, 2) and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert message in err, err
    assert not out.exists()


@pytest.mark.parametrize("command", ["track", "montecarlo", "robustness"])
def test_a_config_for_another_system_is_one_error_line(tmp_path, capsys, monkeypatch, command):
    """The tractor-trailer (the default system) given the cart-pole's weights."""
    import json

    import numpy as np

    monkeypatch.chdir(tmp_path)
    np.savez(tmp_path / "ref.npz", y=np.zeros((5, 8)), dt=0.05, x0=np.zeros(6))
    (tmp_path / "cart_pole.json").write_text(json.dumps({"Q": [10, 10, 1, 1], "R": [0.01]}))
    options = {"track": ["--controller", "lmpc"], "montecarlo": ["--controller", "lmpc"],
               "robustness": ["--controllers", "lmpc"]}[command]
    out = tmp_path / "refused"
    code = main([command, "--reference", "ref.npz", *options, "--config", "cart_pole.json", "--out", str(out),
                 "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert ("--config cart_pole.json for system 'tractor_trailer': Q must be (8, 8) for this system (8 outputs), "
            "got (4, 4)") in err, err
    assert not out.exists() or not any(out.iterdir())
