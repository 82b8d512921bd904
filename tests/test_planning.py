"""Reference planning: the plan against an independent numpy RK4 and polygon geometry, the
0.05 s resampling and its defect, the solver on a closed-form problem, the file, the CLI."""

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from kbjax.cli import main
from kbjax.errors import DataFileError, InvalidInputError
from kbjax.io import save_npz
from kbjax.planning import (
    REPORT_KEYS,
    SCENARIOS,
    Footprint,
    augmented_lagrangian,
    geometry,
    load_reference,
    plan,
    resample,
    save_reference,
)
from kbjax.systems import TractorTrailer

MARGIN, TOL = 0.9, 1e-6


@pytest.fixture(scope="module")
def parking():
    return plan("parking")


# --- independent references ------------------------------------------------------------------
def output_np(x, l_h=1.0, l1=6.0):
    """Eq. (2) for `x: (..., 6)` in numpy."""
    x1 = x[..., 0] - l_h * np.cos(x[..., 2]) - l1 * np.cos(x[..., 3])
    y1 = x[..., 1] - l_h * np.sin(x[..., 2]) - l1 * np.sin(x[..., 3])
    return np.concatenate([x, x1[..., None], y1[..., None]], axis=-1)


def bodies_np(y):
    """Tractor and trailer rectangles `(2, 4, 2)` at output `y (8,)`, from Footprint's docstring:
    tractor [-lH, l0 + 1] x 2.5 m from (x0, y0), trailer [-1.5, l1 - 1] x 2.5 m from (x1, y1)."""
    out = []
    for (px, py, th), (rear, front) in (((y[0], y[1], y[2]), (-1.0, 4.6)),
                                        ((y[6], y[7], y[3]), (-1.5, 5.0))):
        along, across = np.array([np.cos(th), np.sin(th)]), np.array([-np.sin(th), np.cos(th)])
        out.append([np.array([px, py]) + a * along + b * 1.25 * across
                    for a, b in ((rear, -1), (front, -1), (front, 1), (rear, 1))])
    return np.array(out)


def separation(p, q):
    """Separating-axis gap of convex polygons `p`, `q` `(4, 2)`: > 0 iff they are disjoint."""
    gap = -np.inf
    for poly in (p, q):
        for i in range(len(poly)):
            edge = poly[(i + 1) % len(poly)] - poly[i]
            axis = np.array([-edge[1], edge[0]]) / np.hypot(*edge)
            a, b = p @ axis, q @ axis
            gap = max(gap, b.min() - a.max(), a.min() - b.max())
    return gap


