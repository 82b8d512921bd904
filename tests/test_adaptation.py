"""The adaptation study and the CLI of adaptive K-BMPC: `kbjax adaptation-study` and `kbjax track
--controller kbmpc-adaptive` write what they report; the targets by hand; bad options."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from helpers import X0, planner_like_reference

from kbjax.checkpoint import save_model
from kbjax.cli import main
from kbjax.studies.adaptation import ROWS, episode_params, target_checks


@pytest.fixture(scope="module")
def files(tmp_path_factory, tractor, tractor_family):
    """A reference of 2 s and a rho = 1 KBM checkpoint (a family member: no identification run)."""
    from kbjax.planning import save_reference

    root = tmp_path_factory.mktemp("adapt")
    save_model(root / "kbm", tractor_family.at(jnp.array([0.98, 0.94])))
    save_reference(root / "ref.npz", planner_like_reference(tractor, X0, 4))
    return root


def test_cli_track_kbmpc_adaptive_writes_its_json(files, capsys):
    out = files / "track.json"
    rc = main(["track", "--reference", str(files / "ref.npz"), "--controller", "kbmpc-adaptive", "--model",
               str(files / "kbm"), "--mu", "0.95", "--kappa", "0.9", "--family-n", "300", "--steps", "20",
               "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    result = json.loads(out.read_text())
    assert result["controller"] == "kbmpc-adaptive" and result["steps"] == 20 and result["family_n"] == 300
    assert result["plant"] == {"mu": 0.95, "kappa": 0.9} and result["qp_failures"] == 0
    assert set(result["estimate"]) == {"mu", "kappa"} and abs(result["estimate"]["mu"] - 0.95) < 0.01
    assert main(["track", "--reference", str(files / "ref.npz"), "--controller", "kbmpc-adaptive",
                 "--out", str(out)]) == 2
    assert "--model" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_adapt_study_writes_table_and_json(files, capsys):
    out = files / "study"
    rc = main(["adaptation-study", "--reference", str(files / "ref.npz"), "--model", str(files / "kbm"),
               "--episodes", "2", "--seed", "3", "--steps", "15", "--family-n", "300", "--out", str(out), "--json"])
    stdout, err = capsys.readouterr()
    assert rc == 0, err
    study = json.loads((out / "adapt_study.json").read_text())
    assert [e["params"] for e in study["episodes"]] == episode_params(2, 3)
    assert list(study["summary"]) == list(ROWS) and study["config"]["steps"] == 15
    for row in ROWS:
        values = [e["rows"][row]["e_x1y1"] for e in study["episodes"]]
        assert study["summary"][row]["e_x1y1"]["mean"] == pytest.approx(np.mean(values))
        assert all(e["rows"][row]["qp_failures"] == 0 for e in study["episodes"])
    for e in study["episodes"]:
        assert set(e["estimate"]) == {"mu", "kappa"} and e["steps_on_prior"]["mu"] <= 15
    ratio = study["summary"]["adaptive K-BMPC"]["e_x0y0"]["mean"] / study["summary"]["oracle NMPC"]["e_x0y0"]["mean"]
    assert study["targets"]["adaptive/oracle e_x0y0"] == pytest.approx(ratio)
    table = (out / "adapt_study.md").read_text()
    assert all(f"| {row} |" in table for row in ROWS)
    printed = json.loads(stdout)  # --json: one object, the study's summary and targets
    assert printed["out"] == str(out) and printed["summary"] == study["summary"]
    assert printed["targets"] == study["targets"]


def test_episode_params_are_seeded_and_in_range():
    a, b = episode_params(6, seed=1), episode_params(6, seed=1)
    assert a == b and a != episode_params(6, seed=2) and a[:3] == episode_params(3, seed=1)
    assert all(0.95 <= p["mu"] <= 1.0 and 0.9 <= p["kappa"] <= 0.98 for p in a)


def test_target_checks_by_hand():
    def row(e, ms):
        return {"e_x0y0": e, "e_x1y1": 2 * e, "solve_ms_median": ms}

    episodes = [{"rows": {"adaptive K-BMPC": row(1.1, 1.5), "oracle NMPC": row(1.0, 9.0), "K-BMPC": row(3.0, 1.2)}},
                {"rows": {"adaptive K-BMPC": row(1.2, 2.5), "oracle NMPC": row(1.0, 9.0), "K-BMPC": row(3.0, 1.4)}}]
    summary = {r: {k: {"mean": np.mean([e["rows"][r][k] for e in episodes])} for k in ("e_x0y0", "e_x1y1")}
               for r in ("adaptive K-BMPC", "oracle NMPC", "K-BMPC")}
    checks = target_checks({"summary": summary, "episodes": episodes})
    assert checks["adaptive/oracle e_x0y0"] == pytest.approx(1.15)
    assert checks["adaptive within 1.2x of the oracle"] is True
    assert checks["adaptive K-BMPC median step ms"] == 2.0 and checks["adaptive median step < 2 ms"] is False
    assert checks["K-BMPC median step ms"] == pytest.approx(1.3)


def test_cli_adapt_study_rejects_bad_ranges(files, capsys):
    for bad in (["1.0", "0.9"], ["1.0,0.9"]):  # LOW HIGH, or the deprecated LOW,HIGH
        assert main(["adaptation-study", "--reference", str(files / "ref.npz"), "--model", str(files / "kbm"),
                     "--mu-range", *bad, "--out", str(files / "x")]) == 2
        assert "--mu-range: LOW must not exceed HIGH" in capsys.readouterr().err and not (files / "x").exists()
    with pytest.raises(SystemExit) as exit_:  # an argparse usage error
        main(["adaptation-study", "--reference", str(files / "ref.npz"), "--model", str(files / "kbm"),
              "--mu-range", "0.9", "--out", str(files / "x")])
    assert exit_.value.code == 2 and "--mu-range" in capsys.readouterr().err
    (files / "taken").write_text("")
    assert main(["adaptation-study", "--reference", str(files / "ref.npz"), "--model", str(files / "kbm"),
                 "--out", str(files / "taken")]) == 1
    assert "not a directory" in capsys.readouterr().err
