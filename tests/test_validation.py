"""Pre-flight validation (issue 7): every user input (the case, inflation targets, activation tables, user meshes)
is checked before any compute, with ONE message naming the field and what is allowed, and exit code 2.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from _cases import TINY, check, runner, write
from _meshes import gmsh_box
from heartpatch.cli import app
from heartpatch.errors import ConfigError, MeshError, MissingTagError

# ==============================================================================================================
# Malformed configurations: one message naming the field and what is allowed, exit code 2
# ==============================================================================================================
BAD_CASES = {
    "unknown key": ("[material]\nbff = 1.0\n", "unknown key 'material.bff'; did you mean 'b_ff'?"),
    "wrong type": ('[numerics]\ndegree = "two"\n', "numerics.degree: Input should be 1 or 2"),
    "negative radius": (
        "[geometry.parameters]\nlv_endo_r_short = -3.0\n",
        "geometry.parameters: biv geometry parameter lv_endo_r_short = -3.0 must be a positive length",
    ),
    "unknown geometry parameter": (
        "[geometry.parameters]\nrv_wal = 6.0\n",
        "unknown biv parameter 'rv_wal' (did you mean 'rv_wall'?)",
    ),
    "nested ellipsoids": ("[geometry.parameters]\nlv_epi_r_short = 20.0\n", "lv_epi_r_short = 20.0 must exceed"),
    "negative activation": (
        "[activation]\nalpha_max_rv = -1.0\n",
        "activation.alpha_max_rv: Input should be greater than or equal to 0",
    ),
    "period shorter than systole": ("[circulation.parameters]\nT = 0.5\n", "must satisfy 0 < t_ed < t_es < T"),
    "twitch beyond the period": ("[circulation.parameters]\nT = 0.7\n", "the ventricular twitch [t_ed, t_ed + 1.8"),
    "period in ms": (
        "[circulation.parameters]\nT = 800.0\nt_ed = 200.0\nt_es = 530.0\n",
        "T = 800 s; the cycle length is in seconds, allowed 0.1 <= T <= 5 s",
    ),
    "unknown circulation parameter": (
        "[circulation.parameters]\nR_ar_sy = 1e-4\n",
        "circulation.parameters: unknown parameter 'R_ar_sy' (did you mean 'R_ar_sys'?)",
    ),
    "negative resistance": ("[circulation.parameters]\nR_ven_sys = -1e-5\n", "'R_ven_sys' must be > 0"),
    "output time outside the cycle": (
        "[heartbeat]\noutput_times = [0.2, 1.5]\n",
        "heartbeat.output_times are fractions of the period, each in [0, 1)",
    ),
    "step too coarse for the twitch": (
        "[heartbeat]\ndt_active = 0.09\ndt_passive = 0.1\n",
        "heartbeat.dt_active = 0.09 s cannot resolve the ventricular twitch",
    ),
    "step order": ("[heartbeat]\ndt_min = 0.1\n", "heartbeat needs dt_min <= dt_active <= dt_passive"),
    "missing mesh file": ('[geometry]\nkind = "file"\npath = "nowhere.msh"\n', "geometry.path: file not found"),
    "missing activation table": ('[activation]\ntable = "nowhere.csv"\n', "activation.table: file not found"),
    "path without kind file": (
        '[geometry]\npath = "heart.msh"\n',
        "geometry.path is used only with geometry.kind = 'file'",
    ),
    "LV geometry for the heartbeat": ('[geometry]\nkind = "lv"\n', "geometry.kind = 'lv' has no RV"),
    "verification-law parameters": (
        "[material.parameters]\nC = 2.0\n",
        "material.parameters applies to the verification laws",
    ),
    "unknown law parameter": (
        '[material]\nlaw = "guccione"\n[material.parameters]\nb_ff = 2.0\n',
        "unknown parameter of law 'guccione' 'b_ff' (did you mean 'b_f'?)",
    ),
    "infarct radii": (
        "[infarct]\ncore_radius = 20.0\nborder_radius = 10.0\n",
        "infarct.border_radius = 10.0 mm must exceed infarct.core_radius = 20.0 mm",
    ),
    "infarct centre off the wall": ("[infarct]\ncentre = [0.0, 0.0, -40.0]\n", "mm from the LV epicardium"),
    "infarct centre under the RV": ("[infarct]\ncentre = [0.0, 38.2, -40.0]\n", "lies under the RV"),
    "border zone reaching the base": (
        "[infarct]\nborder_radius = 80.0\n",
        "infarct.border_radius = 80 mm reaches the base (valve plane)",
    ),
    "surface patch reaching the base": (
        '[infarct]\n[patch]\nkind = "surface"\nradius = 70.0\n',
        "patch.radius = 70 mm reaches the base",
    ),
    "patch without infarct": ("[patch]\nactivation = 0.5\n", "patch: a patch needs an infarct"),
    "surface patch with fibers": (
        '[infarct]\n[patch]\nkind = "surface"\nfibers = "native"\n',
        "patch.fibers applies to transmural patches only",
    ),
    "invalid TOML": ("[geometry\n", "invalid TOML"),
    "verification law with an infarct": (
        '[material]\nlaw = "holzapfel_ogden"\n[infarct]\n',
        "verification law without spatial multipliers",
    ),
}


@pytest.mark.parametrize("name", list(BAD_CASES))
def test_bad_case_gets_one_clear_message(name, tmp_path, monkeypatch):
    """Each malformed case: a ConfigError (exit code 2) whose message names the field and the allowed values."""
    import heartpatch.geometry.idealized as geo

    monkeypatch.setattr(geo, "_generated_geometry", lambda *a, **k: pytest.fail("validation built a mesh"))
    text, expected = BAD_CASES[name]
    code, _, exc = check(write(tmp_path / "case.toml", text))
    assert isinstance(exc, ConfigError) and code == 2
    assert expected in str(exc)
    assert len(str(exc).splitlines()) == 1


def test_all_problems_of_a_case_are_listed_together(tmp_path):
    case = write(tmp_path / "case.toml", '[geometry]\nkind = "lv"\n[circulation.parameters]\nT = 0.5\n')
    _, _, exc = check(case)
    lines = str(exc).splitlines()
    assert lines[0] == "2 problems in case 'case':"
    assert "geometry.kind = 'lv' has no RV" in lines[1] and "0 < t_ed < t_es < T" in lines[2]


def test_inflation_targets_are_validated(tmp_path):
    both = write(tmp_path / "both.toml", "[inflation]\nlv_pressure_mmHg = 8.0\nlv_volume_mL = 150.0\n")
    _, _, exc = check(both, "--for", "inflate")
    assert "not both and not neither" in str(exc)
    rv_on_lv = write(tmp_path / "lv.toml", '[geometry]\nkind = "lv"\n[inflation]\nrv_pressure_mmHg = 4.0\n')
    _, _, exc = check(rv_on_lv, "--for", "inflate")
    assert "an RV target (rv_pressure_mmHg / rv_volume_mL) needs an RV" in str(exc)
    ok = write(
        tmp_path / "ok.toml", '[geometry]\nkind = "lv"\nresolution = "coarse"\n[inflation]\nlv_pressure_mmHg = 8.0\n'
    )
    code, output, exc = check(ok, "--for", "inflate")
    assert exc is None and code == 0 and "valid for heartpatch inflate" in output


def test_a_valid_case_is_summarized_without_meshing(tmp_path, monkeypatch):
    import heartpatch.geometry.idealized as geo
    from heartpatch.geometry import BiVParameters, geometry_hash

    monkeypatch.setattr(geo, "_generated_geometry", lambda *a, **k: pytest.fail("check built a mesh"))
    code, output, exc = check(write(tmp_path / "tiny.toml", TINY))
    assert exc is None and code == 0
    assert "valid for heartpatch run" in output
    assert geometry_hash("biv", BiVParameters(), "coarse")[:12] in output  # the mesh hash, computed not meshed
    assert "T = 1 s, t_ed = 0.2 s, t_es = 0.53 s" in output


def test_a_binary_case_file_is_one_error_line(tmp_path):
    """A file passed by mistake (not text) is a user error with exit code 2, not a UnicodeDecodeError traceback."""
    case = tmp_path / "heart.toml"
    case.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe binary")
    code, _, exc = check(case)
    assert isinstance(exc, ConfigError) and code == 2
    assert "not a text file" in str(exc) and len(str(exc).splitlines()) == 1


def test_the_summary_describes_the_law_the_run_uses(tmp_path, monkeypatch):
    """The Klotz and RV multipliers are shown for the paper's law only; a verification law shows its parameters."""
    import heartpatch.geometry.idealized as geo

    monkeypatch.setattr(geo, "_generated_geometry", lambda *a, **k: pytest.fail("check built a mesh"))
    code, output, _ = check(write(tmp_path / "paper.toml", TINY))
    assert code == 0 and "RV x28.9" in output
    ho = TINY + '[material]\nlaw = "holzapfel_ogden"\n[material.parameters]\na = 0.5\n'
    code, output, _ = check(write(tmp_path / "ho.toml", ho))
    assert code == 0
    line = next(ln for ln in output.splitlines() if "holzapfel_ogden" in ln)
    assert "RV x" not in line and "a = 0.5" in line and "no RV or Klotz multipliers" in line


