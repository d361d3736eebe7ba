"""heartpatch design (issue 17): the schema, sampling, GP surrogates, Sobol' indices, inverse design, Pareto front
and the adaptive loop on analytic models standing in for a run; patch.fiber_angle on a mesh; one real tiny
design end to end through the study runner."""

from __future__ import annotations

import json
import math
import time
import tomllib

import numpy as np
import pytest
from _cases import FAST_BEATS, tiny_case
from pydantic import ValidationError

from heartpatch.config import PatchSpec
from heartpatch.design import (
    GP,
    Input,
    Point,
    Space,
    Surrogate,
    design_points,
    inverse_design,
    non_dominated,
    pareto_front,
    parse_design,
    parse_output,
    run_adaptive,
    sobol_indices,
    unit_design,
)
from heartpatch.design.spec import SamplingSpec
from heartpatch.errors import ConfigError

#: the patched heart of both designs here (after their [base] sections) and its first design variable
PATCHED = """\
[base.infarct]
morphology = "acute"
[base.patch]
kind = "transmural"
activation = 0.5
fiber_angle = 0.0
[[variable]]
key = "patch.activation"
bounds = [0.1, 0.9]
"""

BASE = (
    """
[design]
name = "t"
[base.geometry]
resolution = "coarse"
"""
    + PATCHED
    + """\
[[variable]]
key = "patch.fiber_angle"
bounds = [0.0, 90.0]
[[uncertain]]
key = "infarct.kappa"
dist = "lognormal"
median = 10.7
sigma = 0.3
[[objective]]
output = "FR(SW)"
[[objective]]
output = "patch.activation"
sense = "min"
[[constraint]]
output = "D(EDV)"
min = 0.0
[inverse]
minimize = "patch.activation"
target = "FR(SW)"
at_least = 0.5
[[check]]
name = "basic"
at = { "patch.activation" = 0.1 }
[presets.quick]
numerics.degree = 1
sampling = { initial = 4, budget = 6 }
"""
)


def design_of(text: str, preset=None):
    return parse_design(tomllib.loads(text), source="t.toml", preset=preset, text=text)


# ==============================================================================================================
# the schema
# ==============================================================================================================
def test_a_design_resolves_its_inputs_outputs_and_preset():
    d = design_of(BASE, preset="quick")
    assert d.space.keys == ["patch.activation", "patch.fiber_angle", "infarct.kappa"]
    kappa = d.space.inputs[2]
    assert kappa.kind == "uncertain" and kappa.nominal == pytest.approx(10.7)
    assert (kappa.lo, kappa.hi) == pytest.approx((10.7 * math.exp(-0.9), 10.7 * math.exp(0.9)))
    assert d.space.inputs[0].nominal == 0.5  # the base case's value
    assert [o.name for o in d.outputs] == ["FR(SW)", "D(EDV)"]
    assert d.base["numerics"]["degree"] == 1 and (d.sampling.initial, d.sampling.budget) == (4, 6)
    case = d.case_of({"patch.activation": 0.3, "infarct.kappa": 5.0})
    assert case["patch"] == {"kind": "transmural", "activation": 0.3, "fiber_angle": 0.0}
    assert case["infarct"]["kappa"] == 5.0 and d.base["infarct"] == {"morphology": "acute"}


