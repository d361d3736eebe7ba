"""Fibres from a file (issue 16, item 2): third-party-style VTU / .npy fibre files of the coarse BiV, read onto the
quadrature points, orthonormalised there (S_v stress-free at F = I), checked, rendered and run.

The files are written the way another tool would: the mesh's nodes and cells in another order than dolfinx's,
the fibres of the rule-based method as point data (per node) or cell data (per cell), or as .npy arrays in the
mesh file's order.
"""

from __future__ import annotations

import json

import meshio
import numpy as np
import pytest
import ufl
from _cases import ONE_CYCLE, check, cli, runner, tiny_case, write
from scipy.spatial import cKDTree

import dolfinx
import dolfinx.io
from heartpatch import constitutive
from heartpatch.cli import app
from heartpatch.config import CaseConfig, FiberConfig
from heartpatch.errors import ConfigError, MeshError
from heartpatch.fiberfile import frame_defect
from heartpatch.fields import nodal_values
from heartpatch.heart import build_anatomy, build_microstructure, fibers_in_space
from heartpatch.microstructure import compute_fibers
from heartpatch.tissue import gather_mesh


@pytest.fixture(scope="module")
def rule(biv_coarse):
    """The rule-based fibres of the coarse BiV: nodal (P1), per cell (DG0) and at the quadrature points (Q4)."""
    return {space: compute_fibers(biv_coarse, space=space) for space in ("P1", "DG0", "Q4")}


def _per_cell(f) -> np.ndarray:
    """A DG0 vector Function's values per local cell (serial: the gathered cell order)."""
    V = f.function_space
    n = V.mesh.topology.index_map(3).size_local
    return f.x.array.reshape(-1, 3)[V.dofmap.list[:n, 0]].copy()


@pytest.fixture(scope="module")
def files(tmp_path_factory, biv_coarse, rule):
    """Fibre files of the coarse BiV as another tool would write them."""
    d = tmp_path_factory.mktemp("fibre-files")
    a = gather_mesh(biv_coarse)
    f, s = nodal_values(rule["P1"].e_f), nodal_values(rule["P1"].e_s)
    cf, cs = _per_cell(rule["DG0"].e_f), _per_cell(rule["DG0"].e_s)
    rng = np.random.default_rng(1)
    perm = rng.permutation(len(a.points))  # the file lists the nodes in another order ...
    cperm = rng.permutation(len(a.cells))  # ... and the cells too
    cells = np.argsort(perm)[a.cells][cperm]
    pts = a.points[perm]
    out = {}

    def vtu(name, point_data=None, cell_data=None, points=pts):
        out[name] = d / f"{name}.vtu"
        cd = {k: [v] for k, v in (cell_data or {}).items()}
        meshio.write(out[name], meshio.Mesh(points, [("tetra", cells)], point_data=point_data or {}, cell_data=cd))

    vtu("point", {"fiber": f[perm], "sheet": s[perm]})
    vtu("fiber_only", {"myfibres": f[perm], "scalar": np.ones(len(pts))})  # the only 3-vector: taken
    vtu("cell", cell_data={"fiber": cf[cperm], "sheet": cs[cperm]})
    # refusals
    zero = f[perm].copy()
    zero[7] = 0.0
    vtu("zero", {"fiber": zero})
    vtu("parallel", {"fiber": f[perm], "sheet": 2.0 * f[perm]})
    vtu("two_arrays", {"a": f[perm], "b": s[perm]})
    vtu("shifted", {"fiber": f[perm]}, points=pts + np.array([1.0, 0.0, 0.0]))
    # XDMF + HDF5 as dolfinx writes functions (one temporal collection each): P1 per node, DG0 per cell
    for name, space in (("xdmf_nodes", "P1"), ("xdmf_cells", "DG0")):
        out[name] = d / f"{name}.xdmf"
        with dolfinx.io.XDMFFile(biv_coarse.mesh.comm, str(out[name]), "w") as xdmf:
            xdmf.write_mesh(biv_coarse.mesh)
            for k, label in (("e_f", "fiber"), ("e_s", "sheet")):
                g = getattr(rule[space], k).copy()
                g.name = label
                xdmf.write_function(g)
    # .npy in the mesh file's order: dolfinx's input node / cell numbers
    mesh = biv_coarse.mesh
    at_geometry_nodes = cKDTree(a.points).query(mesh.geometry.x)[1]
    nodes = np.zeros_like(f)
    nodes[mesh.geometry.input_global_indices] = f[at_geometry_nodes]
    cell_arr = np.zeros_like(cf)
    cell_arr[mesh.topology.original_cell_index] = cf
    for name, arr in (("nodes", nodes), ("cells", cell_arr), ("short", nodes[:-1])):
        out[name] = d / f"{name}.npy"
        np.save(out[name], arr)
    return out