def test_run_and_inflate_validate_before_building_anything(tmp_path, monkeypatch):
    """The whole case (here: the circulation timing, an inflation target) is checked before any mesh."""
    import heartpatch.heart
    import heartpatch.run

    def computing(*args, **kwargs):
        pytest.fail("a computation started before the case was validated")

    for mod, name in (
        (heartpatch.heart, "build_heart"),
        (heartpatch.run, "run_case"),
        (heartpatch.run, "run_inflation"),
    ):
        monkeypatch.setattr(mod, name, computing)
    case = write(tmp_path / "case.toml", "[circulation.parameters]\nt_es = 0.9\n")
    result = runner.invoke(app, ["run", str(case), "--out", str(tmp_path / "out")])
    assert isinstance(result.exception, ConfigError) and "'t_es' (0.9): the ventricular twitch" in str(result.exception)
    result = runner.invoke(app, ["run", str(case), "--restart", str(tmp_path / "none.npz")])
    assert isinstance(result.exception, ConfigError) and "--restart: checkpoint not found" in str(result.exception)
    result = runner.invoke(app, ["inflate", "--lv-pressure", "8", "--lv-volume", "150"])
    assert isinstance(result.exception, ConfigError) and "not both and not neither" in str(result.exception)


# --------------------------------------------------------------------------------------------------------------
# activation tables
# --------------------------------------------------------------------------------------------------------------
def _table(tmp_path, text: str) -> Path:
    path = tmp_path / "alpha.csv"
    path.write_text(text)
    return write(tmp_path / "case.toml", f'[activation]\ntable = "{path}"\n')


