"""Mesh convergence numerics (heartpatch.convergence): Richardson extrapolation, observed order, GCI, and the
choice of the cheapest mesh whose fractional recoveries are within tolerance of the converged ones."""

from __future__ import annotations

import math

import pytest

from heartpatch.convergence import (
    SAFETY_ASSUMED,
    SAFETY_OBSERVED,
    mesh_size,
    pick_resolution,
    richardson,
)


@pytest.mark.parametrize("p", [1.0, 1.5, 2.0, 3.0])
def test_richardson_recovers_the_limit_and_the_order_of_an_exact_power_law(p):
    h = [0.5, 0.31, 0.17]  # refinement ratios that differ, as on unstructured meshes
    m = [5.0 - 3.0 * x**p for x in h]
    e = richardson(h, m)
    assert e.status == "richardson"
    assert e.order == pytest.approx(p, rel=1e-8)
    assert e.value == pytest.approx(5.0, rel=1e-10)
    for x, u in zip(m, e.uncertainty, strict=True):
        assert u == pytest.approx(SAFETY_OBSERVED * abs(x - 5.0), rel=1e-8)


def test_the_uncertainties_follow_the_order_the_meshes_were_given_in():
    h = [0.17, 0.5, 0.31]
    m = [7.0 + 2.0 * x**2 for x in h]
    e = richardson(h, m)
    assert e.value == pytest.approx(7.0)
    assert e.uncertainty[1] > e.uncertainty[2] > e.uncertainty[0]  # coarsest (0.5) has the largest error


def test_four_meshes_use_the_three_finest():
    h = [1.0, 0.5, 0.25, 0.125]
    m = [10.0, 9.0 + 0.5, 9.0 + 0.125, 9.0 + 0.03125]  # the coarsest is outside the asymptotic range
    e = richardson(h, m)
    assert e.order == pytest.approx(2.0) and e.value == pytest.approx(9.0)
    assert e.uncertainty[0] == pytest.approx(SAFETY_OBSERVED * 1.0)


def test_an_oscillating_sequence_is_not_extrapolated_and_is_bounded_by_its_spread():
    e = richardson([0.4, 0.2, 0.1], [1.0, 1.2, 1.1])
    assert e.status == "oscillatory" and e.value is None and e.order is None
    assert e.uncertainty[2] == pytest.approx(0.2)  # 0 from the finest + spread 0.2
    assert e.uncertainty[0] == pytest.approx(0.1 + 0.2)


def test_two_meshes_assume_the_order_with_the_larger_safety_factor():
    e = richardson([0.2, 0.1], [1.3, 1.075], assumed_order=2.0)
    assert e.status == "assumed order" and e.order is None
    assert e.value == pytest.approx(1.0)
    assert e.uncertainty[1] == pytest.approx(SAFETY_ASSUMED * 0.075)


def test_an_implausible_observed_order_falls_back_to_the_assumed_one():
    h = [0.4, 0.2, 0.1]
    # differences 0.1 then 1e-6: an 'order' of ~17, far outside the plausible range
    e = richardson(h, [1.1000010, 1.0000010, 1.0000000])
    assert e.status == "assumed order" and "outside" in e.note


def test_a_converged_sequence_and_bad_input():
    e = richardson([0.4, 0.2, 0.1], [2.0, 2.0, 2.0])
    assert e.status == "converged" and e.value == 2.0 and e.uncertainty == (0.0, 0.0, 0.0)
    assert richardson([0.3], [1.0]).status == "one mesh"
    assert richardson([0.3, 0.2], [1.0, math.nan]).status == "missing"
    with pytest.raises(ValueError):
        richardson([0.3, 0.3], [1.0, 2.0])
    with pytest.raises(ValueError):
        richardson([0.3, 0.2], [1.0])


def test_mesh_size_of_the_unknowns():
    assert mesh_size(8000) == pytest.approx(0.05)
    assert mesh_size(8 * 8000) == pytest.approx(0.025)
    with pytest.raises(ValueError):
        mesh_size(0)