def _file(path, sheet=None, space="quadrature") -> FiberConfig:
    return FiberConfig(source="file", path=path, sheet_path=sheet, space=space)


def _vectors(f) -> np.ndarray:
    return f.x.array.reshape(-1, 3)


def _sv_at_identity(ms, normalised=True) -> float:
    """||S_v(F = I)||^2 integrated over the heart with the paper's law (SPEC 3), at the quadrature points."""
    law = constitutive.Nordsletten2021()
    S = law.S_v(ufl.Identity(3), ms["e_f"], ms["e_s"], ms["e_n"])
    dx = ufl.dx(domain=ms["e_f"].function_space.mesh, metadata={"quadrature_degree": 4})
    return float(dolfinx.fem.assemble_scalar(dolfinx.fem.form(ufl.inner(S, S) * dx)))


def test_point_data_at_the_quadrature_points_is_orthonormal_and_stress_free(biv_coarse, rule, files):
    ms = build_microstructure(biv_coarse, _file(files["point"]), 4)
    assert ms.space == "Q4" and frame_defect(ms) < 1e-12
    # the file's nodal fibres, interpolated as the rule-based nodal fibres are (same cells, any node order)
    resampled = fibers_in_space(rule["P1"], "Q4")
    for k in ("e_f", "e_s", "e_n"):
        assert np.allclose(_vectors(getattr(ms, k)), _vectors(getattr(resampled, k)), atol=1e-6)
    for k in ("e_c", "e_l", "e_t", "transmural", "region"):  # the rule-based basis and labels stay
        assert np.array_equal(getattr(ms, k).x.array, getattr(rule["Q4"], k).x.array)
    frame = {k: getattr(ms, k) for k in ("e_f", "e_s", "e_n")}
    assert _sv_at_identity(frame) < 1e-20
    # without the orthonormalisation the interpolated vectors load the unstrained heart (the check can fail)
    V = ms.e_f.function_space
    raw = {}
    for k in ("e_f", "e_s", "e_n"):
        raw[k] = dolfinx.fem.Function(V)
        raw[k].interpolate(dolfinx.fem.Expression(getattr(rule["P1"], k), V.element.interpolation_points))
    assert _sv_at_identity(raw) > 1e-4
    # the helix angle is that of the file's fibre: where it is the rule-based one, the angle is too (mod 180)
    same = np.abs(np.sum(_vectors(ms.e_f) * _vectors(rule["Q4"].e_f), axis=1)) > 1 - 1e-9
    diff = np.radians(ms.alpha.x.array - rule["Q4"].alpha.x.array)[same]
    assert same.sum() > 100 and np.allclose(np.cos(2 * diff), 1.0, atol=1e-6)


def test_point_data_on_the_nodes_is_the_rule_based_frame(biv_coarse, rule, files):
    ms = build_microstructure(biv_coarse, _file(files["point"], space="P1"), 4)
    for k in ("e_f", "e_s", "e_n"):
        assert np.allclose(getattr(ms, k).x.array, getattr(rule["P1"], k).x.array, atol=1e-9), k
    diff = np.radians(ms.alpha.x.array - rule["P1"].alpha.x.array)  # +-90 deg is one fibre direction
    assert np.allclose(np.cos(2 * diff), 1.0, atol=1e-9)


def test_cell_data_is_constant_in_each_cell(biv_coarse, rule, files):
    ms = build_microstructure(biv_coarse, _file(files["cell"]), 4)
    assert frame_defect(ms) < 1e-12
    V = ms.e_f.function_space
    n = V.mesh.topology.index_map(3).size_local
    at_points = _vectors(ms.e_f)[V.dofmap.list[:n]]  # (cells, quadrature points, 3)
    expected = _per_cell(rule["DG0"].e_f)
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    assert np.allclose(at_points, expected[:, None, :], atol=1e-12)


