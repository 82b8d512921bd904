"""The README's "Your own system" example runs as written (a smaller data set) and identifies a
model that predicts its own training trajectory better than the zero-input guess."""

from pathlib import Path

import numpy as np

README = Path(__file__).parent.parent / "README.md"


def test_readme_own_system_example_runs():
    text = README.read_text()
    code = text.split("## Your own system, data and reference")[1].split("```python")[1].split("```")[0]
    assert "n=2000" in code
    scope: dict = {}
    exec(compile(code.replace("n=2000", "n=200"), "README.md", "exec"), scope)
    kbm, data = scope["kbm"], scope["data"]
    assert type(kbm.lifting.system).__name__ == "Duffing"
    y = np.asarray(kbm.predict(data.x[0, 0], data.u[0]))
    error = np.abs(y - data.x[0]).max()
    assert error < 0.5 * np.abs(data.x[0] - data.x[0, 0]).max()