@pytest.mark.parametrize(
    "edit, message",
    [
        (("bounds = [0.1, 0.9]", "bounds = [0.9, 0.1]"), "lo < hi"),
        (('key = "patch.activation"', 'key = "patch.activaton"'), "did you mean 'activation'"),
        (("bounds = [0.1, 0.9]", "bounds = [0.1, 20.0]"), "patch.activation"),  # the case's own range: <= 10
        (('key = "patch.fiber_angle"', 'key = "numerics.max_iterations"'), "integer case key"),
        (('key = "patch.fiber_angle"', 'key = "geometry.resolution"'), "not a numeric case key"),
        (('key = "patch.fiber_angle"', 'key = "patch.activation"'), "given twice"),
        (("sigma = 0.3", "sd = 0.3"), "lognormal distribution needs median, sigma"),
        (('dist = "lognormal"', 'dist = "gamma"'), "dist"),
        (('output = "D(EDV)"', 'output = "D(EDVV)"'), "unknown metric"),
        (('minimize = "patch.activation"', 'minimize = "infarct.kappa"'), "must be a design variable"),
        (('"patch.activation" = 0.1 }', '"patch.activation" = 2.0 }'), "outside its bounds"),
        (("[[check]]", "[[checks]]"), "unknown key 'checks'"),
        (("fiber_angle = 0.0", 'fiber_angle = 0.0\nfibers = "circumferential"'), "both set the patch fibres"),
        (("[inverse]", "[sampling]\ninitial = 8\nbudget = 4\n[inverse]"), "below sampling.initial"),
    ],
)
def test_invalid_designs_name_the_problem(edit, message):
    with pytest.raises(ConfigError, match=message):
        design_of(BASE.replace(*edit))


def test_a_design_needs_an_infarct_and_a_patch_and_a_known_preset():
    with pytest.raises(ConfigError, match="base.patch"):
        design_of(BASE.replace('[base.patch]\nkind = "transmural"\nactivation = 0.5\nfiber_angle = 0.0\n', ""))
    with pytest.raises(ConfigError, match="no preset 'quik'"):
        design_of(BASE, preset="quik")


def test_fiber_angle_and_fibers_are_exclusive_and_transmural_only():
    with pytest.raises(ValidationError, match="both set the patch fibres"):
        PatchSpec(fibers="longitudinal", fiber_angle=90.0)
    with pytest.raises(ValidationError, match="transmural patches only"):
        PatchSpec(kind="surface", fiber_angle=10.0)
    with pytest.raises(ValidationError):
        PatchSpec(fiber_angle=120.0)
    assert PatchSpec(fiber_angle=0.0).fiber_orientation == "circumferential"
    assert PatchSpec(fiber_angle=90.0).fiber_orientation == "longitudinal"
    assert PatchSpec(fiber_angle=30.0).fiber_orientation == "helix 30 deg"
    assert PatchSpec(fibers="native").fiber_helix_angle is None and PatchSpec().fiber_helix_angle == 0.0
    assert PatchSpec(fibers="longitudinal").fiber_helix_angle == 90.0


def test_outputs():
    assert parse_output("FR(SW)").name == "FR(SW)" and parse_output("fr( sw_j )".upper()).kind == "fr"
    o = parse_output("D(RV.edv_ml)")
    assert (o.name, o.kind, o.chamber, o.metric) == ("D(RV.EDV)", "diff", "RV", "edv_ml")
    m = lambda v: {"values": {"LV": {"sw_j": v}}, "u": {"LV": {"sw_j": 0.01}}}  # noqa: E731
    fr, u = parse_output("FR(SW)").evaluate(m(0.7), m(0.6), m(0.8))
    assert fr == pytest.approx(0.5) and u == pytest.approx((0.01 + 0.5 * 0.01 + 0.5 * 0.01) / 0.2)
    assert parse_output("D(SW)").evaluate(m(0.7), m(0.6), None) == pytest.approx((0.1, 0.02))
    assert parse_output("FR(SW)").evaluate(m(0.7), None, m(0.8)) == (None, None)
    with pytest.raises(ConfigError):
        parse_output("XX(SW)")


def test_shipped_designs_validate():
    from pathlib import Path

    from heartpatch.design import load_design

    root = Path(__file__).resolve().parents[1] / "designs"
    d = load_design(root / "patch_activation_fiber.toml", preset="quick")
    assert d.space.keys == ["patch.activation", "patch.fiber_angle", "patch.stiffness"]
    assert d.base["geometry"]["resolution"] == "coarse" and not d.start_from_healthy
    assert {c.name for c in d.checks} >= {"basic", "longitudinal", "stiffer"}
    smoke = load_design(root / "patch_activation_fiber.toml", preset="smoke")
    assert smoke.base["numerics"]["degree"] == 1 and smoke.sampling.budget == 6
    u = load_design(root / "infarct_uncertainty.toml")
    assert [i.kind for i in u.space.inputs] == ["variable", "uncertain", "uncertain", "uncertain"]


