"""Tests of heartpatch.geometry (SPEC 1): tags, analytic areas/volumes, BiV anatomy, caching, I/O, validation."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import heartpatch  # noqa: F401

import dolfinx.fem
import meshio
import numpy as np
import pytest
import ufl
from mpi4py import MPI
from scipy.integrate import quad

from _meshes import BOX, gmsh_box
from heartpatch import geometry as geo
from heartpatch import meshkit
from heartpatch.geometry import idealized
from heartpatch.errors import ConfigError, MeshError, MissingTagError

# ---------------------------------------------------------------------------------------------- helpers


def spheroid_area(a: float, c: float, base: float) -> float:
    """Area of the spheroid (a, a, c) below z = base: 2 pi int a sin(t) sqrt(a^2 cos^2 t + c^2 sin^2 t) dt."""
    t_base = math.acos(-base / c)  # z = -c cos t
    return quad(lambda t: 2 * math.pi * a * math.sin(t) * math.hypot(a * math.cos(t), c * math.sin(t)), 0, t_base)[0]


def global_triangles(g: geo.Geometry, *names: str) -> np.ndarray:
    tris = geo.surface_triangles(g, *names)
    return np.concatenate(g.mesh.comm.allgather(tris))


def area(tris: np.ndarray) -> float:
    return float(np.linalg.norm(meshkit.triangle_area_normals(tris), axis=1).sum())


def ray_hits(tris: np.ndarray, origin, direction) -> np.ndarray:
    """Sorted distances t > 0 at which the ray origin + t direction crosses the triangles (Moller-Trumbore)."""
    o, d = np.asarray(origin, float), np.asarray(direction, float)
    a, e1, e2 = tris[:, 0], tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    p = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = o - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ d) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return np.unique(np.round(np.sort(t[hit]), 9))


def cavity_volume_ufl(g: geo.Geometry, name: str) -> float:
    """V = -1/3 int_endo (x - x0) . n ds (n: outward normal of the myocardium, x0 on the base plane)."""
    x = ufl.SpatialCoordinate(g.mesh)
    n = ufl.FacetNormal(g.mesh)
    x0 = dolfinx.fem.Constant(g.mesh, np.asarray(g.landmarks["base_centre"], dtype=float))
    form = dolfinx.fem.form(-ufl.dot(x - x0, n) / 3 * g.ds(name, metadata={"quadrature_degree": 2}))
    return g.mesh.comm.allreduce(dolfinx.fem.assemble_scalar(form), op=MPI.SUM)


def normal_integral(g: geo.Geometry, name: str) -> np.ndarray:
    vector_area = meshkit.triangle_area_normals(geo.surface_triangles(g, name)).sum(0)
    return np.asarray(g.mesh.comm.allreduce(vector_area, op=MPI.SUM))


# ---------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def cache_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("mesh_cache")


@pytest.fixture(scope="module")
def biv(cache_root) -> geo.Geometry:
    return geo.biv_ellipsoid(resolution="coarse", cache_dir=cache_root)


@pytest.fixture(scope="module")
def lv() -> geo.Geometry:
    return geo.lv_ellipsoid(resolution="default", cache_dir=False)


BOX_GROUPS = {"LV_ENDO": (11, "x", 0.0), "EPI": (22, "x", BOX[0]), "BASE": (33, "z", BOX[2])}


def box_points_cells(size: float = 4.0):
    """A tetrahedral box [0,10]x[0,20]x[0,30] from gmsh: points, tets, and the tagged faces (triangles, tags)."""
    return gmsh_box(BOX_GROUPS, size)[:4]


def write_box_msh(path: Path, named: bool = True) -> dict[str, int]:
    """The box as gmsh .msh with one physical surface group per tagged face; returns facet counts per name."""
    return gmsh_box(BOX_GROUPS, 4.0, path, named)[4]


def write_vtu(path: Path, points, tets, tris, values, array="gmsh:physical") -> None:
    cells = [("tetra", tets), ("triangle", tris)]
    meshio.write(path, meshio.Mesh(points, cells, cell_data={array: [np.zeros(len(tets), int), values]}))


BOX_AREAS = {"LV_ENDO": BOX[1] * BOX[2], "EPI": BOX[1] * BOX[2], "BASE": BOX[0] * BOX[1]}
BOX_MARKERS = {name: tag for name, (tag, _, _) in BOX_GROUPS.items()}


# ---------------------------------------------------------------------------------------------- parameters


def test_parameters_defaults_and_errors():
    p = geo.BiVParameters()
    p.validate()
    # Wall thickness of the default LV at mid height (SPEC 1: 12-14 mm) from the ellipsoids themselves.
    z = -p.lv_epi_r_long / 2
    radial = p.lv_epi().a_x * p.lv_epi().section_scale(z) - p.lv_endo().a_x * p.lv_endo().section_scale(z)
    assert 12.0 <= radial <= 14.0
    assert 90.0 <= p.lv_epi_r_long <= 100.0
    assert 120e3 <= p.lv_endo().truncated_volume(0.0) <= 160e3
    land = geo.LVParameters.land2015()
    assert (land.r_short_endo, land.r_short_epi, land.r_long_endo, land.r_long_epi, land.base) == (7, 10, 17, 20, 5)
    with pytest.raises(ConfigError, match="lv_wall"):
        geo.BiVParameters.from_overrides({"lv_wall": 13})
    with pytest.raises(ConfigError, match="lv_epi_r_short"):
        geo.BiVParameters.from_overrides({"lv_epi_r_short": 20.0})
    with pytest.raises(ConfigError, match="no septum"):
        geo.BiVParameters.from_overrides({"rv_offset": 80.0})
    with pytest.raises(ConfigError, match="base"):
        geo.LVParameters.from_overrides({"base": 90.0})
    with pytest.raises(ConfigError, match="resolution") as err:
        geo.lv_ellipsoid(resolution="medium", cache_dir=False)
    assert "xfine" in str(err.value)  # the message lists every resolution
    # the uniform family refines strictly, each level its own mesh (cache key)
    uniform = [r for r in geo.RESOLUTIONS if r != "graded"]
    sizes = [geo.mesh_size(p, r) for r in uniform]
    assert uniform == ["coarse", "default", "fine", "xfine"] and sizes == sorted(sizes, reverse=True)
    assert len(set(sizes)) == len(sizes) and len({geo.geometry_hash("biv", p, r) for r in uniform}) == len(uniform)
    assert geo.geometry_hash("biv", p, "coarse") != geo.geometry_hash("biv", p, "default")
    assert geo.geometry_hash("biv", p, "coarse") != geo.geometry_hash(
        "biv", geo.BiVParameters.from_overrides({"rv_wall": 4.0}), "coarse"
    )


def test_tetrahedron_quality_of_regular_and_flat_tetrahedra():
    X = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1], [0.5, 0.5, 0.0]], float)
    T = np.array([[0, 1, 2, 3], [0, 1, 2, 4]])
    vol, q = meshkit.signed_volumes(X, T), meshkit.radius_ratio(X, T)
    assert abs(vol[0]) == pytest.approx(8.0 / 3.0)  # edge 2 sqrt(2): V = a^3 / (6 sqrt 2)
    assert q[0] == pytest.approx(1.0)
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1e-12]], float)
    assert meshkit.radius_ratio(flat, np.array([[0, 1, 2, 3]]))[0] < 1e-6


# ---------------------------------------------------------------------------------------------- LV analytic


def test_lv_tags_and_base_plane(lv):
    assert lv.markers == {"LV_ENDO": 1, "EPI": 3, "BASE": 4}
    for name in lv.markers:
        assert lv.facet_count(name) > 0
    base = global_triangles(lv, "BASE")
    assert np.abs(base[:, :, 2]).max() < 1e-9
    n = meshkit.triangle_area_normals(base)
    assert np.all(n[:, 2] > 0) and np.allclose(n[:, :2], 0, atol=1e-9)  # outward = +z


def test_lv_surface_areas_match_truncated_spheroids(lv):
    p = geo.LVParameters()
    expected = {
        "LV_ENDO": spheroid_area(p.r_short_endo, p.r_long_endo, p.base),
        "EPI": spheroid_area(p.r_short_epi, p.r_long_epi, p.base),
        "BASE": math.pi * (p.r_short_epi**2 - p.r_short_endo**2),
    }
    for name, value in expected.items():
        assert area(global_triangles(lv, name)) == pytest.approx(value, rel=0.015), name


def test_lv_shell_and_cavity_volumes(lv):
    p = geo.LVParameters()
    X, T = meshkit.gather_points_and_cells(lv.mesh, root=0)
    if lv.mesh.comm.rank == 0:
        shell = np.abs(meshkit.signed_volumes(X, T)).sum()
        exact = p.lv_epi().truncated_volume(p.base) - p.lv_endo().truncated_volume(p.base)
        assert shell == pytest.approx(exact, rel=0.015)
    cavity = cavity_volume_ufl(lv, "LV_ENDO")
    assert cavity == pytest.approx(p.lv_endo().truncated_volume(p.base), rel=0.02)
    assert geo.summary(lv)["cavity_volumes_ml"]["LV"] == pytest.approx(cavity * 1e-3, rel=1e-10)


def test_land2015_preset_is_cut_at_z5():
    g = geo.lv_ellipsoid(geo.LVParameters.land2015(), resolution="coarse", cache_dir=False)
    base = global_triangles(g, "BASE")
    assert np.abs(base[:, :, 2] - 5.0).max() < 1e-9
    x = g.mesh.geometry.x
    assert x[:, 2].max() == pytest.approx(5.0) and x[:, 2].min() == pytest.approx(-20.0, abs=1e-6)
    assert area(base) == pytest.approx(math.pi * (100 * (1 - 25 / 400) - 49 * (1 - 25 / 289)), rel=0.03)


def test_curved_elements_follow_the_ellipsoids(tmp_path):
    """order = 2: 10-node tetrahedra with the edge midpoints on the ellipsoids. The wall and cavity volumes of
    the coarse Land LV are exact to O(h^3) (measured 3e-5 and 1e-4) where the straight-sided mesh misses by
    O(h^2) (0.5 % and 2.6 %); the curved mesh is its own cache entry and survives the cache's XDMF round trip."""
    land = geo.LVParameters.land2015()
    exact = {"wall": land.lv_epi().truncated_volume(land.base) - land.lv_endo().truncated_volume(land.base)}
    exact["cavity"] = land.lv_endo().truncated_volume(land.base)
    error = {}
    for order in (1, 2):
        g = geo.lv_ellipsoid(land, resolution="coarse", cache_dir=tmp_path, order=order)
        again = geo.lv_ellipsoid(land, resolution="coarse", cache_dir=tmp_path, order=order)  # a cache hit
        assert g.mesh.geometry.cmaps[0].degree == again.mesh.geometry.cmaps[0].degree == order
        wall = g.mesh.comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(1.0 * ufl.dx(g.mesh))))
        error[order] = {
            "wall": abs(wall / exact["wall"] - 1),
            "cavity": abs(cavity_volume_ufl(g, "LV_ENDO") / exact["cavity"] - 1),
        }
        assert {n: again.facet_count(n) for n in g.markers} == {n: g.facet_count(n) for n in g.markers}
    assert error[2]["wall"] < 1e-3 and error[2]["cavity"] < 1e-3, error
    assert error[1]["cavity"] > 10 * error[2]["cavity"], error
    assert len(list(tmp_path.iterdir())) == 2  # two cache entries
    assert geo.geometry_hash("lv", land, "coarse", order=1) == geo.geometry_hash("lv", land, "coarse")
    assert geo.geometry_hash("lv", land, "coarse", order=2) != geo.geometry_hash("lv", land, "coarse")
    with pytest.raises(ConfigError, match="order"):
        geo.lv_ellipsoid(land, resolution="coarse", cache_dir=False, order=3)


