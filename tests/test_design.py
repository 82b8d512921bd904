"""Design by the closed loop (`kbjax.design`): the tuned weights, the objective, its derivative
and the tuner.

References: the scaled weights and the objective against numpy written here from their
definitions; the forward-mode derivative of the closed-loop objective against central finite
differences of the same objective (the QPs solved to `DESIGN_QP_SETTINGS`, the controller
running its full `iter_max` QP iterations every step so that no stopping test flips between
the two sides of a difference). The closed loops run K-BMPC with the shipped model at `N_p = 5`
on a planner-like reference.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import X0, assert_one_error_line, planner_like_reference, run_cli

from kbjax import shipped_model_path
from kbjax.checkpoint import load_model
from kbjax.design import (
    DESIGN_QP_SETTINGS,
    ClosedLoopDesign,
    LogWeights,
    ParkingObjective,
    evaluate,
    tune,
    value_and_gradient,
)
from kbjax.design import closed_loop as design_loop
from kbjax.errors import KbjaxError
from kbjax.montecarlo import Batched, BatchedMPC, Track, draw_episodes, run_batched
from kbjax.mpc import MPCConfig, kbmpc
from kbjax.planning import save_reference
from kbjax.systems import TractorTrailer

HORIZON = 5
# Every step runs `iter_max` QPs (`tol` never met, no defect test): the objective is smooth in
# the weights, so that finite differences mean something.
CONFIG = MPCConfig(horizon=HORIZON, tol=1e-12, defect_tol=None, iter_max=2).for_system(TractorTrailer())
TUNED = [("Q", (0, 1, 6, 7)), "R", ("Q_N", (0, 1, 6, 7))]
FD_STEP, FD_RTOL = 1e-4, 1e-3


@pytest.fixture(scope="module")
def model():
    return load_model(shipped_model_path())[0]


@pytest.fixture(scope="module")
def reference(tractor):
    return planner_like_reference(tractor, X0, 10)  # 101 samples, 5 s


def make_design(model, reference, steps):
    return ClosedLoopDesign.of(kbmpc(model, CONFIG), Track.of(reference, steps=steps), LogWeights.of(CONFIG, TUNED))


@pytest.fixture(scope="module")
def small(model, reference, tractor):
    """A design of 2 episodes x 20 steps and its training episodes."""
    return make_design(model, reference, 20), draw_episodes(tractor, reference.x0, 2, seed=1)


def test_log_weights_scale_the_chosen_entries():
    params = LogWeights.of(CONFIG, TUNED)
    assert params.names == ("Q[0,1,6,7]", "R[0]", "R[1]", "Q_N[0,1,6,7]")
    theta = np.array([0.3, -0.2, 0.5, 1.1])
    tuned = params.config(CONFIG, theta)
    q, r, qn = (np.diag(np.asarray(W, float)).copy() for W in (CONFIG.Q, CONFIG.R, CONFIG.Q_N))
    q[[0, 1, 6, 7]] *= np.exp(0.3)
    r *= np.exp([-0.2, 0.5])
    qn[[0, 1, 6, 7]] *= np.exp(1.1)
    for W, expected in ((tuned.Q, q), (tuned.R, r), (tuned.Q_N, qn)):
        np.testing.assert_allclose(np.asarray(W), np.diag(expected), rtol=1e-15)
    assert (tuned.horizon, tuned.blocks, tuned.iter_max, tuned.tol) == (CONFIG.horizon, CONFIG.blocks, 2, 1e-12)
    every = LogWeights.of(CONFIG)  # every nonzero diagonal entry: Q has 6, R 2, Q_N 6
    assert every.size == 14 and "Q[4]" not in every.names


@pytest.mark.parametrize("tuned, words", [
    (["horizon"], ["horizon", "not differentiable"]),
    (["moves"], ["moves", "not differentiable"]),
    (["iter_max"], ["iter_max", "integer"]),
    ([3], ["name or (name, entries)"]),
    (["soft_output_weight"], ["hard output constraints"]),
    (["gain"], ["unknown setting", "Q, R, Q_N"]),
    ([("Q", (4,))], ["[4] are 0"]),
    ([("Q", (8,))], ["indices [8]"]),
    ([("Q", (0,)), "Q"], ["tuned twice"]),
    ([], ["non-empty"]),
])
def test_settings_that_cannot_be_tuned_are_refused(tuned, words):
    with pytest.raises(KbjaxError) as err:
        LogWeights.of(CONFIG, tuned)
    assert all(w in str(err.value) for w in words), str(err.value)


def test_bad_theta_and_non_diagonal_weights_are_refused():
    params = LogWeights.of(CONFIG, TUNED)
    for theta in (np.zeros(3), np.array([0.0, np.nan, 0.0, 0.0])):
        with pytest.raises(KbjaxError, match="4 finite log-scales"):
            params.config(CONFIG, theta)
    full = np.diag(np.ones(2))
    full[0, 1] = full[1, 0] = 0.1
    with pytest.raises(KbjaxError, match="R is not diagonal"):
        LogWeights.of(MPCConfig(horizon=HORIZON, R=full).for_system(TractorTrailer()), ["R"])


def parking_objective_np(y, y_ref, u, pose, tol_p, tol_h, rate_weight, miss_weight):
    """The objective of `ParkingObjective`'s docstring in numpy, loop by loop."""
    B, T = y.shape[:2]
    i0, j0, i1, j1, h0, h1 = pose
    track = np.mean([[np.hypot(*(y[b, t, [i0, j0]] - y_ref[t, [i0, j0]]))
                      + np.hypot(*(y[b, t, [i1, j1]] - y_ref[t, [i1, j1]])) for t in range(T)] for b in range(B)])
    rate = np.mean([sum(np.sum((u[b, t] - u[b, t - 1]) ** 2) for t in range(1, T)) / T for b in range(B)])
    miss = []
    for b in range(B):
        e = y[b, -1] - y_ref[-1]
        wrap = lambda a: np.arctan2(np.sin(a), np.cos(a))  # noqa: E731
        ratios = [np.hypot(e[i0], e[j0]) / tol_p, np.hypot(e[i1], e[j1]) / tol_p,
                  abs(wrap(e[h0])) / tol_h, abs(wrap(e[h1])) / tol_h]
        miss.append(sum(max(r * r - 1.0, 0.0) ** 2 for r in ratios))
    return track + rate_weight * rate + miss_weight * np.mean(miss), np.array([max(r) <= 1 for r in [
        [np.hypot(*(y[b, -1, [i0, j0]] - y_ref[-1, [i0, j0]])) / tol_p,
         np.hypot(*(y[b, -1, [i1, j1]] - y_ref[-1, [i1, j1]])) / tol_p,
         abs(wrap(y[b, -1, h0] - y_ref[-1, h0])) / tol_h, abs(wrap(y[b, -1, h1] - y_ref[-1, h1])) / tol_h]
        for b in range(B)]])