# ==============================================================================================================
# sampling
# ==============================================================================================================
@pytest.mark.parametrize("method", ["sobol", "lhs"])
def test_samples_fill_the_box(method):
    sp = Space((Input("a", 0.1, 0.9), Input("b", -90.0, 90.0), Input("c", 2.0, 3.0)))
    X = design_points(sp, 32, method, seed=3)
    assert X.shape == (32, 3) and np.all(X >= sp.lo) and np.all(X <= sp.hi)
    U = sp.to_unit(X)
    for k in range(3):  # one point in each of the 32 strata of every axis (LHS; Sobol' for n = 2^5)
        assert sorted(np.floor(U[:, k] * 32).astype(int)) == list(range(32))
    np.testing.assert_array_equal(X, design_points(sp, 32, method, seed=3))  # deterministic
    assert not np.array_equal(X, design_points(sp, 32, method, seed=4))


def test_distributions_are_truncated_to_their_support():
    n = Input("k", 4.0, 20.0, "uncertain", "normal", {"mean": 10.0, "sd": 3.0})
    ln = Input("l", 5.0, 25.0, "uncertain", "lognormal", {"median": 10.7, "sigma": 0.4})
    q = unit_design(4096, 1, "sobol", 0)[:, 0]
    for inp, med in ((n, 10.0), (ln, 10.7)):
        x = inp.ppf(q)
        assert x.min() >= inp.lo and x.max() <= inp.hi
        assert inp.median() == pytest.approx(med, rel=0.03)  # truncation shifts the median a little
    x = n.ppf(q)
    assert np.mean(np.abs(x - 10.0) < 3.0) == pytest.approx(0.68 / 0.9545, abs=0.02)  # 1 sd of a 2-sd truncation


# ==============================================================================================================
# the surrogate
# ==============================================================================================================
def _smooth(X):
    return np.sin(3.0 * X[:, 0]) + 0.5 * X[:, 1] ** 2


def test_gp_reaches_its_loo_error_on_an_analytic_function_and_the_loo_formula_is_exact():
    sp = Space((Input("x", 0.0, 1.0), Input("y", -1.0, 1.0)))
    X = design_points(sp, 32, "sobol", 0)
    gp = GP(sp.to_unit(X), _smooth(X))
    q = gp.quality()
    assert q.relative < 0.01 and q.q2 > 0.999
    Xt = design_points(sp, 200, "sobol", 99)
    err = gp.predict(sp.to_unit(Xt)) - _smooth(Xt)
    assert np.sqrt(np.mean(err**2)) < 3 * q.loo_rmse  # the LOO error states the held-out error
    # the closed-form LOO equals the posterior of the other points (hyperparameters and normalisation fixed)
    pred, sd = gp.loo()
    U, y = sp.to_unit(X), _smooth(X)
    mean, scale = y.mean(), y.std()
    K = gp.kernel(U) + np.diag(gp.alpha)
    for i in (0, 7, 31):
        keep = np.arange(len(X)) != i
        k = K[i, keep]
        mu = mean + scale * k @ np.linalg.solve(K[np.ix_(keep, keep)], (y[keep] - mean) / scale)
        var = K[i, i] - k @ np.linalg.solve(K[np.ix_(keep, keep)], k)
        assert pred[i] == pytest.approx(mu, abs=1e-8) and sd[i] == pytest.approx(scale * np.sqrt(var), rel=1e-6)