def test_a_fibre_without_sheet_takes_the_rule_based_sheet_orthogonalised(biv_coarse, rule, files):
    ms = build_microstructure(biv_coarse, _file(files["fiber_only"], space="P1"), 4)
    assert np.allclose(_vectors(ms.e_f), _vectors(rule["P1"].e_f), atol=1e-12)
    assert np.allclose(_vectors(ms.e_s), _vectors(rule["P1"].e_s), atol=1e-9)  # already orthogonal there
    ms = build_microstructure(biv_coarse, _file(files["fiber_only"]), 4)
    assert frame_defect(ms) < 1e-12


def test_xdmf_written_by_dolfinx_equals_the_vtu(biv_coarse, files):
    nodes = build_microstructure(biv_coarse, _file(files["xdmf_nodes"]), 4)
    vtu = build_microstructure(biv_coarse, _file(files["point"]), 4)
    for k in ("e_f", "e_s", "e_n"):
        assert np.allclose(_vectors(getattr(nodes, k)), _vectors(getattr(vtu, k)), atol=1e-9)
    cells = build_microstructure(biv_coarse, _file(files["xdmf_cells"]), 4)
    cell_vtu = build_microstructure(biv_coarse, _file(files["cell"]), 4)
    assert np.allclose(_vectors(cells.e_f), _vectors(cell_vtu.e_f), atol=1e-12)


def test_npy_in_the_mesh_file_order_equals_the_vtu(biv_coarse, files):
    by_node = build_microstructure(biv_coarse, _file(files["nodes"]), 4)
    vtu = build_microstructure(biv_coarse, _file(files["point"]), 4)
    assert np.allclose(_vectors(by_node.e_f), _vectors(vtu.e_f), atol=1e-9)
    by_cell = build_microstructure(biv_coarse, _file(files["cells"]), 4)
    cell_vtu = build_microstructure(biv_coarse, _file(files["cell"]), 4)
    assert np.allclose(_vectors(by_cell.e_f), _vectors(cell_vtu.e_f), atol=1e-12)


@pytest.mark.parametrize(
    "name, sheet, error, words",
    [
        ("zero", None, ConfigError, ["zero.vtu", "zero length", "fill those nodes"]),
        ("point", "parallel", ConfigError, ["parallel.vtu", "parallel to the fibre", "normal to the fibre"]),
        ("two_arrays", None, ConfigError, ["two_arrays.vtu", "which array", "name it one of"]),
        ("short", None, ConfigError, ["short.npy", "vectors, the mesh", "one vector per node or per cell"]),
        ("shifted", None, MeshError, ["shifted.vtu", "does not match the mesh", "write the fibres on the mesh"]),
    ],
)
def test_bad_fibre_files_are_refused_naming_the_file_and_the_fix(biv_coarse, files, name, sheet, error, words):
    cfg = _file(files[name], files[sheet] if sheet else None)
    with pytest.raises(error) as exc:
        build_microstructure(biv_coarse, cfg, 4)
    for w in words:
        assert w in str(exc.value), str(exc.value)


def test_config_needs_a_path_for_file_fibres(tmp_path, files):
    with pytest.raises(ValueError, match="needs fibers.path"):
        FiberConfig(source="file")
    with pytest.raises(ValueError, match="applies to source = 'file'"):
        FiberConfig(path=files["point"])
    with pytest.raises(ValueError, match="file not found"):
        FiberConfig(source="file", path=tmp_path / "nope.vtu")


def test_a_transmural_patch_turns_file_fibres_circumferential(biv_coarse, files):
    """The patch rule (SPEC 5) works on top of file fibres: in the core the fibre turns to e_c, exactly as it
    does on the rule-based fibres the file holds."""
    cases = {}
    for source in ("rule", "file"):
        fibers = {"space": "P1"} | ({"source": "file", "path": str(files["point"])} if source == "file" else {})
        cases[source] = CaseConfig.model_validate(
            {
                "geometry": {"resolution": "coarse"},
                "fibers": fibers,
                "infarct": {},
                "patch": {"kind": "transmural", "fibers": "circumferential"},
            }
        )
    _, ms, tissue = build_anatomy(cases["file"])
    _, _, reference = build_anatomy(cases["rule"])
    for k in ("e_f", "e_s", "e_n"):
        assert np.allclose(_vectors(getattr(tissue, k)), _vectors(getattr(reference, k)), atol=1e-9), k
    along_c = np.abs(np.sum(_vectors(tissue.e_f) * _vectors(ms.e_c), axis=1)) > 1 - 1e-9
    native = np.abs(np.sum(_vectors(ms.e_f) * _vectors(ms.e_c), axis=1)) > 1 - 1e-9
    assert along_c.sum() >= native.sum() + 5  # the core's nodes
    assert np.allclose(np.linalg.norm(_vectors(tissue.e_f), axis=1), 1.0)


