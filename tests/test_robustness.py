"""The plant-side disturbances (input delay, dead zone) against numpy references, both Monte
Carlo backends applying the same plant inputs, their validation, and `kbjax robustness`.

The backends are compared with a stand-in controller (the batched controller's own step is
tested against the OSQP one in `test_montecarlo.py`, and compiling it takes tens of seconds);
the CLI test runs LMPC at a short horizon (`N_p = 2`) on the OSQP backend along a
planner-like reference for a few tens of steps.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import X0, planner_like_reference, rk4_np, tractor_rhs_np

from kbjax.cli import main
from kbjax.errors import InvalidInputError
from kbjax.montecarlo import (
    Batched,
    BatchedMPC,
    Randomization,
    batched,
    distributed,
    draw_episodes,
    run_batched,
    run_sequential,
)
from kbjax.montecarlo.disturbances import dead_zone, delay_buffer, plant_input
from kbjax.mpc import MPCConfig, lmpc
from kbjax.mpc.controllers import AbstractController, StepInfo
from kbjax.planning import save_reference
from kbjax.studies.robustness import RobustnessConfig, input_checks, run_robustness

HORIZON, STEPS = 2, 24


def delayed_np(u, d):
    """`u: (T, ..., m)` delayed by `d` samples along the first axis, zeros first."""
    out = np.zeros_like(u)
    out[d:] = u[: len(u) - d]
    return out


def dead_zone_np(u, w):
    return np.where(u > w, u - w, np.where(u < -w, u + w, 0.0))


@pytest.fixture(scope="module")
def reference(tractor):
    return planner_like_reference(tractor, X0, 6)


@pytest.mark.parametrize("d", [0, 1, 3])
def test_delay_buffer_is_a_delay(d):
    u = np.random.default_rng(d).standard_normal((12, 3, 2))  # (T, B, m)
    buffer, applied = delay_buffer((3,), d, 2), []
    for t in range(len(u)):
        a, buffer = jax.jit(plant_input)(buffer, u[t], np.zeros(2))
        applied.append(a)
    np.testing.assert_array_equal(np.stack(applied), delayed_np(u, d))
    assert buffer.shape == (3, d, 2)


def test_dead_zone_is_the_shifted_dead_zone():
    w = np.array([0.1, 0.5])
    u = np.concatenate([np.random.default_rng(0).uniform(-2, 2, (200, 2)),
                        [[0.1, 0.5], [-0.1, -0.5], [0.0, -0.0], [0.1 + 1e-12, -0.5 - 1e-12]]])
    np.testing.assert_allclose(dead_zone(u, w), dead_zone_np(u, w), rtol=0, atol=1e-15)
    assert np.any(dead_zone_np(u, w) == 0) and np.any(dead_zone_np(u, w) != 0)
    np.testing.assert_array_equal(dead_zone(u, np.zeros(2)), u)  # no dead zone: exactly the input


class _Proportional(AbstractController):
    """A stand-in for the controller in both backends: `u = y_ref[0, 4:6] - x[4:6]` (the next
    reference steering and speed minus the measured ones), as cheap to compile as the plant."""

    horizon, name = HORIZON, "proportional"
    config = MPCConfig(horizon=HORIZON)

    def init(self, x0, u0=None):
        return None

    def step(self, state, x, y_ref):
        u = np.asarray(y_ref)[0, 4:6] - np.asarray(x)[4:6]
        return u, state, StepInfo(0, 0, 0, True, 0.0, 0.0, 0.0, 0, "solved")

    @staticmethod
    def batched_step(mpc, state, x, y_ref):
        u = y_ref[0, 4:6] - x[:, 4:6]
        zero = jnp.zeros(x.shape[0])
        return u, state, batched.StepRecord(u, zero, zero.astype(int), zero.astype(int), zero.astype(int),
                                            zero.astype(int))


def test_both_backends_apply_the_same_plant_inputs(tractor, reference, monkeypatch):
    """Two episodes with noise, a 2-step delay and a dead zone, the same stand-in controller in
    both backends (`_Proportional`; the batched one by patching `controller_step`): in each the
    plant input is the dead-zoned, delayed controller input and drives the recorded states
    (numpy RK4 of eq. 1), and the backends agree to rounding."""
    random = Randomization(noise_std=(0.005, 0.005, 0.002, 0.002, 0.01, 0.01), input_delay=2,
                           dead_zone=(0.01, 0.02))
    table = draw_episodes(tractor, reference.x0, 2, seed=1, randomization=random)
    assert table.input_delay == 2 and np.array_equal(table.dead_zone, [0.01, 0.02])
    mpc = BatchedMPC.from_controller(lmpc(tractor, reference.dt, MPCConfig(horizon=HORIZON)))  # its init only
    monkeypatch.setattr(batched, "controller_step", _Proportional.batched_step)
    distributed._programs.cache_clear()  # trace the segment anew, with the stand-in
    try:
        ours = run_batched(mpc, tractor, reference.y, reference.dt, table, STEPS, Batched(chunk=2, segment=10))
    finally:
        distributed._programs.cache_clear()
    seq = run_sequential(_Proportional(), tractor, reference.y, reference.dt, table, STEPS)
    for r in (ours, seq):
        expected = np.swapaxes(dead_zone_np(delayed_np(np.swapaxes(r.u, 0, 1), 2), table.dead_zone), 0, 1)
        np.testing.assert_allclose(r.u_plant, expected, rtol=0, atol=1e-15)
        assert np.all(r.u_plant[:, :2] == 0) and np.sum(r.u_plant[:, 2:] == 0) > 4 and np.any(r.u_plant != 0)
        for k in range(2):
            rhs = lambda x, u, k=k: tractor_rhs_np(x, u, table.mu[k], table.kappa[k])  # noqa: E731
            np.testing.assert_allclose(r.x[k], rk4_np(rhs, r.x[k, 0], r.u_plant[k], reference.dt), rtol=0,
                                       atol=1e-10)
    np.testing.assert_allclose(ours.u, seq.u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ours.u_plant, seq.u_plant, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ours.x, seq.x, rtol=0, atol=1e-12)


def test_disturbances_are_validated(tractor):
    for kwargs, name in [({"input_delay": -1}, "input_delay"), ({"input_delay": 1.0}, "input_delay"),
                         ({"input_delay": True}, "input_delay"), ({"dead_zone": (-0.1, 0.0)}, "dead_zone"),
                         ({"dead_zone": (np.nan, 0.0)}, "dead_zone"), ({"dead_zone": ((0.1,),)}, "dead_zone")]:
        with pytest.raises(InvalidInputError, match=name):
            Randomization(**kwargs)
    with pytest.raises(InvalidInputError, match="dead_zone"):
        draw_episodes(tractor, X0, 2, randomization=Randomization(dead_zone=(0.1, 0.1, 0.1)))
    assert json.dumps(Randomization(input_delay=np.int64(2)).as_dict())  # stored as an int


def test_input_checks_by_hand(tractor):
    u = np.zeros((2, 3, 2))
    u[0, 1, 0] = 2.5  # omega_max = 2
    u[1, 2, 1] = -2.25  # a_max = 2
    u[1, 0, 0] = np.nan
    assert input_checks(tractor, u) == (1, 0.5)
    assert input_checks(tractor, np.zeros((4, 2)), u[1]) == (1, 0.25)


def test_study_arguments_are_validated(reference):
    with pytest.raises(InvalidInputError, match="conditions"):
        run_robustness(reference, None, RobustnessConfig(("windy",), ("lmpc",)))
    with pytest.raises(InvalidInputError, match="model"):
        run_robustness(reference, None, RobustnessConfig(("nominal",), ("kbmpc",)))
    with pytest.raises(InvalidInputError, match="nmpc_episodes"):
        run_robustness(reference, None, RobustnessConfig(("nominal",), ("lmpc",), nmpc_episodes=0))


def test_cli_writes_the_study_and_fails_cleanly(tmp_path, reference, capsys):
    ref_path = tmp_path / "ref.npz"
    save_reference(ref_path, reference)
    out = tmp_path / "study"
    base = ["robustness", "--reference", str(ref_path), "--episodes", "2",
            "--steps", str(STEPS), "--horizon", str(HORIZON), "--controllers", "lmpc", "--backend", "osqp"]
    assert main(base + ["--conditions", "noise_2cm_1deg_delay_1", "--out", str(out)]) == 0
    study = json.loads((out / "robustness.json").read_text())
    rows = study["rows"]
    assert [(r["condition"], r["controller"], r["episodes"]) for r in rows] == [("noise_2cm_1deg_delay_1", "lmpc", 2)]
    assert study["conditions"]["noise_2cm_1deg_delay_1"]["randomization"]["input_delay"] == 1
    assert study["checks"]["inputs_ok"] and rows[0]["nonfinite_inputs"] == 0 and rows[0]["successes"] <= 2
    assert "| noise_2cm_1deg_delay_1 | lmpc |" in (out / "robustness.md").read_text()
    assert "noise_2cm_1deg_delay_1" in capsys.readouterr().out
    bad = tmp_path / "bad"
    with pytest.raises(SystemExit) as err:
        main(base + ["--conditions", "windy", "--out", str(bad)])
    assert err.value.code != 0
    assert main(base + ["--controllers", "kbmpc", "--model", str(tmp_path / "missing"), "--out", str(bad)]) == 1
    assert main(base + ["--steps", "10000", "--out", str(bad)]) == 1
    assert not bad.exists()
    assert sorted(p.name for p in out.iterdir()) == ["robustness.json", "robustness.md"]
