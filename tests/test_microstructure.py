"""Tests of heartpatch.microstructure (SPEC 2): the LDRB rule-based fibres of Bayer et al. 2012.

Helix angles are measured against a frame built independently from the analytic ellipsoid surfaces
(outward normal e_t, e_l = z projected on the wall, e_c = e_l x e_t), never against the module's own basis.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import heartpatch  # noqa: F401

import dolfinx.fem
import dolfinx.geometry
import h5py
import numpy as np
import pytest
import ufl

from heartpatch import geometry as geo
from heartpatch import microstructure as mic
from heartpatch.errors import ConfigError, MeshError, MissingTagError

# ---------------------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def cache_root(mesh_cache) -> Path:
    """The session mesh cache (conftest.py), which holds the coarse BiV for the 2-rank test."""
    return mesh_cache


@pytest.fixture(scope="module")
def biv(biv_coarse) -> geo.Geometry:
    return biv_coarse


@pytest.fixture(scope="module")
def lv(lv_coarse) -> geo.Geometry:
    return lv_coarse


@pytest.fixture(scope="module")
def sphere(cache_root) -> geo.Geometry:
    """A hemispherical shell (LV-only), r = 20 -> 30 mm: the transmural potential is known in closed form."""
    p = geo.LVParameters(r_short_endo=20.0, r_long_endo=20.0, r_short_epi=30.0, r_long_epi=30.0, base=0.0)
    return geo.lv_ellipsoid(p, resolution="default", cache_dir=cache_root)


@pytest.fixture(scope="module")
def ms_biv(biv) -> mic.Microstructure:
    return mic.compute_fibers(biv)


@pytest.fixture(scope="module")
def ms_lv(lv) -> mic.Microstructure:
    return mic.compute_fibers(lv)


# ---------------------------------------------------------------------------------------------- helpers


def vec(f: dolfinx.fem.Function) -> np.ndarray:
    return f.x.array.reshape(-1, 3)


def surface_nodes(g: geo.Geometry, ms: mic.Microstructure, name: str) -> np.ndarray:
    V = ms.e_f.function_space
    return dolfinx.fem.locate_dofs_topological(V, 2, g.facet_tags.find(g.markers[name]))


def ellipsoid_normal(x: np.ndarray, a: float, b: float, c: float, y0: float = 0.0) -> np.ndarray:
    n = np.column_stack([x[:, 0] / a**2, (x[:, 1] - y0) / b**2, x[:, 2] / c**2])
    return n / np.linalg.norm(n, axis=1)[:, None]


def ellipsoid_level(x: np.ndarray, a: float, b: float, c: float, y0: float = 0.0) -> np.ndarray:
    return (x[:, 0] / a) ** 2 + ((x[:, 1] - y0) / b) ** 2 + (x[:, 2] / c) ** 2


def wall_frame(e_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(e_c, e_l) of the wall with outward normal e_t: e_l = z projected on the wall, e_c = e_l x e_t."""
    z = np.array([0.0, 0.0, 1.0])
    e_l = z - (e_t @ z)[:, None] * e_t
    e_l /= np.linalg.norm(e_l, axis=1)[:, None]
    return np.cross(e_l, e_t), e_l


def helix_deg(e_f: np.ndarray, e_t: np.ndarray) -> np.ndarray:
    """Helix angle in (-90, 90]: from e_c towards e_l, counter-clockwise seen from the epicardium (outside)."""
    e_c, e_l = wall_frame(e_t)
    a = np.degrees(np.arctan2(np.sum(e_f * e_l, axis=1), np.sum(e_f * e_c, axis=1)))
    return -((90.0 - a) % 180.0) + 90.0


def angle_error(measured: np.ndarray, target: float) -> np.ndarray:
    """Distance between fibre directions (sign-less axes) in degrees."""
    return np.abs((measured - target + 90.0) % 180.0 - 90.0)