# ---------------------------------------------------------------------------------------------- BiV anatomy


def test_biv_tags_connected_and_valid(biv):
    assert biv.markers == geo.MARKERS
    assert all(biv.facet_count(n) > 0 for n in geo.MARKERS)
    report = geo.check_mesh(biv.mesh)
    assert report.valid and report.num_components == 1
    assert report.quality_min > 0.15
    assert 8000 <= geo.p2_dofs(biv.mesh) <= 15000
    base = global_triangles(biv, "BASE")
    assert np.abs(base[:, :, 2]).max() < 1e-9


def test_biv_surface_is_closed_and_cavities_are_closed_by_the_base(biv):
    every = global_triangles(biv, *geo.MARKERS)
    edges = np.sort(np.concatenate([every[:, [i, j]] for i, j in ((0, 1), (1, 2), (2, 0))]), axis=1)
    _, counts = np.unique(edges.reshape(len(edges), -1).round(9), axis=0, return_counts=True)
    assert np.all(counts == 2)  # watertight boundary
    for name in ("LV_ENDO", "RV_ENDO"):
        tris = global_triangles(biv, name)
        e = np.sort(np.concatenate([tris[:, [i, j]] for i, j in ((0, 1), (1, 2), (2, 0))]), axis=1)
        flat = e.reshape(len(e), -1).round(9)
        uniq, counts = np.unique(flat, axis=0, return_counts=True)
        rim = uniq[counts == 1].reshape(-1, 2, 3)
        assert len(rim) > 0 and np.abs(rim[:, :, 2]).max() < 1e-9, name  # the only open edges lie on z = 0
        # closed by the lid: int_endo n dA = (lid area) e_z
        n = normal_integral(biv, name)
        assert abs(n[0]) < 1e-8 * n[2] and abs(n[1]) < 1e-8 * n[2] and n[2] > 0