GOOD_TABLE = "t_s,alpha_LV_kPa,alpha_RV_kPa\n" + "".join(
    f"{t:.2f},{50 * t:.3f},{30 * t:.3f}\n" for t in np.arange(0, 1.01, 0.1)
)


@pytest.mark.parametrize(
    "text, expected",
    [
        ("t_s,alpha_LV_kPa,alpha_RV_kPa\n0,1,x\n1,2,3\n", "not a table of numbers with the header"),
        ("", "not a table of numbers"),
        ("t_s,alpha_LV_kPa\n0,1\n0.5,2\n1,1\n", "no column alpha_RV_kPa (columns: alpha_LV_kPa)"),
        ("t_s,alpha_LV_kPa,alpha_RV_kPa\n0,1,1\n0.5,-2,1\n1,1,1\n", "alpha_LV must be finite and >= 0 kPa"),
        ("t_s,alpha_LV_kPa,alpha_RV_kPa\n0,1,1\n0.5,2,1\n0.4,1,1\n", "strictly increasing"),
        ("t_s,alpha_LV_kPa,alpha_RV_kPa\n0,1,1\n0.2,2,1\n0.4,1,1\n", "covers [0, 0.4] s, but one whole cycle"),
        ("t_s,alpha_LV_kPa,alpha_RV_kPa\n0,1,1\n0.6,2,1\n1.2,1,1\n", "times must lie in [0, T = 1.0] s"),
    ],
)
def test_bad_activation_table(tmp_path, text, expected):
    _, _, exc = check(_table(tmp_path, text))
    assert isinstance(exc, ConfigError) and expected in str(exc) and "activation.table" in str(exc)


def test_good_activation_table_and_its_exclusive_keys(tmp_path):
    case = _table(tmp_path, GOOD_TABLE)
    code, output, exc = check(case)
    assert exc is None and code == 0 and "peak alpha LV 50 kPa, RV 30 kPa" in output
    case.write_text(case.read_text() + "alpha_max_lv = 80.0\n")
    _, _, exc = check(case)
    assert "activation.alpha_max_lv scales the default twitch only" in str(exc)