def test_check_show_and_run_with_file_fibres(tmp_path, biv_coarse, rule, files):
    """The commands on a case with point-data fibres (equal to the rule-based ones) next to it: check lists
    the file, show renders it, and a short run gives the rule-based run's metrics.

    Both runs keep the fibres at the nodes (``space = "P1"``), where the file holds exactly the rule-based frame,
    so the runs agree to the solver's tolerance. (At the quadrature points, the default, the file's nodal fibres
    are interpolated between the nodes, the rule-based ones evaluated exactly: on this coarse mesh the fibre
    turns by up to ~100 degrees within a cell and the interpolated fibres differ by 8 degrees on average, which
    moved the one-cycle EDV by 8 % in a measurement; the test above checks that case point by point.)"""
    import shutil

    shutil.copy(files["point"], tmp_path / "fibres.vtu")
    fibres = {"space": "P1", "source": "file", "path": "fibres.vtu"}
    case = write(tmp_path / "file.toml", tiny_case("file", heartbeat=ONE_CYCLE, fibers=fibres))
    code, out, _ = check(case)
    assert code == 0, out
    assert "fibers" in out and "fibres.vtu:fiber" in out and "per node" in out and "sheet fibres.vtu:sheet" in out
    result = runner.invoke(app, ["show", str(case), "--out", str(tmp_path / "show")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "show" / "fibers.png").stat().st_size > 1000
    grid = meshio.read(tmp_path / "show" / "tissue.vtu")
    # (show reads the mesh from the cache, which may number the nodes otherwise than the fixture: match by position)
    given = meshio.read(files["point"])
    dist, index = cKDTree(given.points).query(grid.points)
    assert dist.max() < 1e-9
    assert np.allclose(np.abs(np.sum(grid.point_data["e_f"] * given.point_data["fiber"][index], axis=1)), 1.0)
    _, at_fixture = cKDTree(gather_mesh(biv_coarse).points).query(grid.points)
    alpha = nodal_values(rule["P1"].alpha)[at_fixture]  # the file's fibres are the rule-based ones: same helix angle
    assert np.allclose(np.cos(np.radians(2 * (grid.point_data["helix_angle"] - alpha))), 1.0)
    reference = write(tmp_path / "rule.toml", tiny_case("rule", heartbeat=ONE_CYCLE, fibers={"space": "P1"}))
    metrics = {}
    for name, path in (("file", case), ("rule", reference)):
        result = runner.invoke(app, ["run", str(path), "--out", str(tmp_path / name)])
        assert result.exit_code == 0, result.output
        metrics[name] = json.loads((tmp_path / name / "metrics.json").read_text())["metrics"]
    for c in ("LV", "RV"):
        for key in ("edv_ml", "esv_ml", "sv_ml", "p_peak_mmhg"):
            a, b = metrics["file"][c][key], metrics["rule"][c][key]
            assert a == pytest.approx(b, rel=1e-6), (c, key, a, b)


def test_program_refuses_a_bad_fibre_file_with_one_error_line(tmp_path, files, env):
    case = write(tmp_path / "case.toml", f'[fibers]\nsource = "file"\npath = "{files["zero"]}"\n')
    r = cli("check", case, env=env)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: fibers.path") and "zero.vtu" in lines[0], r.stderr


def test_check_refuses_file_fibres_on_a_thinned_heart(tmp_path, files):
    case = write(
        tmp_path / "case.toml",
        f'[fibers]\nsource = "file"\npath = "{files["point"]}"\n[infarct]\nmorphology = "thinned"\n',
    )
    code, _, exc = check(case)
    assert code == 2 and "thinning moves the mesh nodes" in str(exc) and "acute morphology" in str(exc)
