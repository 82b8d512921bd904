"""K-BMPC's prediction by horizon: `kbmpc(relift=...)` and the re-lifted KBM (`kbjax.relifted`).

References: central finite differences of `ReliftedKBM.step` (numpy) for the linearization the
first QP is built on; an `IterativeMPC` built by hand on `ReliftedKBM(kbm)` for a closed loop;
the sequential OSQP engine for the batched jax one; on the planned reverse-parking reference,
`kbjax montecarlo`'s success tolerances for what the long look-ahead is for.
"""

import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import CHECKPOINT, X0, assert_one_error_line, planner_like_reference, run_cli

from kbjax.closed_loop import run_closed_loop
from kbjax.errors import InvalidInputError
from kbjax.lifting import build_lifting
from kbjax.models import KBM, NM
from kbjax.montecarlo import Batched, BatchedMPC, Randomization, Track, draw_episodes, run_batched, run_sequential
from kbjax.mpc import IterativeMPC, MPCConfig, kbmpc
from kbjax.mpc.controllers import LONG_HORIZON, predicts_relifted
from kbjax.mpc.domain import OutOfDomainWarning, training_domain
from kbjax.mpc.jax_qp import JaxQPSettings
from kbjax.mpc.linearize import linearize
from kbjax.mpc.problem import DEFAULT_MOVES
from kbjax.planning import save_reference
from kbjax.relifted import ReliftedKBM
from kbjax.systems import Pendulum

DT = 0.05
PENDULUM_CONFIG = MPCConfig(horizon=3, Q=[1.0, 0.1], R=[0.1], Q_N=[1.0, 0.1])


@pytest.fixture(scope="module")
def pendulum_kbm():
    """A pendulum KBM with a derivative lifting (its matrices only need to be stable)."""
    lifting = build_lifting(Pendulum(), rho=0, n_samples=200)
    rng = np.random.default_rng(0)
    A = 0.9 * np.eye(lifting.N) + 0.01 * rng.normal(size=(lifting.N, lifting.N))
    B = 0.05 * rng.normal(size=(lifting.N, 1))
    H = 0.01 * rng.normal(size=(1, lifting.N, lifting.N))
    return KBM(jnp.asarray(A), jnp.asarray(B), jnp.asarray(H), lifting, DT)


@pytest.fixture(scope="module")
def shipped_kbm():
    if not (CHECKPOINT / "kbjax.json").is_file():
        pytest.skip("the default checkpoint is not in this checkout")
    from kbjax.checkpoint import load_model

    return load_model(CHECKPOINT)[0]


def pendulum_config(horizon):
    return MPCConfig(horizon=horizon, Q=[1.0, 0.1], R=[0.1], Q_N=[1.0, 0.1])


@pytest.mark.parametrize("horizon, relifted", [(LONG_HORIZON, False), (LONG_HORIZON + 1, True), (80, True)])
def test_default_prediction_by_horizon(pendulum_kbm, horizon, relifted):
    """The lifted KBM up to `LONG_HORIZON` = 20 steps (the paper's K-BMPC), re-lifted beyond;
    stated by `prediction` and the repr, and the model the problem holds."""
    ctrl = kbmpc(pendulum_kbm, pendulum_config(horizon))
    assert LONG_HORIZON == 20 and predicts_relifted(horizon) is relifted
    assert ctrl.prediction == ("re-lifted" if relifted else "lifted")
    assert f"prediction={ctrl.prediction!r}" in repr(ctrl)
    assert isinstance(ctrl.problem.model, ReliftedKBM) is relifted
    np.testing.assert_array_equal(ctrl.problem.model.identified_model().A, pendulum_kbm.A)
    assert ctrl.n_moves == (horizon if horizon <= 20 else DEFAULT_MOVES)


