"""Interrupted Monte Carlo runs resumed from their kept chunks (`montecarlo.partial`): the same
metrics as an uninterrupted run, a different run refused, a damaged chunk recomputed.

Tiny runs: LMPC at `N_p = 5` on a short planner-like reference, a few episodes of a few steps in
chunks of 2 episodes; the interruption is a progress callback raising `KeyboardInterrupt`, as
Ctrl-C does, in the process.
"""

import dataclasses
import json
import shutil

import numpy as np
import pytest
from helpers import X0, planner_like_reference

from kbjax import progress
from kbjax.cli import main
from kbjax.cli._out_folder import MANIFEST_FILE
from kbjax.errors import InvalidInputError
from kbjax.montecarlo import Batched, Randomization, Sequential, Track, run
from kbjax.montecarlo.partial import PartialRun
from kbjax.mpc import MPCConfig, lmpc
from kbjax.planning import save_reference

EPISODES, STEPS, CHUNK = 5, 4, 2
RANDOM = Randomization(noise_std=(0.002, 0.002, 1e-3, 1e-3, 0, 0))


@pytest.fixture(scope="module")
def reference(tractor):
    return planner_like_reference(tractor, X0, 2)


@pytest.fixture(scope="module")
def controller(tractor, reference):
    return lmpc(tractor, reference.dt, MPCConfig(horizon=5))


class Interrupt:
    """A progress callback that raises `KeyboardInterrupt` once `after` episode-steps are done."""

    def __init__(self, after):
        self.after, self.done = after, 0

    def __call__(self, n):
        self.done += n
        if self.done > self.after:
            raise KeyboardInterrupt


def _run(controller, reference, backend, partial=None, progress=None, seed=0):
    engine = Batched(CHUNK, segment=2) if backend == "jax" else Sequential(CHUNK)
    return run(controller, Track.of(reference, STEPS), EPISODES, seed, RANDOM, engine, progress, partial)


def _same_results(a, b):
    for field in ("x", "u", "u_plant", "cost", "iterations", "failures", "inaccurate", "qp_iterations"):
        np.testing.assert_array_equal(getattr(a.result, field), getattr(b.result, field), err_msg=field)
    for key in a.metrics:
        if not key.startswith("solve_ms"):  # the only metrics from the clock
            np.testing.assert_array_equal(a.metrics[key], b.metrics[key], err_msg=key)


@pytest.mark.parametrize("backend", ["osqp", pytest.param("jax", marks=pytest.mark.slow)])
def test_resumed_run_equals_an_uninterrupted_one(tmp_path, controller, reference, backend):
    """Interrupted in its second chunk (of 2, 2, 1 episodes; the jax backend pads the last),
    then resumed: the same arrays and metrics as a run that was never interrupted."""
    whole = _run(controller, reference, backend)
    directory = tmp_path / "partial"
    with pytest.raises(KeyboardInterrupt):
        _run(controller, reference, backend, PartialRun(directory, {"run": 1}), Interrupt(CHUNK * STEPS))
    assert sorted(p.name for p in directory.iterdir()) == ["chunk-000000.npz", "run.json"]
    partial = PartialRun(directory, {"run": 1}, resume=True)
    steps_done = []
    resumed = _run(controller, reference, backend, partial, steps_done.append)
    assert steps_done[0] == CHUNK * STEPS  # the kept chunk, counted first
    assert sum(steps_done) == EPISODES * STEPS and partial.episodes_kept() == EPISODES
    _same_results(whole, resumed)
    assert sorted(p.name for p in directory.iterdir()) == [
        "chunk-000000.npz", "chunk-000002.npz", "chunk-000004.npz", "run.json"]
    partial.remove()
    assert not directory.exists()


def test_a_different_run_is_refused_and_a_run_is_never_overwritten(tmp_path, controller, reference):
    directory = tmp_path / "partial"
    with pytest.raises(KeyboardInterrupt):
        _run(controller, reference, "osqp", PartialRun(directory, {"seed": 0, "steps": 4}), Interrupt(CHUNK * STEPS))
    with pytest.raises(InvalidInputError, match=r"another run: seed 0 there, 1 now$"):  # only what differs
        PartialRun(directory, {"seed": 1, "steps": 4}, resume=True)
    with pytest.raises(InvalidInputError, match="holds an interrupted run: continue it with --resume"):
        PartialRun(directory, {"seed": 0, "steps": 4})
    assert PartialRun(tmp_path / "fresh", {"seed": 0}, resume=True).episodes_kept() == 0  # nothing to resume