# --------------------------------------------------------------------------------------------------------------
# meshes: tags, inverted and degenerate elements
# --------------------------------------------------------------------------------------------------------------
def lv_box_mesh(path: Path, size: float = 6.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A box [0,10]x[0,20]x[0,30] with LV_ENDO (x = 0), EPI (x = 10), BASE (z = 30): an LV-only tagging.

    Writes the gmsh .msh with named groups; returns points, tets, tagged triangles and their tags (1, 3, 4).
    """
    groups = {"LV_ENDO": (1, "x", 0.0), "EPI": (3, "x", 10.0), "BASE": (4, "z", 30.0)}
    return gmsh_box(groups, size, path)[:4]


def _vtu(path: Path, points, tets, tris, values) -> Path:
    import meshio

    meshio.write(
        path,
        meshio.Mesh(
            points,
            [("tetra", tets), ("triangle", tris)],
            cell_data={"gmsh:physical": [np.zeros(len(tets), int), values]},
        ),
    )
    path.with_suffix(".json").write_text(json.dumps({"markers": {"LV_ENDO": 1, "EPI": 3, "BASE": 4}}))
    return path


def _mesh_case(tmp_path, mesh: Path, extra: str = "") -> Path:
    return write(tmp_path / f"{mesh.stem}.toml", f'[geometry]\nkind = "file"\npath = "{mesh}"\n{extra}')


def test_biv_case_on_an_lv_only_mesh_names_the_missing_tag(tmp_path):
    mesh = tmp_path / "lv_box.msh"
    lv_box_mesh(mesh)
    _, _, exc = check(_mesh_case(tmp_path, mesh))
    assert isinstance(exc, MissingTagError) and exc.exit_code == 2 and exc.tag == "RV_ENDO"
    assert str(exc) == (
        f"geometry.path {mesh} has no surface tag 'RV_ENDO' (needed by the coupled BiV heartbeat "
        "(heartpatch run)); tags present: LV_ENDO=1, EPI=3, BASE=4"
    )
    lv = _mesh_case(tmp_path, mesh, "[inflation]\nlv_pressure_mmHg = 8.0\n")
    code, output, exc = check(lv, "--for", "inflate")  # an LV inflation needs no RV
    assert exc is None and code == 0 and "tags LV_ENDO=1, EPI=3, BASE=4" in output
    rv = _mesh_case(tmp_path, mesh, "[inflation]\nrv_pressure_mmHg = 4.0\n")
    _, _, exc = check(rv, "--for", "inflate")
    assert isinstance(exc, MissingTagError) and "'RV_ENDO' (needed by passive inflation)" in str(exc)
    geo_params = _mesh_case(tmp_path, mesh, "[geometry.parameters]\nrv_wall = 4.0\n")
    _, _, exc = check(geo_params)
    assert "geometry.parameters applies to the built-in hearts" in str(exc)


def test_inverted_and_degenerate_elements_are_refused(tmp_path):
    points, tets, tris, values = lv_box_mesh(tmp_path / "box.msh")
    interior = np.flatnonzero(np.all((points > 1e-6) & (points < np.array([10, 20, 30]) - 1e-6), axis=1))
    v = int(interior[0])
    cell = tets[np.flatnonzero((tets == v).any(axis=1))[0]]
    a, b, c = points[[k for k in cell if k != v]]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    inverted, flat = points.copy(), points.copy()
    inverted[v] -= 2.0 * ((points[v] - a) @ n) * n  # mirrored through the opposite face
    flat[v] -= ((points[v] - a) @ n) * n  # onto the opposite face: zero volume
    _, _, exc = check(_mesh_case(tmp_path, _vtu(tmp_path / "inverted.vtu", inverted, tets, tris, values)))
    assert isinstance(exc, MeshError) and exc.exit_code == 2
    assert "inverted/overlapping tetrahedra" in str(exc) and "repair the mesh" in str(exc)
    _, _, exc = check(_mesh_case(tmp_path, _vtu(tmp_path / "flat.vtu", flat, tets, tris, values)))
    assert isinstance(exc, MeshError) and "1 degenerate (zero-volume)" in str(exc)
    stl = tmp_path / "heart.stl"
    stl.write_text("solid heart\n")
    _, _, exc = check(_mesh_case(tmp_path, stl))
    assert isinstance(exc, MeshError) and "unsupported mesh format '.stl'" in str(exc)