def test_biv_wall_thickness_at_mid_height_and_rv_crescent(biv):
    p = geo.BiVParameters()
    z = -p.lv_epi_r_long / 2
    endo, epi, rv = (global_triangles(biv, n) for n in ("LV_ENDO", "EPI", "RV_ENDO"))
    origin = [0.0, 0.0, z]
    for angle in (-40, -20, 0, 20, 45, 60):  # LV free wall, degrees from lateral (-y) towards +x
        d = [math.sin(math.radians(angle)), -math.cos(math.radians(angle)), 0.0]
        t_endo, t_epi = ray_hits(endo, origin, d), ray_hits(epi, origin, d)
        assert len(t_endo) == 1 and len(t_epi) == 1 and len(ray_hits(rv, origin, d)) == 0
        assert 12.0 <= t_epi[0] - t_endo[0] <= 14.0, angle
    # Towards the RV (+y) and 45 deg either side: LV cavity, septum (LV wall), RV cavity, RV free wall.
    for angle in (-45, 0, 45):
        d = [math.sin(math.radians(angle)), math.cos(math.radians(angle)), 0.0]
        t_endo, t_rv, t_epi = ray_hits(endo, origin, d), ray_hits(rv, origin, d), ray_hits(epi, origin, d)
        assert len(t_endo) == 1 and len(t_rv) == 2 and len(t_epi) == 1, angle
        assert t_endo[0] < t_rv[0] < t_rv[1] < t_epi[0]
        assert 12.0 <= t_rv[0] - t_endo[0] <= 14.0  # the septum is LV wall
        assert t_rv[1] - t_rv[0] > 5.0  # an open RV cavity
        if angle == 0:
            assert 4.0 <= t_epi[0] - t_rv[1] <= 6.0  # RV free wall
    # The free-wall landmark lies on the epicardium (not under the RV).
    mid = np.asarray(biv.landmarks["lv_free_wall_mid"])
    d = mid - origin
    assert ray_hits(epi, origin, d / np.linalg.norm(d))[0] == pytest.approx(np.linalg.norm(d), abs=1.0)