def test_forced_both_ways_and_a_relifted_kbm_passed_directly(pendulum_kbm):
    short, long = pendulum_config(5), pendulum_config(80)
    assert kbmpc(pendulum_kbm, short, relift=True).prediction == "re-lifted"
    lifted = kbmpc(pendulum_kbm, long, relift=False)
    assert lifted.prediction == "lifted" and type(lifted.problem.model) is KBM
    assert kbmpc(pendulum_kbm, long, relift=False, precision="float32").precision == "float32"
    relifted = ReliftedKBM(pendulum_kbm)
    for relift in (None, True):
        ctrl = kbmpc(relifted, short, relift=relift)
        assert ctrl.prediction == "re-lifted" and isinstance(ctrl.problem.model, ReliftedKBM)
    assert (predicts_relifted(80, False), predicts_relifted(5, True)) == (False, True)


def test_refusals(pendulum_kbm, pendulum):
    for config, relift in ((pendulum_config(80), None), (pendulum_config(5), True)):
        with pytest.raises(InvalidInputError, match="runs in float64; pass relift=False"):
            kbmpc(pendulum_kbm, config, precision="float32", relift=relift)
    with pytest.raises(InvalidInputError, match="model.kbm"):
        kbmpc(ReliftedKBM(pendulum_kbm), pendulum_config(5), relift=False)
    with pytest.raises(InvalidInputError, match="must be a KBM or a ReliftedKBM, got NM"):
        kbmpc(NM(pendulum, DT), pendulum_config(5))


