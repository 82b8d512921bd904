"""Closed-loop tracking: metrics against hand-computed values, exact tracking with the true
model, K-BMPC on a planner-like reference with the identified model, and `kbjax track`."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CHECKPOINT, X0, planner_like_reference, smooth_inputs

from kbjax.cli import main
from kbjax.closed_loop import (
    AbstractActuator,
    LoopOptions,
    StepStats,
    draw_params,
    reference_window,
    run_closed_loop,
    tracking_metrics,
)
from kbjax.io import save_npz
from kbjax.models import KBM
from kbjax.mpc import MPCConfig, kbmpc, lmpc
from kbjax.planning import save_reference
from kbjax.simulate import simulate
from kbjax.systems import LinearSystem


def test_metrics_by_hand(tractor):
    T = 5
    y_ref = np.zeros((T, 8))
    y = y_ref.copy()
    y[:, 0], y[:, 1] = 3.0, 4.0  # tractor 5 m off
    y[:, 6] = np.arange(T)  # trailer 0, 1, .., 4 m off
    y[:, 2] = 2 * np.pi + 0.1  # one turn and 0.1 rad: wraps to 0.1
    y[:, 3] = 2 * np.pi - 0.2  # jack-knife angle 0.3 rad: within its limit
    y[2, 5] = 1.5  # v 0.5 above v_max at one sample
    u = np.zeros((T - 1, 2))
    u[1, 0] = 2.5  # 0.5 above omega_max
    Q, R = np.diag([1.0, 0, 0, 0, 0, 0, 0, 0]), np.diag([1.0, 0.0])
    stats = StepStats(cost=np.arange(4.0), solve_ms=np.array([1.0, 2, 3, 10]), iterations=np.full(4, 3),
                      failures=np.array([0, 1, 0, 1]), inaccurate=np.zeros(4))
    m = tracking_metrics(tractor, y, y_ref, u, stats, Q=Q, R=R)
    assert m["e_x0y0"] == pytest.approx(5.0)
    assert m["e_x1y1"] == pytest.approx(2.0)
    assert m["e_th0"] == pytest.approx(0.1)
    assert m["e_th1"] == pytest.approx(0.2)
    assert m["mean_cost"] == pytest.approx(1.5)
    assert m["mean_stage_cost"] == pytest.approx(9.0 + 2.5**2 / 4)  # x0 error 3 each step, one omega
    assert m["solve_ms_median"] == pytest.approx(2.5)
    assert m["solve_ms_max"] == 10.0
    assert m["qp_failures"] == 2 and m["steps"] == 4
    assert m["max_constraint_violation"] == pytest.approx(0.5)
    assert m["max_input_violation"] == pytest.approx(0.5)


def test_reference_window_pads_with_the_last_sample():
    y_ref = np.arange(10.0)[:, None] * np.ones((1, 3))
    np.testing.assert_array_equal(reference_window(y_ref, 0, 4)[:, 0], [1, 2, 3, 4])
    np.testing.assert_array_equal(reference_window(y_ref, 7, 4)[:, 0], [8, 9, 9, 9])


def test_draw_params(tractor):
    p, values = draw_params(tractor, seed=3, kappa=0.9)
    assert values["kappa"] == 0.9 and 0.97 <= values["mu"] <= 0.99
    assert draw_params(tractor, seed=3)[1]["mu"] == values["mu"]
    assert draw_params(tractor, seed=4)[1]["mu"] != values["mu"]
    _, given = draw_params(tractor, mu=0.98, kappa=0.94)
    assert given == {"mu": 0.98, "kappa": 0.94}
    with pytest.raises(ValueError, match="unknown parameters"):
        draw_params(tractor, slip=1.0)
    with pytest.raises(ValueError, match="mu"):
        draw_params(tractor, mu=-1.0)


def test_lmpc_with_the_true_model_tracks_a_feasible_reference(tractor):
    """Prediction model = plant (mu = 0.98, kappa = 0.94) and a reference that is a plant
    trajectory at 0.05 s; with a negligible input weight the tracking error vanishes."""
    params, _ = draw_params(tractor, mu=0.98, kappa=0.94)
    steps = 60  # the reference runs one horizon further, so no window is padded
    xs = simulate(tractor, X0[None], smooth_inputs(steps + 20, 0.05)[None], params, 0.05)[0]
    y_ref = np.asarray(jax.vmap(tractor.output)(xs))
    config = MPCConfig(R=[1e-6, 1e-6], iter_max=5, tol=1e-8)
    settings = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 20000}
    ctrl = lmpc(tractor, config=config, params=params, osqp_settings=settings)
    r = run_closed_loop(ctrl, tractor, y_ref, X0, params, steps=steps)
    assert r.metrics["steps"] == steps and r.metrics["qp_failures"] == 0
    assert r.metrics["e_max"] < 2e-4 and r.metrics["max_input_violation"] == 0.0
    # the nominal model on the same plant does not: the slip is what it misses
    r_nominal = run_closed_loop(lmpc(tractor, config=config, osqp_settings=settings), tractor, y_ref, X0,
                                params, steps=steps)
    assert r_nominal.metrics["e_max"] > 10 * r.metrics["e_max"]


def linear_kbm(u_max=1.0):
    """`(system, model, x0, xs, us)`: the KBM of a linear plant with the RK4 discretization
    (lifting = identity, H = 0), and a plant trajectory under the inputs `us`."""
    Ac = np.array([[0.0, 1.0], [-1.0, -0.2]])
    Bc = np.array([[0.0], [1.0]])
    system = LinearSystem(Ac, Bc, u_max=u_max)
    dt, Ad = 0.05, Ac * 0.05
    A = np.eye(2) + Ad + Ad @ Ad / 2 + Ad @ Ad @ Ad / 6 + Ad @ Ad @ Ad @ Ad / 24
    B = (np.eye(2) + Ad / 2 + Ad @ Ad / 6 + Ad @ Ad @ Ad / 24) @ Bc * dt
    from helpers import IdentityLifting

    model = KBM(jnp.asarray(A), jnp.asarray(B), jnp.zeros((1, 2, 2)), IdentityLifting(system), dt)
    us = 0.5 * np.sin(0.3 * np.arange(75))[:, None]
    x0 = np.array([0.5, 0.0])
    xs = simulate(system, x0[None], us[None], dt=dt)[0]
    return system, model, x0, np.asarray(xs), us


LINEAR_CONFIG = MPCConfig(horizon=15, Q=[1.0, 1.0], R=[1e-8], Q_N=[1.0, 1.0], tol=1e-9)


def test_kbm_of_a_linear_system_tracks_exactly():
    system, model, x0, xs, us = linear_kbm()
    ctrl = kbmpc(model, LINEAR_CONFIG, osqp_settings={"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 20000})
    r = run_closed_loop(ctrl, system, xs, x0, dt=model.dt, steps=60)
    assert r.metrics["e_max"] < 1e-6 and r.metrics["qp_failures"] == 0
    np.testing.assert_allclose(r.u[:, 0], us[:60, 0], atol=1e-3)


class _TwoStepDelay(AbstractActuator):
    """The plant applies the command of two samples ago (zero before)."""

    def init(self):
        return jnp.zeros((2, 1))

    def apply(self, memory, u):
        return memory[0], jnp.concatenate([memory[1:], u[None]])


def test_options_put_noise_and_an_actuator_between_controller_and_plant():
    """`LoopOptions`: the plant applies the actuator's output (`u_plant`, the command delayed by
    two samples) and the states are the plant's under it; the controller sees the noisy state
    (its commands differ from the noiseless run's); a callable `progress` counts the steps."""
    system, model, x0, xs, _ = linear_kbm()
    ctrl = kbmpc(model, LINEAR_CONFIG)
    steps, counted = 10, []
    noise = 0.05 * np.random.default_rng(0).standard_normal((steps, 2))
    options = LoopOptions(progress=counted.append, noise=noise, actuator=_TwoStepDelay())
    r = run_closed_loop(ctrl, system, xs, x0, dt=model.dt, steps=steps, options=options)
    assert counted == [1] * steps
    np.testing.assert_array_equal(r.u_plant[:2], 0.0)
    np.testing.assert_array_equal(r.u_plant[2:], r.u[:-2])
    np.testing.assert_allclose(r.x, simulate(system, x0[None], r.u_plant[None], dt=model.dt)[0], atol=1e-12)
    plain = run_closed_loop(ctrl, system, xs, x0, dt=model.dt, steps=steps, options=LoopOptions(warmup=False))
    np.testing.assert_array_equal(plain.u_plant, plain.u)
    assert np.abs(plain.u[0] - r.u[0]).max() > 1e-6
    with pytest.raises(ValueError, match="noise"):
        run_closed_loop(ctrl, system, xs, x0, dt=model.dt, steps=steps, options=LoopOptions(noise=noise[:3]))


def test_float32_kbmpc_keeps_the_float64_input_limits():
    """`precision="float32"`: an input limit that float32 rounds upwards (float32(1e-3) > 1e-3)
    still holds on the plant (the input is clipped again in float64); the reference needs far
    more, so the input saturates."""
    system, model, x0, xs, _ = linear_kbm(u_max=1e-3)
    ctrl = kbmpc(model, LINEAR_CONFIG, precision="float32")
    r = run_closed_loop(ctrl, system, xs, x0, dt=model.dt, steps=10)
    assert float(np.float32(1e-3)) > 1e-3
    assert r.u.dtype == np.float64 and np.max(np.abs(r.u)) == 1e-3 and r.metrics["qp_failures"] == 0


@pytest.fixture(scope="module")
def identified():
    if not (CHECKPOINT / "kbjax.json").is_file():
        pytest.skip("the default checkpoint is not in this checkout")
    from kbjax.checkpoint import load_model

    return load_model(CHECKPOINT)[0]


@pytest.mark.slow
def test_kbmpc_tracks_a_planner_like_reference(tractor, identified):
    """K-BMPC with the identified model on a 30 s planner-like reference (forward, then
    reversing), plant mu = 0.98, kappa = 0.94: no failure, limits kept, small errors."""
    ref = planner_like_reference(tractor, X0, 60)
    params, _ = draw_params(tractor, mu=0.98, kappa=0.94)
    r = run_closed_loop(kbmpc(identified), tractor, ref.y, ref.x0, params)
    m = r.metrics
    assert m["steps"] == 600 and m["qp_failures"] == 0
    assert m["max_input_violation"] == 0.0 and m["max_constraint_violation"] <= 1e-6
    assert m["e_x0y0"] < 0.05 and m["e_x1y1"] < 0.05 and m["e_th0"] < 0.02 and m["e_th1"] < 0.02
    assert np.all(np.isfinite(r.u)) and np.all(r.iterations >= 1)
    # In float32 (`kbjax.mpc.precision`), over the first half: the estimate stays float32, the
    # closed loop differs from the float64 one (so the arithmetic is float32) by far less than
    # the errors, with the same mean position errors and plan costs to 0.5 %.
    ctrl32 = kbmpc(identified, precision="float32")
    _, state, _ = ctrl32.step(ctrl32.init(ref.x0), ref.x0, ref.y[1:21])
    assert state.z_hat.dtype == state.u_hat.dtype == jnp.float32
    half = 300
    r32 = run_closed_loop(ctrl32, tractor, ref.y, ref.x0, params, steps=half)
    assert 0 < np.max(np.abs(r32.x - r.x[: half + 1])) < 1e-3 and r32.metrics["qp_failures"] == 0
    assert r32.metrics["max_input_violation"] == 0.0 and r32.metrics["max_constraint_violation"] <= 1e-6

    def position_errors(result):
        e = result.y[: half + 1] - ref.y[: half + 1]
        return [np.mean(np.hypot(e[:, 0], e[:, 1])), np.mean(np.hypot(e[:, 6], e[:, 7]))]

    np.testing.assert_allclose(position_errors(r32), position_errors(r), rtol=5e-3)
    np.testing.assert_allclose(r32.cost, r.cost[:half], rtol=5e-3)


def test_cli_track_writes_the_metrics(tmp_path, tractor):
    ref = planner_like_reference(tractor, X0, 4)
    save_reference(tmp_path / "ref.npz", ref)
    out = tmp_path / "result.json"
    rc = main(["track", "--reference", str(tmp_path / "ref.npz"), "--controller", "lmpc", "--mu", "0.98",
               "--out", str(out)])
    assert rc == 0
    result = json.loads(out.read_text())
    for key in ("e_x0y0", "e_x1y1", "e_th0", "e_th1", "mean_cost", "solve_ms_median", "solve_ms_p95",
                "solve_ms_max", "qp_failures", "max_constraint_violation", "steps"):
        assert key in result, key
    assert result["steps"] == 40 and result["max_input_violation"] == 0.0
    assert result["plant"] == {"mu": 0.98, "kappa": 0.94} and result["controller"] == "lmpc"
    assert result["precision"] == "float64"


def test_cli_track_kbmpc_in_float32(tmp_path, tractor, identified):
    ref = planner_like_reference(tractor, X0, 4)
    save_reference(tmp_path / "ref.npz", ref)
    out = tmp_path / "result.json"
    assert main(["track", "--reference", str(tmp_path / "ref.npz"), "--controller", "kbmpc", "--model",
                 str(CHECKPOINT), "--precision", "float32", "--mu", "0.98", "--steps", "10", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["precision"] == "float32" and result["steps"] == 10 and result["qp_failures"] == 0
    assert result["max_input_violation"] == 0.0 and result["e_x0y0"] < 0.05


def test_cli_track_errors(tmp_path, tractor, capsys):
    ref = planner_like_reference(tractor, X0, 2)
    save_reference(tmp_path / "ref.npz", ref)
    args = ["track", "--reference", str(tmp_path / "ref.npz"), "--out", str(tmp_path / "r.json")]
    assert main([*args, "--controller", "kbmpc"]) == 2
    assert "--model" in capsys.readouterr().err
    assert main([*args, "--controller", "lmpc", "--model", str(tmp_path)]) == 2
    assert "--model" in capsys.readouterr().err
    assert main([*args, "--controller", "lmpc", "--precision", "float32"]) == 2
    assert "--precision float32 applies to --controller kbmpc" in capsys.readouterr().err
    assert main(["track", "--reference", str(tmp_path / "missing.npz"), "--controller", "lmpc",
                 "--out", str(tmp_path / "r.json")]) == 1
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()


def test_cli_track_writes_strict_json_and_fails_when_every_qp_fails(tmp_path, tractor, capsys):
    """A reference whose trailer position is 1e300 m: every QP has non-finite data. The result file
    is standard JSON (the non-finite costs null and listed), and the command exits non-zero with one
    line."""
    ref = planner_like_reference(tractor, X0, 4)
    # a file of another planner (y, t, x0): one of kbjax plan's would be refused, its y not being h(x)
    save_npz(tmp_path / "ref.npz", t=ref.t, y=ref.y + np.r_[np.zeros(6), 1e300, 0.0], x0=ref.x0)
    out = tmp_path / "result.json"
    rc = main(["track", "--reference", str(tmp_path / "ref.npz"), "--controller", "lmpc", "--mu", "0.98",
               "--steps", "5", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc != 0 and "every one of the 5 steps ended in a failed QP" in err and len(err.strip().splitlines()) == 1

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    result = json.loads(out.read_text(), parse_constant=refuse)
    assert result["qp_failures"] == result["steps"] == 5 and result["status"].startswith("failed")
    assert result["mean_cost"] is None and "mean_cost" in result["non_finite_written_as_null"]