def test_run_uncertainty_enters_as_noise():
    """A run whose value is uncertain (u) is not interpolated: an outlier with a large u barely moves the fit."""
    sp = Space((Input("x", 0.0, 1.0),))
    X = design_points(sp, 16, "sobol", 0)
    f = np.sin(3 * X[:, 0])
    y = f.copy()
    y[5] += 0.5
    u = np.zeros(len(X))
    u[5] = 0.5
    exact, noisy = GP(sp.to_unit(X), y), GP(sp.to_unit(X), y, u=u)
    Xt = design_points(sp, 100, "sobol", 5)
    ft = np.sin(3 * Xt[:, 0])
    assert np.abs(exact.predict(sp.to_unit(Xt)) - ft).max() > 0.3  # interpolates the outlier
    assert np.abs(noisy.predict(sp.to_unit(Xt)) - ft).max() < 0.01


def _ishigami(X, a=7.0, b=0.1):
    return np.sin(X[:, 0]) + a * np.sin(X[:, 1]) ** 2 + b * X[:, 2] ** 4 * np.sin(X[:, 0])


@pytest.mark.slow
def test_sobol_indices_of_the_ishigami_function_on_its_surrogate():
    """Analytic S1 = (0.314, 0.442, 0), ST = (0.558, 0.442, 0.244) within the bootstrap intervals."""
    a, b = 7.0, 0.1
    V = a**2 / 8 + b * math.pi**4 / 5 + b**2 * math.pi**8 / 18 + 0.5
    V1 = 0.5 * (1 + b * math.pi**4 / 5) ** 2
    V2 = a**2 / 8
    V13 = b**2 * math.pi**8 * (1 / 18 - 1 / 50)
    S1 = np.array([V1 / V, V2 / V, 0.0])
    ST = np.array([(V1 + V13) / V, V2 / V, V13 / V])
    assert S1 == pytest.approx([0.3139, 0.4424, 0.0], abs=1e-3) and ST == pytest.approx(
        [0.5576, 0.4424, 0.2437], abs=1e-3
    )
    sp = Space(tuple(Input(f"x{i}", -math.pi, math.pi) for i in range(3)))
    X = design_points(sp, 256, "sobol", 0)
    sur = Surrogate(sp, X, {"y": _ishigami(X)}, restarts=0)
    assert sur.quality()["y"].q2 > 0.95
    s = sobol_indices(lambda Z: sur.predict(Z), sp, n=4096, bootstrap=100, seed=0)["y"]
    assert np.all(np.abs(np.array(s["S1"]) - S1) <= np.array(s["S1_conf"]))
    assert np.all(np.abs(np.array(s["ST"]) - ST) <= np.array(s["ST_conf"]))


# ==============================================================================================================
# inverse design and Pareto front
# ==============================================================================================================
def _gain(X):
    """FR-like response: activation x cos(fibre angle - 30 deg); and a 'filling' output falling with angle."""
    return {"fr": X[:, 0] * np.cos(np.deg2rad(X[:, 1] - 30.0)), "fill": 20.0 - X[:, 1]}


SP2 = Space((Input("patch.activation", 0.0, 1.0), Input("patch.fiber_angle", 0.0, 90.0)))


def test_inverse_design_finds_the_known_optimum():
    r = inverse_design(_gain, SP2, "patch.activation", ("fr", 0.5, None), candidates=1024)
    assert r.feasible
    assert r.x == pytest.approx([0.5, 30.0], abs=2e-3) and r.predicted["fr"] >= 0.5 - 1e-6
    # a constraint moves it: fibre angle <= 20 deg costs 0.5 / cos(10 deg) activation
    r = inverse_design(_gain, SP2, "patch.activation", ("fr", 0.5, None), [("fill", 0.0, None)], candidates=1024)
    assert r.x == pytest.approx([0.5 / math.cos(math.radians(10.0)), 20.0], abs=2e-3)
    r = inverse_design(_gain, SP2, "patch.activation", ("fr", 1.5, None), candidates=1024)
    assert not r.feasible and r.x is None and r.best_target == pytest.approx(1.0, abs=0.01)


