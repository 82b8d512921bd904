"""The batched Monte Carlo closed loop against the OSQP controller it vectorizes.

References: `build_qp`/`apply_increment` for the batched QP building; OSQP on the QPs a real
K-BMPC run visits; a batch against the same episodes one at a time; the sequential OSQP
backend against the batched JAX one; two processes (`jax.distributed` on localhost) against
one. The closed loops run K-BMPC with the shipped model at a short horizon (`N_p = 5`) on a
planner-like reference, so the scan compiles in seconds.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import osqp
import pytest
from helpers import CHECKPOINT, X0, osqp_solve, planner_like_reference, random_qp
from helpers import QP_TIGHT as TIGHT

from kbjax.cli import main
from kbjax.closed_loop import reference_window
from kbjax.errors import InvalidInputError
from kbjax.montecarlo import (
    Batched,
    BatchedMPC,
    Randomization,
    Sequential,
    Track,
    batched,
    draw_episodes,
    run,
    run_batched,
    run_sequential,
)
from kbjax.mpc import MPCConfig, OSQPBackend, jax_qp, kbmpc, lmpc
from kbjax.mpc.controllers import apply_increment, build_qp
from kbjax.mpc.jax_qp import WarmStart, solve_qp, solve_qp_batch
from kbjax.planning import save_reference

HORIZON, STEPS, SEGMENT = 5, 20, 10
RANDOM = Randomization(position_offset=0.05, heading_offset=0.01, noise_std=(0.002, 0.002, 1e-3, 1e-3, 0, 0))


@pytest.fixture(scope="module")
def model():
    if not (CHECKPOINT / "kbjax.json").is_file():
        pytest.skip("the default checkpoint is not in this checkout")
    from kbjax.checkpoint import load_model

    return load_model(CHECKPOINT)[0]


@pytest.fixture(scope="module")
def reference(tractor):
    return planner_like_reference(tractor, X0, 8)


@pytest.fixture(scope="module")
def controller(model):
    """K-BMPC solving with OSQP, the algorithm the batched engine's JAX ADMM reproduces."""
    return kbmpc(model, MPCConfig(horizon=HORIZON), qp_backend=OSQPBackend)


@pytest.fixture(scope="module")
def table(tractor, reference):
    return draw_episodes(tractor, reference.x0, 4, seed=3, randomization=RANDOM)


@pytest.fixture(scope="module")
def batch_run(controller, tractor, reference, table):
    """The 4 episodes in one batch (chunk 4, two segments of 10 samples)."""
    mpc = BatchedMPC.from_controller(controller)
    return run_batched(mpc, tractor, reference.y, reference.dt, table, STEPS, Batched(chunk=4, segment=SEGMENT))


def test_one_core_gives_the_same_closed_loops(controller, tractor, reference, table, batch_run):
    """The batched run confined to one core (`Batched.one_core`, the default) and left on every
    core are the same run, bit for bit."""
    mpc = BatchedMPC.from_controller(controller)
    free = run_batched(mpc, tractor, reference.y, reference.dt, table, STEPS,
                       Batched(chunk=4, segment=SEGMENT, one_core=False))
    for name in ("x", "u", "iterations", "qp_iterations"):
        np.testing.assert_array_equal(getattr(free, name), getattr(batch_run, name), err_msg=name)


def test_episodes_are_drawn_per_episode(tractor):
    ten = draw_episodes(tractor, X0, 10, seed=5, randomization=RANDOM)
    five = draw_episodes(tractor, X0, 5, seed=5, randomization=RANDOM, first=5)
    for name in ("index", "mu", "kappa", "x0", "offset"):
        np.testing.assert_array_equal(getattr(ten, name)[5:], getattr(five, name))
    np.testing.assert_array_equal(jax.random.key_data(ten.noise_keys())[5:], jax.random.key_data(five.noise_keys()))
    assert np.all((ten.mu >= 0.97) & (ten.mu <= 0.99) & (ten.kappa >= 0.92) & (ten.kappa <= 0.96))
    assert np.all(np.abs(ten.offset[:, :2]) <= 0.05) and np.all(np.abs(ten.offset[:, 2:4]) <= 0.01)
    assert np.all(ten.offset[:, 4:] == 0) and len(set(ten.mu)) == 10
    np.testing.assert_allclose(ten.x0 - ten.offset, np.broadcast_to(X0, (10, 6)), atol=1e-15)
    assert not np.array_equal(draw_episodes(tractor, X0, 10, seed=6).mu, ten.mu)
    with pytest.raises(ValueError, match="mu_range"):
        Randomization(mu_range=(0.99, 0.97))