def test_pick_resolution_takes_the_cheapest_mesh_within_tolerance():
    levels = ["coarse", "default", "fine"]
    dofs = {"coarse": 1e4, "default": 4e4, "fine": 1.6e5}
    h = [mesh_size(dofs[lv]) for lv in levels]

    def fr_on(level, a, c):
        return a + c * mesh_size(dofs[level]) ** 2

    fr = {
        lv: {"basic": {"sv_ml": fr_on(lv, 0.10, 40.0), "sw_j": fr_on(lv, 0.20, 10.0)}, "surface": {"sv_ml": 0.0}}
        for lv in levels
    }
    star = {
        "basic": {k: richardson(h, [fr[lv]["basic"][k] for lv in levels]) for k in ("sv_ml", "sw_j")},
        "surface": {"sv_ml": richardson(h, [0.0, 0.0, 0.0])},
    }
    # FR(SV) of basic: 40 h^2 = 0.086 (coarse), 0.034 (default), 0.0135 (fine)
    level, table = pick_resolution(levels, dofs, fr, star, tol=0.02)
    assert level == "fine"
    assert table["coarse"]["where"] == "basic FR(sv_ml)" and not table["default"]["within"]
    level, _ = pick_resolution(levels, dofs, fr, star, tol=0.04)
    assert level == "default"
    level, _ = pick_resolution(levels, dofs, fr, star, tol=1e-4)
    assert level is None
    # a variant not (yet) computed on a mesh disqualifies that mesh; so does one mesh alone (no estimate)
    partial = {**fr, "fine": {"surface": {"sv_ml": 0.0}}}
    level, table = pick_resolution(levels, dofs, partial, star, tol=0.02)
    assert level is None and table["fine"]["worst"] == float("inf") and table["fine"]["where"] == "basic FR(sv_ml)"
    # a graded mesh is a candidate, measured against the uniform family's estimate
    graded = {**fr, "graded": {"basic": {"sv_ml": 0.10 + 0.005, "sw_j": 0.20}, "surface": {"sv_ml": 0.0}}}
    cost = {**dofs, "graded": 8e4}
    level, table = pick_resolution([*levels, "graded"], cost, graded, star, tol=0.02, family=levels)
    assert level == "graded" and table["graded"]["worst"] == pytest.approx(0.005, abs=1e-6)
    one = {"coarse": {"basic": {"sv_ml": 0.1}}}
    level, table = pick_resolution(["coarse"], dofs, one, {"basic": {"sv_ml": richardson(h[:1], [0.1])}})
    assert level is None and not table["coarse"]["within"]


def test_level_estimates_give_mesh_uncertainty_tables_the_report_reads(tmp_path):
    import json

    from heartpatch.convergence import CHAMBERS, METRICS, estimate_levels, mesh_uncertainty_tables
    from heartpatch.report.uncertainty import read_mesh_uncertainty

    dofs = {"coarse": 1e4, "default": 4e4, "fine": 1.6e5, "graded": 9e4}

    def level(lv, shift):
        h2 = mesh_size(dofs[lv]) ** 2
        metrics = {c: {k: 50.0 + shift + 1000.0 * h2 for k in METRICS} for c in CHAMBERS}
        return {"dofs": dofs[lv], "metrics": metrics, "fr": {k: 0.1 + 10.0 * h2 for k in METRICS}}

    values = {lv: {"healthy": level(lv, 0.0), "fibrotic": level(lv, -5.0)} for lv in dofs}
    family = ["coarse", "default", "fine"]
    est = estimate_levels(values, family, ["healthy", "fibrotic"])
    assert est["healthy"]["metrics"]["LV"]["sv_ml"].value == pytest.approx(50.0)
    assert est["fibrotic"]["fr"]["sv_ml"].value == pytest.approx(0.1) and est["fibrotic"]["fr"]["sv_ml"].order == (
        pytest.approx(2.0)
    )
    tables = mesh_uncertainty_tables(values, est, list(dofs), family)
    for lv, table in tables.items():
        path = tmp_path / f"mesh_uncertainty_{lv}.json"
        path.write_text(json.dumps(table))
        mesh = read_mesh_uncertainty(path)
        expected = 1.25 * 1000.0 * mesh_size(dofs[lv]) ** 2
        assert mesh.get("healthy", "LV", "sv_ml") == pytest.approx(expected, rel=1e-6)
        assert mesh.get("active_20", "RV", "ef") == pytest.approx(expected, rel=1e-6)  # the default: the largest
        # the FR's own mesh part, from Richardson on the FR sequence (not from its metrics' mesh parts)
        assert mesh.get_fr("fibrotic", "sv_ml") == pytest.approx(1.25 * 10.0 * mesh_size(dofs[lv]) ** 2, rel=1e-6)
        assert mesh.get_fr("active_20", "sv_ml") is None  # no default for FRs: propagated from the metrics
    assert (
        tables["fine"]["variants"]["healthy"]["LV"]["edv_ml"] < tables["coarse"]["variants"]["healthy"]["LV"]["edv_ml"]
    )
    # the two hearts carry the same mesh error here (a shift apart): their difference has none, measured as such
    for lv, table in tables.items():
        pair = table["pairs"]["fibrotic|healthy"]
        assert pair["sv_ml"] == pytest.approx(0.0, abs=1e-9), lv
        assert read_mesh_uncertainty(tmp_path / f"mesh_uncertainty_{lv}.json").get_pair(
            "healthy", "fibrotic", "sv_ml"
        ) == (pytest.approx(0.0, abs=1e-9))


def _benchmark():
    """benchmarks/convergence.py as a module (its record-seeding rules are what is tested here)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "benchmarks" / "convergence.py"
    spec = importlib.util.spec_from_file_location("benchmark_convergence", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_convergence_record_seeds_only_the_same_variants_of_the_same_study(tmp_path):
    """``benchmarks/convergence.py --record``: a stored record gives its finished variants only for the same mode
    and calibration; a variant whose hash is another (another case or start) is run again, so is one that a
    variant run here starts from (``start_from``)."""
    import json
    import tomllib

    from heartpatch.config.hashing import file_digest
    from heartpatch.study import parse_study

    mod = _benchmark()
    study = parse_study(
        tomllib.loads(
            """
