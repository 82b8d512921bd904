"""`reproduce` on tiny sizes: a full run and two quick runs on its model give the same tables, the
tables against the JSON they summarize, the argument checks, and `kbjax reproduce`."""

import json
import re

import pytest
from helpers import X0, planner_like_reference

from kbjax.checkpoint import load_model
from kbjax.cli import main
from kbjax.closed_loop import run_closed_loop
from kbjax.dataset import generate_dataset
from kbjax.errors import InvalidInputError
from kbjax.evaluation import compare
from kbjax.models import NM
from kbjax.mpc import MPCConfig, lmpc
from kbjax.relifted import ReliftedKBM
from kbjax.studies.openloop import LENGTHS, MODEL_ORDER, PAPER_TABLE_II, RELIFTED
from kbjax.studies.reproduce import DEFAULT_MODEL, LMPC_IS_NMPC, reproduce, summary_tables
from kbjax.studies.tracking import PAPER_TABLE_III, ROWS

TINY = {"n_train": 256, "train_steps": 40, "n_test": 16, "test_steps": 10, "track_steps": 12}
FILES = ["summary.md", "reproduce.json", "model/kbjax.json", "openloop/table.md", "openloop/openloop.json",
         "openloop/error_propagation.png", "tracking/table.md", "tracking/tracking.json", "tracking/path.png",
         "tracking/errors.png", "tracking/inputs.png", "tracking/cost_time.png"]


@pytest.fixture(scope="module")
def reference(tractor):
    return planner_like_reference(tractor, X0, 2)  # 1 s: 20 closed-loop steps per controller


@pytest.fixture(scope="module")
def runs(tmp_path_factory, reference):
    """A full run with seed 3 (data, identification, both studies), then two quick runs on its
    model with the same test set and tracking steps, each in its own directory."""
    dirs = [tmp_path_factory.mktemp(name) for name in ("full", "quick1", "quick2")]
    full = reproduce(dirs[0], seed=3, progress=False, reference=reference, **TINY)
    quick = [reproduce(d, seed=2, quick=True, progress=False, reference=reference, model=dirs[0] / "model",
                       **{k: v for k, v in TINY.items() if k not in ("n_train", "train_steps")})
             for d in dirs[1:]]
    return dirs, [full, *quick]


def rows(markdown, heading):
    """`{first cell: [other cells]}` of the table under `## heading` in `markdown`."""
    section = markdown.split(f"## {heading}")[1].split("\n## ")[0]
    table = [line for line in section.splitlines() if line.startswith("| ")][1:]
    return {cells[0]: cells[1:] for cells in ([c.strip() for c in line.strip("|").split("|")] for line in table)}


@pytest.mark.slow
def test_same_seed_same_tables(runs):
    dirs, (full, quick, again) = runs
    assert quick["tables"] == again["tables"] and quick["timing"] != again["timing"]
    # The quick runs used the full run's model, test set (seed 2 + 1 is the training seed, so
    # 2 + 2 = 4 = 3 + 1) and tracking steps: the same Tables II and III.
    assert quick["config"]["seed"] == full["config"]["seed"] == 4
    assert quick["openloop"] == full["openloop"]
    for heading in ("Table II", "Table III"):
        assert rows(quick["tables"], heading) == rows(full["tables"], heading)
    for d, r in zip(dirs, (full, quick, again)):
        assert (d / "summary.md").read_text() == r["tables"] + "\n" + r["timing"]
        for name in FILES if d == dirs[0] else [f for f in FILES if not f.startswith("model/")]:
            assert (d / name).stat().st_size > 0, name
        assert not list(d.rglob(".*tmp"))
    assert not (dirs[1] / "model").exists()
    assert "solve ms" not in full["tables"] and "solve ms" in full["timing"]
    assert list(full["stage_s"]) == ["generate", "identify", "openloop", "plan", "tracking"]
    assert list(quick["stage_s"]) == ["load", "openloop", "plan", "tracking"]
    assert quick["config"]["model"] == "model" and quick["config"]["train_seed"] == 3
    assert full["config"]["tracking"]["steps"] == 12 and "the first 12 of its 20 steps" in full["tables"]
    assert all(m["steps"] == 12 for m in full["tracking"].values())
    assert (DEFAULT_MODEL / "kbjax.json").is_file()  # quick's default: the shipped checkpoint


