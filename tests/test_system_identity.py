"""Checkpoints know their system (`kbjax.systems.identity`, `kbjax.checkpoint`): a user's class
defined here, unregistered, is rebuilt on load with its own constants; a class that cannot be
imported or whose dynamics changed is refused naming it; the record survives a round trip."""

import json
from typing import ClassVar

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import resign_checkpoint

from kbjax.checkpoint import load_model, save_model
from kbjax.errors import CheckpointError
from kbjax.lifting import build_lifting
from kbjax.models import KBM
from kbjax.systems import Pendulum
from kbjax.systems.identity import SystemIdentityError, check_fingerprint, describe, fingerprint, rebuild


class StiffPendulum(Pendulum):
    """A user's system: not in kbjax's registry, with a constant the base class lacks."""

    stiffness: float = 0.5
    name: ClassVar[str] = "stiff_pendulum"

    def drift(self, x, params):
        f = super().drift(x, params)
        return jnp.stack([f[0], f[1] - self.stiffness * x[0]])


class ChangedStiffPendulum(StiffPendulum):
    """Same name and fields, other dynamics (what an edited class would load as)."""

    def drift(self, x, params):
        return super().drift(x, params) * 1.01


def _kbm(system):
    lifting = build_lifting(system, rho=1, n_samples=200)
    n, m = lifting.N, system.n_u
    rng = np.random.default_rng(0)
    return KBM(jnp.asarray(np.eye(n) + 0.01 * rng.standard_normal((n, n))), jnp.asarray(rng.standard_normal((n, m))),
               jnp.asarray(0.01 * rng.standard_normal((m, n, n))), lifting, 0.05)


def test_fingerprint_tells_dynamics_apart_and_equal_systems_agree():
    a, b = StiffPendulum(stiffness=0.5), StiffPendulum(stiffness=0.5)
    assert check_fingerprint(b, describe(a)) is b
    with pytest.raises(SystemIdentityError, match="dynamics other than"):
        check_fingerprint(StiffPendulum(stiffness=0.6), describe(a))
    f = np.asarray(fingerprint(a)["f"])
    assert f.shape == (8, 2) and np.all(np.isfinite(f))


def test_user_system_round_trip_rebuilds_its_own_constants(tmp_path):
    system = StiffPendulum(stiffness=0.7, length=2.5)
    model = _kbm(system)
    save_model(tmp_path / "m", model)
    loaded, meta = load_model(tmp_path / "m")
    assert type(loaded.lifting.system) is StiffPendulum
    assert loaded.lifting.system.stiffness == 0.7 and loaded.lifting.system.length == 2.5
    assert meta["nominal_system"]["class"].endswith(":StiffPendulum")
    x0, us = np.array([0.3, -0.2]), np.zeros((5, 1))
    np.testing.assert_allclose(np.asarray(loaded.predict(x0, us)), np.asarray(model.predict(x0, us)), rtol=1e-13)


def test_changed_dynamics_refused_naming_both_classes(tmp_path):
    save_model(tmp_path / "m", _kbm(StiffPendulum()))
    with pytest.raises(CheckpointError, match="ChangedStiffPendulum has dynamics other than the recorded .*:StiffPen"):
        load_model(tmp_path / "m", system=ChangedStiffPendulum())


def _edit_class(path, new_class):
    meta_file = path / "kbjax.json"
    meta = json.loads(meta_file.read_text())
    meta["nominal_system"]["class"] = new_class
    meta_file.write_text(json.dumps(meta))


def test_class_that_cannot_be_imported_is_refused_naming_it(tmp_path):
    save_model(tmp_path / "m", _kbm(StiffPendulum()))
    _edit_class(tmp_path / "m", "no_such_package.dynamics:Gone")
    resign_checkpoint(tmp_path / "m")
    with pytest.raises(CheckpointError, match="no_such_package.dynamics:Gone is in the module .* not imported"):
        load_model(tmp_path / "m")
    with pytest.raises(CheckpointError, match="cannot import the system class no_such_package.dynamics:Gone"):
        load_model(tmp_path / "m", allow_import=["no_such_package"])


def test_rebuild_refuses_a_class_that_is_not_a_system():
    with pytest.raises(SystemIdentityError, match="is not a kbjax ControlAffineSystem"):
        rebuild({"class": "json:JSONDecoder", "fields": {}, "fingerprint": {}})


def test_registered_system_with_other_constants_keeps_them(tmp_path):
    """Before the record, a checkpoint of Pendulum(length=2.5) would be rebuilt on Pendulum()."""
    save_model(tmp_path / "m", _kbm(Pendulum(length=2.5)))
    loaded, _ = load_model(tmp_path / "m")
    assert loaded.lifting.system == Pendulum(length=2.5)