@pytest.mark.parametrize("name", ["kbmpc", "lmpc"])
def test_batched_qp_building_equals_build_qp(name, model, tractor, reference):
    """The shared-product sensitivities and the rollout increment give `build_qp`'s QP and
    `apply_increment`'s estimate."""
    config = MPCConfig(horizon=HORIZON)
    ctrl = kbmpc(model, config) if name == "kbmpc" else lmpc(tractor, config=config)
    problem = ctrl.problem
    rng = np.random.default_rng(0)
    x = jnp.asarray(reference.x0 + 0.02 * rng.standard_normal(6))
    state = ctrl.init(reference.x0)
    z_hat = state.z_hat + 0.01 * rng.standard_normal(state.z_hat.shape)
    u_hat = state.u_hat + 0.1 * rng.standard_normal(state.u_hat.shape)
    y_ref = jnp.asarray(reference_window(reference.y, 3, HORIZON))
    z0 = jax.jit(lambda m, x: m.lift(x))(problem.model, x)
    qp, _, sens = jax.jit(build_qp)(problem, x, y_ref, z_hat, u_hat, z0)
    ours, lin = jax.jit(batched._qp_at)(problem, x, z0, y_ref, z_hat, u_hat)
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(qp)):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11 * float(jnp.max(jnp.abs(b))))
    du = jnp.asarray(0.05 * rng.standard_normal(HORIZON * 2))
    for a, b in zip(jax.jit(batched._apply)(problem, lin, z_hat, u_hat, du),
                    jax.jit(apply_increment)(sens, z_hat, u_hat, du)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_solve_qp_batch_equals_one_at_a_time_and_flags_infeasible():
    """A batch of random feasible QPs with one primal infeasible one: each problem's solution,
    status and iterations as solved alone (the others' longer runs leave it untouched)."""
    rng = np.random.default_rng(1)
    qps = [random_qp(rng) for _ in range(5)]
    P, q, A, l, u = (a.copy() for a in qps[2])
    A[40] = A[41]  # two rows with the same A and disjoint intervals
    l[40], u[40] = u[41] + 1.0, u[41] + 2.0
    l[41] = -np.inf
    qps[2] = (P, q, A, l, u)
    batch = solve_qp_batch(*(np.stack(a) for a in zip(*qps)), settings=TIGHT)
    for i, qp in enumerate(qps):
        alone = solve_qp(*qp, settings=TIGHT)
        assert batch.status[i] == alone.status and batch.iterations[i] == alone.iterations
        np.testing.assert_allclose(batch.x[i], alone.x, rtol=0, atol=1e-9)
    assert batch.status[2] == jax_qp.PRIMAL_INFEASIBLE
    assert osqp_solve(qps[2], TIGHT).info.status_val == osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE
    assert np.sum(batch.status == jax_qp.SOLVED) == 4


def test_jax_qp_on_recorded_controller_qps(controller, reference, tractor):
    """The QPs K-BMPC builds along 40 closed-loop steps (at the states and estimates it
    visits), solved by the JAX solver and by OSQP at tight tolerances from the controller's
    dual warm starts: the relative solution error is below 1e-4 on at least 99% of them."""
    from kbjax.closed_loop import draw_params
    from kbjax.simulate import rk4_step

    ctrl, build, step = controller, jax.jit(build_qp), jax.jit(rk4_step, static_argnums=0)
    params, _ = draw_params(tractor, mu=0.98, kappa=0.94)
    state, x, recorded = ctrl.init(reference.x0), reference.x0, []
    for t in range(40):
        window = reference_window(reference.y, t, ctrl.horizon)
        qp, _, _ = build(ctrl.problem, jnp.asarray(x), jnp.asarray(window), state.z_hat, state.u_hat)
        recorded.append((jax.tree.map(np.asarray, qp), np.asarray(state.y_dual)))
        u, state, _ = ctrl.step(state, x, window)
        x = np.asarray(step(tractor, jnp.asarray(x), jnp.asarray(u), params, 0.05))
    errors = []
    for qp, y0 in recorded:
        data = (qp.P, qp.q, qp.A, qp.l, qp.u)
        ours = solve_qp(*data, WarmStart(y=y0), settings=TIGHT)
        ref = osqp_solve(data, TIGHT, np.zeros(len(qp.q)), y0)
        assert ours.status == jax_qp.SOLVED and ref.info.status_val == osqp.SolverStatus.OSQP_SOLVED
        errors.append(np.linalg.norm(ours.x - ref.x) / max(np.linalg.norm(ref.x), 1e-12))
    errors = np.array(errors)
    assert np.mean(errors < 1e-4) >= 0.99, f"errors above 1e-4: {np.sort(errors[errors >= 1e-4])}"


def test_batch_equals_one_episode_at_a_time(controller, tractor, reference, table, batch_run):
    """Each episode of the mixed batch as in a batch of only itself (its `while` loops then
    stop when it is done, as if it ran alone): the same program, another composition."""
    mpc = BatchedMPC.from_controller(controller)
    for k in range(len(table)):
        alone = run_batched(mpc, tractor, reference.y, reference.dt, table.take([k] * 4), STEPS,
                            Batched(chunk=4, segment=SEGMENT))
        np.testing.assert_allclose(alone.x[0], batch_run.x[k], rtol=0, atol=1e-9)
        np.testing.assert_allclose(alone.u[0], batch_run.u[k], rtol=0, atol=1e-9)
        np.testing.assert_array_equal(alone.iterations[0], batch_run.iterations[k])
    assert batch_run.x.shape == (4, STEPS + 1, 6) and np.all(batch_run.iterations >= 1)
    assert np.sum(batch_run.failures) == 0
    np.testing.assert_array_equal(batch_run.x[:, 0], table.x0)


def test_jax_backend_agrees_with_the_osqp_backend(controller, tractor, reference, table, batch_run):
    """The same episodes (parameters, offsets, noise) with the OSQP controller: the same
    trajectories to the QP tolerance, and per-episode metrics within 2%."""
    seq = run_sequential(controller, tractor, reference.y, reference.dt, table, STEPS)
    np.testing.assert_allclose(seq.x, batch_run.x, rtol=0, atol=1e-4)
    np.testing.assert_array_equal(seq.failures, batch_run.failures)
    assert_same_metrics(controller, tractor, reference, batch_run, seq, rtol=0.02)


def assert_same_metrics(controller, tractor, reference, result, expected, rtol):
    """The per-episode errors and costs (`episode_metrics`) of two runs agree to `rtol`, and so
    do their success flags."""
    from kbjax.montecarlo import episode_metrics

    y_ref, Q, R = reference.y[: STEPS + 1], controller.config.Q, controller.config.R
    _, m, ok = episode_metrics(tractor, result, y_ref, Q, R)
    _, m_expected, ok_expected = episode_metrics(tractor, expected, y_ref, Q, R)
    for key in ("e_x0y0", "e_x1y1", "e_th0", "e_th1", "mean_cost", "mean_stage_cost"):
        np.testing.assert_allclose(m[key], m_expected[key], rtol=rtol, err_msg=key)
    np.testing.assert_array_equal(ok, ok_expected)


def test_float32_controller_agrees_with_float64(controller, tractor, reference, table, batch_run):
    """`precision="float32"`: the controller's state stays float32 from step to step, the plant
    gets float64 inputs; the closed loop differs from the float64 one (the arithmetic is float32)
    by far less than the QP tolerance allows the two backends, with the same per-episode metrics
    to 0.1 %. A nonlinear prediction model is refused."""
    mpc = BatchedMPC.from_controller(controller, precision="float32")
    x0 = jnp.asarray(table.x0)
    state = batched.init_controller(mpc, x0)
    y_ref = jnp.asarray(reference.y[1 : HORIZON + 1])
    step_of = lambda mpc: jax.jit(lambda state, x: batched.controller_step(mpc, state, x, y_ref))  # noqa: E731
    u, state, record = step_of(mpc)(state, x0)
    assert {a.dtype for a in state} == {jnp.dtype(jnp.float32)}
    assert u.dtype == record.cost.dtype == jnp.float64 and record.iterations.dtype == jnp.int64
    # An input limit that float32 rounds upwards (float32(1e-3) > 1e-3) still holds on the plant.
    tight = eqx.tree_at(lambda m: m.problem.u_max, mpc, jnp.full(2, 1e-3))
    u_tight = np.asarray(step_of(tight)(batched.init_controller(tight, x0), x0)[0])
    assert float(np.float32(1e-3)) > 1e-3 and np.max(u_tight) == 1e-3
    run = run_batched(mpc, tractor, reference.y, reference.dt, table, STEPS, Batched(chunk=4, segment=SEGMENT))
    assert 0 < np.max(np.abs(run.x - batch_run.x)) < 1e-5
    np.testing.assert_array_equal(run.failures, batch_run.failures)
    assert_same_metrics(controller, tractor, reference, run, batch_run, rtol=1e-3)
    with pytest.raises(InvalidInputError, match="float32"):
        BatchedMPC.from_controller(lmpc(tractor, reference.dt, MPCConfig(horizon=HORIZON)), precision="float32")
    with pytest.raises(InvalidInputError, match="precision"):
        BatchedMPC.from_controller(controller, precision="float16")


def test_infeasible_qps_are_failures_in_both_backends(controller, tractor, reference, table):
    """An episode starting at 1.5 m/s (v_max = 1, and a_max = 2 m/s^2 cannot bring it within
    the limit in one 0.05 s step): every QP is primal infeasible, each step falls back to the
    (zero) plan and is counted as a failure, in both backends alike."""
    import dataclasses

    x0 = table.x0.copy()
    x0[1, 5] = 1.5
    fast = dataclasses.replace(table, x0=x0)
    mpc = BatchedMPC.from_controller(controller)
    ours = run_batched(mpc, tractor, reference.y, reference.dt, fast, STEPS, Batched(chunk=4, segment=SEGMENT))
    from kbjax.mpc.domain import OutOfDomainWarning

    with pytest.warns(OutOfDomainWarning):  # v = 1.5 is outside the data the model was fitted on
        seq = run_sequential(kbmpc(controller.problem.model, controller.config), tractor, reference.y,
                             reference.dt, fast.take([1]), STEPS)
    assert np.all(ours.failures[1] == 1) and np.all(seq.failures[0] == 1)
    assert np.all(ours.u[1] == 0.0) and np.all(ours.iterations[1] == 0)
    np.testing.assert_allclose(ours.x[1], seq.x[0], rtol=0, atol=1e-12)
    assert np.sum(ours.failures[[0, 2, 3]]) == 0


_TWO_PROCESS_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    from kbjax.cli._workers import local_workers
    from kbjax.montecarlo import init_distributed

    def run(coordinator, me, checkpoint, reference, out):
        init_distributed(coordinator, 2, me)
        import jax
        from kbjax.checkpoint import load_model
        from kbjax.montecarlo import Batched, BatchedMPC, Randomization, draw_episodes, run_batched
        from kbjax.mpc import MPCConfig, kbmpc
        from kbjax.planning import load_reference
        model, _ = load_model(checkpoint)
        ref = load_reference(reference)
        random = Randomization(position_offset=0.05, heading_offset=0.01, noise_std={noise})
        table = draw_episodes(model.lifting.system, ref.x0, 4, seed=3, randomization=random)
        mpc = BatchedMPC.from_controller(kbmpc(model, MPCConfig(horizon={horizon})))
        r = run_batched(mpc, model.lifting.system, ref.y, ref.dt, table, {steps},
                        Batched(chunk=2, segment={segment}))
        assert len(jax.devices()) == 2 and jax.process_count() == 2
        if me == 0:
            np.savez(out, x=r.x, u=r.u, iterations=r.iterations)

    if "--coordinator" in sys.argv:  # process 1, started by process 0's local_workers
        run(sys.argv[-5], int(sys.argv[-1]), *sys.argv[1:4])
    else:
        with local_workers([sys.executable] + sys.argv, 2) as coordinator:
            run(coordinator, 0, *sys.argv[1:4])
""").format(noise=RANDOM.noise_std, horizon=HORIZON, steps=STEPS, segment=SEGMENT)


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path, reference, batch_run):
    """`jax.distributed` with two CPU processes on localhost (`kbjax montecarlo
    --local-processes`' launcher: process 0 starts process 1, each pinned to its own cores),
    one device and two episodes each: the results gathered in process 0 are the
    single-process batch's."""
    save_reference(tmp_path / "ref.npz", reference)
    script = tmp_path / "worker.py"
    script.write_text(_TWO_PROCESS_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent.parent)}
    args = [str(CHECKPOINT), str(tmp_path / "ref.npz"), str(tmp_path / "out.npz")]
    done = subprocess.run([sys.executable, str(script), *args], env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, timeout=600)
    assert done.returncode == 0, done.stdout
    out = np.load(tmp_path / "out.npz")
    np.testing.assert_allclose(out["x"], batch_run.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(out["u"], batch_run.u, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(out["iterations"], batch_run.iterations)


def test_local_workers_report_a_failed_worker(tmp_path):
    """A worker that exits non-zero is a `WorkerError` naming its status and its last words,
    and the launcher gives this process its cores back."""
    from kbjax.cli._workers import WorkerError, core_groups, local_workers, without_option

    assert without_option(["a", "--n", "2", "b", "--n=3"], "--n") == ["a", "b"]
    groups = core_groups(2)
    assert len(groups) == 2 and set().union(*groups) == os.sched_getaffinity(0)
    cores = os.sched_getaffinity(0)
    cmd = [sys.executable, "-c", "import sys; print('broken worker', file=sys.stderr); sys.exit(3)"]
    with pytest.raises(WorkerError, match="status 3: broken worker"):
        with local_workers(cmd, 2):
            pass
    assert os.sched_getaffinity(0) == cores


def test_run_montecarlo_summary_and_files(tmp_path, controller, reference):
    from kbjax.studies.montecarlo_study import write_study

    mc = run(controller, Track.of(reference, STEPS), 3, seed=3, randomization=RANDOM, engine=Sequential())
    s = write_study(mc, tmp_path / "out", walls=reference.walls)
    for key in ("episodes", "success_rate", "qp_failures", "wall_s", "compile_s", "episode_steps_per_second"):
        assert key in s, key
    assert s["episodes"] == 3 and s["metrics"]["e_x0y0"]["p5"] <= s["metrics"]["e_x0y0"]["p95"]
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["episodes"] == 3
    data = np.load(tmp_path / "out" / "episodes.npz")
    assert data["paths"].shape == (3, STEPS + 1, 4) and data["metric_e_x0y0"].shape == (3,)
    np.testing.assert_array_equal(data["mu"], mc.table.mu)
    assert (tmp_path / "out" / "summary.md").read_text().startswith("# Monte Carlo")
    assert (tmp_path / "out" / "histograms.png").stat().st_size > 0
    assert (tmp_path / "out" / "trajectories.png").stat().st_size > 0
    # success is the documented final-pose test
    final = mc.metrics
    expected = ((final["final_e_x0y0"] <= 0.3) & (final["final_e_x1y1"] <= 0.3) & (final["final_e_th0"] <= 0.1)
                & (final["final_e_th1"] <= 0.1))
    np.testing.assert_array_equal(mc.success, expected)


def test_engines_are_declared_and_checked(controller, reference):
    """An engine that leaves a method of `AbstractEngine` out fails at construction naming it;
    `run` refuses a string for an engine and arrays for a track; engine options are checked."""
    from kbjax.montecarlo import AbstractEngine

    class Half(AbstractEngine):
        def chunk_episodes(self):
            return 1

    with pytest.raises(TypeError, match="chunks"):
        Half()
    track = Track.of(reference, STEPS)
    with pytest.raises(InvalidInputError, match="engine must be"):
        run(controller, track, 2, engine="jax")
    with pytest.raises(InvalidInputError, match="track must be"):
        run(controller, reference.y, 2, engine=Sequential())
    with pytest.raises(InvalidInputError, match="chunk"):
        Batched(chunk=0)
    assert Batched().chunk_episodes() == 64 * len(jax.devices()) and Sequential().chunk_episodes() == 8


def test_cli_montecarlo(tmp_path, tractor, capsys):
    ref = planner_like_reference(tractor, X0, 2)
    save_reference(tmp_path / "ref.npz", ref)
    args = ["montecarlo", "--reference", str(tmp_path / "ref.npz"), "--out", str(tmp_path / "mc")]
    assert main([*args, "--controller", "lmpc", "--backend", "osqp", "--episodes", "2", "--steps", "3",
                 "--horizon", "4", "--no-plots"]) == 0
    s = json.loads((tmp_path / "mc" / "summary.json").read_text())
    assert s["episodes"] == 2 and s["steps"] == 3 and s["backend"] == "osqp" and s["controller"] == "lmpc"
    assert s["horizon"] == 4
    assert not (tmp_path / "mc" / "histograms.png").exists()
    assert "wrote" in capsys.readouterr().out
    assert main([*args, "--controller", "kbmpc"]) == 2
    assert "--model" in capsys.readouterr().err
    assert main([*args, "--controller", "lmpc", "--coordinator", "localhost:1"]) == 2
    assert "go together" in capsys.readouterr().err
    assert main([*args, "--controller", "lmpc", "--backend", "osqp", "--local-processes", "2"]) == 2
    assert "--local-processes needs" in capsys.readouterr().err
    assert main([*args, "--controller", "lmpc", "--mu-range", "0.99", "0.97"]) == 2
    assert "LOW" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:  # an argparse usage error
        main([*args, "--controller", "lmpc", "--horizon", "0"])
    assert exit_.value.code == 2 and "--horizon" in capsys.readouterr().err
    assert main([*args, "--controller", "lmpc", "--precision", "float32"]) == 2
    assert "--precision float32 applies to --controller kbmpc" in capsys.readouterr().err


def test_cli_montecarlo_accounts_for_its_wall_time(tmp_path, tractor, capsys):
    """`summary.json`'s `timings` split the command's wall time into start-up, compiling,
    stepping, preparing and writing: the parts add up to it, it is the wall time measured around
    the command (what runs after the summary is written is negligible), and the episode-steps/s
    figure is stepping only."""
    import time

    ref = planner_like_reference(tractor, X0, 2)
    save_reference(tmp_path / "ref.npz", ref)
    tic = time.perf_counter()
    assert main(["montecarlo", "--reference", str(tmp_path / "ref.npz"), "--out", str(tmp_path / "mc"),
                 "--controller", "lmpc", "--backend", "osqp", "--episodes", "2", "--steps", "3", "--horizon", "4",
                 "--no-plots"]) == 0
    outside = time.perf_counter() - tic
    s = json.loads((tmp_path / "mc" / "summary.json").read_text())
    t = s["timings"]
    assert set(t) == {"wall_s", "startup_s", "compiling_s", "stepping_s", "preparing_s", "writing_s"}
    assert all(v >= 0 for v in t.values())
    assert sum(v for k, v in t.items() if k != "wall_s") == pytest.approx(t["wall_s"], rel=1e-9)
    assert t["wall_s"] <= outside and t["wall_s"] >= 0.98 * outside - 0.05
    assert t["compiling_s"] == pytest.approx(s["compile_s"])
    assert t["stepping_s"] == pytest.approx(s["wall_s"] - s["compile_s"])
    assert s["episode_steps_per_second"] == pytest.approx(2 * 3 / t["stepping_s"])
    line = capsys.readouterr().out
    assert "episode-steps/s stepping" in line and f"wall {t['wall_s']:.1f} s: startup" in line
    assert "| writing |" in (tmp_path / "mc" / "summary.md").read_text()