def _damage(path, how):
    if how == "unreadable":
        path.write_bytes(b"not a zip file")
        return
    data = dict(np.load(path))
    if how == "nan":
        data["x"][1, 2, 0] = np.nan
    elif how == "shape":
        data["u"] = data["u"][:, :-1]
    elif how == "episodes":
        data["x0"] = data["x0"] + 1e-9
    np.savez(path, **data)


@pytest.mark.parametrize("how", ["unreadable", "nan", "shape", "episodes"])
def test_a_damaged_chunk_is_recomputed(tmp_path, controller, reference, capsys, how):
    whole = _run(controller, reference, "osqp")
    directory = tmp_path / "partial"
    with pytest.raises(KeyboardInterrupt):
        _run(controller, reference, "osqp", PartialRun(directory, {}), Interrupt(2 * CHUNK * STEPS))
    _damage(directory / "chunk-000002.npz", how)
    capsys.readouterr()
    partial = PartialRun(directory, {}, resume=True)
    steps_done = []
    resumed = _run(controller, reference, "osqp", partial, steps_done.append)
    err = capsys.readouterr().err
    assert "chunk-000002.npz" in err and "recomputing that chunk" in err
    assert steps_done[0] == CHUNK * STEPS  # chunk 0 kept, chunk 2 run again
    _same_results(whole, resumed)


def _interrupted(directory, controller, reference, description, randomization=RANDOM, chunks=1):
    """Run into `directory` and stop after `chunks` chunks were written."""
    engine = Sequential(CHUNK)
    with pytest.raises(KeyboardInterrupt):
        run(controller, Track.of(reference, STEPS), EPISODES, 0, randomization, engine,
            Interrupt(chunks * CHUNK * STEPS), PartialRun(directory, description))


@pytest.mark.parametrize(("other", "said"), [
    pytest.param({"randomization": Randomization(mu_range=(0.89, 0.91), noise_std=RANDOM.noise_std)},
                 "mu of episode 2 is 0.89", id="mu-range"),
    pytest.param({"randomization": Randomization(kappa_range=(0.90, 0.91), noise_std=RANDOM.noise_std)},
                 "kappa of episode 2 is 0.90", id="kappa-range"),
    pytest.param({"randomization": Randomization()}, "noise_std is [0.0, 0.0, 0.0, 0.0, 0.0, 0.0] there",
                 id="noise"),
    pytest.param({"randomization": dataclasses.replace(RANDOM, input_delay=1)}, "input_delay is 1 there, 0 in this run",
                 id="delay"),
    pytest.param({"description": {"model": "another"}}, "is from another run", id="model"),
])
def test_a_chunk_of_another_run_is_refused_naming_what_differs(tmp_path, controller, reference, capsys, other,
                                                               said):
    """A chunk copied into `partial/` from a run of other draws (another --mu-range, ...) or of
    another model, its episodes' `index` and `x0` the same: named on stderr with what differs and
    recomputed, so the results are this run's, not a mix."""
    whole = _run(controller, reference, "osqp")
    mine, theirs = tmp_path / "mine", tmp_path / "theirs"
    _interrupted(mine, controller, reference, {"model": "this"})
    _interrupted(theirs, controller, reference, other.get("description", {"model": "this"}),
                 other.get("randomization", RANDOM), chunks=2)
    shutil.copy(theirs / "chunk-000002.npz", mine / "chunk-000002.npz")
    capsys.readouterr()
    resumed = _run(controller, reference, "osqp", PartialRun(mine, {"model": "this"}, resume=True))
    err = capsys.readouterr().err
    assert "chunk-000002.npz" in err and said in err and "recomputing that chunk" in err, err
    _same_results(whole, resumed)
    np.testing.assert_array_equal(resumed.table.mu, whole.table.mu)


def test_a_symlinked_partial_folder_is_refused_and_nothing_not_ours_is_removed(tmp_path, controller, reference):
    """`OUT/partial` a symbolic link: refused before anything runs, the link and its target kept;
    `remove` deletes the run's own files only, and keeps the folder if something else is in it."""
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "keep.txt").write_text("mine")
    (tmp_path / "partial").symlink_to(target)
    with pytest.raises(InvalidInputError, match="is a symbolic link"):
        PartialRun(tmp_path / "partial", {}, resume=True)
    assert (tmp_path / "partial").is_symlink() and (target / "keep.txt").read_text() == "mine"

    directory = tmp_path / "real"
    partial = PartialRun(directory, {})
    _run(controller, reference, "osqp", partial)
    (directory / "notes.txt").write_text("mine")
    partial.remove()
    assert sorted(p.name for p in directory.iterdir()) == ["notes.txt"]