def evaluate(f: dolfinx.fem.Function, points: np.ndarray) -> np.ndarray:
    """Point values of f (serial)."""
    mesh = f.function_space.mesh
    tree = dolfinx.geometry.bb_tree(mesh, mesh.topology.dim)
    cand = dolfinx.geometry.compute_collisions_points(tree, points)
    cells = dolfinx.geometry.compute_colliding_cells(mesh, cand, points)
    idx = np.array([cells.links(i)[0] for i in range(len(points))], dtype=np.int32)
    return f.eval(points, idx)


def edges(ms: mic.Microstructure) -> np.ndarray:
    """Mesh edges as pairs of P1 dofs of the fibre space."""
    mesh = ms.mesh
    mesh.topology.create_connectivity(1, 0)
    e = mesh.topology.connectivity(1, 0).array.reshape(-1, 2)
    V = ms.e_f.function_space
    vertex_to_dof = np.empty(mesh.topology.index_map(0).size_local + mesh.topology.index_map(0).num_ghosts, int)
    mesh.topology.create_connectivity(3, 0)
    c2v = mesh.topology.connectivity(3, 0).array.reshape(-1, 4)
    vertex_to_dof[c2v] = V.dofmap.list
    return vertex_to_dof[e]


def lv_surfaces(g: geo.Geometry) -> dict[str, tuple[float, float, float]]:
    p = g.parameters
    if g.kind == "biv":
        return {
            "LV_ENDO": (p["lv_endo_r_short"],) * 2 + (p["lv_endo_r_long"],),
            "EPI": (p["lv_epi_r_short"],) * 2 + (p["lv_epi_r_long"],),
        }
    return {
        "LV_ENDO": (p["r_short_endo"],) * 2 + (p["r_long_endo"],),
        "EPI": (p["r_short_epi"],) * 2 + (p["r_long_epi"],),
    }


def lv_free_wall_helix(g: geo.Geometry, ms: mic.Microstructure, name: str) -> np.ndarray:
    """Measured helix angles at the LV free-wall (-y, mid-height) nodes of surface ``name``."""
    a, b, c = lv_surfaces(g)[name]
    X = ms.e_f.function_space.tabulate_dof_coordinates()
    d = surface_nodes(g, ms, name)
    x = X[d]
    sel = d[(x[:, 1] < -0.5 * a) & (x[:, 2] < -0.15 * c) & (x[:, 2] > -0.7 * c)]
    assert sel.size >= 10
    return helix_deg(vec(ms.e_f)[sel], ellipsoid_normal(X[sel], a, b, c))


# ---------------------------------------------------------------------------------------------- frame algebra


def random_rotations(n: int, seed: int = 0) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=(n, 4))
    return mic.quaternion_to_rotation(q / np.linalg.norm(q, axis=1)[:, None])


def test_quaternion_round_trip_and_rotations():
    R = random_rotations(200)
    assert np.allclose(np.einsum("nji,njk->nik", R, R), np.eye(3), atol=1e-13)
    assert np.allclose(np.linalg.det(R), 1.0, atol=1e-13)
    assert np.allclose(mic.quaternion_to_rotation(mic.rotation_to_quaternion(R)), R, atol=1e-12)


def test_bislerp_ignores_axis_signs_and_interpolates_the_angle():
    Q_a, Q_b = random_rotations(50, 1), random_rotations(50, 2)
    assert np.allclose(mic.bislerp(Q_a, Q_b, np.ones(50)), Q_b, atol=1e-12)
    # t = 0 returns Q_a up to the signs of two axes ...
    B0 = mic.bislerp(Q_a, Q_b, np.zeros(50))
    assert np.allclose(np.abs(np.einsum("nij,nij->nj", B0, Q_a)), 1.0, atol=1e-12)
    # ... and reversing two axes of Q_a (the same fibre frame) changes nothing.
    for flip in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        t = np.linspace(0, 1, 50)
        assert np.allclose(mic.bislerp(Q_a @ flip, Q_b, t), mic.bislerp(Q_a, Q_b, t), atol=1e-10)
    # Two frames rotated by 40 deg about a common axis: halfway is 20 deg.
    I = np.tile(np.eye(3), (1, 1, 1))
    R40 = mic.orient(I, np.radians([40.0]), np.zeros(1))
    R20 = mic.orient(I, np.radians([20.0]), np.zeros(1))
    assert np.allclose(mic.bislerp(I, R40, np.array([0.5])), R20, atol=1e-12)
    # The sign-less choice takes the short way: 0 deg -> 170 deg (= -10 deg) passes through -5 deg.
    R170 = mic.orient(I, np.radians([170.0]), np.zeros(1))
    mid = mic.bislerp(I, R170, np.array([0.5]))[0, :, 0]
    assert abs(abs(mid @ [math.cos(math.radians(-5)), math.sin(math.radians(-5)), 0]) - 1) < 1e-12