def check_plan(ref, scenario, rhs_np, rk4_np):
    """The properties every plan must have; returns nothing, asserts."""
    s = TractorTrailer()
    x, u = ref.x_plan, ref.u_plan
    # multiple-shooting defect, against numpy RK4 at 0.5 s and at 10 x 0.05 s
    one = rk4_np(rhs_np, x[:-1], u[:, None], ref.dt_plan)[:, -1]
    ten = rk4_np(rhs_np, x[:-1], np.repeat(u[:, None], 10, axis=1), ref.dt_plan / 10)[:, -1]
    assert np.abs(one - x[1:]).max() < TOL
    assert np.abs(ten - x[1:]).max() < TOL
    # start, goal
    np.testing.assert_array_equal(x[0], scenario.start)
    np.testing.assert_array_equal(ref.x0, scenario.start)
    np.testing.assert_allclose(x[-1], scenario.goal, atol=TOL)
    # limits with margin, at the nodes and (by convexity) at every 0.05 s sample
    for states, inputs in ((x, u), (ref.x, ref.u)):
        assert np.abs(states[:, 4]).max() <= MARGIN * math.tan(s.phi_max) + TOL
        assert np.abs(states[:, 5]).max() <= MARGIN * s.v_max + TOL
        assert np.abs(states[:, 2] - states[:, 3]).max() <= MARGIN * s.jackknife_max + TOL
        assert np.all(np.abs(inputs) <= MARGIN * np.array([s.omega_max, s.a_max]) + TOL)
    # footprints clear of the walls at the nodes and at every 0.05 s sample
    walls = geometry.box_polygons(scenario.walls)
    np.testing.assert_array_equal(ref.walls, walls)
    for y in ref.y[::2]:
        assert min(separation(b, w) for b in bodies_np(y) for w in walls) > 0
    # resampling: the nodes are samples, y = h(x)
    np.testing.assert_array_equal(ref.x[::10], x)
    np.testing.assert_allclose(ref.y, output_np(ref.x), atol=1e-12)
    # the defect at 0.05 s: nonzero, small, and for tan(phi) and v (exact under the held
    # inputs) only a tenth of the nodes' defect
    y_next = output_np(rk4_np(rhs_np, ref.x[:-1], ref.u[:, None], ref.dt)[:, -1])
    defect = np.linalg.norm(ref.y[1:] - y_next, axis=1)
    np.testing.assert_allclose([defect.max(), defect.mean()],
                               [ref.report["defect_max"], ref.report["defect_mean"]], rtol=1e-6)
    assert 1e-4 < defect.max() < 1e-2
    assert np.abs(ref.y[1:, 4:6] - y_next[:, 4:6]).max() <= ref.report["node_defect"] / 10 + 1e-14
    assert ref.report["converged"] == 1.0 and ref.report["clearance"] > 0
    assert max(ref.report[k] for k in ("node_defect", "violation", "goal_error")) < TOL


# --- the plans ---------------------------------------------------------------------------------
def test_parking_plan(parking, numpy_reference):
    check_plan(parking, SCENARIOS["parking"], *numpy_reference)
    assert parking.t[-1] == SCENARIOS["parking"].duration and parking.dt == 0.05
    assert parking.report["plan_time"] < 120


def test_parking_ends_inside_the_slot_after_reversing(parking):
    (lo_x, lo_y), (hi_x, hi_y) = SCENARIOS["parking"].target
    corners = bodies_np(parking.y[-1]).reshape(-1, 2)
    assert np.all((corners >= [lo_x, lo_y]) & (corners <= [hi_x, hi_y]))
    v = parking.x[:, 5]
    assert v.max() > 0.5 and v.min() < -0.5  # drives forward, then reverses into the slot


@pytest.mark.slow
def test_reverse_parking_plan_reverses_into_the_slot(numpy_reference):
    ref = plan("reverse_parking")
    scenario = SCENARIOS["reverse_parking"]
    check_plan(ref, scenario, *numpy_reference)
    assert len(ref.y) == 801 and ref.dt == 0.05
    (lo_x, lo_y), (hi_x, hi_y) = scenario.target
    corners = bodies_np(ref.y[-1]).reshape(-1, 2)
    assert np.all((corners >= [lo_x, lo_y]) & (corners <= [hi_x, hi_y]))
    assert ref.x[:, 5].max() <= 1e-6 and ref.x[:, 5].min() < -0.5  # reverses only
    start_corners = bodies_np(ref.y[0]).reshape(-1, 2)
    assert start_corners[:, 0].min() > hi_x and start_corners[:, 1].min() > 0  # past the slot, in the lane


@pytest.mark.slow
def test_other_scenarios(numpy_reference):
    from kbjax.planning.augmented_lagrangian import _minimize_subproblem

    lane = plan("lane_change")
    compiled = _minimize_subproblem._cached._cache_size()
    s_curve = plan("s_curve")
    assert _minimize_subproblem._cached._cache_size() == compiled  # same shapes: no recompile
    for ref in (lane, s_curve):
        check_plan(ref, SCENARIOS[ref.scenario], *numpy_reference)
    v = s_curve.x[:, 5] * s_curve.dt  # reverses (after at most a short pull forward)
    assert -v[v < 0].sum() > 30 and v[v > 0].sum() < 2