@pytest.mark.slow
def test_cli_interrupt_then_resume_gives_the_same_summary(tmp_path, tractor, monkeypatch, capsys):
    """`kbjax montecarlo` interrupted after its second chunk: one line saying how to resume and no
    final outputs; `--resume` with other options refused naming them; `--resume` then writes
    the summary of an uninterrupted run (the same metrics, exactly) and removes `partial/`."""
    save_reference(tmp_path / "ref.npz", planner_like_reference(tractor, X0, 2))
    args = ["montecarlo", "--reference", str(tmp_path / "ref.npz"), "--controller", "lmpc", "--backend", "osqp",
            "--episodes", str(EPISODES), "--steps", str(STEPS), "--no-plots", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "whole")]) == 0  # one chunk of 8 episodes
    whole = json.loads((tmp_path / "whole" / "summary.json").read_text())

    out = tmp_path / "resumed"
    original = progress.Progress.update

    def interrupt(self, n=1):
        original(self, n)
        if self.done > 2 * CHUNK * STEPS:
            raise KeyboardInterrupt

    monkeypatch.setattr(progress.Progress, "update", interrupt)
    chunked = [*args, "--chunk", str(CHUNK), "--out", str(out)]
    capsys.readouterr()
    assert main(chunked) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"kbjax: interrupted; 4 of {EPISODES} episodes kept in {out / 'partial'}, continue with --resume")
    assert sorted(p.name for p in out.iterdir()) == ["partial"]
    monkeypatch.setattr(progress.Progress, "update", original)

    assert main([*chunked, "--seed", "1", "--resume"]) == 1
    assert "seed 0 there, 1 now" in capsys.readouterr().err
    assert main(chunked) == 1
    assert "--resume" in capsys.readouterr().err
    assert main([*chunked, "--resume"]) == 0
    resumed = json.loads((out / "summary.json").read_text())
    assert resumed["metrics"] == whole["metrics"]
    assert resumed["success_rate"] == whole["success_rate"] and resumed["episodes"] == EPISODES
    assert sorted(p.name for p in out.iterdir()) == [MANIFEST_FILE, "episodes.npz", "summary.json", "summary.md"]


@pytest.mark.slow
def test_robustness_interrupted_then_resumed(tmp_path, tractor, monkeypatch, capsys):
    """`kbjax robustness` interrupted in its second run keeps the first run's chunks (one
    subfolder per run under one run.json); `--resume` gives the rows of an uninterrupted study."""
    save_reference(tmp_path / "ref.npz", planner_like_reference(tractor, X0, 2))
    args = ["robustness", "--reference", str(tmp_path / "ref.npz"), "--controllers", "lmpc", "--backend", "osqp",
            "--conditions", "nominal", "delay_1", "--episodes", "2", "--steps", str(STEPS), "--horizon", "5",
            "--quiet"]
    assert main([*args, "--out", str(tmp_path / "whole")]) == 0
    out = tmp_path / "resumed"
    original = progress.Progress.update

    def interrupt(self, n=1):
        original(self, n)
        if self.done > 2 * STEPS:
            raise KeyboardInterrupt

    monkeypatch.setattr(progress.Progress, "update", interrupt)
    assert main([*args, "--out", str(out)]) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1].startswith("kbjax: interrupted; 2 of 4 episodes kept")
    assert sorted(p.name for p in (out / "partial").iterdir()) == ["nominal.lmpc", "run.json"]
    monkeypatch.setattr(progress.Progress, "update", original)
    assert main([*args, "--conditions", "nominal", "--out", str(out), "--resume"]) == 1
    assert "conditions" in capsys.readouterr().err
    assert main([*args, "--out", str(out), "--resume"]) == 0
    rows = [json.loads((d / "robustness.json").read_text())["rows"] for d in (tmp_path / "whole", out)]
    for row in rows[0] + rows[1]:
        del row["wall_s"], row["compile_s"]
    assert rows[0] == rows[1] and len(rows[0]) == 2
    assert not (out / "partial").exists()