def test_axis_and_orient_follow_bayer():
    Q = mic.axis(np.array([[0.0, 0.0, 2.0]]), np.array([[0.0, -1.0, 0.3]]))[0]
    assert np.allclose(Q, np.column_stack([[1, 0, 0], [0, 0, 1], [0, -1, 0]]), atol=1e-14)  # e_c = e_l x e_t
    F = mic.orient(np.tile(np.eye(3), (1, 1, 1)), np.radians([30.0]), np.radians([20.0]))[0]
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    assert np.allclose(F[:, 0], [c, s, 0])  # fibre rotated from e_c towards e_l
    e_x = np.array([-s, c, 0.0])
    assert np.allclose(F[:, 2], math.cos(math.radians(20)) * np.array([0, 0, 1.0]) - math.sin(math.radians(20)) * e_x)


# ---------------------------------------------------------------------------------------------- coordinates


def test_transmural_potentials(biv):
    c = mic.laplace_coordinates(biv)
    e, lv_, rv = c.phi_epi.x.array, c.phi_lv.x.array, c.phi_rv.x.array
    assert np.allclose(e + lv_ + rv, 1.0, atol=1e-10)  # linearity + uniqueness
    assert e.min() > -5e-3 and e.max() < 1 + 5e-3  # maximum principle, up to P1 undershoot on obtuse tetrahedra
    V = c.phi_epi.function_space
    for name, phi in (("LV_ENDO", lv_), ("RV_ENDO", rv), ("EPI", e)):
        dofs = dolfinx.fem.locate_dofs_topological(V, 2, biv.facet_tags.find(biv.markers[name]))
        assert np.allclose(phi[dofs], 1.0) and np.allclose(e[dofs], 1.0 if name == "EPI" else 0.0)
    assert np.isclose(c.apex[2], c.psi.function_space.tabulate_dof_coordinates()[:, 2].min())


def test_iterative_solver_agrees_with_lu(biv):
    lu, cg = mic.laplace_coordinates(biv), mic.laplace_coordinates(biv, linear_solver="gamg")
    for name in ("psi", "phi_epi", "phi_lv", "phi_rv"):
        assert np.allclose(getattr(cg, name).x.array, getattr(lu, name).x.array, atol=1e-8), name
    with pytest.raises(ConfigError, match="linear_solver"):
        mic.laplace_coordinates(biv, linear_solver="jacobi")


def test_transmural_matches_the_spherical_shell_solution(sphere):
    ms = mic.compute_fibers(sphere)
    X = ms.transmural.function_space.tabulate_dof_coordinates()
    r = np.linalg.norm(X, axis=1)
    exact = (1 / 20 - 1 / r) / (1 / 20 - 1 / 30)  # harmonic, 0 at r = 20, 1 at r = 30, no flux through z = 0
    err = np.abs(ms.transmural.x.array - exact)
    assert err.max() < 0.03 and err.mean() < 0.01, (err.max(), err.mean())
    # The basis is radial / meridional there (axisymmetry), away from the apex.
    body = (X[:, 2] > -0.8 * r) & (X[:, 2] < -2.0)
    radial = X / r[:, None]
    meridian = np.array([0, 0, 1.0]) - radial[:, 2:3] * radial
    meridian /= np.linalg.norm(meridian, axis=1)[:, None]
    assert np.min(np.sum(vec(ms.e_t) * radial, axis=1)[body]) > math.cos(math.radians(6))
    assert np.min(np.sum(vec(ms.e_l) * meridian, axis=1)[body]) > math.cos(math.radians(6))