[study]
healthy = "healthy"
[base.geometry]
resolution = "coarse"
[variants.healthy]
[variants.fibrotic]
infarct = { kappa = 10.7 }
[variants.basic]
extends = "fibrotic"
start_from = "healthy"
patch = { kind = "transmural", activation = 0.1 }
"""
        ),
        source="t.toml",
    )
    calibration = tmp_path / "healthy.toml"
    calibration.write_text("name = 'healthy'\n")
    values = {n: {"hash": study.variants[n].hash, "metrics": {}, "state_x": [1.0, 2.0]} for n in study.variants}
    values["basic"]["hash"] = "another"
    record = {
        "mode": "quasistatic",
        "commit": "abc1234",
        "calibration_digest": file_digest(calibration),
        "values": {"coarse": values},
    }
    path = tmp_path / "convergence.json"
    path.write_text(json.dumps(record))
    seed = mod.read_seed(path, "quasistatic", calibration)
    assert seed["values"]["coarse"]["healthy"]["commit"] == "abc1234"  # each value says where it comes from
    assert mod.read_seed(path, "dynamic", calibration) == {}
    other = tmp_path / "other.toml"
    other.write_text("name = 'another healthy heart'\n")
    assert mod.read_seed(path, "quasistatic", other) == {}
    assert mod.read_seed(tmp_path / "missing.json", "quasistatic", calibration) == {}
    out = tmp_path / "coarse"
    # fibrotic is taken (its own hash); basic is another variant, run here, and it starts from healthy: run too
    assert set(mod.seeded_variants(seed, "coarse", study, out)) == {"fibrotic"}
    only = study.select(["healthy", "fibrotic"])  # nothing here starts from healthy
    assert set(mod.seeded_variants(seed, "coarse", only, out)) == {"healthy", "fibrotic"}
    assert mod.seeded_variants(seed, "default", study, out) == {}  # the record has no such level


def test_an_unfinished_run_is_kept_in_the_record_and_resumed_from_its_last_beat(tmp_path):
    """A variant unfinished when the convergence study stopped leaves the 0D state of its last finished beat in the
    record (``unfinished_states``); a run of the benchmark from that record (on another machine) starts it there
    (``warm_starts``), not from the beginning or from a coarser mesh."""
    import json

    import numpy as np

    from heartpatch.calibration import default_calibration_dir
    from heartpatch.config.hashing import read_start_state

    mod = _benchmark()
    x = np.linspace(1.0, 2.0, 18)
    work = tmp_path / "fine" / "variants" / "basic.tmp-0123456789abcdef"
    work.mkdir(parents=True)
    raw = np.frombuffer(json.dumps({"cycles_done": 2}).encode(), dtype=np.uint8)
    np.savez(
        work / "checkpoint.npz",
        u__X=np.zeros((1, 3)),
        u__values=np.zeros((1, 3)),
        state__x=x,
        state__periodicity_errors=np.array([0.04, 0.002]),
        state__json=raw,
    )
    found = mod.unfinished_states(tmp_path / "fine", ["basic", "surface"])
    assert list(found) == ["basic"] and found["basic"]["cycles"] == 2
    assert found["basic"]["periodicity_errors"] == [0.04, 0.002] and found["basic"]["state_x"] == x.tolist()
    data, path = mod.study_of(["coarse", "fine"], default_calibration_dir("coarse") / "healthy.toml")
    root = tmp_path / "elsewhere"
    starts = mod.warm_starts(data, path, root, ["coarse", "fine"], "fine", ["basic"], {}, {"fine": found})
    start, source = starts["basic"]
    assert source == "fine after 2 beats" and np.array_equal(read_start_state(start), x)
    assert mod.warm_starts(data, path, root, ["coarse", "fine"], "fine", ["basic"], {}, {}) == {}  # nothing to go on
    # finished here from that start, then run again from a record that no longer holds it unfinished: the variant is
    # kept as it finished (the start it ran from, so the same hash), not run again from the coarser mesh
    done = root / "fine" / "variants" / "basic"
    done.mkdir(parents=True)
    same = mod.level_study(data, path, "fine", ["basic"], {"basic": start}).variants["basic"].hash
    (done / "variant.json").write_text(json.dumps({"name": "basic", "hash": same}))
    (done / "metrics.json").write_text("{}")
    coarse = root / "coarse" / "variants" / "basic"
    coarse.mkdir(parents=True)
    (coarse / "variant.json").write_text(json.dumps({"name": "basic", "hash": "x"}))
    (coarse / "metrics.json").write_text("{}")
    np.savez(coarse / "checkpoint.npz", state__x=x + 1.0)
    kept = mod.warm_starts(data, path, root, ["coarse", "fine"], "fine", ["basic"], {}, {})
    assert kept["basic"] == (start, "fine after 2 beats")
    (done / "variant.json").write_text(json.dumps({"name": "basic", "hash": "another start"}))
    assert mod.warm_starts(data, path, root, ["coarse", "fine"], "fine", ["basic"], {}, {})["basic"][1] == "coarse"