@pytest.mark.slow
def test_tables_match_the_json_and_the_paper(runs):
    dirs, (a, *_) = runs
    payload = json.loads((dirs[0] / "reproduce.json").read_text())
    openloop = json.loads((dirs[0] / "openloop" / "openloop.json").read_text())["mean"]
    tracking = json.loads((dirs[0] / "tracking" / "tracking.json").read_text())
    table_ii = rows(a["tables"], "Table II")
    assert list(table_ii) == ["KBM", RELIFTED, "LKBM", "NM", "LLNM", "calibrated nominal"]
    for model, cells in table_ii.items():
        for key, cell in zip(("e_x0y0", "e_x1y1", "e_theta0", "e_theta1"), cells):
            ours, paper = re.fullmatch(r"([\d.]+) \((.+)\)", cell).groups()
            assert float(ours) == pytest.approx(openloop[model][key], abs=0.005)
            assert paper == (f"{PAPER_TABLE_II[model][key]:.2f}" if model in PAPER_TABLE_II else "-")
    table_iii = rows(a["tables"], "Table III")
    assert list(table_iii) == list(ROWS)
    for row, cells in table_iii.items():
        m = tracking[row]["metrics"]
        assert payload["tracking"]["metrics"][row]["e_x0y0"] == m["e_x0y0"]
        for key, cell in zip(("e_x0y0", "e_x1y1", "e_th0", "e_th1"), cells):
            ours, paper = re.fullmatch(r"([\d.]+) \((.+)\)", cell).groups()
            assert float(ours) == pytest.approx(m[key], abs=5e-5)
            assert paper == (f"{PAPER_TABLE_III[row][key]:.4f}" if row in PAPER_TABLE_III else "-")
        assert cells[-1] == str(m["qp_failures"])
    timing = rows(a["timing"], "Timing")
    assert float(timing["total"][0]) == pytest.approx(sum(a["stage_s"].values()), abs=0.06)
    # The identified model is the one saved and reported.
    model = json.loads((dirs[0] / "model" / "kbjax.json").read_text())
    assert model["info"]["data_seed"] == 3 and model["N"] == a["config"]["N"]
    assert a["config"]["seed"] == 4 and a["sizes"]["n_test"] == TINY["n_test"]


@pytest.mark.slow
def test_relifted_rows_are_the_relifted_kbm_on_the_same_trajectories(runs, tractor):
    dirs, (full, quick, _) = runs
    kbm, meta = load_model(dirs[0] / "model")
    ranges = {k: tuple(v) for k, v in meta["info"]["data_param_ranges"].items()}
    seed, n, dt = full["config"]["seed"], TINY["n_test"], kbm.dt
    models = {"relifted": ReliftedKBM(kbm), "NM": NM(tractor, dt)}
    short = compare(tractor, models, generate_dataset(tractor, n, TINY["test_steps"], dt, seed, param_ranges=ranges))
    assert full["openloop"][RELIFTED] == pytest.approx(short.mean["relifted"], rel=1e-12)
    assert full["openloop"]["NM"] == pytest.approx(short.mean["NM"], rel=1e-12)
    assert rows(full["tables"], "Table II")[RELIFTED] == [f"{v:.2f} (-)" for v in short.mean["relifted"].values()]
    long = compare(tractor, models, generate_dataset(tractor, n, max(LENGTHS), dt, seed, param_ranges=ranges))
    printed = rows(full["tables"], "Open-loop errors by prediction length")
    assert list(printed) == ["KBM", RELIFTED, "NM", "calibrated nominal"]
    for i, k in enumerate(LENGTHS):
        e, nm = long.errors["relifted"]["e_x0y0"][:, k - 1].mean(), long.errors["NM"]["e_x0y0"][:, k - 1].mean()
        assert full["by_length"]["mean"][RELIFTED]["e_x0y0"][k] == pytest.approx(e, rel=1e-12)
        assert printed[RELIFTED][i] == f"{e:.2f} ({e / nm:.3f})"
    assert quick["by_length"] == full["by_length"]