def test_helix_is_linear_through_the_wall(sphere):
    """alpha(t) = 60 - 120 t at every node of the shell body (Bayer's own endo/epi blend would give +30 at t = 1/2)."""
    ms = mic.compute_fibers(sphere)
    X = ms.e_f.function_space.tabulate_dof_coordinates()
    r = np.linalg.norm(X, axis=1)
    body = (X[:, 2] > -0.8 * r) & (X[:, 2] < -2.0)
    t = ms.transmural.x.array  # the P1 and the fibre space share vertices
    measured = helix_deg(vec(ms.e_f)[body], X[body] / r[body, None])
    assert np.count_nonzero((t[body] > 0.3) & (t[body] < 0.7)) >= 20  # there are mid-wall nodes
    err = np.abs((measured - (60.0 - 120.0 * t[body]) + 90) % 180 - 90)
    assert err.max() < 5.0 and err.mean() < 1.0, (err.max(), err.mean())  # worst near the apex (e_l)


def test_apex_base_is_monotone_along_the_lv_free_wall(biv, ms_biv):
    p = biv.parameters
    z = np.linspace(-0.85 * p["lv_endo_r_long"], -1.0, 40)
    r_endo = p["lv_endo_r_short"] * np.sqrt(1 - (z / p["lv_endo_r_long"]) ** 2)
    r_epi = p["lv_epi_r_short"] * np.sqrt(1 - (z / p["lv_epi_r_long"]) ** 2)
    for s in (0.2, 0.5, 0.8):  # sub-endocardial, mid-wall and sub-epicardial lines on the free wall (-y)
        pts = np.column_stack([np.zeros_like(z), -((1 - s) * r_endo + s * r_epi), z])
        psi = evaluate(ms_biv.apex_base, pts)[:, 0]
        assert np.all(np.diff(psi) > 0), psi
    psi = ms_biv.apex_base.x.array
    assert psi.min() > -5e-3 and psi.max() < 1 + 5e-3
    base = surface_nodes(biv, ms_biv, "BASE")
    assert np.allclose(psi[base], 1.0)


def test_ventricle_field_and_region_labels(biv, ms_biv):
    p = biv.parameters
    d = ms_biv.ventricle.x.array
    assert np.allclose(d[surface_nodes(biv, ms_biv, "LV_ENDO")], 0.0)
    assert np.allclose(d[surface_nodes(biv, ms_biv, "RV_ENDO")], 1.0)
    X = ms_biv.ventricle.function_space.tabulate_dof_coordinates()
    mid = (X[:, 2] < -15) & (X[:, 2] > -60)
    lv_free = mid & (X[:, 1] < -0.6 * p["lv_epi_r_short"])
    rv_free = mid & (X[:, 1] > p["lv_epi_r_short"] + 3) & (np.abs(X[:, 0]) < 20)
    assert d[lv_free].max() < 0.1 and d[rv_free].min() > 0.9
    # d increases across the septum (x = 0, mid height) from the LV to the RV cavity.
    z0 = -40.0
    y_endo = p["lv_endo_r_short"] * math.sqrt(1 - (z0 / p["lv_endo_r_long"]) ** 2)
    y_epi = p["lv_epi_r_short"] * math.sqrt(1 - (z0 / p["lv_epi_r_long"]) ** 2)
    ys = np.linspace(y_endo + 0.5, y_epi - 0.5, 12)
    across = evaluate(ms_biv.ventricle, np.column_stack([0 * ys, ys, 0 * ys + z0]))[:, 0]
    assert np.all(np.diff(across) > 0) and across[0] < 0.2 and across[-1] > 0.8
    # Region labels of cells at known places (DG0 dof = cell).
    Z = ms_biv.region.function_space
    C = Z.tabulate_dof_coordinates()
    lab = ms_biv.region.x.array
    cmid = (C[:, 2] < -15) & (C[:, 2] > -60)
    assert np.all(lab[cmid & (C[:, 1] < -0.6 * p["lv_epi_r_short"])] == mic.REGION_LV)
    assert np.all(lab[cmid & (C[:, 1] > p["lv_epi_r_short"] + 5) & (np.abs(C[:, 0]) < 15)] == mic.REGION_RV)
    septum = cmid & (np.abs(C[:, 0]) < 10) & (C[:, 1] > 0) & (C[:, 1] < p["lv_epi_r_short"] - 2)
    assert septum.any() and np.all(lab[septum] == mic.REGION_SEPTUM)


