"""Studies: the TOML format, variant resolution, the paper's 22 variants, and the sweep runner (SPEC 10).

The runner tests beat a tiny study (coarse BiV, P1, one large-step cycle) as real child processes: caching,
atomic publication, failure isolation, resume from a checkpoint and a Dask LocalCluster.
"""

from __future__ import annotations

import json
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from _cases import tiny_study

from heartpatch.errors import ConfigError
from heartpatch.rundir import RunDirectory
from heartpatch.study import (
    RECORD,
    VARIANTS_DIR,
    deep_merge,
    expand_grid,
    finished_record,
    load_study,
    parse_study,
    plan_study,
    run_study,
    variant_run,
    work_dir,
)


def study_of(text: str, preset=None):
    return parse_study(tomllib.loads(text), source="test.toml", preset=preset, text=text)


# ==============================================================================================================
# format and resolution
# ==============================================================================================================
SMALL = """
[study]
healthy = "healthy"
[base.geometry]
resolution = "coarse"
[base.heartbeat]
max_cycles = 3
[presets.quick]
numerics.degree = 1
heartbeat = { max_cycles = 1 }
[variants.healthy]
group = "baseline"
[variants.fibrotic]
group = "baseline"
infarct = { kappa = 10.7 }
[variants.basic]
group = ["activation", "stiffness"]
reference = "fibrotic"
extends = "fibrotic"
patch = { kind = "transmural", activation = 0.1, fibers = "circumferential" }
"""


def test_variant_overrides_deep_merge_onto_the_base_and_the_extended_variant():
    s = study_of(SMALL)
    basic = s.variants["basic"]
    assert basic.data["geometry"] == {"resolution": "coarse"}
    assert basic.data["heartbeat"] == {"max_cycles": 3}
    assert basic.data["infarct"] == {"kappa": 10.7}  # from 'fibrotic'
    assert basic.data["patch"]["fibers"] == "circumferential"
    assert basic.groups == ("activation", "stiffness") and basic.group == "activation"
    assert basic.reference == "fibrotic" and s.healthy == "healthy"
    assert basic.traits.patch == "transmural" and basic.traits.activation == 0.1
    assert s.variants["healthy"].traits.morphology is None and s.variants["fibrotic"].traits.morphology == "acute"


def test_preset_applies_to_every_variant_last():
    s = study_of(SMALL, preset="quick")
    for v in s.variants.values():
        assert v.config["numerics"]["degree"] == 1
        assert v.config["heartbeat"]["max_cycles"] == 1
        assert v.config["geometry"]["resolution"] == "coarse"  # the base is kept where the preset is silent
    assert {v.hash for v in s.variants.values()}.isdisjoint({v.hash for v in study_of(SMALL).variants.values()})


def test_deep_merge():
    base = {"a": {"b": 1, "c": [1, 2]}, "d": 1}
    over = {"a": {"c": [3], "e": {"f": 2}}, "g": 3}
    merged = deep_merge(base, over)
    assert merged == {"a": {"b": 1, "c": [3], "e": {"f": 2}}, "d": 1, "g": 3}
    assert base == {"a": {"b": 1, "c": [1, 2]}, "d": 1}  # inputs untouched
    merged["a"]["e"]["f"] = 99
    assert over["a"]["e"]["f"] == 2  # no shared mutable values


def test_grid_expansion_is_the_cartesian_product():
    out = expand_grid({"patch.activation": [0.1, 0.5, 1.0], "patch.fibers": ["native", "circumferential"]}, "act")
    assert len(out) == 6
    names = [n for n, _, _ in out]
    assert len(set(names)) == 6 and names[0] == "act_activation-0.1_fibers-native"
    combos = {(o["patch"]["activation"], o["patch"]["fibers"]) for _, _, o in out}
    assert combos == {(a, f) for a in (0.1, 0.5, 1.0) for f in ("native", "circumferential")}
    # equal last components are disambiguated by the full path
    dup = expand_grid({"patch.activation": [1.0], "x.activation": [2.0]}, "g")
    assert dup[0][0] == "g_patch-activation-1_x-activation-2"