# --- the pieces --------------------------------------------------------------------------------
class _Quadratic(eqx.Module):
    """min |z - (2, 1, 0)|^2 s.t. z0 + z1 + z2 = 1, z0 - z1 <= 0.5. Both constraints are active
    and their normals orthogonal, so z = c - a (a.c - 1)/3 - b (b.c - 0.5)/2 with a = (1, 1, 1),
    b = (1, -1, 0): z = (13/12, 7/12, -2/3)."""

    def __call__(self, z):
        return ((z[0] - 2) ** 2 + (z[1] - 1) ** 2 + z[2] ** 2, jnp.array([z.sum() - 1]),
                jnp.array([z[0] - z[1] - 0.5]))


def test_augmented_lagrangian_closed_form():
    sol = augmented_lagrangian.minimize(_Quadratic(), np.array([-3.0, 5.0, 2.0]), tol=1e-10)
    assert sol.converged and sol.violation < 1e-10
    np.testing.assert_allclose(sol.z, [13 / 12, 7 / 12, -2 / 3], atol=1e-7)


def test_box_signed_distance_against_brute_force():
    rng = np.random.default_rng(0)
    boxes = np.array([[[-1.0, -2.0], [3.0, 0.5]], [[4.0, 4.0], [5.0, 9.0]]])
    p = rng.uniform(-6, 10, (2, 500))
    got = np.asarray(geometry.box_signed_distance(jnp.asarray(p), boxes))
    for b, (lo, hi) in enumerate(boxes):
        outside = np.linalg.norm(p.T - np.clip(p.T, lo, hi), axis=1)
        depth = np.minimum(p.T - lo, hi - p.T).min(axis=1)
        np.testing.assert_allclose(got[b], np.where(outside > 0, outside, -depth), atol=1e-12)


def test_discs_cover_the_footprint():
    s, fp = TractorTrailer(), Footprint()
    rng = np.random.default_rng(1)
    y = np.asarray(s.output(jnp.array([2.0, -1.0, 0.7, 0.2, 0.1, 0.5])))
    centers = np.asarray(geometry.disc_centers(s, fp, jnp.asarray(y)))  # (n_d, 2)
    _, radii, _ = geometry.discs(s, fp)
    for body in bodies_np(y):  # random convex combinations of the corners
        w = rng.dirichlet(np.ones(4), 2000)
        pts = w @ body
        dist = np.linalg.norm(pts[:, None] - centers[None], axis=2)
        assert np.all((dist <= radii[None] + 1e-12).any(axis=1))


def test_resample_is_linear_interpolation_with_held_inputs():
    rng = np.random.default_rng(2)
    x_plan, u_plan = rng.normal(size=(5, 6)), rng.normal(size=(4, 2))
    t, x, u, y = resample(TractorTrailer(), x_plan, u_plan, 0.5, 0.05)
    assert t.shape == (41,) and x.shape == (41, 6) and u.shape == (40, 2) and y.shape == (41, 8)
    np.testing.assert_allclose(t, np.linspace(0, 2.0, 41), atol=1e-15)
    for i in range(6):
        expected = np.interp(t, np.arange(5) * 0.5, x_plan[:, i])
        np.testing.assert_allclose(x[:, i], expected, atol=1e-12)
    np.testing.assert_array_equal(u[10:20], np.broadcast_to(u_plan[1], (10, 2)))
    np.testing.assert_allclose(y, output_np(x), atol=1e-12)
    with pytest.raises(InvalidInputError, match="integer"):
        resample(TractorTrailer(), x_plan, u_plan, 0.5, 0.03)


def test_plan_rejects_bad_arguments():
    with pytest.raises(InvalidInputError, match="unknown scenario 'garage'"):
        plan("garage")
    with pytest.raises(InvalidInputError, match="margin"):
        plan("parking", margin=1.5)
    with pytest.raises(InvalidInputError, match="dt_plan"):
        plan("parking", dt_plan=0.7)
    with pytest.raises(InvalidInputError, match="TractorTrailer"):
        plan("parking", system=object())