def test_biv_cavity_volumes(biv):
    p = geo.BiVParameters()
    lv_cavity = cavity_volume_ufl(biv, "LV_ENDO")
    assert lv_cavity == pytest.approx(p.lv_endo().truncated_volume(0.0), rel=0.05)  # coarse: chords cut in
    # RV cavity: RV endo ellipsoid below the base minus the LV epicardium, by midpoint quadrature on a grid.
    rv, lv_epi, hgrid = p.rv_endo(), p.lv_epi(), 0.5
    x = np.arange(-rv.a_x, rv.a_x, hgrid) + hgrid / 2
    y = np.arange(rv.y0 - rv.a_y, rv.y0 + rv.a_y, hgrid) + hgrid / 2
    zs = np.arange(-rv.c, 0.0, hgrid) + hgrid / 2
    total = 0.0
    X, Y = np.meshgrid(x, y, indexing="ij")
    for zz in zs:
        pts = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, zz)])
        total += np.count_nonzero((rv.level(pts) < 0) & (lv_epi.level(pts) > 0)) * hgrid**3
    assert 100e3 <= total <= 150e3
    assert cavity_volume_ufl(biv, "RV_ENDO") == pytest.approx(total, rel=0.04)


# ---------------------------------------------------------------------------------------------- caching, I/O