@pytest.mark.slow
def test_track_steps_see_the_reference_beyond(runs, reference, tractor):
    # `track_steps` (as --quick's 400) runs the first steps of the whole reference: the MPC
    # windows read the true reference past the last step run, not its last sample repeated.
    _, (full, *_) = runs
    true = tractor.make_params(mu=0.98, kappa=0.94)

    def lmpc_metrics(y_ref, steps):
        controller = lmpc(tractor, reference.dt, MPCConfig())
        return run_closed_loop(controller, tractor, y_ref, reference.x0, true, reference.dt, steps=steps).metrics

    beyond, cut = lmpc_metrics(reference.y, 12), lmpc_metrics(reference.y[:13], None)
    assert full["tracking"]["LMPC"]["steps"] == beyond["steps"] == cut["steps"] == 12
    for key in ("e_x0y0", "e_max", "mean_cost"):
        assert full["tracking"]["LMPC"][key] == pytest.approx(beyond[key], rel=1e-9, abs=1e-12), key
    assert abs(cut["mean_cost"] - beyond["mean_cost"]) > 1e-6 * beyond["mean_cost"]


def test_lmpc_nmpc_sentence_only_when_they_agree():
    metrics = {"e_x0y0": 0.01, "e_x1y1": 0.02, "e_th0": 0.001, "e_th1": 0.0003, "mean_cost": 0.3,
               "realized_cost": 0.02, "qp_failures": 0}
    config = {"mode": "quick", "model": "m", "rho": 2, "N": 48, "dt": 0.05, "train_seed": 0, "n": 1, "steps": 1,
              "seed": 1, "calibrated_params": {"mu": 0.98}, "tracking": {"scenario": "s", "plant": {"mu": 0.98}}}
    openloop = {name: dict.fromkeys(("e_x0y0", "e_x1y1", "e_theta0", "e_theta1"), 1.0) for name in MODEL_ORDER}
    # 0.0100 vs 0.0100 and 0.0003 vs 0.0003: the same errors; the costs may differ (LMPC's looser tolerance)
    same = {"NMPC": metrics, "LMPC": dict(metrics, e_x0y0=0.01004, e_th1=0.00025, mean_cost=0.31)}
    assert LMPC_IS_NMPC in summary_tables(openloop, same, config, "all")
    differ = {"NMPC": metrics, "LMPC": dict(metrics, e_th1=0.00045)}
    assert "tracking errors agree" not in summary_tables(openloop, differ, config, "all")


def test_rejects_bad_arguments(tmp_path):
    with pytest.raises(InvalidInputError, match="unknown sizes"):
        reproduce(tmp_path, n_trajectories=3)
    with pytest.raises(InvalidInputError, match="n_test"):
        reproduce(tmp_path, n_test=0)
    with pytest.raises(InvalidInputError, match="quick"):
        reproduce(tmp_path, model="checkpoints/tractor_trailer_rho2")
    (tmp_path / "file").write_text("")
    with pytest.raises(InvalidInputError, match="not a directory"):
        reproduce(tmp_path / "file")


def test_cli(tmp_path, capsys, monkeypatch):
    assert main(["reproduce", "--model", "x", "--out", str(tmp_path)]) == 2
    assert "--model applies to --quick" in capsys.readouterr().err
    assert main(["reproduce", "--quick", "--model", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err.splitlines()
    assert err[-1].startswith("kbjax: error:") and "checkpoint" in err[-1] and len(err) == 2  # the stage, the error
    assert not (tmp_path / "o").exists()

    calls = []

    def fake(out_dir, **kwargs):
        calls.append((out_dir, kwargs))
        return {"tables": "TABLES", "timing": "TIMING", "files": ["f"], "openloop": {}, "stage_s": {"load": 1.0},
                "sizes": {}, "config": {}, "tracking": {"K-BMPC": {"e_x0y0": 0.00123}, "NMPC": {"e_x0y0": 0.5}}}

    monkeypatch.setattr("kbjax.studies.reproduce.reproduce", fake)
    assert main(["reproduce", "--quick", "--seed", "2", "--out", str(tmp_path / "q")]) == 0
    assert calls == [(str(tmp_path / "q"), {"seed": 2, "quick": True, "progress": True, "model": None})]
    out = capsys.readouterr().out
    assert out.count("\n") == 1 and "K-BMPC 0.0012, NMPC 0.5000" in out and "summary.md" in out
    assert main(["reproduce", "--quick", "--out", str(tmp_path / "q"), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["tracking"]["K-BMPC"] == {"e_x0y0": 0.00123} and printed["files"] == ["f"]