def test_grid_in_a_study_file():
    text = (
        SMALL
        + """
[grid]
prefix = "sweep"
group = "activation"
reference = "fibrotic"
extends = "fibrotic"
patch = { kind = "transmural" }
"patch.activation" = [0.2, 0.8]
"patch.fibers" = ["native", "longitudinal"]
"""
    )
    s = study_of(text)
    grid = [v for n, v in s.variants.items() if n.startswith("sweep_")]
    assert len(grid) == 4
    assert {(v.traits.activation, v.traits.fibers) for v in grid} == {
        (0.2, "native"),
        (0.2, "longitudinal"),
        (0.8, "native"),
        (0.8, "longitudinal"),
    }
    assert all(v.reference == "fibrotic" and v.data["infarct"] == {"kappa": 10.7} for v in grid)
    assert len({v.hash for v in s.variants.values()}) == len(s.variants)


@pytest.mark.parametrize(
    "edit, message",
    [
        (("[variants.basic]", "[variants.basic]\ngrup = 'x'"), "did you mean 'group'"),
        (("[variants.healthy]", "[variants.healthy]\nheartbeat.max_cylces = 2"), "did you mean 'max_cycles'"),
        (("[variants.basic]", "[variants.basic]\ngeometri = { resolution = 'coarse' }"), "did you mean 'geometry'"),
        (('reference = "fibrotic"', 'reference = "fibrotc"'), "did you mean 'fibrotic'"),
        (('extends = "fibrotic"', 'extends = "fibrotik"'), "did you mean 'fibrotic'"),
        (('healthy = "healthy"', 'healthy = "helthy"'), "did you mean 'healthy'"),
        (("[study]", "[study]\ntitel = 'x'"), "did you mean 'title'"),
        (("[variants.healthy]", "[variant.x]\n[variants.healthy]"), "did you mean 'variants'"),
        (("activation = 0.1,", "activation = -0.1,"), "patch.activation"),
    ],
)
def test_invalid_studies_name_the_field(edit, message):
    old, new = edit
    with pytest.raises(ConfigError, match=message):
        study_of(SMALL.replace(old, new, 1))


def test_extends_cycle_is_an_error():
    text = SMALL.replace("[variants.fibrotic]\n", "[variants.fibrotic]\nextends = 'basic'\n")
    with pytest.raises(ConfigError, match="cycle: fibrotic -> basic -> fibrotic"):
        study_of(text)


def test_unknown_preset_and_only_names():
    with pytest.raises(ConfigError, match="did you mean 'quick'"):
        study_of(SMALL, preset="quik")
    with pytest.raises(ConfigError, match="did you mean 'basic'"):
        study_of(SMALL).select(["basik"])
    with pytest.raises(ConfigError, match="paper"):
        load_study("papr")


def test_a_change_of_one_variant_changes_only_its_hash_and_those_extending_it():
    before = study_of(SMALL).variants
    after = study_of(SMALL.replace("kappa = 10.7", "kappa = 8.0")).variants
    assert before["healthy"].hash == after["healthy"].hash
    assert before["fibrotic"].hash != after["fibrotic"].hash
    assert before["basic"].hash != after["basic"].hash  # it extends 'fibrotic'
    renamed = study_of(
        SMALL.replace("[variants.healthy]", "[variants.baseline_heart]").replace(
            'healthy = "healthy"', 'healthy = "baseline_heart"'
        )
    )
    assert renamed.variants["baseline_heart"].hash == before["healthy"].hash  # the name is not physics