def test_generation_is_deterministic():
    a = geo.lv_ellipsoid(geo.LVParameters.land2015(), resolution="coarse", cache_dir=False)
    b = geo.lv_ellipsoid(geo.LVParameters.land2015(), resolution="coarse", cache_dir=False)
    # (the mesh hash is of the parameters and the resolution, equal by construction: compare the meshes)
    assert {n: a.facet_count(n) for n in a.markers} == {n: b.facet_count(n) for n in b.markers}
    xa, xb = a.mesh.geometry.x, b.mesh.geometry.x
    assert len(xa) == len(xb)
    if MPI.COMM_WORLD.size == 1:
        assert np.array_equal(np.sort(xa.view("f8,f8,f8"), axis=0), np.sort(xb.view("f8,f8,f8"), axis=0))


def test_cache_hit_is_used_and_atomic(biv, cache_root, monkeypatch):
    entries = [p for p in cache_root.iterdir()]
    assert [p.name for p in entries] == [biv.mesh_hash]  # no temporary directory left behind
    assert (cache_root / biv.mesh_hash / "geometry.json").is_file()

    def no_meshing(*args, **kwargs):
        raise AssertionError("the cached mesh should have been read")

    monkeypatch.setattr(idealized, "_mesh_with_gmsh", no_meshing)
    again = geo.biv_ellipsoid(resolution="coarse", cache_dir=cache_root)
    assert again.mesh_hash == biv.mesh_hash
    assert again.mesh.topology.index_map(0).size_global == biv.mesh.topology.index_map(0).size_global
    assert {n: again.facet_count(n) for n in again.markers} == {n: biv.facet_count(n) for n in biv.markers}
    # the run that generated the mesh got it as read back from the cache: the same numbering as every later run
    # (so the same round-off: a first run and a resumed one continue alike)
    assert np.array_equal(again.mesh.geometry.x, biv.mesh.geometry.x)
    assert np.array_equal(again.mesh.geometry.dofmaps[0], biv.mesh.geometry.dofmaps[0])
    with pytest.raises(AssertionError, match="cached"):  # other parameters: a different hash, a cache miss
        geo.biv_ellipsoid(geo.BiVParameters(rv_wall=4.5), resolution="coarse", cache_dir=cache_root)


def test_environment_variable_sets_cache_root(tmp_path, monkeypatch):
    monkeypatch.setenv("HEARTPATCH_CACHE", str(tmp_path))
    assert geo.default_cache_dir() == tmp_path / "meshes"


def test_write_read_roundtrip(biv, tmp_path):
    directory = geo.write_geometry(biv, tmp_path / "heart")
    grids = {g.get("Name") for g in ET.parse(directory / "mesh.xdmf").getroot().iter("Grid")}
    assert {"mesh", "facet_tags", "cell_tags"} <= grids
    meta = json.loads((directory / "geometry.json").read_text())
    assert meta["markers"] == geo.MARKERS and meta["mesh_hash"] == biv.mesh_hash
    back = geo.read_geometry(directory)
    assert (back.kind, back.markers, back.parameters, back.mesh_hash, back.landmarks) == (
        biv.kind,
        biv.markers,
        biv.parameters,
        biv.mesh_hash,
        biv.landmarks,
    )
    for name in geo.MARKERS:
        assert back.facet_count(name) == biv.facet_count(name)
        assert area(global_triangles(back, name)) == pytest.approx(area(global_triangles(biv, name)), rel=1e-12)
    # the same file through load_mesh: names from the sibling geometry.json
    user = geo.load_mesh(directory / "mesh.xdmf")
    assert user.kind == "user" and user.markers == geo.MARKERS
    assert user.landmarks["long_axis"] == pytest.approx([0, 0, -1], abs=1e-9)
    assert np.linalg.norm(np.asarray(user.landmarks["septum_direction"]) - [0, 1, 0]) < 0.1


