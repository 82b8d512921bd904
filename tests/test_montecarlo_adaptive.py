"""Adaptive K-BMPC in the Monte Carlo study: the sequential (OSQP) backend runs it, each episode
as `closed_loop.run_closed_loop` runs it alone (the reference), the batched jax backend refuses
it, and `kbjax montecarlo --controller kbmpc-adaptive` writes its summary.

The family is the session's rho = 1 one (`tractor_family`, as `--family-n 300` builds it), the
reference 2 s of a planner-like one."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import X0, planner_like_reference

from kbjax.checkpoint import save_model
from kbjax.cli import main
from kbjax.closed_loop import run_closed_loop
from kbjax.errors import InvalidInputError
from kbjax.montecarlo import Batched, Randomization, Sequential, Track, run
from kbjax.mpc import kbmpc
from kbjax.mpc.adaptive import kbmpc_adaptive
from kbjax.planning import save_reference

STEPS = 20
# Slip far from the prior (0.98, 0.94), so the adapted models differ clearly from the offline one.
FAR = Randomization(mu_range=(0.93, 0.95), kappa_range=(0.88, 0.9), position_offset=0.05, heading_offset=0.01)


@pytest.fixture(scope="module")
def reference(tractor):
    return planner_like_reference(tractor, X0, 4)


@pytest.fixture(scope="module")
def controller(tractor_family):
    return kbmpc_adaptive(tractor_family)


def test_each_episode_is_the_closed_loop_alone(tractor, tractor_family, controller, reference):
    mc = run(controller, Track.of(reference, STEPS), 2, seed=5, randomization=FAR, engine=Sequential())
    assert mc.info["controller"] == "kbmpc-adaptive" and mc.result.x.shape == (2, STEPS + 1, tractor.n_x)
    offline = kbmpc(tractor_family.at(jnp.array([0.98, 0.94])), controller.config)
    for k in range(2):
        params = tractor.make_params(mu=mc.table.mu[k], kappa=mc.table.kappa[k])
        controller.backend.reset()  # as the Monte Carlo engine does before each episode
        alone = run_closed_loop(controller, tractor, reference.y, mc.table.x0[k], params, reference.dt,
                                steps=STEPS)
        # run_closed_loop's compiling first step leaves OSQP's adapted rho in the fresh workspace
        # (the engine's episodes start without it), so the runs agree to OSQP's tolerances.
        np.testing.assert_allclose(mc.result.u[k], alone.u, atol=3e-5)
        np.testing.assert_allclose(mc.result.x[k], alone.x, atol=1e-6)
        np.testing.assert_allclose(mc.result.cost[k], alone.cost, rtol=1e-4, atol=1e-9)
        np.testing.assert_array_equal(mc.result.iterations[k], alone.iterations)
        assert mc.metrics["e_x0y0"][k] == pytest.approx(alone.metrics["e_x0y0"], rel=1e-4)
        # ... and it is not the offline K-BMPC: the model did adapt.
        fixed = run_closed_loop(offline, tractor, reference.y, mc.table.x0[k], params, reference.dt, steps=STEPS)
        assert np.abs(fixed.u - alone.u).max() > 1e-3


def test_the_batched_backend_refuses_it(controller, reference):
    with pytest.raises(InvalidInputError, match="osqp"):
        run(controller, Track.of(reference, STEPS), 2, engine=Batched())


def test_cli(tmp_path, tractor, tractor_family, reference, capsys):
    save_model(tmp_path / "kbm", tractor_family.at(jnp.array([0.98, 0.94])))
    save_reference(tmp_path / "ref.npz", reference)
    args = ["montecarlo", "--reference", str(tmp_path / "ref.npz"), "--controller", "kbmpc-adaptive",
            "--model", str(tmp_path / "kbm"), "--out", str(tmp_path / "mc")]
    assert main([*args, "--backend", "osqp", "--family-n", "300", "--episodes", "2", "--steps", str(STEPS),
                 "--no-plots"]) == 0, capsys.readouterr().err
    s = json.loads((tmp_path / "mc" / "summary.json").read_text())
    assert s["controller"] == "kbmpc-adaptive" and s["backend"] == "osqp" and s["family_n"] == 300
    assert s["episodes"] == 2 and s["steps"] == STEPS and s["qp_failures"] == 0
    assert "wrote" in capsys.readouterr().out
    for backend in ([], ["--backend", "jax"]):  # jax is the default
        assert main([*args, *backend, "--episodes", "2"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--backend osqp only" in err, err
    assert main([*args[:-4], "--backend", "osqp", "--out", str(tmp_path / "mc2")]) == 2  # no --model
    assert "--model" in capsys.readouterr().err