# ==============================================================================================================
# the paper's study (SPEC 10)
# ==============================================================================================================
# name: (label, group, reference, (morphology, patch, activation, stiffness, fibers), paper LV SV mL / SW J)
PAPER = {
    "healthy": ("Healthy", "baseline", None, (None, None, None, None, None), 66.82, 0.8948),
    "fibrotic": ("Fibrotic", "baseline", None, ("acute", None, None, None, None), 57.92, 0.6556),
    "basic": ("Basic", "activation", "fibrotic", ("acute", "transmural", 0.1, 1.0, "circumferential"), 58.26, 0.6605),
    "aligned": ("Aligned", "alignment", "fibrotic", ("acute", "transmural", 0.1, 1.0, "native"), 59.55, 0.6950),
    "longitudinal": (
        "Longitudinal",
        "alignment",
        "fibrotic",
        ("acute", "transmural", 0.1, 1.0, "longitudinal"),
        57.79,
        0.6524,
    ),
    "stiffer": (
        "Stiffer",
        "stiffness",
        "fibrotic",
        ("acute", "transmural", 0.1, 1.5, "circumferential"),
        58.16,
        0.6581,
    ),
    "softer": ("Softer", "stiffness", "fibrotic", ("acute", "transmural", 0.1, 0.5, "circumferential"), 58.39, 0.6636),
    "active_20": (
        "Active 20 %",
        "activation",
        "fibrotic",
        ("acute", "transmural", 0.2, 1.0, "circumferential"),
        59.01,
        0.6786,
    ),
    "active_30": (
        "Active 30 %",
        "activation",
        "fibrotic",
        ("acute", "transmural", 0.3, 1.0, "circumferential"),
        59.76,
        0.6971,
    ),
    "active_50": (
        "Active 50 %",
        "activation",
        "fibrotic",
        ("acute", "transmural", 0.5, 1.0, "circumferential"),
        61.11,
        0.7316,
    ),
    "active_80": (
        "Active 80 %",
        "activation",
        "fibrotic",
        ("acute", "transmural", 0.8, 1.0, "circumferential"),
        62.65,
        0.7725,
    ),
    "aligned_50": ("Aligned 50 %", "alignment", "fibrotic", ("acute", "transmural", 0.5, 1.0, "native"), 63.48, 0.7972),
    "aligned_80": ("Aligned 80 %", "alignment", "fibrotic", ("acute", "transmural", 0.8, 1.0, "native"), 65.74, 0.8629),
    "surface": ("Surface", "surface_acute", "fibrotic", ("acute", "surface", 0.1, 1.0, "epicardial"), 56.34, 0.6172),
    "active_surface": (
        "Active Surface",
        "surface_acute",
        "fibrotic",
        ("acute", "surface", 1.0, 1.0, "epicardial"),
        56.82,
        0.6289,
    ),
    "hyperactive_surface": (
        "Hyperactive Surface",
        "surface_acute",
        "fibrotic",
        ("acute", "surface", 1.5, 1.0, "epicardial"),
        57.12,
        0.6364,
    ),
    "soft_surface": (
        "Soft Surface",
        "surface_acute",
        "fibrotic",
        ("acute", "surface", 0.1, 0.5, "epicardial"),
        56.80,
        0.6443,
    ),
    "thinned_fibrotic": ("Thinned Fibrotic", "baseline", None, ("thinned", None, None, None, None), 57.43, 0.6421),
    "thin_surface": (
        "Thin Surface",
        "surface_thinned",
        "thinned_fibrotic",
        ("thinned", "surface", 0.1, 1.0, "epicardial"),
        57.53,
        0.6447,
    ),
    "active_thin_surface": (
        "Active Thin Surface",
        "surface_thinned",
        "thinned_fibrotic",
        ("thinned", "surface", 1.0, 1.0, "epicardial"),
        57.96,
        0.6552,
    ),
    "hyperactive_thin_surface": (
        "Hyperactive Thin Surface",
        "surface_thinned",
        "thinned_fibrotic",
        ("thinned", "surface", 1.5, 1.0, "epicardial"),
        58.40,
        0.6660,
    ),
    "thin_soft_surface": (
        "Thin Soft Surface",
        "surface_thinned",
        "thinned_fibrotic",
        ("thinned", "surface", 0.1, 0.5, "epicardial"),
        57.51,
        0.6443,
    ),
}


