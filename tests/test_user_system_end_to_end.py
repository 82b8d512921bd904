"""A user's own system, defined here and registered nowhere, through the whole pipeline:
generate_dataset -> identify -> KBM.predict -> kbmpc / lmpc / nmpc -> run_closed_loop -> a batch of
episodes through `montecarlo.run` with the batched JAX-QP engine (issue 20, item 1)."""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from kbjax.closed_loop import run_closed_loop
from kbjax.dataset import generate_dataset
from kbjax.errors import InvalidInputError
from kbjax.evaluation import predict_batch
from kbjax.identify import identify
from kbjax.models import NM
from kbjax.montecarlo import Batched, Randomization, Track, draw_episodes
from kbjax.montecarlo import run as run_montecarlo
from kbjax.mpc import MPCConfig, kbmpc, lmpc, nmpc
from kbjax.mpc.controllers import nmpc_config
from kbjax.systems import ControlAffineSystem, get_system
from kbjax.systems.base import LinearConstraints

DT, HORIZON = 0.05, 10


class DuffingParams(eqx.Module):
    cubic: float = 1.0
    damping: float = 0.2


class Duffing(ControlAffineSystem):
    """A forced, damped Duffing oscillator `q'' = -k q - cubic q^3 - damping q' + F`."""

    stiffness: float = 1.0
    force_max: float = 4.0

    name: ClassVar[str] = "duffing_end_to_end_test"
    state_names: ClassVar[tuple[str, ...]] = ("q", "v")
    input_names: ClassVar[tuple[str, ...]] = ("F",)
    output_names: ClassVar[tuple[str, ...]] = ("q", "v")
    param_names: ClassVar[tuple[str, ...]] = ("cubic", "damping")

    def drift(self, x, params):
        q, v = x[0], x[1]
        return jnp.stack([v, -self.stiffness * q - params.cubic * q**3 - params.damping * v])

    def input_matrix(self, x, params):
        return jnp.stack([jnp.zeros_like(x[0]), jnp.ones_like(x[0])])[:, None]

    def make_params(self, cubic=1.0, damping=0.2):
        return DuffingParams(cubic=cubic, damping=damping)

    def param_bounds(self):
        return {"cubic": (0.0, 10.0), "damping": (0.0, 10.0)}

    def training_param_ranges(self):
        return {"cubic": (1.3, 1.5), "damping": (0.25, 0.3)}

    @property
    def input_bounds(self):
        return np.array([-self.force_max]), np.array([self.force_max])

    @property
    def output_constraints(self):
        return LinearConstraints(np.array([[1.0, 0.0]]), np.array([-3.0]), np.array([3.0]), ("q",))

    def state_box(self):
        return np.array([-1.5, -1.5]), np.array([1.5, 1.5])


@pytest.fixture(scope="module")
def duffing_kbm():
    kbm, _ = identify(generate_dataset(Duffing(), 200, 20, DT, seed=0), 2)
    return kbm


@pytest.fixture(scope="module")
def y_ref():
    t = np.arange(41) * DT
    return np.stack([0.6 * np.sin(2 * t), 1.2 * np.cos(2 * t)], axis=1)


def test_the_system_is_registered_nowhere():
    with pytest.raises(InvalidInputError):
        get_system(Duffing.name)


def test_identified_model_predicts_the_mismatched_plants_better_than_the_nominal_model(duffing_kbm):
    system = Duffing()
    assert duffing_kbm.lifting.system == system
    test = generate_dataset(system, 50, 20, DT, seed=1)
    y_true = test.x  # the outputs are the state
    kbm_error = np.abs(predict_batch(duffing_kbm, test.x[:, 0], test.u) - y_true).mean()
    nm_error = np.abs(predict_batch(NM(system, DT), test.x[:, 0], test.u) - y_true).mean()
    assert kbm_error < 0.5 * nm_error


@pytest.mark.slow
def test_controllers_track_the_mismatched_plant(duffing_kbm, y_ref):
    system = Duffing()
    plant = system.make_params(cubic=1.4, damping=0.28)
    config = MPCConfig(horizon=HORIZON, Q=[10.0, 1.0], R=[0.01])
    free = np.abs(y_ref).mean()  # the error of staying at rest
    for controller in (kbmpc(duffing_kbm, config), lmpc(system, DT, config), nmpc(system, DT, nmpc_config(config))):
        run = run_closed_loop(controller, system, y_ref, y_ref[0], plant, DT)
        assert run.metrics["qp_failures"] == 0, controller.name
        assert np.abs(run.y - y_ref).mean() < 0.1 * free, controller.name


def test_episodes_draw_the_systems_own_parameters_and_state_offsets(y_ref):
    system = Duffing()
    default = draw_episodes(system, y_ref[0], 20, seed=2)
    for name, (low, high) in system.training_param_ranges().items():
        values = default.params[name]
        assert np.all((values >= low) & (values <= high)) and len(set(values)) == 20
    assert np.all(default.offset == 0)
    wide = Randomization(param_ranges={"cubic": (2.0, 3.0)}, state_offset=(0.1, 0.0))
    table = draw_episodes(system, y_ref[0], 20, seed=2, randomization=wide)
    assert np.all((table.params["cubic"] >= 2.0) & (table.params["cubic"] <= 3.0))
    assert np.all(table.params["damping"] == 0.2)  # no range: the nominal value
    assert np.all(np.abs(table.offset[:, 0]) <= 0.1) and np.all(np.abs(table.offset[:, 0]) > 0)
    assert np.all(table.offset[:, 1] == 0)
    with pytest.raises(InvalidInputError, match="mu"):
        draw_episodes(system, y_ref[0], 2, randomization=Randomization(param_ranges={"mu": (0.9, 1.0)}))
    with pytest.raises(InvalidInputError, match="cubic"):
        draw_episodes(system, y_ref[0], 2, randomization=Randomization(param_ranges={"cubic": (-2.0, -1.0)}))
    with pytest.raises(InvalidInputError, match="state_offset"):
        draw_episodes(system, y_ref[0], 2, randomization=Randomization(state_offset=(0.1, 0.1, 0.1)))


@pytest.mark.slow
def test_a_batch_of_episodes_runs_on_the_jax_qp_controller(duffing_kbm, y_ref):
    system = Duffing()
    controller = kbmpc(duffing_kbm, MPCConfig(horizon=HORIZON, Q=[10.0, 1.0], R=[0.01]))
    randomization = Randomization(state_offset=(0.1, 0.2))
    mc = run_montecarlo(controller, Track(y_ref, y_ref[0], DT), 3, seed=2, randomization=randomization,
             engine=Batched(chunk=3))
    assert mc.result.x.shape == (3, len(y_ref), 2) and mc.result.u.shape == (3, len(y_ref) - 1, 1)
    assert mc.result.failures.sum() == 0 and np.all(mc.metrics["qp_failures"] == 0)
    # Episode 2 is the closed loop of the OSQP controller with that plant and start, to the QPs' tolerances.
    one = run_closed_loop(controller, system, y_ref, mc.table.x0[2], mc.table.plant_params(system, 2), DT)
    np.testing.assert_allclose(mc.result.x[2], one.x, atol=2e-3)
    assert np.abs(mc.y - y_ref).mean() < 0.1 * np.abs(y_ref).mean()
    final = np.linalg.norm(mc.y[:, -1] - y_ref[-1], axis=1)
    np.testing.assert_allclose(mc.metrics["final_e_output"], final)
    np.testing.assert_array_equal(mc.success, final <= Track(y_ref, y_ref[0], DT).output_tol)
    assert mc.info["output_tol"] == 0.1 and "position_tol" not in mc.info