# ---------------------------------------------------------------------------------------------- user meshes


def test_load_msh_with_named_groups(tmp_path):
    path = tmp_path / "box.msh"
    counts = write_box_msh(path)
    g = geo.load_mesh(path)
    assert g.kind == "user" and g.markers == {"LV_ENDO": 1, "EPI": 3, "BASE": 4}  # relabelled to the standard
    for name, value in BOX_AREAS.items():
        assert g.facet_count(name) == counts[name]
        assert area(global_triangles(g, name)) == pytest.approx(value, rel=1e-12)
    assert g.landmarks["base_centre"] == pytest.approx([5.0, 10.0, 30.0])
    assert g.landmarks["long_axis"] == pytest.approx([0.0, 0.0, -1.0])
    with pytest.raises(MissingTagError, match="RV_ENDO"):
        g.require("LV_ENDO", "RV_ENDO")  # e.g. BiV inflation on an LV mesh


def test_load_msh_unnamed_groups_need_markers(tmp_path):
    path = tmp_path / "unnamed.msh"
    write_box_msh(path, named=False)
    with pytest.raises(MeshError, match="no names"):
        geo.load_mesh(path)
    g = geo.load_mesh(path, markers={"lv_endo": 11, "EPI": 22, "BASE": 33})
    assert g.markers == {"LV_ENDO": 1, "EPI": 3, "BASE": 4}
    assert area(global_triangles(g, "BASE")) == pytest.approx(BOX_AREAS["BASE"], rel=1e-12)
    with pytest.raises(MeshError, match="no facet has that tag"):
        geo.load_mesh(path, markers={"LV_ENDO": 11, "RV_ENDO": 99})


def test_load_vtu_with_gmsh_physical_and_named_array(tmp_path):
    points, tets, tris, values = box_points_cells()
    path = tmp_path / "box.vtu"
    write_vtu(path, points, tets, tris, values)
    with pytest.raises(MeshError, match="no names"):
        geo.load_mesh(path)
    g = geo.load_mesh(path, markers=BOX_MARKERS)
    for name, value in BOX_AREAS.items():
        assert g.facet_count(name) == np.count_nonzero(values == BOX_MARKERS[name])
        assert area(global_triangles(g, name)) == pytest.approx(value, rel=1e-12)
    other = tmp_path / "named.vtu"
    write_vtu(other, points, tets, tris, values, array="surface_id")
    g2 = geo.load_mesh(other, markers=BOX_MARKERS, facet_array="surface_id")
    assert g2.facet_count("EPI") == g.facet_count("EPI")
    (tmp_path / "named.json").write_text(json.dumps({"markers": BOX_MARKERS}))  # names from a sibling JSON
    assert geo.load_mesh(other, facet_array="surface_id").markers == {"LV_ENDO": 1, "EPI": 3, "BASE": 4}


def _interior_vertex_cell(points, tets):
    centre = np.asarray(BOX) / 2
    v = int(np.argmin(np.linalg.norm(points - centre, axis=1)))
    cell = int(np.flatnonzero((tets == v).any(axis=1))[0])
    others = [k for k in tets[cell] if k != v]
    a, b, c = points[others]
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    return v, a, n


def test_inverted_and_degenerate_elements_are_rejected(tmp_path):
    points, tets, tris, values = box_points_cells()
    ok = geo.check_tetrahedra(points, tets)
    assert ok.valid and ok.num_components == 1
    v, a, n = _interior_vertex_cell(points, tets)
    inverted = points.copy()
    inverted[v] -= 2.0 * ((points[v] - a) @ n) * n  # mirror the vertex through the opposite face
    report = geo.check_tetrahedra(inverted, tets)
    assert report.num_inverted >= 1 and report.num_folded_facets >= 1 and not report.valid
    write_vtu(tmp_path / "inverted.vtu", inverted, tets, tris, values)
    with pytest.raises(MeshError, match=r"[1-9]\d* inverted"):
        geo.load_mesh(tmp_path / "inverted.vtu", markers=BOX_MARKERS)
    flat = points.copy()
    flat[v] -= ((points[v] - a) @ n) * n  # onto the opposite face: zero volume
    assert geo.check_tetrahedra(flat, tets).num_degenerate >= 1
    write_vtu(tmp_path / "flat.vtu", flat, tets, tris, values)
    with pytest.raises(MeshError, match="degenerate"):
        geo.load_mesh(tmp_path / "flat.vtu", markers=BOX_MARKERS)