# ---------------------------------------------------------------------------------------------- fibres


@pytest.mark.parametrize("space", ["P1", "DG0", "Q2"])
def test_fields_are_orthonormal_and_right_handed(biv, ms_biv, space):
    ms = ms_biv if space == "P1" else mic.compute_fibers(biv, space=space)
    f, s, n = vec(ms.e_f), vec(ms.e_s), vec(ms.e_n)
    c, l_, t = vec(ms.e_c), vec(ms.e_l), vec(ms.e_t)
    for a in (f, s, n, c, l_, t):
        assert np.allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-12)
    for a, b in ((f, s), (f, n), (s, n), (c, l_), (c, t), (l_, t)):
        assert np.max(np.abs(np.sum(a * b, axis=1))) < 1e-12
    assert np.allclose(np.cross(f, s), n, atol=1e-12)  # e_n = e_f x e_s
    assert np.allclose(np.cross(l_, t), c, atol=1e-12)  # e_c = e_l x e_t
    alpha = np.radians(ms.alpha.x.array)
    assert np.allclose(f, np.cos(alpha)[:, None] * c + np.sin(alpha)[:, None] * l_, atol=1e-12)
    assert np.allclose(s, t, atol=1e-12)  # sheet angle 0: sheets are transmural


def test_helix_angles_on_the_free_walls(biv, ms_biv):
    """LV +60 (endo) / -60 (epi), RV +90 / -25, measured in the wall frame of the analytic surfaces."""
    for name, target in (("LV_ENDO", 60.0), ("EPI", -60.0)):
        err = angle_error(lv_free_wall_helix(biv, ms_biv, name), target)
        assert err.max() < 5.0 and err.mean() < 2.0, (name, err)
    p = biv.parameters
    y0, w = p["rv_offset"], p["rv_wall"]
    X = ms_biv.e_f.function_space.tabulate_dof_coordinates()
    rv_endo = (p["rv_endo_r_x"], p["rv_endo_r_y"], p["rv_endo_r_long"])
    for name, axes, target in (("RV_ENDO", rv_endo, 90.0), ("EPI", tuple(a + w for a in rv_endo), -25.0)):
        d = surface_nodes(biv, ms_biv, name)
        x = X[d]
        on = np.abs(ellipsoid_level(x, *axes, y0=y0) - 1) < 0.02  # the free wall, not the septum
        mid = (x[:, 2] < -0.15 * axes[2]) & (x[:, 2] > -0.7 * axes[2])
        sel = d[on & mid & (x[:, 1] > y0) & (np.abs(x[:, 0]) < 0.6 * axes[0])]
        assert sel.size >= 10
        err = angle_error(helix_deg(vec(ms_biv.e_f)[sel], ellipsoid_normal(X[sel], *axes, y0=y0)), target)
        assert err.max() < 6.0 and err.mean() < 2.5, (name, err)


def test_angles_are_configurable_and_sheet_angle_rotates_about_the_fibre(lv):
    angles = mic.FiberAngles(alpha_endo_lv=45.0, alpha_epi_lv=-30.0, beta_endo_lv=20.0, beta_epi_lv=20.0)
    ms = mic.compute_fibers(lv, angles)
    for name, target in (("LV_ENDO", 45.0), ("EPI", -30.0)):
        assert angle_error(lv_free_wall_helix(lv, ms, name), target).max() < 3.0
    cos_beta = np.sum(vec(ms.e_s) * vec(ms.e_t), axis=1)
    assert np.allclose(cos_beta, math.cos(math.radians(20.0)), atol=1e-12)
    assert np.max(np.abs(np.sum(vec(ms.e_s) * vec(ms.e_f), axis=1))) < 1e-12
    assert ms.angles == angles