def test_paper_study_has_the_22_variants_of_spec_10():
    s = load_study("paper")
    assert sorted(s.variants) == sorted(PAPER) and len(s.variants) == 22
    assert s.healthy == "healthy"
    for name, (label, group, ref, traits, sv, sw) in PAPER.items():
        v = s.variants[name]
        t = v.traits
        assert (v.label, v.group, v.reference) == (label, group, ref), name
        assert (t.morphology, t.patch, t.activation, t.stiffness, t.fibers) == traits, name
        assert (v.paper.sv_ml, v.paper.sw_j) == (sv, sw), name
        case = v.case()
        if t.morphology == "thinned":
            assert case.infarct.thinning == pytest.approx(0.378)
        if t.patch == "surface":
            assert (case.patch.thickness, case.patch.radius) == (2.0, 30.0)  # SPEC 5 lens
    # the groups of the paper's figures
    assert {g for v in s.variants.values() for g in v.groups} == {
        "baseline",
        "activation",
        "alignment",
        "stiffness",
        "surface_acute",
        "surface_thinned",
    }
    assert set(s.fiber_stretch) == {"healthy", "fibrotic", "active_50", "surface", "longitudinal"}
    assert s.fiber_stretch_time == 0.2
    assert len({v.hash for v in s.variants.values()}) == 22


def test_paper_presets():
    from heartpatch.calibration import default_calibration_dir, load_calibration, stored_resolutions

    # every variant starts from the stored calibrated healthy heart of the resolution it runs on (SPEC 8); a
    # resolution without one falls back to another with a warning naming the command that makes it
    if "default" in stored_resolutions():
        default = load_study("paper")
    else:
        with pytest.warns(UserWarning, match="calibrate paper --resolution default --store"):
            default = load_study("paper")
    quick = load_study("paper", preset="quick")
    assert "quick" in default.presets
    for study, res in ((default, "default" if "default" in stored_resolutions() else "coarse"), (quick, "coarse")):
        cal = load_calibration(default_calibration_dir(res))
        for v in study.variants.values():
            assert {k: v.config["material"][k] for k in cal.material} == cal.material
            assert Path(v.config["activation"]["table"]).samefile(default_calibration_dir(res) / "activation.csv")
            assert v.config["circulation"]["parameters"] == cal.circulation
    for v in default.variants.values():
        assert (v.config["geometry"]["resolution"], v.config["numerics"]["degree"]) == ("default", 2)
        # the paper's dynamic problem (issue 14 item 5), from the quasi-static lead-in or the healthy heart's state
        assert v.config["heartbeat"]["mode"] == "dynamic" and v.config["heartbeat"]["lead_in"] == "quasistatic"
    for v in [*quick.variants.values(), *load_study("paper", preset="smoke").variants.values()]:
        assert v.config["heartbeat"]["mode"] == "quasistatic"
    for v in quick.variants.values():
        assert (v.config["geometry"]["resolution"], v.config["numerics"]["degree"]) == ("coarse", 2)
        assert v.config["heartbeat"]["max_cycles"] < default.variants[v.name].config["heartbeat"]["max_cycles"]
        assert 0.2 in v.config["heartbeat"]["output_times"]  # the fiber-stretch picture
        assert v.start_from is None  # a fixed budget of cycles: all from rest, like with like
    assert {n for n, v in default.variants.items() if v.start_from == "healthy"} == {
        "fibrotic",
        "basic",
        "aligned",
        "longitudinal",
        "stiffer",
        "softer",
        "active_20",
        "active_30",
        "active_50",
        "active_80",
        "aligned_50",
        "aligned_80",
    }  # the variants on the healthy heart's mesh