# --- the file ----------------------------------------------------------------------------------
def test_save_load_roundtrip(parking, tmp_path):
    path = tmp_path / "ref.npz"
    save_reference(path, parking)
    back = load_reference(path)
    for name in ("t", "x", "y", "u", "walls", "footprint", "x_plan", "u_plan"):
        np.testing.assert_array_equal(getattr(back, name), getattr(parking, name))
    assert back.scenario == "parking" and back.dt == 0.05 and back.dt_plan == 0.5
    assert back.report == pytest.approx(parking.report)
    assert sorted(back.report) == sorted(REPORT_KEYS)


@pytest.mark.parametrize("change, message", [
    (lambda a: a.pop("y"), r"missing y"),
    (lambda a: a.update(dt=np.float64(0.1)), "sampled every 0.1 s, expected dt = 0.05 s"),
    (lambda a: a.update(u=a["u"][:-1]), "u has shape"),
    (lambda a: a.update(walls=a["walls"][:, :3]), "walls has shape"),
    (lambda a: a["x"].__setitem__((3, 1), np.nan), "NaN/inf"),
    (lambda a: a.update(x0=a["x0"] + 1.0), "x0"),
    (lambda a: a.update(t=a["t"] * 2), "t is not"),
])
def test_load_rejects_bad_files(parking, tmp_path, change, message):
    good = tmp_path / "good.npz"
    save_reference(good, parking)
    with np.load(good) as f:
        arrays = {k: f[k].copy() for k in f.files}
    change(arrays)
    bad = tmp_path / "bad.npz"
    save_npz(bad, **arrays)
    with pytest.raises(DataFileError, match=message):
        load_reference(bad)


def test_load_rejects_missing_and_foreign_files(tmp_path):
    with pytest.raises(DataFileError, match="does not exist"):
        load_reference(tmp_path / "none.npz")
    (tmp_path / "junk.npz").write_text("not a zip")
    with pytest.raises(DataFileError, match="not a readable"):
        load_reference(tmp_path / "junk.npz")


# --- the command line (planning itself is the fixture's: the CLI is monkeypatched to it) --------
@pytest.fixture
def cli_plan(parking, monkeypatch):
    import kbjax.planning

    calls = []
    # `kbjax plan` passes the `--system` it plans for (the tractor-trailer by default).
    monkeypatch.setattr(kbjax.planning, "plan",
                        lambda scenario, system: calls.append(scenario) or (system == TractorTrailer() and parking))
    return calls


def test_cli_writes_a_loadable_file_and_a_plot(cli_plan, tmp_path, capsys):
    out, fig = tmp_path / "ref.npz", tmp_path / "ref.png"
    assert main(["plan", "--scenario", "parking", "--out", str(out), "--plot", str(fig)]) == 0
    assert cli_plan == ["parking"]
    ref = load_reference(out)
    np.testing.assert_array_equal(ref.y, load_reference(out).y)
    printed = capsys.readouterr().out
    assert "dynamic defect at 0.05 s: max" in printed and "planned in" in printed
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_errors_are_one_line(cli_plan, parking, tmp_path, capsys, monkeypatch):
    assert main(["plan", "--out", str(tmp_path / "missing" / "ref.npz")]) == 1
    out = str(tmp_path / "ref.npz")
    assert main(["plan", "--out", out, "--plot", str(tmp_path / "ref.xyz")]) == 1
    import dataclasses

    import kbjax.planning

    failed = dataclasses.replace(parking, report={**parking.report, "converged": 0.0})
    monkeypatch.setattr(kbjax.planning, "plan", lambda scenario, system: failed)
    assert main(["plan", "--out", str(tmp_path / "ref.npz")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("kbjax: error: ") for line in err)
    assert "does not exist" in err[0] and "suffix" in err[1] and "did not converge" in err[2]
    assert not (tmp_path / "ref.npz").exists() and cli_plan == []
    with pytest.raises(SystemExit):
        main(["plan", "--scenario", "garage", "--out", str(tmp_path / "ref.npz")])
