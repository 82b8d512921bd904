"""The tracking study (Table III): the four rows, the realized cost against numpy, the files."""

import json

import numpy as np
import pytest
from helpers import CHECKPOINT, X0, planner_like_reference

from kbjax.cli import main
from kbjax.mpc import MPCConfig
from kbjax.planning import save_reference
from kbjax.studies.tracking import ROWS, realized_cost, run_tracking_study, target_checks, write_study
from kbjax.systems import TractorTrailer


@pytest.fixture(scope="module")
def study(tractor):
    from kbjax.checkpoint import load_model

    ref = planner_like_reference(tractor, X0, 3)  # 1.5 s: 30 closed-loop steps per controller
    kbm, _ = load_model(CHECKPOINT)
    return ref, run_tracking_study(ref, kbm, tractor, mu=0.98, kappa=0.94)


@pytest.mark.slow
def test_rows_and_realized_cost(study):
    ref, results = study
    assert list(results) == list(ROWS)
    paper = MPCConfig().for_system(TractorTrailer())
    Q, R = np.asarray(paper.Q), np.asarray(paper.R)
    for name, r in results.items():
        assert r.params == {"mu": 0.98, "kappa": 0.94}, name
        assert np.all(np.isfinite(r.u)) and r.metrics["max_input_violation"] == 0.0
        expected = np.mean([(y - yr) @ Q @ (y - yr) + u @ R @ u for y, yr, u in zip(r.y[1:], ref.y[1:], r.u)])
        assert realized_cost(r, paper) == pytest.approx(expected, rel=1e-12)
    # The oracle knows the plant: it cannot track worse than the nominal NMPC by much.
    assert results["oracle NMPC"].metrics["e_x0y0"] <= 1.5 * results["NMPC"].metrics["e_x0y0"] + 1e-3
    checks = target_checks(results)
    assert isinstance(checks["kbmpc_beats_nmpc_and_lmpc_on_positions"], bool)


@pytest.mark.slow
def test_write_study_files(study, tmp_path):
    _, results = study
    text = write_study(results, tmp_path / "out")
    for row in ROWS:
        assert f"| {row} |" in text
    payload = json.loads((tmp_path / "out" / "tracking.json").read_text())
    assert set(ROWS) <= set(payload) and "paper" in payload and "targets" in payload
    for name in ("table.md", "path.png", "errors.png", "inputs.png", "cost_time.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0, name
    assert not list((tmp_path / "out").glob(".*tmp"))


def test_cli_compare_rejects_bad_input(tmp_path, tractor, capsys):
    ref = planner_like_reference(tractor, X0, 2)
    save_reference(tmp_path / "ref.npz", ref)
    assert main(["tracking-study", "--reference", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "o")]) == 1
    assert "error" in capsys.readouterr().err
    assert main(["tracking-study", "--reference", str(tmp_path / "ref.npz"), "--model", str(tmp_path / "nope"),
                 "--out", str(tmp_path / "o")]) == 1
    assert "checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