# ==============================================================================================================
# the result store
# ==============================================================================================================
def test_half_written_and_stale_variant_dirs_are_not_results(tmp_path):
    s = study_of(SMALL)
    vdir = tmp_path / VARIANTS_DIR
    (vdir / "healthy").mkdir(parents=True)
    variant_run(tmp_path, "healthy").metrics.write_text("{}")  # no record: e.g. copied by hand, or half-written
    assert finished_record(tmp_path, "healthy") is None
    (vdir / "fibrotic").mkdir()
    variant_run(tmp_path, "fibrotic").metrics.write_text("{}")
    (vdir / "fibrotic" / RECORD).write_text(json.dumps({"name": "fibrotic", "hash": "0" * 16, "case_hash": "x"}))
    work = work_dir(tmp_path, s.variants["basic"])
    work.mkdir()
    RunDirectory(work).checkpoint.write_bytes(b"")
    assert plan_study(s, tmp_path) == {"healthy": "run", "fibrotic": "run", "basic": "resume"}
    (vdir / "fibrotic" / RECORD).write_text(json.dumps({"name": "fibrotic", "hash": s.variants["fibrotic"].hash}))
    assert plan_study(s, tmp_path)["fibrotic"] == "cached"


# ==============================================================================================================
# the runner (real child processes)
# ==============================================================================================================
TINY = tiny_study(
    "tiny",
    """\
[variants.broken]            # forced to fail: one Newton iteration per step is never enough
group = "baseline"
reference = "fibrotic"
extends = "fibrotic"
numerics.max_iterations = 1
""",
)


def _lv(out, name):
    return variant_run(out, name).read_metrics()["metrics"]["LV"]


def _mtime(out, name):
    return variant_run(out, name).metrics.stat().st_mtime_ns


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "res"
    study = study_of(TINY)
    states = run_study(study, out, jobs=2)
    return out, study, states


@pytest.mark.slow
def test_a_failed_variant_is_isolated(tiny):
    out, study, states = tiny
    assert states["healthy"].state == "done" and states["fibrotic"].state == "done"
    assert states["broken"].state == "failed"
    assert "SolverError" in states["broken"].message and "Newton" in states["broken"].message
    assert not (out / VARIANTS_DIR / "broken").exists()  # nothing half-done is published
    fail = json.loads((out / VARIANTS_DIR / "broken.failed.json").read_text())
    assert fail["hash"] == study.variants["broken"].hash and "Newton" in fail["message"]
    for name in ("healthy", "fibrotic"):
        rec = finished_record(out, name)
        assert rec["hash"] == study.variants[name].hash and rec["wall_seconds"] > 0
        assert not work_dir(out, study.variants[name]).exists()  # the work directory became the result
        lv = _lv(out, name)
        assert lv["sv_ml"] == pytest.approx(lv["edv_ml"] - lv["esv_ml"])
    # the infarct (no active tension over a 15-30 mm disc of the LV free wall) lowers the stroke volume
    assert _lv(out, "fibrotic")["sv_ml"] < _lv(out, "healthy")["sv_ml"]