def test_parking_objective_against_numpy(tractor):
    rng = np.random.default_rng(0)
    B, T = 5, 7
    y_ref = rng.normal(size=(T, tractor.n_y))
    y = y_ref + 0.2 * rng.normal(size=(B, T, tractor.n_y))
    y[0, -1] = y_ref[-1]  # an episode that ends on the reference: success, no miss
    y[1, -1, 2] += 2 * np.pi  # a heading off by a turn: wrapped
    u = rng.normal(size=(B, T, tractor.n_u))
    objective = ParkingObjective.for_system(tractor, 0.3, 0.1, rate_weight=0.3, miss_weight=2.0)
    value, success = parking_objective_np(y, y_ref, u, objective.pose, 0.3, 0.1, 0.3, 2.0)
    np.testing.assert_allclose(float(objective.value(jnp.asarray(y), jnp.asarray(y_ref), jnp.asarray(u))), value,
                               rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(objective.success(jnp.asarray(y), jnp.asarray(y_ref))), success)
    assert success[0]
    slope = jax.grad(lambda y: objective.value(y, jnp.asarray(y_ref), jnp.asarray(u)))(jnp.asarray(y))
    assert np.all(np.isfinite(np.asarray(slope)))  # finite at the zero final error of episode 0


def test_parking_objective_refuses_other_systems(pendulum):
    with pytest.raises(KbjaxError, match="write an AbstractObjective"):
        ParkingObjective.for_system(pendulum)


