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