def test_lv_only_geometry(lv, ms_lv):
    for name, target in (("LV_ENDO", 60.0), ("EPI", -60.0)):
        assert angle_error(lv_free_wall_helix(lv, ms_lv, name), target).max() < 2.0
    assert np.all(ms_lv.ventricle.x.array == 0.0) and np.all(ms_lv.region.x.array == mic.REGION_LV)
    # No transition zone without an RV: e_f is a continuous signed vector along every wall-parallel edge.
    e = edges(ms_lv)
    t = ms_lv.transmural.x.array
    X = ms_lv.e_f.function_space.tabulate_dof_coordinates()
    tangential = (np.abs(t[e[:, 0]] - t[e[:, 1]]) < 0.15) & (X[e, 2].min(axis=1) > -0.75 * lv.parameters["r_long_epi"])
    dots = np.sum(vec(ms_lv.e_f)[e[:, 0]] * vec(ms_lv.e_f)[e[:, 1]], axis=1)
    assert tangential.sum() > 100 and dots[tangential].min() > 0.8


def test_no_fibre_flip_across_the_septum(biv, ms_biv):
    """Neighbouring septal nodes at equal septal depth carry nearly the same signed fibre vector.

    A sign flip (e_f -> -e_f) gives e_f . e_f' ~ -1, a Bayer-type orientation jump |e_f . e_f'| << 1; both
    fail.  The helix also turns the right way across the septum: +60 deg on the LV side, about -90 deg
    (= the RV endocardial +90 deg) on the RV side, in the LV -> RV orientation of e_t.
    """
    ms = ms_biv
    X = ms.e_f.function_space.tabulate_dof_coordinates()
    septal = (np.abs(X[:, 0]) < 15) & (X[:, 1] > 0) & (X[:, 2] < -8) & (X[:, 2] > -65)
    septal &= ellipsoid_level(X, *lv_surfaces(biv)["EPI"]) < 1 + 1e-6
    e = edges(ms)
    d, t = ms.ventricle.x.array, ms.transmural.x.array
    inside = septal[e].all(axis=1) & (np.abs(d[e[:, 0]] - d[e[:, 1]]) < 0.15) & (np.abs(t[e[:, 0]] - t[e[:, 1]]) < 0.15)
    f = vec(ms.e_f)
    dots = np.sum(f[e[inside, 0]] * f[e[inside, 1]], axis=1)
    assert inside.sum() > 30 and dots.min() > 0.7, dots.min()
    # Orientation of the septal basis and helix at its two surfaces.
    lv_side = np.intersect1d(surface_nodes(biv, ms, "LV_ENDO"), np.flatnonzero(septal))
    rv_side = np.intersect1d(surface_nodes(biv, ms, "RV_ENDO"), np.flatnonzero(septal))
    lv_n = ellipsoid_normal(X[lv_side], *lv_surfaces(biv)["LV_ENDO"])  # LV -> RV
    rv_n = ellipsoid_normal(X[rv_side], *lv_surfaces(biv)["EPI"])  # also LV -> RV
    assert np.min(np.sum(vec(ms.e_t)[lv_side] * lv_n, axis=1)) > 0.9
    assert np.min(np.sum(vec(ms.e_t)[rv_side] * rv_n, axis=1)) > 0.9
    assert angle_error(helix_deg(f[lv_side], lv_n), 60.0).max() < 6.0
    assert angle_error(helix_deg(f[rv_side], rv_n), -90.0).max() < 6.0
    # Densely along a line through the septum (x = 0, mid height): the signed fibre turns smoothly from the
    # LV to the RV side (the coarse mesh has a single element across, so the edge test above cannot see this).
    p = biv.parameters
    z0 = -40.0
    y_endo = p["lv_endo_r_short"] * math.sqrt(1 - (z0 / p["lv_endo_r_long"]) ** 2)
    y_epi = p["lv_epi_r_short"] * math.sqrt(1 - (z0 / p["lv_epi_r_long"]) ** 2)
    ys = np.linspace(y_endo + 1.5, y_epi - 1.5, 60)
    line = mic.evaluate_fibers(mic.laplace_coordinates(biv), np.column_stack([0 * ys, ys, 0 * ys + z0]))
    assert not np.isnan(line["e_f"]).any()
    steps = np.sum(line["e_f"][1:] * line["e_f"][:-1], axis=1)
    assert steps.min() > math.cos(math.radians(10.0)), steps.min()
    alpha = line["alpha"]
    assert np.all(np.diff(alpha) < 0) and alpha[0] > 30.0 and alpha[-1] < -60.0 and alpha[0] - alpha[-1] > 100, alpha
    n = ellipsoid_normal(np.column_stack([0 * ys, ys, 0 * ys + z0]), *lv_surfaces(biv)["EPI"])  # LV -> RV
    assert np.allclose(helix_deg(line["e_f"], n)[[0, -1]], alpha[[0, -1]], atol=4.0)