def test_pareto_front_of_a_known_bi_objective():
    assert list(non_dominated(np.array([[1, 1], [2, 0.5], [2, 2], [0.5, 3], [3, 0.1]]), ("min", "min"))) == [3, 0, 1, 4]
    sp = Space((Input("x", 0.0, 1.0), Input("y", 0.0, 1.0)))
    zdt1 = lambda X: {"f2": 1.0 + 9.0 * X[:, 1] - np.sqrt(X[:, 0] / (1.0 + 9.0 * X[:, 1]))}  # noqa: E731
    pf = pareto_front(zdt1, sp, [("x", "min"), ("f2", "min")], candidates=8192)
    f1, f2 = pf["front"][:, 0], pf["front"][:, 1]
    assert len(f1) > 20 and f1.min() < 0.02 and f1.max() > 0.9
    inner = f1 > 0.05  # (at its very end the sampled front holds a few designs of least f1 at any y)
    assert inner.sum() > 15
    np.testing.assert_allclose(f2[inner], 1.0 - np.sqrt(f1[inner]), atol=0.02)  # the analytic front (y = 0)
    pf = pareto_front(zdt1, sp, [("x", "min"), ("f2", "min")], [("f2", 0.5, None)], candidates=4096)
    assert pf["front"][:, 1].min() >= 0.5 - 1e-8


# ==============================================================================================================
# the adaptive loop (an analytic model standing in for a run)
# ==============================================================================================================
def _analytic_evaluator(f, calls):
    def evaluate(X, kind, rnd):
        calls.append(len(X))
        return [
            Point(list(map(float, x)), kind, rnd, f"p{len(calls)}-{i}", y={"y": float(f(x[None])[0])}, u={"y": 0.0})
            for i, x in enumerate(X)
        ]

    return evaluate


def test_adaptive_sampling_stops_at_the_tolerance():
    sp = Space((Input("x", 0.0, 1.0), Input("y", -1.0, 1.0)))
    calls = []
    s = SamplingSpec(initial=6, batch=3, budget=60, tolerance=0.01, candidates=512)
    hist, sur = run_adaptive(sp, ["y"], _analytic_evaluator(_smooth, calls), s)
    assert hist.stop == "tolerance" and len(hist.points) < 60
    assert sur.quality()["y"].relative <= 0.01
    assert hist.rounds[-1]["decision"] == "tolerance" and "held_out_next" in hist.rounds[0]
    assert calls[0] == 6 and all(c == 3 for c in calls[1:])
    again, _ = run_adaptive(sp, ["y"], _analytic_evaluator(_smooth, []), s)
    assert [p.x for p in again.points] == [p.x for p in hist.points]  # deterministic: a re-run hits the cache


def test_adaptive_sampling_stops_at_the_budget_and_spreads_its_batches():
    sp = Space((Input("x", -math.pi, math.pi), Input("y", -math.pi, math.pi), Input("z", -math.pi, math.pi)))
    calls = []
    s = SamplingSpec(initial=8, batch=4, budget=18, tolerance=1e-4, candidates=256)
    hist, _ = run_adaptive(sp, ["y"], _analytic_evaluator(_ishigami, calls), s)
    assert hist.stop == "budget" and len(hist.points) == 18 and calls == [8, 4, 4, 2]
    X = np.array([p.x for p in hist.points])
    d = np.linalg.norm(X[:, None] - X[None], axis=-1) + np.eye(len(X)) * 1e9
    assert d.min() > 0.1  # the kriging believer never picks a point twice nor crowds one batch