def test_weights_are_traced_leaves():
    """A weight change runs the same compiled program: `Q`, `R`, `Q_N` are leaves of the config
    and of the controller's problem, not static fields."""
    leaves = jax.tree.leaves(CONFIG)
    assert any(leaf is CONFIG.Q for leaf in leaves) and any(leaf is CONFIG.R for leaf in leaves)
    assert any(leaf is CONFIG.Q_N for leaf in leaves)


def test_design_refuses_what_it_cannot_run(model, reference, pendulum):
    track = Track.of(reference, steps=20)
    with pytest.raises(KbjaxError, match="montecarlo.Track"):
        ClosedLoopDesign.of(kbmpc(model, CONFIG), reference)
    with pytest.raises(KbjaxError, match="hard output constraints"):
        ClosedLoopDesign.of(kbmpc(model, MPCConfig(horizon=HORIZON, soft_output_weight=10.0)), track)
    design = make_design(model, reference, 20)
    table = draw_episodes(design.system, reference.x0, 2, seed=1)
    with pytest.raises(KbjaxError, match="4 finite log-scales"):
        evaluate(design, np.zeros(3), table)
    with pytest.raises(KbjaxError, match="not of 'tractor_trailer'"):
        evaluate(design, np.zeros(4), draw_episodes(pendulum, np.zeros(pendulum.n_x), 2))


def test_objective_is_that_of_the_monte_carlo_engine(small, model, reference, tractor):
    """The design's closed loop against the engine's own run (`run_batched`: sharded, in
    segments) of the same episodes, and its objective against `parking_objective_np`."""
    design, table = small
    controller = kbmpc(model, CONFIG)
    mpc = BatchedMPC.from_controller(controller, DESIGN_QP_SETTINGS)
    run = run_batched(mpc, tractor, reference.y, reference.dt, table, 20, Batched(chunk=2, segment=10))
    y = np.stack([np.asarray(jax.vmap(tractor.output)(x)) for x in run.x])
    objective = design.objective
    expected, success = parking_objective_np(y[:, 1:], reference.y[1:21], run.u, objective.pose, objective.position_tol,
                                             objective.heading_tol, objective.rate_weight, objective.miss_weight)
    got = evaluate(design, np.zeros(design.parameters.size), table)
    np.testing.assert_allclose(got.objective, expected, rtol=1e-9)
    assert got.success_rate == np.mean(success) and got.failures == int(run.failures.sum())


def assert_gradient_matches_differences(design, table):
    theta = np.array([0.1, -0.1, 0.2, 0.05])
    value, gradient = value_and_gradient(design, theta, table)
    compiled = design_loop._value_and_jacobian._cache_size()
    fd = []
    for i in range(len(theta)):
        step = FD_STEP * np.eye(len(theta))[i]
        plus, _ = value_and_gradient(design, theta + step, table)
        minus, _ = value_and_gradient(design, theta - step, table)
        fd.append((plus.objective - minus.objective) / (2 * FD_STEP))
    assert design_loop._value_and_jacobian._cache_size() == compiled  # other weights: no recompilation
    assert value.failures == 0 and np.isfinite(value.objective)
    np.testing.assert_allclose(gradient, fd, rtol=FD_RTOL)
    assert np.all(np.abs(gradient) > 1e-6)  # every parameter moves the objective


def test_gradient_matches_central_differences(small):
    assert_gradient_matches_differences(*small)