@pytest.mark.slow
def test_rerun_is_cached_and_a_changed_variant_alone_recomputes(tiny):
    out, study, _ = tiny
    before = {n: _mtime(out, n) for n in ("healthy", "fibrotic")}
    t0 = time.perf_counter()
    states = run_study(study, out, only=["healthy", "fibrotic"])
    assert time.perf_counter() - t0 < 5.0
    assert {n: s.state for n, s in states.items()} == {"healthy": "cached", "fibrotic": "cached"}
    assert {n: _mtime(out, n) for n in before} == before
    changed = study_of(TINY.replace("kappa = 10.7", "kappa = 5.0"))
    assert plan_study(changed, out) == {"healthy": "cached", "fibrotic": "run", "broken": "run"}
    sv_before = _lv(out, "fibrotic")["sv_ml"]
    states = run_study(changed, out, only=["healthy", "fibrotic"])
    assert (states["healthy"].state, states["fibrotic"].state) == ("cached", "done")
    assert _mtime(out, "healthy") == before["healthy"] and _mtime(out, "fibrotic") != before["fibrotic"]
    assert finished_record(out, "fibrotic")["hash"] == changed.variants["fibrotic"].hash
    # a softer infarct core (kappa 5 instead of 10.7) impedes filling less: the stroke volume changes
    assert _lv(out, "fibrotic")["sv_ml"] != pytest.approx(sv_before, rel=1e-6)
    assert not list((out / VARIANTS_DIR).glob("fibrotic.old-*")) and not list(
        (out / VARIANTS_DIR).glob("fibrotic.tmp-*")
    )


@pytest.mark.slow
def test_cli_runs_the_study_and_exits_nonzero_on_failure(tiny, tmp_path):
    from typer.testing import CliRunner

    from heartpatch.cli import app

    out, _, _ = tiny
    toml = tmp_path / "tiny.toml"
    toml.write_text(TINY)
    runner = CliRunner()
    res = runner.invoke(app, ["study", str(toml), "--out", str(out), "--only", "healthy", "--no-report"])
    assert res.exit_code == 0, res.output
    assert "cached" in res.output
    res = runner.invoke(app, ["study", str(toml), "--out", str(out), "--only", "healthy,broken"])
    assert res.exit_code != 0
    assert "broken" in str(res.exception) and "failed" in str(res.exception)
    assert (out / "report.html").is_file() and "Newton" in (out / "report.html").read_text()
    res = runner.invoke(app, ["study", str(toml), "--out", str(out), "--only", "nope"])
    assert res.exit_code != 0 and "no variant" in str(res.exception)


@pytest.mark.slow
def test_dask_local_cluster(tiny, tmp_path):
    """Two variants as tasks of a 2-worker Dask cluster (separate processes) give the locally computed result."""
    distributed = pytest.importorskip("distributed")
    out_local, study, _ = tiny
    out = tmp_path / "dask"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        states = run_study(study, out, scheduler=cluster.scheduler_address, only=["healthy", "broken"])
    assert states["healthy"].state == "done" and states["broken"].state == "failed"
    assert json.loads((out / "run.json").read_text())["scheduler"] == cluster.scheduler_address
    assert _lv(out, "healthy")["sv_ml"] == pytest.approx(_lv(out_local, "healthy")["sv_ml"], rel=1e-9)


@pytest.mark.slow
def test_more_cycles_resume_from_the_checkpoint(tiny):
    """Raising max_cycles keeps the physics (case hash): the run continues from the cached cycle's checkpoint."""
    out, _, _ = tiny
    two = study_of(TINY.replace("max_cycles = 1", "max_cycles = 2"))
    assert plan_study(two, out)["healthy"] == "resume"
    old = variant_run(out, "healthy").read_traces()
    states = run_study(two, out, only=["healthy"])
    assert states["healthy"].state == "done"
    summary = variant_run(out, "healthy").read_metrics()
    assert summary["cycles"] == 2
    new = variant_run(out, "healthy").read_traces()
    n = len(old["t"])
    assert len(new["t"]) > n
    for col in ("t", "p_LV", "V_LV"):  # cycle 1 is the cached one, not a recomputation
        np.testing.assert_array_equal(new[col][:n], old[col])
    assert len(summary["seconds_per_cycle"]) == 2