def test_the_pipeline_verifies_the_inverse_design_and_checks_the_surrogate(tmp_path):
    """run_design with an analytic model standing in for the study runner: the inverse design of FR >= 0.5 is
    the known optimum, its verification run and the checks agree with the surrogate, the report is written."""
    from heartpatch.design import run_design
    from heartpatch.design.report import REPORT_HTML

    text = BASE.replace('"FR(SW)"', '"FR(SV)"').replace('output = "D(EDV)"\nmin = 0.0', 'output = "D(EDV)"\nmin = -1.0')
    d = design_of(
        text.replace(
            "[presets.quick]",
            "[sampling]\ninitial = 16\nbatch = 4\nbudget = 24\ncandidates = 512\nsobol_n = 512\nbootstrap = 20\n"
            "[presets.quick]",
        )
    )
    kinds = []

    def model(x):  # FR(SV) rises with activation, falls with the fibre angle, barely depends on kappa
        return {"FR(SV)": x[0] * np.cos(np.deg2rad(x[1]) / 2) + 0.001 * x[2], "D(EDV)": 1.0 - x[1] / 90.0}

    def evaluate(X, kind, rnd, labels=None):
        kinds.append(kind)
        per_row = [kind] * len(X) if isinstance(kind, str) else kind
        return [
            Point(
                list(map(float, x)),
                per_row[i],
                rnd,
                f"p{i}",
                (labels or [""] * len(X))[i],
                y=model(x),
                u={"FR(SV)": 1e-4, "D(EDV)": 1e-4},
            )
            for i, x in enumerate(X)
        ]

    res = run_design(d, tmp_path, evaluator=evaluate)
    # the verification run and the checks in one call: they share the jobs (no round with an idle one)
    assert kinds[0] == "initial" and kinds[-1] == ["verify"] + ["check"] * len(d.checks) and len(d.checks) > 0
    inv = res["inverse"]
    nominal_kappa = d.space.nominal[2]
    assert inv["feasible"] and inv["x"]["patch.fiber_angle"] == pytest.approx(0.0, abs=1.0)
    assert inv["x"]["patch.activation"] == pytest.approx(0.5 - 0.001 * nominal_kappa, abs=0.01)
    ver = inv["verification"]["outputs"]["FR(SV)"]
    assert ver["agrees"] and inv["verification"]["meets_target"] in (True, False)
    assert abs(ver["direct"] - 0.5) < 0.01
    assert res["checks"][0]["outputs"]["FR(SV)"]["agrees"]
    st = res["sobol"]["FR(SV)"]["ST"]
    assert st[2] < 0.01 < st[1] < st[0]  # kappa matters least, activation most
    assert (tmp_path / REPORT_HTML).is_file() and "verification" in (tmp_path / REPORT_HTML).read_text().lower()


# ==============================================================================================================
# patch.fiber_angle on a mesh
# ==============================================================================================================
@pytest.fixture(scope="module")
def biv(biv_coarse):
    from heartpatch.microstructure import compute_fibers

    return biv_coarse, compute_fibers(biv_coarse)


def test_fiber_angle_0_and_90_are_the_circumferential_and_longitudinal_patch_fibres(biv):
    from heartpatch import fields
    from heartpatch import tissue as T
    from heartpatch.config import InfarctSpec

    g, ms = biv
    for angle, named in ((0.0, "circumferential"), (90.0, "longitudinal")):
        a = T.build_tissue(g, ms, InfarctSpec(), PatchSpec(fiber_angle=angle))
        b = T.build_tissue(g, ms, InfarctSpec(), PatchSpec(fibers=named))
        for n in ("e_f", "e_s", "e_n"):
            np.testing.assert_array_equal(getattr(a, n).x.array, getattr(b, n).x.array)
    t = T.build_tissue(g, ms, InfarctSpec(), PatchSpec(fiber_angle=45.0))
    ef = fields.nodal_values(t.e_f)
    phi = T.fibrosis_profile(fields.nodal_values(t.distance), 15.0, 30.0)
    core = phi == 1.0
    assert core.sum() > 5
    ec, el = fields.nodal_values(ms.e_c)[core], fields.nodal_values(ms.e_l)[core]
    c = math.cos(math.radians(45.0))
    np.testing.assert_allclose(np.einsum("ij,ij->i", ef[core], ec), c, atol=1e-10)
    np.testing.assert_allclose(np.einsum("ij,ij->i", ef[core], el), c, atol=1e-10)
    healthy = phi == 0.0
    np.testing.assert_allclose(ef[healthy], fields.nodal_values(ms.e_f)[healthy], atol=1e-12)