@pytest.mark.slow
def test_gradient_matches_central_differences_8_episodes_100_steps(model, reference, tractor):
    """The figure: 8 episodes x 100 steps, every derivative within 1e-3 of the differences."""
    assert_gradient_matches_differences(make_design(model, reference, 100),
                                        draw_episodes(tractor, reference.x0, 8, seed=1))


def test_tune_lowers_the_training_objective(small, tractor, reference):
    design, train = small
    held_out = draw_episodes(tractor, reference.x0, 2, seed=2)
    result = tune(design, train, held_out, steps=3, learning_rate=0.2)
    assert result.trace.shape == (4,) and result.gradients.shape == (3, 4)
    assert result.trace[-1] < result.trace[0]
    best = int(np.argmin(result.trace))
    np.testing.assert_allclose(result.after["train"].objective, result.trace[best], rtol=1e-9)
    np.testing.assert_allclose(result.before["train"].objective, result.trace[0], rtol=1e-9)
    tuned = design.tuned(result.theta)
    np.testing.assert_array_equal(np.asarray(result.config.R), np.asarray(tuned.R))
    assert result.names == design.parameters.names
    np.testing.assert_allclose(result.after["held_out"].objective,
                               evaluate(design, result.theta, held_out).objective, rtol=1e-12)
    with pytest.raises(KbjaxError, match="another seed"):
        tune(design, train, train, steps=1)


@pytest.fixture
def reference_file(tmp_path, reference):
    path = tmp_path / "reference.npz"
    save_reference(path, reference)
    return path


@pytest.mark.parametrize("extra, status, words", [
    (["--tune", "Q,horizon"], 1, ["'horizon'", "not differentiable"]),
    (["--tune", "soft_output_weight"], 1, ["hard output constraints"]),
    (["--held-out-seed", "0"], 2, ["--held-out-seed must differ"]),
    (["--steps", "500"], 1, ["reference has 100 steps"]),
    (["--model", "no-such-checkpoint"], 1, ["no-such-checkpoint"]),
])
def test_cli_tune_refuses_bad_input_and_writes_nothing(capsys, tmp_path, reference_file, extra, status, words):
    out = tmp_path / "tuned"
    argv = ["tune", "--reference", reference_file, "--model", shipped_model_path(), "--out", out, *extra]
    code, stdout, err = run_cli(capsys, *argv)
    assert code == status and stdout == ""
    assert_one_error_line(err, *words)
    assert not out.exists()


@pytest.mark.slow
def test_cli_tune_writes_the_tuned_config(capsys, tmp_path, reference_file):
    out = tmp_path / "tuned"
    code, stdout, err = run_cli(capsys, "tune", "--reference", reference_file, "--model", shipped_model_path(),
                                "--out", out, "--horizon", HORIZON, "--steps", 20, "--episodes", 2,
                                "--held-out", 2, "--iterations", 2, "--tune", "R", "--json")
    assert code == 0, err
    written = json.loads((out / "config.json").read_text())
    assert json.loads(stdout)["out"] == str(out / "config.json")
    tuned = MPCConfig(horizon=written["horizon"], Q=written["Q"], R=written["R"], Q_N=written["Q_N"],
                      moves=written["moves"])
    paper = MPCConfig(horizon=HORIZON).for_system(TractorTrailer())
    np.testing.assert_array_equal(tuned.Q, paper.Q)  # only R tuned
    theta = np.asarray(written["tuning"]["theta"])
    np.testing.assert_allclose(np.diag(tuned.R), np.diag(paper.R) * np.exp(theta), rtol=1e-12)
    assert written["tuning"]["parameters"] == ["R[0]", "R[1]"] and len(written["tuning"]["trace"]) == 3
    assert set(written["objective"]["after"]) == {"train", "held_out"}
    assert written["system"] == "tractor_trailer" and list(tmp_path.glob("tuned/*")) == [out / "config.json"]