# ==============================================================================================================
# start_from: a variant begins at another variant's final state
# ==============================================================================================================
def test_start_from_is_checked_and_hashes_the_start():
    text = SMALL.replace("[variants.basic]\n", "[variants.basic]\nstart_from = 'healthy'\n")
    s = study_of(text)
    basic = s.variants["basic"]
    assert basic.start_from == "healthy" and basic.start_hash == s.variants["healthy"].hash
    assert basic.hash != study_of(SMALL).variants["basic"].hash
    # a change of the start state alone recomputes the variant that starts from it
    changed = study_of(text.replace("[variants.healthy]\n", "[variants.healthy]\nheartbeat.max_cycles = 5\n"))
    assert changed.variants["basic"].hash != basic.hash and changed.variants["basic"].config == basic.config
    with pytest.raises(ConfigError, match="start_from.*did you mean 'healthy'"):
        study_of(text.replace("start_from = 'healthy'", "start_from = 'helthy'"))
    surface = text.replace(
        'patch = { kind = "transmural", activation = 0.1, fibers = "circumferential" }',
        'patch = { kind = "surface", activation = 0.1 }',
    )
    with pytest.raises(ConfigError, match="start_from = 'healthy' needs the same mesh"):
        study_of(surface)
    # the mode does not change the mesh: a dynamic variant starts from the quasi-static state (the wall at rest)
    dyn = study_of(text.replace("[variants.basic]\n", "[variants.basic]\nheartbeat.mode = 'dynamic'\n"))
    assert (
        dyn.variants["basic"].start_from == "healthy" and dyn.variants["basic"].config["heartbeat"]["mode"] == "dynamic"
    )
    # a preset with start_from = false: every variant from rest
    rest = study_of(text.replace("[presets.quick]\n", "[presets.quick]\nstart_from = false\n"), preset="quick")
    assert rest.variants["basic"].start_from is None and rest.variants["basic"].start_hash is None
    assert study_of(text, preset="quick").variants["basic"].start_from == "healthy"
    loop = text.replace("[variants.healthy]\n", "[variants.healthy]\nstart_from = 'basic'\n")
    with pytest.raises(ConfigError, match="start from each other in a cycle"):
        study_of(loop)


CHAIN = TINY.replace("[variants.fibrotic]\n", '[variants.fibrotic]\nstart_from = "healthy"\n').replace(
    "[variants.broken]", '[variants.after_broken]\ngroup = "baseline"\nstart_from = "broken"\n[variants.broken]'
)


@pytest.mark.slow
def test_a_variant_starts_from_the_final_state_of_its_start(tmp_path):
    """fibrotic waits for healthy and begins at healthy's end-of-cycle state; a variant whose start fails fails."""
    s = study_of(CHAIN)
    out = tmp_path / "chain"
    states = run_study(s, out, jobs=2)
    assert states["healthy"].state == "done" and states["fibrotic"].state == "done"
    assert states["broken"].state == "failed" and states["after_broken"].state == "failed"
    assert "its start state, variant 'broken', failed" in states["after_broken"].message
    h, f = variant_run(out, "healthy").read_traces(), variant_run(out, "fibrotic").read_traces()
    assert f["t"][0] == 0.0
    for col in ("V_LV", "V_RV", "p_LV", "p_ar_sys", "blood_volume"):
        assert f[col][0] == pytest.approx(h[col][-1], rel=1e-9), col
    assert not np.allclose(h["V_LV"][-1], h["V_LV"][0])  # (the healthy run moved: a real state handed on)
    assert finished_record(out, "fibrotic")["hash"] == s.variants["fibrotic"].hash


def test_every_variant_is_validated_before_anything_runs(tmp_path):
    """A variant whose circulation period is shorter than its twitch is refused with its name; nothing is run."""
    from typer.testing import CliRunner

    from heartpatch.cli import app
    from heartpatch.errors import ConfigError

    toml = tmp_path / "bad.toml"
    toml.write_text(
        TINY.replace("[variants.fibrotic]\n", "[variants.fibrotic]\ncirculation.parameters = { T = 0.5 }\n")
    )
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["study", str(toml), "--out", str(out)])
    assert isinstance(res.exception, ConfigError) and res.exception.exit_code == 2
    msg = str(res.exception)
    # 'broken' extends 'fibrotic', so it inherits the bad period
    assert msg.startswith("2 of 3 variants of study 'tiny' are invalid:")
    assert "variant 'fibrotic': " in msg and "variant 'broken': " in msg and "variant 'healthy'" not in msg
    assert "0 < t_ed < t_es < T" in msg and not out.exists()


