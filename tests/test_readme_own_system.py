"""The README's Python example runs as written: a user's own system (a Duffing oscillator,
registered nowhere) identified, then tracked by K-BMPC in closed loop against a plant whose
parameter the controller does not know, much closer than staying at rest would."""

from pathlib import Path

import numpy as np

README = Path(__file__).parent.parent / "README.md"


def test_readme_python_example_runs_as_written():
    text = README.read_text()
    code = text.split("## Your own system, in Python")[1].split("```python")[1].split("```")[0]
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    kbm, result, y_ref = scope["kbm"], scope["result"], scope["y_ref"]
    assert type(kbm.lifting.system).__name__ == "Duffing"
    assert result.y.shape == y_ref.shape and result.metrics["qp_failures"] == 0
    assert np.abs(result.y - y_ref).mean() < 0.1 * np.abs(y_ref - y_ref[0]).mean()