def test_fibres_away_from_the_rv_insertions_are_continuous(biv, ms_biv):
    """Sign changes of e_f along wall-parallel edges only occur at the RV insertions (the documented zone)."""
    e = edges(ms_biv)
    d, t = ms_biv.ventricle.x.array, ms_biv.transmural.x.array
    X = ms_biv.e_f.function_space.tabulate_dof_coordinates()
    wall_parallel = (np.abs(d[e[:, 0]] - d[e[:, 1]]) < 0.15) & (np.abs(t[e[:, 0]] - t[e[:, 1]]) < 0.15)
    below_apex = X[e, 2].max(axis=1) < -0.8 * biv.parameters["lv_epi_r_long"]
    f = vec(ms_biv.e_f)
    flipped = wall_parallel & ~below_apex & (np.sum(f[e[:, 0]] * f[e[:, 1]], axis=1) < 0)
    # every flipped edge touches the RV endocardium with d = 1 on both ends, where the helix is +-90 deg
    assert np.all(d[e[flipped]] > 0.99)
    assert np.all(np.abs(np.abs(ms_biv.alpha.x.array[e[flipped]]) - 90.0) < 1.0)
    assert flipped.sum() < 0.05 * wall_parallel.sum()


# ---------------------------------------------------------------------------------------------- errors


def test_invalid_input_is_reported(biv):
    with pytest.raises(ConfigError, match="alpha_endo_lv"):
        mic.FiberAngles(alpha_endo_lv=120.0)
    with pytest.raises(ConfigError, match="P1"):
        mic.compute_fibers(biv, space="P2")
    no_epi = dataclasses.replace(biv, markers={k: v for k, v in biv.markers.items() if k != "EPI"})
    with pytest.raises(MissingTagError, match="EPI"):
        mic.compute_fibers(no_epi)


# ---------------------------------------------------------------------------------------------- I/O


def test_save_load_and_cache(biv, lv, ms_biv, tmp_path, monkeypatch):
    path = mic.save_microstructure(ms_biv, tmp_path / "f.npz")
    back = mic.load_microstructure(biv, path)
    for name in (*mic.Microstructure.VECTORS, *mic.Microstructure.SCALARS):
        assert np.array_equal(getattr(back, name).x.array, getattr(ms_biv, name).x.array), name
    assert back.angles == ms_biv.angles and back.space == "P1"
    with pytest.raises(MeshError):
        mic.load_microstructure(lv, path)
    # compute_fibers with a cache directory: the second call must not solve anything.
    first = mic.compute_fibers(biv, space="Q2", cache_dir=tmp_path)
    assert len(list(tmp_path.glob("fibers-*.npz"))) == 1

    def no_solve(*args, **kwargs):
        raise AssertionError("recomputed despite the cache")

    monkeypatch.setattr(mic, "laplace_coordinates", no_solve)
    second = mic.compute_fibers(biv, space="Q2", cache_dir=tmp_path)
    assert np.array_equal(second.e_f.x.array, first.e_f.x.array)
    with pytest.raises(AssertionError, match="recomputed"):  # other angles: another key
        mic.compute_fibers(biv, mic.FiberAngles(alpha_epi_lv=-50.0), space="Q2", cache_dir=tmp_path)