def test_a_start_state_replaces_start_from_and_is_hashed_by_what_it_holds(tmp_path):
    """``heartbeat.start_state`` (another run's 0D state, e.g. a coarser mesh's): the variant no longer waits for
    its start_from; its hash sees the checkpoint's 0D state, not where the file lies."""

    def checkpoint(name, x):
        path = tmp_path / name
        state = json.dumps({"cycle": 1})
        raw = np.frombuffer(state.encode(), dtype=np.uint8)
        np.savez(path, u__X=np.zeros((1, 3)), u__values=np.zeros((1, 3)), state__x=x, state__json=raw)
        return path

    x = np.linspace(1.0, 2.0, 12)
    a, b, c = checkpoint("a.npz", x), checkpoint("b.npz", x), checkpoint("c.npz", x + 1e-9)
    text = SMALL.replace("[variants.basic]\n", "[variants.basic]\nstart_from = 'healthy'\n")

    def basic(path):
        return study_of(text.replace("[variants.basic]\n", f"[variants.basic]\nheartbeat.start_state = '{path}'\n"))

    s = basic(a)
    assert s.variants["basic"].start_from is None and s.variants["basic"].start_hash is None
    assert s.variants["basic"].hash == basic(b).variants["basic"].hash  # the same state elsewhere
    from heartpatch.checkpoint import write_start_state
    from heartpatch.config.hashing import read_start_state

    alone = write_start_state(tmp_path / "x.json", x, source="a benchmark record")
    assert np.array_equal(read_start_state(alone), x)  # the floats round-trip exactly
    assert basic(alone).variants["basic"].hash == s.variants["basic"].hash  # the 0D state alone, hashed alike
    for bad, why in (("{}", "holds no 0D state"), ('{"x": []}', "not a finite vector"), ("[1", "holds no 0D state")):
        (tmp_path / "bad.json").write_text(bad)
        with pytest.raises(ConfigError, match=why):
            read_start_state(tmp_path / "bad.json")
    assert s.variants["basic"].hash != basic(c).variants["basic"].hash  # another state
    assert s.variants["basic"].hash != study_of(text).variants["basic"].hash
    assert s.variants["healthy"].hash == study_of(text).variants["healthy"].hash  # the others as they were
    with pytest.raises(ConfigError, match="start_state: file not found"):
        basic(tmp_path / "missing.npz")


def test_a_case_is_hashed_by_what_its_files_hold_not_where_they_lie(tmp_path):
    """A case's input files (here the calibrated activation table) enter its hash by their content: a checkout moved
    elsewhere, or a copy of the file, keeps every cached result and every hash in a benchmark record valid; another
    table is another case."""
    import shutil

    from heartpatch.calibration import default_calibration_dir
    from heartpatch.config import load_case
    from heartpatch.run import case_hash

    cfg = load_case(default_calibration_dir("coarse") / "healthy.toml")
    assert cfg.activation.table is not None and cfg.activation.table.is_file()
    copy = tmp_path / "elsewhere" / "activation.csv"
    copy.parent.mkdir()
    shutil.copy(cfg.activation.table, copy)
    moved = cfg.model_copy(update={"activation": cfg.activation.model_copy(update={"table": copy})})
    assert case_hash(moved) == case_hash(cfg)
    lines = copy.read_text().splitlines()
    i = next(k for k, line in enumerate(lines) if line[:1].isdigit())
    lines[i] = lines[i].rstrip() + "1"  # one more digit in one number
    copy.write_text("\n".join(lines) + "\n")
    assert case_hash(moved) != case_hash(cfg)