def test_training_domain_is_the_kbms_and_leaving_it_is_warned(pendulum_kbm):
    ctrl = kbmpc(pendulum_kbm, PENDULUM_CONFIG, relift=True)
    expected = training_domain(pendulum_kbm)
    assert ctrl.prediction == "re-lifted" and expected is not None
    for name in ("G", "lower", "upper"):
        np.testing.assert_array_equal(getattr(ctrl.domain, name), getattr(expected, name))
    limit = Pendulum().omega_max / 2
    y_ref = np.zeros((6, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        inside = run_closed_loop(ctrl, Pendulum(), y_ref, np.array([0.5, 0.2 * limit]), dt=DT)
    assert inside.metrics["out_of_domain_steps"] == 0
    with pytest.warns(OutOfDomainWarning, match="omega"):
        beyond = run_closed_loop(kbmpc(pendulum_kbm, PENDULUM_CONFIG, relift=True), Pendulum(), y_ref,
                                 np.array([0.5, 1.5 * limit]), dt=DT)
    assert beyond.metrics["out_of_domain_steps"] > 0


def test_closed_loop_is_the_hand_built_relifted_controller(pendulum_kbm, pendulum):
    """`kbmpc(relift=True)` runs `IterativeMPC` on `ReliftedKBM(kbm)`, and not the lifted KBM."""
    y_ref = np.zeros((16, 2))
    y_ref[:, 0] = 0.3
    x0 = np.array([0.1, 0.0])

    def loop(controller):
        return run_closed_loop(controller, pendulum, y_ref, x0, dt=DT)

    ours = loop(kbmpc(pendulum_kbm, PENDULUM_CONFIG, relift=True))
    by_hand = loop(IterativeMPC(ReliftedKBM(pendulum_kbm), pendulum, PENDULUM_CONFIG, name="kbmpc"))
    lifted = loop(kbmpc(pendulum_kbm, PENDULUM_CONFIG))
    np.testing.assert_array_equal(ours.u, by_hand.u)
    np.testing.assert_array_equal(ours.x, by_hand.x)
    assert np.max(np.abs(ours.u - lifted.u)) > 1e-6


def test_first_qp_linearization_is_the_finite_difference_of_the_relifted_step(pendulum_kbm):
    """The stage Jacobians and defects the re-lifted K-BMPC's QP is built on, at a perturbed
    estimate: central differences of `ReliftedKBM.step` (step 1e-6), evaluated one by one."""
    ctrl = kbmpc(pendulum_kbm, PENDULUM_CONFIG, relift=True)
    model = ctrl.problem.model
    rng = np.random.default_rng(2)
    x = np.array([0.4, -0.3])
    state = ctrl.init(x)
    z_hat = np.asarray(state.z_hat) + 0.1 * rng.standard_normal(state.z_hat.shape)
    u_hat = rng.standard_normal(state.u_hat.shape)
    lin = jax.jit(linearize)(model, jnp.asarray(x), jnp.asarray(z_hat), jnp.asarray(u_hat))
    step = jax.jit(lambda z, u: model.step(z, u))
    h = 1e-6
    for k in range(PENDULUM_CONFIG.horizon):
        z, u = z_hat[k], u_hat[k]
        dA = np.stack([(step(z + h * e, u) - step(z - h * e, u)) / (2 * h) for e in np.eye(2)], axis=1)
        dB = (step(z, u + h) - step(z, u - h))[:, None] / (2 * h)
        np.testing.assert_allclose(lin.A[k], dA, rtol=0, atol=1e-7)
        np.testing.assert_allclose(lin.B[k], dB, rtol=0, atol=1e-7)
        np.testing.assert_allclose(lin.c[k], np.asarray(step(z, u)) - z_hat[k + 1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(lin.dz0, x - z_hat[0], rtol=0, atol=1e-15)
    assert lin.A.shape == (3, 2, 2) and np.max(np.abs(lin.A[0] - np.eye(2))) > 1e-3
    assert np.max(np.abs(lin.B[1] - lin.B[0])) > 1e-6  # the bilinear term makes B depend on the state


@pytest.mark.slow  # compiling the batched loop of the re-lifted tractor-trailer KBM: a minute or more
def test_batched_relifted_kbmpc_agrees_with_the_sequential_engine(shipped_kbm, tractor):
    """`montecarlo`'s jax engine with the default long-look-ahead K-BMPC (N_p = 21: re-lifted,
    `DEFAULT_MOVES` moves, terminal weight 100 Q, as at 80): the same trajectories as the OSQP controller, one
    episode at a time, both QP solvers at tolerances 1e-9 (at the engines' default 1e-5 the two
    ADMM solutions of these QPs differ by up to 7e-4 in tan(phi) over the 6 steps)."""
    steps = 6
    reference = planner_like_reference(tractor, X0, 8)
    tight = {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 20000}
    controller = kbmpc(shipped_kbm, MPCConfig(horizon=LONG_HORIZON + 1), osqp_settings=tight)
    assert controller.prediction == "re-lifted"
    randomization = Randomization(position_offset=0.05, heading_offset=0.01)
    table = draw_episodes(tractor, reference.x0, 2, seed=3, randomization=randomization)
    batched = BatchedMPC.from_controller(controller, JaxQPSettings(**tight, check_every=5, adaptive_rho_interval=25,
                                                                   scaling=2))
    batch = run_batched(batched, tractor, reference.y, reference.dt, table, steps, Batched(chunk=2, segment=steps))
    seq = run_sequential(controller, tractor, reference.y, reference.dt, table, steps)
    np.testing.assert_allclose(batch.x, seq.x, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(batch.failures, seq.failures)
    assert np.sum(batch.failures) == 0 and np.max(np.abs(batch.x[:, -1] - batch.x[:, 0])) > 0.02
    with pytest.raises(InvalidInputError, match="float64"):
        BatchedMPC.from_controller(controller, precision="float32")


def _track(tmp_path, tractor):
    save_reference(tmp_path / "ref.npz", planner_like_reference(tractor, X0, 2))
    return ["--reference", tmp_path / "ref.npz", "--steps", 3]


@pytest.mark.parametrize("flag, prediction", [(None, "re-lifted"), ("--no-relift", "lifted")])
def test_cli_track_states_the_prediction(tmp_path, tractor, capsys, flag, prediction):
    """At 21 steps (the shortest long look-ahead: the CLI tests of montecarlo and robustness
    reuse its compiled steps)."""
    out = tmp_path / "r.json"
    code, _, err = run_cli(capsys, "track", *_track(tmp_path, tractor), "--controller", "kbmpc", "--model",
                           CHECKPOINT, "--mu", 0.98, "--horizon", 21, *([flag] if flag else []), "--out", out)
    assert code == 0, err
    result = json.loads(out.read_text())
    assert result["prediction"] == prediction and result["moves"] == DEFAULT_MOVES and result["horizon"] == 21


KBMPC_OPTIONS = ["--controller", "kbmpc", "--model", CHECKPOINT]


@pytest.mark.parametrize("command", ["track", "montecarlo"])
def test_cli_float32_with_the_relifted_default_is_one_usage_error(tmp_path, tractor, capsys, command):
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, command, *_track(tmp_path, tractor), *KBMPC_OPTIONS, "--horizon", 40,
                           "--precision", "float32", "--out", out)
    assert code == 2
    assert_one_error_line(err, "--precision float32", "--no-relift")
    assert not out.exists()


@pytest.mark.parametrize("command, controller", [("track", ["--controller", "lmpc"]),
                                                 ("montecarlo", ["--controller", "lmpc"]),
                                                 ("robustness", ["--controllers", "lmpc"])])
def test_cli_relift_without_kbmpc_is_one_usage_error(tmp_path, tractor, capsys, command, controller):
    out = tmp_path / "out"
    code, _, err = run_cli(capsys, command, *_track(tmp_path, tractor), *controller, "--no-relift", "--out", out)
    assert code == 2
    assert_one_error_line(err, "--no-relift", "kbmpc")
    assert not out.exists()


def test_cli_montecarlo_states_the_prediction(tmp_path, tractor, capsys):
    out = tmp_path / "mc"
    code, _, err = run_cli(capsys, "montecarlo", *_track(tmp_path, tractor), "--controller", "kbmpc", "--model",
                           CHECKPOINT, "--backend", "osqp", "--episodes", 1, "--horizon", 21, "--no-plots",
                           "--out", out)
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["prediction"] == "re-lifted" and s["moves"] == DEFAULT_MOVES and s["horizon"] == 21


def test_cli_robustness_states_the_prediction(tmp_path, tractor, capsys):
    out = tmp_path / "study"
    code, _, err = run_cli(capsys, "robustness", *_track(tmp_path, tractor), "--controllers", "kbmpc",
                           "--conditions", "nominal", "--episodes", 1, "--backend", "osqp", "--horizon", 21,
                           "--no-relift", "--model", CHECKPOINT, "--out", out)
    assert code == 0, err
    info = json.loads((out / "robustness.json").read_text())["info"]
    assert info["prediction"] == "lifted" and info["moves"] == DEFAULT_MOVES


@pytest.mark.slow
def test_long_look_ahead_parks_from_a_lateral_offset_and_the_papers_horizon_does_not(shipped_kbm, tractor):
    """The planned reverse-parking reference from a 7 cm lateral offset (plant mu 0.98, kappa
    0.94): the default K-BMPC at N_p = 80 (re-lifted, `DEFAULT_MOVES` moves) ends within `kbjax montecarlo`'s
    tolerances, the paper's N_p = 20 (lifted) misses the slot."""
    from kbjax.planning import plan

    reference = plan("reverse_parking")
    x0 = np.array(reference.x0, float)
    x0[1] += 0.07
    params = tractor.make_params(mu=0.98, kappa=0.94)
    track = Track.of(reference, len(reference.y) - 1)

    def final_errors(horizon):
        r = run_closed_loop(kbmpc(shipped_kbm, MPCConfig(horizon=horizon)), tractor, reference.y, x0, params,
                            reference.dt)
        e = r.y[-1] - reference.y[-1]
        wrap = (np.array([e[2], e[3]]) + np.pi) % (2 * np.pi) - np.pi
        return np.hypot(e[0], e[1]), np.hypot(e[6], e[7]), np.max(np.abs(wrap)), r.metrics["qp_failures"]

    tractor_error, trailer_error, heading_error, failures = final_errors(80)
    assert max(tractor_error, trailer_error) <= track.position_tol and heading_error <= track.heading_tol
    assert failures == 0
    tractor_error, trailer_error, heading_error, _ = final_errors(20)
    assert max(tractor_error, trailer_error) > track.position_tol or heading_error > track.heading_tol