def test_write_microstructure_for_paraview(ms_biv, tmp_path):
    path = mic.write_microstructure(ms_biv, tmp_path / "fibers.xdmf")
    assert path.suffix == ".xdmf" and path.is_file()
    names = []
    with h5py.File(path.with_suffix(".h5"), "r") as h5:
        h5.visit(names.append)
        e_f = next(h5[n][()] for n in names if n.startswith("Function/e_f/") and isinstance(h5[n], h5py.Dataset))
    for field in (*mic.Microstructure.VECTORS, *mic.Microstructure.SCALARS):
        assert any(n.startswith(f"Function/{field}/") for n in names), field
    assert np.allclose(np.linalg.norm(e_f, axis=1), 1.0)


# ---------------------------------------------------------------------------------------------- MPI

MPI_SCRIPT = r"""
import heartpatch, json, sys
import dolfinx.fem, ufl
from mpi4py import MPI
from heartpatch import geometry as geo, microstructure as mic
from test_microstructure import global_quantities
cache, serial_file, out_file = sys.argv[1:4]
g = geo.biv_ellipsoid(resolution="coarse", cache_dir=cache)
result = {}
for space in ("P1", "Q2"):
    ms = mic.compute_fibers(g, space=space)
    result[space] = [g.mesh.comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(q)), op=MPI.SUM)
                     for q in global_quantities(ms)]
    if space == "P1":
        mic.save_microstructure(ms, out_file)
loaded = mic.load_microstructure(g, serial_file)
result["loaded"] = [g.mesh.comm.allreduce(dolfinx.fem.assemble_scalar(dolfinx.fem.form(q)), op=MPI.SUM)
                    for q in global_quantities(loaded)]
result["owned"] = g.mesh.topology.index_map(3).size_local < g.mesh.topology.index_map(3).size_global
if MPI.COMM_WORLD.rank == 0:
    print("RESULT", json.dumps(result))
"""


def global_quantities(ms: mic.Microstructure) -> list:
    """Integrals (UFL forms) that fingerprint the fields: int e_f.e_z, int (e_f.e_z)^2, int e_s.e_x, ..."""
    dx = ufl.dx(domain=ms.mesh, metadata={"quadrature_degree": 2})
    ez, ex = ufl.as_vector([0.0, 0.0, 1.0]), ufl.as_vector([1.0, 0.0, 0.0])
    return [
        ufl.dot(ms.e_f, ez) * dx,
        ufl.dot(ms.e_f, ez) ** 2 * dx,
        ufl.dot(ms.e_s, ex) * dx,
        ufl.dot(ms.e_c, ex) ** 2 * dx,
        ms.alpha * dx,
        ms.transmural * dx,
        ms.apex_base * dx,
        ms.ventricle * dx,
    ]


def integrals(ms: mic.Microstructure) -> np.ndarray:
    return np.array([dolfinx.fem.assemble_scalar(dolfinx.fem.form(q)) for q in global_quantities(ms)])


@pytest.mark.mpi
def test_two_ranks_give_the_same_fields(biv, ms_biv, cache_root, tmp_path):
    mpiexec = Path(sys.executable).parent / "mpiexec"
    if not mpiexec.exists():
        pytest.skip("mpiexec not available")
    serial_file = mic.save_microstructure(ms_biv, tmp_path / "serial.npz")
    out_file = tmp_path / "parallel.npz"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(Path(__file__).parent))
    run = subprocess.run(
        [str(mpiexec), "-n", "2", sys.executable, "-c", MPI_SCRIPT, str(cache_root), str(serial_file), str(out_file)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert run.returncode == 0, run.stderr
    result = json.loads(next(ln for ln in run.stdout.splitlines() if ln.startswith("RESULT"))[7:])
    assert result["owned"]  # the mesh really was distributed
    # The ranks read the mesh back from the geometry cache (other partition, other numbering); serial is the
    # freshly generated mesh.
    serial = {"P1": integrals(ms_biv), "Q2": integrals(mic.compute_fibers(biv, space="Q2"))}
    for space in ("P1", "Q2"):
        assert np.allclose(result[space], serial[space], rtol=1e-9, atol=1e-9), space
    assert np.allclose(result["loaded"], serial["P1"], rtol=1e-9, atol=1e-9)  # serial file read on 2 ranks
    back = mic.load_microstructure(biv, out_file)  # 2-rank file read in serial
    assert np.allclose(integrals(back), serial["P1"], rtol=1e-9, atol=1e-9)
