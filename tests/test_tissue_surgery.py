"""Mesh surgery of SPEC 4-5 (tissue.surgery, tissue.wall, meshkit): geodesic distance, thinning, the patch layer."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.csgraph as csg
from scipy.spatial import cKDTree

import heartpatch  # noqa: F401
import dolfinx
from mpi4py import MPI

from heartpatch import geometry as G
from heartpatch import fields
from heartpatch import meshkit as mk
from heartpatch import tissue as T
from heartpatch.config import InfarctSpec
from heartpatch.errors import ConfigError
from heartpatch.microstructure import compute_fibers

LV = G.LVParameters()


# --------------------------------------------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------------------------------------------
# lv_fine: the session fixture of conftest.py
@pytest.fixture(scope="module")
def lv(lv_default):
    return lv_default


@pytest.fixture(scope="module")
def biv(biv_default):
    return biv_default


@pytest.fixture(scope="module")
def centre(lv):
    return np.asarray(lv.landmarks["lv_free_wall_mid"])


@pytest.fixture(scope="module")
def thinned(lv):
    return T.thin_infarct(lv, InfarctSpec())


@pytest.fixture(scope="module")
def patched(lv):
    return T.add_surface_patch(lv)


def surface_mesh(shape: str, h: float):
    """A gmsh triangulation of a flat disc (radius 60) or a sphere (radius 50): (points, triangles)."""
    import gmsh

    gmsh.initialize(readConfigFiles=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("Mesh.RandomSeed", 1)
        if shape == "disc":
            gmsh.model.occ.addDisk(0, 0, 0, 60, 60)
        else:
            gmsh.model.occ.addSphere(0, 0, 0, 50)
        gmsh.model.occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMax", h)
        gmsh.option.setNumber("Mesh.MeshSizeMin", 0.5 * h)
        gmsh.model.mesh.generate(2)
        tags, xyz, _ = gmsh.model.mesh.getNodes()
        _, nodes = gmsh.model.mesh.getElementsByType(2)
    finally:
        gmsh.finalize()
    points = np.zeros((int(tags.max()) + 1, 3))
    points[tags.astype(int)] = xyz.reshape(-1, 3)
    return points, nodes.reshape(-1, 3).astype(np.int64)


def lv_cavity_volume(geometry) -> float:
    """V = -1/3 int_endo x . n dA (n out of the myocardium; the base z = 0 contains the origin: no lid term)."""
    t = G.surface_triangles(geometry, "LV_ENDO")
    local = -np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0
    return geometry.mesh.comm.allreduce(float(local), op=MPI.SUM)


def facet_counts(arrays: T.MeshArrays) -> dict[int, int]:
    v, c = np.unique(arrays.facet_values, return_counts=True)
    return dict(zip(v.tolist(), c.tolist()))


def assemble_area(geometry, name: str) -> float:
    ds = geometry.ds(name, metadata={"quadrature_degree": 1})
    form = dolfinx.fem.form(dolfinx.fem.Constant(geometry.mesh, 1.0) * ds)
    return geometry.mesh.comm.allreduce(dolfinx.fem.assemble_scalar(form), op=MPI.SUM)


# --------------------------------------------------------------------------------------------------------------
# geometry kernels
# --------------------------------------------------------------------------------------------------------------
def test_geodesic_distance_is_exact_on_a_plane():
    """The virtual-source fast marching update is exact for a point source on a flat triangulation."""
    x, tri = surface_mesh("disc", 4.0)
    source = np.array([3.3, -2.1, 0.0])
    g = mk.geodesic_distance(x, tri, source)
    used = np.unique(tri)
    np.testing.assert_allclose(g[used], np.linalg.norm(x[used] - source, axis=1), atol=1e-9)


def test_geodesic_distance_on_a_sphere():
    """Great-circle distances within 1 %, and between the chord (lower) and the edge-graph path (upper bound)."""
    R = 50.0
    x, tri = surface_mesh("sphere", 5.0)
    direction = np.array([0.3, -0.8, 0.2]) / np.linalg.norm([0.3, -0.8, 0.2])
    source = R * direction
    g = mk.geodesic_distance(x, tri, source, stop=45.0)
    used = np.unique(tri)
    u = x[used] / np.linalg.norm(x[used], axis=1)[:, None]
    exact = R * np.arccos(np.clip(u @ direction, -1, 1))
    ok = (exact > 5.0) & (exact < 40.0)
    assert np.max(np.abs(g[used][ok] / exact[ok] - 1)) < 0.01
    assert np.all(np.isinf(g[used][exact > 50.0]))  # beyond `stop`
    # bounds: chord <= g <= shortest path along edges (from the vertices of the source triangle)
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    A = sp.csr_matrix((np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1), (e[:, 0], e[:, 1])), shape=(len(x),) * 2)
    A = A.maximum(A.T)
    proj = mk.project_to_surface(source[None], x, tri)  # the march starts at the source's foot on the mesh
    foot, t0 = proj.foot[0], tri[proj.triangle[0]]
    dijkstra = np.min([csg.dijkstra(A, indices=v) + np.linalg.norm(x[v] - foot) for v in t0], axis=0)
    fin = np.isfinite(g)
    assert np.all(g[fin] >= np.linalg.norm(x[fin] - foot, axis=1) - 1e-9)
    assert np.all(g[fin] <= dijkstra[fin] + 1e-9)


def test_closest_point_on_triangles():
    rng = np.random.default_rng(0)
    a, b, c = (rng.normal(size=(400, 3)) for _ in range(3))
    p = 2 * rng.normal(size=(400, 3))
    q, bary = mk.closest_point_on_triangles(p, a, b, c)
    assert np.all(bary >= -1e-12) and np.allclose(bary.sum(axis=1), 1.0)
    np.testing.assert_allclose(q, bary[:, :1] * a + bary[:, 1:2] * b + bary[:, 2:] * c)
    # no sampled point of the triangle is closer
    w = rng.dirichlet(np.ones(3), size=2000)
    samples = np.einsum("sk,nkd->nsd", w, np.stack([a, b, c], axis=1))
    best = np.min(np.linalg.norm(samples - p[:, None], axis=2), axis=1)
    assert np.all(np.linalg.norm(p - q, axis=1) <= best + 1e-12)


def test_gather_and_rebuild_roundtrip(lv):
    """gather -> build_mesh reproduces nodes, cells, tags and the dolfinx surface measures."""
    a = T.gather_mesh(lv)
    same = T.derived_geometry(lv, a, "copy", {})
    b = T.gather_mesh(same)
    assert facet_counts(a) == facet_counts(b)
    volume = [np.abs(mk.signed_volumes(m.points, m.cells)).sum() for m in (a, b)]
    assert volume[0] == pytest.approx(volume[1], rel=1e-12)
    for name in ("LV_ENDO", "EPI", "BASE"):
        assert np.isclose(assemble_area(lv, name), assemble_area(same, name), rtol=1e-12)
    assert same.mesh_hash != lv.mesh_hash and same.parameters["copy"] == {}


# --------------------------------------------------------------------------------------------------------------
# chronic thinning (SPEC 4)
# --------------------------------------------------------------------------------------------------------------
def test_thinning_keeps_topology_tags_and_validity(lv, thinned):
    a, b = T.gather_mesh(lv), T.gather_mesh(thinned)
    assert facet_counts(a) == facet_counts(b)
    assert np.array_equal(np.unique(a.cell_values), np.unique(b.cell_values))
    assert len(a.cells) == len(b.cells) and len(a.points) == len(b.points)
    assert thinned.mesh_hash != lv.mesh_hash and thinned.parameters["thinning"]["fraction"] == 0.378
    report = G.check_tetrahedra(b.points, b.cells)
    assert report.valid and report.num_components == 1
    q0 = mk.radius_ratio(a.points, a.cells).min()
    assert report.quality_min > 0.15 and report.quality_min > 0.5 * q0
    # the dolfinx tags follow the moved mesh: EPI and BASE are fixed, the LV endocardium grows
    assert np.isclose(assemble_area(thinned, "EPI"), assemble_area(lv, "EPI"), rtol=1e-12)
    assert np.isclose(assemble_area(thinned, "BASE"), assemble_area(lv, "BASE"), rtol=1e-12)


def test_thinning_moves_only_the_fibrotic_endocardium(lv, thinned, centre):
    """Wall at the centre thinned by 37.8 %; epicardium, base and remote wall untouched."""
    a, b = T.gather_mesh(lv), T.gather_mesh(thinned)
    # same node numbering? match by the fixed surfaces instead of assuming it
    tree_fixed = cKDTree(b.points)
    fixed = a.nodes_tagged(lv.markers, "EPI", "BASE")
    assert np.max(tree_fixed.query(a.points[fixed])[0]) < 1e-9
    wp0 = T.locate_on_lv_wall(a, lv.markers, centre)
    wp1 = T.locate_on_lv_wall(b, thinned.markers, centre)
    assert wp1.thickness / wp0.thickness == pytest.approx(1 - 0.378, abs=0.015)
    d = T.wall_distance(a, lv.markers, wp0, reach=45.0)
    move = tree_fixed.query(a.points)[0]  # distance to the nearest thinned node: 0 for unmoved nodes
    endo = a.nodes_tagged(lv.markers, "LV_ENDO")
    assert np.max(move[endo[d[endo] > 30.0]]) < 1e-9  # remote endocardium: prescribed zero
    assert np.max(move[endo]) > 4.0  # 37.8 % of ~13 mm in the core
    # the harmonic extension decays away from the thinned region: interior nodes farther than 45 mm
    assert np.max(move[d > 45.0]) < 0.05 * np.max(move)


def test_thinning_cavity_volume_gain(lv, lv_fine, thinned, centre):
    """The LV cavity grows by the wall volume removed: exact integral on the spheroids, converging O(h^2)."""
    infarct = InfarctSpec()
    ref = T.reference_thinning_volume(LV.r_short_endo, LV.r_long_endo, LV.r_short_epi, LV.r_long_epi, centre, infarct)
    # rough size: area of the thinned endocardium x its mean displacement (0.378 x 13 mm x mean taper)
    rough = math.pi * (22.5 * 28.0 / 42.0) ** 2 * 0.378 * 13.0
    assert 0.5 * rough < ref < 1.5 * rough
    gain = lv_cavity_volume(thinned) - lv_cavity_volume(lv)
    assert gain > 0
    err_default = gain / ref - 1
    gain_fine = lv_cavity_volume(T.thin_infarct(lv_fine, infarct)) - lv_cavity_volume(lv_fine)
    err_fine = gain_fine / ref - 1
    assert abs(err_default) < 0.06 and abs(err_fine) < 0.03
    assert abs(err_fine) < 0.6 * abs(err_default)  # second order: (4.1/6.4)^2 = 0.41


def test_thinning_of_the_biv_leaves_the_rv_alone(biv):
    th = T.thin_infarct(biv, InfarctSpec())
    a, b = T.gather_mesh(biv), T.gather_mesh(th)
    rv = a.nodes_tagged(biv.markers, "RV_ENDO")
    assert np.max(cKDTree(b.points).query(a.points[rv])[0]) < 1e-9
    assert G.check_tetrahedra(b.points, b.cells).valid
    assert lv_cavity_volume(th) > lv_cavity_volume(biv) + 3000.0


def test_thinning_errors(lv):
    with pytest.raises(ConfigError, match="base"):
        T.thin_infarct(lv, InfarctSpec(centre=(29.0, -29.0, -14.0)))
    with pytest.raises(ConfigError, match="fraction"):
        T.thin_infarct(lv, InfarctSpec(), fraction=1.2)


# --------------------------------------------------------------------------------------------------------------
# surface patch layer (SPEC 5)
# --------------------------------------------------------------------------------------------------------------
def test_surface_patch_is_one_valid_conforming_body(lv, patched):
    a, b = T.gather_mesh(lv), T.gather_mesh(patched)
    layer = b.cell_values == T.PATCH
    assert patched.cell_markers["PATCH"] == T.PATCH and layer.any()
    assert np.array_equal(b.cell_values[~layer], np.full((~layer).sum(), T.MYOCARDIUM))
    report = G.check_tetrahedra(b.points, b.cells)
    assert report.valid and report.num_components == 1  # bonded: the layer shares the epicardial nodes
    quality = mk.radius_ratio(b.points, b.cells)
    assert quality[layer].min() > 0.03  # thin layer (<= 2 mm over ~6 mm triangles); rim collapsed, not cut
    assert np.isclose(quality[~layer].min(), mk.radius_ratio(a.points, a.cells).min())
    # the layer's nodes: the shared epicardial ones plus new ones above them, at most `thickness` away
    epi = T.myocardial_epicardium(b, patched.markers)
    nodes = np.unique(b.cells[layer])
    shared = np.intersect1d(nodes, np.unique(b.cells[~layer]))
    assert np.all(np.isin(shared, epi))
    height = mk.project_to_surface(b.points[nodes], b.points, epi).distance
    assert height.max() <= 2.0 + 1e-9 and height.max() > 1.9
    assert patched.landmarks["patch_centre"] and patched.parameters["surface_patch"]["thickness"] == 2.0


def test_surface_patch_epi_tag_moves_to_the_outer_surface(lv, patched):
    b = T.gather_mesh(patched)
    n = len(b.points)
    layer = b.cell_values == T.PATCH
    boundary = mk.face_keys(mk.boundary_faces(b.cells, n), n)
    tagged = mk.face_keys(b.facets, n)
    assert set(boundary.tolist()) == set(tagged.tolist())  # every boundary face tagged, no interior face tagged
    epi_keys = mk.face_keys(b.facets_tagged(patched.markers, "EPI"), n)
    layer_faces = mk.face_keys(b.cells[layer][:, mk.TET_FACES].reshape(-1, 3), n)
    myo_faces = mk.face_keys(b.cells[~layer][:, mk.TET_FACES].reshape(-1, 3), n)
    interface = np.intersect1d(layer_faces, myo_faces)
    assert len(interface) > 0 and not np.isin(interface, epi_keys).any()  # buried epicardium untagged
    outer = np.intersect1d(layer_faces, boundary)
    assert np.all(np.isin(outer, epi_keys))  # the patch's outer surface is EPI
    a = T.gather_mesh(lv)
    assert facet_counts(a)[lv.markers["LV_ENDO"]] == facet_counts(b)[lv.markers["LV_ENDO"]]
    assert facet_counts(a)[lv.markers["BASE"]] == facet_counts(b)[lv.markers["BASE"]]
    # EPI area (dolfinx tags on the distributed mesh): grows by the lens' extra outer area, a fraction of it
    extra = assemble_area(patched, "EPI") - assemble_area(lv, "EPI")
    footprint = math.pi * 30.0**2
    assert 0.0 < extra < 0.05 * footprint


def test_surface_patch_volume_matches_the_lens(lv, lv_fine, patched, centre):
    """Layer volume vs the exact lens on the spheroid (curvature included), O(h^2) convergence.

    On a plane the paraboloid lens holds pi R^2 h0 / 2; on the epicardium the outward offsets add about
    1.4 %, which the exact reference integrates (h + H h^2/2 + K h^3/3 over the geodesic disc). The
    remaining error is the piecewise-linear profile (under the concave paraboloid) and the collapsed rim.
    """
    ref = T.reference_lens_volume(LV.r_short_epi, LV.r_long_epi, centre, 2.0, 30.0)
    flat = T.flat_lens_volume(2.0, 30.0)
    assert flat == pytest.approx(math.pi * 900.0)
    assert 1.005 < ref / flat < 1.03
    err = T.patch_volume(patched) / ref - 1
    err_fine = T.patch_volume(T.add_surface_patch(lv_fine)) / ref - 1
    assert abs(err) < 0.012 and abs(err_fine) < 0.006
    assert abs(err_fine) < abs(err)


def test_surface_patch_on_the_thinned_morphology(patched, thinned):
    """Thinning leaves the epicardium alone, so the patch is the same layer on the thinned heart."""
    thin_patched = T.add_surface_patch(thinned)
    b = T.gather_mesh(thin_patched)
    report = G.check_tetrahedra(b.points, b.cells)
    assert report.valid and report.num_components == 1
    assert T.patch_volume(thin_patched) == pytest.approx(T.patch_volume(patched), rel=1e-9)


def test_surface_patch_on_the_biv(biv):
    p = T.add_surface_patch(biv, thickness=2.0, radius=30.0, layers=3)
    b = T.gather_mesh(p)
    report = G.check_tetrahedra(b.points, b.cells)
    assert report.valid and report.num_components == 1
    assert mk.radius_ratio(b.points, b.cells)[b.cell_values == T.PATCH].min() > 0.02
    assert facet_counts(T.gather_mesh(biv))[biv.markers["RV_ENDO"]] == facet_counts(b)[biv.markers["RV_ENDO"]]


def test_patched_geometry_survives_write_and_read(patched, tmp_path):
    back = G.read_geometry(G.write_geometry(patched, tmp_path / "geo"), MPI.COMM_WORLD)
    a, b = T.gather_mesh(patched), T.gather_mesh(back)
    assert facet_counts(a) == facet_counts(b)
    assert np.array_equal(np.unique(a.cell_values, return_counts=True), np.unique(b.cell_values, return_counts=True))
    assert back.cell_markers["PATCH"] == T.PATCH and back.mesh_hash == patched.mesh_hash
    assert T.patch_volume(back) == pytest.approx(T.patch_volume(patched), rel=1e-12)


def test_surface_patch_errors(lv, patched, centre):
    with pytest.raises(ConfigError, match="from the epicardium"):
        T.add_surface_patch(lv, centre=centre * 1.5)
    with pytest.raises(ConfigError, match="base"):
        T.add_surface_patch(lv, radius=50.0)
    with pytest.raises(ConfigError, match="already"):
        T.add_surface_patch(patched)


def test_surface_patch_fibres(lv, patched):
    """Myocardium keeps its fibres; the layer gets the epicardial fibre, tangent to the epicardium."""
    ms = compute_fibers(lv)
    msp = T.surface_patch_microstructure(patched, ms)
    a, b = T.gather_mesh(lv), T.gather_mesh(patched)
    ef_src = fields.nodal_values(ms.e_f)
    ef = fields.nodal_values(msp.e_f)
    es, en = fields.nodal_values(msp.e_s), fields.nodal_values(msp.e_n)
    # orthonormal, right-handed everywhere
    for v in (ef, es, en):
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", ef, es), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(ef, es), en, atol=1e-12)
    dist, idx = cKDTree(a.points).query(b.points)
    native = dist < 1e-9
    np.testing.assert_allclose(ef[native], ef_src[idx[native]], atol=1e-14)
    layer_nodes = np.flatnonzero(~native)
    assert len(layer_nodes) > 0
    epi = T.myocardial_epicardium(b, patched.markers)
    proj = mk.project_to_surface(b.points[layer_nodes], b.points, epi)
    n = proj.interpolate(epi, mk.vertex_normals(b.points, epi))
    n /= np.linalg.norm(n, axis=1)[:, None]
    np.testing.assert_allclose(np.einsum("ij,ij->i", ef[layer_nodes], n), 0.0, atol=1e-12)  # tangent
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", es[layer_nodes], n)), 1.0, atol=1e-12)
    # ... and along the fibre of the epicardial point below (helix -60 deg): within a few degrees
    below = proj.interpolate(epi, ef)
    cos = np.abs(np.einsum("ij,ij->i", ef[layer_nodes], below)) / np.linalg.norm(below, axis=1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 5.0
    np.testing.assert_allclose(fields.nodal_values(msp.transmural)[layer_nodes], 1.0)
    alpha = fields.nodal_values(msp.alpha)[layer_nodes]
    assert np.all(np.abs(alpha + 60.0) < 8.0)


# --------------------------------------------------------------------------------------------------------------
# parallel
# --------------------------------------------------------------------------------------------------------------
@pytest.mark.mpi
def test_mesh_operations_in_parallel_match_serial(tmp_path: Path, lv, centre):
    """Thinning and the patch layer on 2 ranks give the same meshes (volumes, tags) as on 1."""
    script = tmp_path / "par.py"
    script.write_text(
        textwrap.dedent("""
        import json, sys
        import numpy as np
        from mpi4py import MPI
        from heartpatch import geometry as G, tissue as T
        from heartpatch.config import InfarctSpec
        g = G.lv_ellipsoid(resolution="default")
        th = T.thin_infarct(g, InfarctSpec())
        sp = T.add_surface_patch(th)
        t = G.surface_triangles(th, "LV_ENDO")
        cav = MPI.COMM_WORLD.allreduce(-np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6)
        out = {"patch": T.patch_volume(sp), "cavity": cav, "cells": sp.mesh.topology.index_map(3).size_global,
               "epi": sp.facet_count("EPI")}
        if MPI.COMM_WORLD.rank == 0:
            print(json.dumps(out))
    """)
    )
    mpiexec = Path(sys.executable).parent / "mpiexec"
    res = subprocess.run(
        [str(mpiexec), "-n", "2", sys.executable, str(script)], capture_output=True, text=True, timeout=240
    )
    assert res.returncode == 0, res.stderr[-2000:]
    import json

    par = json.loads(res.stdout.strip().splitlines()[-1])
    th = T.thin_infarct(lv, InfarctSpec())
    sp_ = T.add_surface_patch(th)
    assert par["patch"] == pytest.approx(T.patch_volume(sp_), rel=1e-12)
    assert par["cavity"] == pytest.approx(lv_cavity_volume(th), rel=1e-12)
    assert par["cells"] == sp_.mesh.topology.index_map(3).size_global
    assert par["epi"] == sp_.facet_count("EPI")