# ==============================================================================================================
# a real tiny design end to end (the coarse heart, one large-step beat per run)
# ==============================================================================================================
TINY = (
    """
[design]
name = "tiny"
start_from_healthy = false   # one beat each from rest: healthy, fibrotic and patched compare like with like
"""
    + tiny_case(None, base=True, heartbeat=FAST_BEATS)
    + PATCHED
    + """\
[[objective]]
output = "FR(SV)"
[[objective]]
output = "patch.activation"
sense = "min"
[inverse]
minimize = "patch.activation"
target = "FR(SV)"
at_least = 0.3
[sampling]
initial = 3
batch = 1
budget = 3
sobol_n = 256
bootstrap = 20
candidates = 128
[[check]]
name = "basic"
label = "Basic"
at = { "patch.activation" = 0.1 }
"""
)


@pytest.mark.slow
def test_a_tiny_design_end_to_end(tmp_path, env):
    from typer.testing import CliRunner

    from heartpatch.cli import app
    from heartpatch.design.analysis import RESULTS_JSON
    from heartpatch.design.report import REPORT_HTML
    from heartpatch.design.runner import POINTS_JSON

    toml = tmp_path / "tiny.toml"
    toml.write_text(TINY)
    out = tmp_path / "out"
    runner = CliRunner()
    res = runner.invoke(app, ["design", str(toml), "--out", str(out), "--jobs", "2"])
    assert res.exit_code == 0, (res.output, res.exception)
    points = json.loads((out / POINTS_JSON).read_text())["points"]
    train = [p for p in points if p["kind"] == "initial"]
    assert len(train) == 3 and all(p["state"] == "done" for p in points)
    by_act = sorted((p["x"][0], p["y"]["FR(SV)"]) for p in train)
    assert by_act[-1][1] > by_act[0][1]  # a more active patch recovers more stroke volume
    study = json.loads((out / "study.json").read_text())
    names = {v["name"] for v in study["variants"]}
    assert {"healthy", "fibrotic"} <= names and sum(n.startswith("pt-") for n in names) >= 4
    results = json.loads((out / RESULTS_JSON).read_text())
    assert set(results["sobol"]["FR(SV)"]) >= {"S1", "ST", "S1_conf", "ST_conf"}
    assert results["sobol"]["FR(SV)"]["ST"][0] == pytest.approx(1.0, abs=0.2)  # one input explains it all (N = 256)
    check = results["checks"][0]["outputs"]["FR(SV)"]
    assert check["direct"] is not None and check["agrees"] is not None
    if results["inverse"]["feasible"]:
        assert results["inverse"]["verification"]["outputs"]["FR(SV)"]["direct"] is not None
    html = (out / REPORT_HTML).read_text()
    for section in ("Surrogate quality", "Global sensitivity", "Inverse design", "Pareto front", "Basic"):
        assert section in html
    # a re-run finds every point in the study runner's cache and gives the same answers
    t0 = time.perf_counter()
    res = runner.invoke(app, ["design", str(toml), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert time.perf_counter() - t0 < 60
    assert json.loads((out / POINTS_JSON).read_text())["points"] == points
    res = runner.invoke(app, ["design", "report", str(out)])
    assert res.exit_code == 0 and (out / REPORT_HTML).is_file()


def test_the_design_command_names_what_is_missing(tmp_path):
    from typer.testing import CliRunner

    from heartpatch.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["design", "report"])
    assert isinstance(res.exception, ConfigError) and "results directory" in str(res.exception)
    res = runner.invoke(app, ["design", "report", str(tmp_path)])
    assert isinstance(res.exception, ConfigError) and "not a design results directory" in str(res.exception)
    toml = tmp_path / "d.toml"
    toml.write_text(BASE)
    res = runner.invoke(app, ["design", str(toml)])
    assert isinstance(res.exception, ConfigError) and "--out" in str(res.exception)
    toml.write_text(BASE.replace("[[uncertain]]", "[[uncertan]]"))
    res = runner.invoke(app, ["design", str(toml), "--out", str(tmp_path / "o")])
    assert isinstance(res.exception, ConfigError) and "uncertan" in str(res.exception)
    assert not (tmp_path / "o" / "variants").exists()  # nothing ran