def test_non_tetrahedral_mesh_is_rejected(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    meshio.write(tmp_path / "hex.vtu", meshio.Mesh(pts, [("hexahedron", np.arange(8)[None, :])]))
    with pytest.raises(MeshError, match="tetra"):
        geo.load_mesh(tmp_path / "hex.vtu", markers={"BASE": 1})
    with pytest.raises(MeshError, match="unsupported format"):
        (tmp_path / "heart.stl").write_text("solid")
        geo.load_mesh(tmp_path / "heart.stl")


def test_missing_tag_error_names_the_tag(lv):
    with pytest.raises(MissingTagError) as info:
        lv.require("LV_ENDO", "RV_ENDO")
    assert info.value.tag == "RV_ENDO"
    assert "RV_ENDO" in str(info.value) and "LV_ENDO=1" in str(info.value)
    with pytest.raises(MissingTagError, match="RV_ENDO"):
        lv.ds("RV_ENDO")


# ---------------------------------------------------------------------------------------------- CLI, MPI


def test_mesh_command_writes_and_summarizes(tmp_path):
    from typer.testing import CliRunner

    from heartpatch.cli import app

    out = tmp_path / "lv"
    args = [
        "mesh",
        "--out",
        str(out),
        "--kind",
        "lv",
        "--resolution",
        "coarse",
        "--r-short-endo",
        "20",
        "--r-long-endo=80",
        "--no-cache",
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    meta = json.loads((out / "geometry.json").read_text())
    assert meta["parameters"]["r_short_endo"] == 20.0 and meta["parameters"]["r_long_endo"] == 80.0
    assert "LV_ENDO" in result.output and "P2 displacement dofs" in result.output
    # the printed LV cavity volume agrees with the analytic truncated ellipsoid (within the coarse chord error)
    line = next(ln for ln in result.output.splitlines() if "LV cavity volume" in ln)
    printed = float(line.split("│")[-2])
    assert printed == pytest.approx(geo.Ellipsoid(20, 20, 80).truncated_volume(0.0) * 1e-3, rel=0.06)
    bad = CliRunner().invoke(app, ["mesh", "--out", str(out), "--kind", "lv", "--rv-wall", "4"])
    assert isinstance(bad.exception, ConfigError) and "rv_wall" in str(bad.exception)


MPI_SCRIPT = """
import heartpatch
from mpi4py import MPI
from heartpatch import geometry as geo
g = geo.biv_ellipsoid(resolution="coarse", cache_dir=False)
counts = {n: g.facet_count(n) for n in g.markers}
cells = g.mesh.topology.index_map(3).size_global
local = g.mesh.topology.index_map(3).size_local
lv = geo.cavity_volume(g, "LV_ENDO")
if MPI.COMM_WORLD.rank == 0:
    print("RESULT", cells, counts, MPI.COMM_WORLD.size, local < cells, round(lv, 6))
"""


@pytest.mark.mpi
def test_parallel_biv_has_the_same_global_mesh(biv):
    mpiexec = Path(sys.executable).parent / "mpiexec"
    if not mpiexec.exists():
        pytest.skip("mpiexec not available")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    run = subprocess.run(
        [str(mpiexec), "-n", "2", sys.executable, "-c", MPI_SCRIPT],
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
    )
    assert run.returncode == 0, run.stderr
    line = next(ln for ln in run.stdout.splitlines() if ln.startswith("RESULT"))
    counts = {n: biv.facet_count(n) for n in biv.markers}
    cells = biv.mesh.topology.index_map(3).size_global
    lv = round(geo.cavity_volume(biv, "LV_ENDO"), 6)
    assert line == f"RESULT {cells} {counts} 2 True {lv}"
