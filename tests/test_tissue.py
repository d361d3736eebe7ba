"""Infarct, border zone and patches as coefficient fields (SPEC 4, 5): volumes, profiles, fibres, errors."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.integrate import quad

import heartpatch  # noqa: F401
from heartpatch import geometry as G
from heartpatch import fields
from heartpatch import tissue as T
from heartpatch.config import InfarctSpec, PatchSpec
from heartpatch.errors import ConfigError, MeshError, MissingTagError
from heartpatch.microstructure import compute_fibers

LV = G.LVParameters()
SPHEROIDS = (LV.r_short_endo, LV.r_long_endo, LV.r_short_epi, LV.r_long_epi)


# the meshes are the session fixtures of conftest.py; here each comes with its fibres
@pytest.fixture(scope="module")
def lv(lv_default):
    return lv_default, compute_fibers(lv_default)


@pytest.fixture(scope="module")
def lv_fine(lv_fine):  # conftest's lv_fine mesh, overridden in this file by (mesh, fibres)
    return lv_fine, compute_fibers(lv_fine)


@pytest.fixture(scope="module")
def biv(biv_default):
    return biv_default, compute_fibers(biv_default)


def centre_of(g):
    return np.asarray(g.landmarks["lv_free_wall_mid"])


def cell_node_values(f):
    """(M, 4) values per gathered cell and vertex of a DG1 field (serial test helper)."""
    return f.x.array[f.function_space.dofmap.list[: f.function_space.mesh.topology.index_map(3).size_local]]


# --------------------------------------------------------------------------------------------------------------
# configuration and profiles
# --------------------------------------------------------------------------------------------------------------
def test_specs_validate_their_ranges():
    spec = InfarctSpec()
    assert (spec.core_radius, spec.border_radius, spec.kappa, spec.k_f) == (15.0, 30.0, 10.7, 1.24)
    assert spec.distance == "geodesic" and spec.centre is None
    with pytest.raises(ValidationError, match="border_radius"):
        InfarctSpec(core_radius=20.0, border_radius=18.0)
    with pytest.raises(ValidationError, match="extra"):
        InfarctSpec(radius=10.0)
    with pytest.raises(ValidationError):
        InfarctSpec(distance="manhattan")
    with pytest.raises(ValidationError):
        PatchSpec(activation=-0.1)
    with pytest.raises(ValidationError):
        PatchSpec(stiffness=0.0)
    with pytest.raises(ValidationError, match="transmural patches only"):
        PatchSpec(kind="surface", fibers="circumferential")
    with pytest.raises(ValidationError, match="surface patches only"):
        PatchSpec(kind="transmural", thickness=3.0)
    assert PatchSpec().fiber_orientation == "circumferential"
    assert PatchSpec(kind="surface").fiber_orientation == "epicardial"
    assert PatchSpec.model_validate({"kind": "surface", "activation": 1.5, "stiffness": 0.5}).thickness == 2.0


def test_fibrosis_profile_and_scalings():
    """SPEC 4: phi = 1 in the core, linear through 15..30 mm, 0 outside; b_ab x kappa, b_ff x (kappa + k_f)."""
    d = np.array([0.0, 15.0, 18.75, 22.5, 30.0, 45.0])
    phi = T.fibrosis_profile(d, 15.0, 30.0)
    np.testing.assert_allclose(phi, [1, 1, 0.75, 0.5, 0, 0])
    act, sb, sbf = T.fibrotic_scalings(phi, 10.7, 1.24)
    np.testing.assert_allclose(act, [0, 0, 0.25, 0.5, 1, 1])
    np.testing.assert_allclose(sb[:2], 10.7)
    np.testing.assert_allclose(sbf[:2], 11.94)
    np.testing.assert_allclose(sb[3], 0.5 * (1 + 10.7))
    act, sb, sbf = T.patch_replacement(phi, 0.1, 1.5)
    np.testing.assert_allclose(act, [0.1, 0.1, 0.325, 0.55, 1, 1])
    np.testing.assert_allclose(sb, sbf)
    np.testing.assert_allclose(sb, [1.5, 1.5, 1.375, 1.25, 1, 1])


def test_reference_quadrature_on_a_sphere():
    """The geodesic-disc rule and the column/lens integrals reproduce closed forms on concentric spheres."""
    R_i, R_e, r = 40.0, 52.0, 30.0
    c = R_e * np.array([np.cos(0.3), -np.sin(0.3), 0.0]) * np.cos(-0.6) + np.array([0, 0, R_e * np.sin(-0.6)])
    rule = T.geodesic_disc_rule(R_e, R_e, c, r)
    assert rule.weights.sum() == pytest.approx(2 * math.pi * R_e**2 * (1 - math.cos(r / R_e)), rel=5e-5)
    vols = T.reference_infarct_volumes(R_i, R_i, R_e, R_e, c, InfarctSpec())
    shell = (R_e**3 - R_i**3) / 3.0

    def cap(s):
        return 2 * math.pi * (1 - math.cos(s / R_e)) * shell

    assert vols["core"] == pytest.approx(cap(15.0), rel=1e-4)
    assert vols["border_zone"] == pytest.approx(cap(30.0) - cap(15.0), rel=1e-4)
    fib = quad(
        lambda s: T.fibrosis_profile(s, 15, 30) * 2 * math.pi * math.sin(s / R_e) / R_e * shell, 0, 30, points=[15]
    )[0]
    assert vols["fibrotic"] == pytest.approx(fib, rel=1e-4)

    def shell_of(s):  # volume between R_e and R_e + h(s) per unit polar angle
        h = 2.0 * (1 - (s / 30.0) ** 2)
        return 2 * math.pi * math.sin(s / R_e) / R_e * ((R_e + h) ** 3 - R_e**3) / 3

    assert T.reference_lens_volume(R_e, R_e, c, 2.0, 30.0) == pytest.approx(quad(shell_of, 0, 30)[0], rel=1e-4)


# --------------------------------------------------------------------------------------------------------------
# region volumes against exact references on the spheroidal LV
# --------------------------------------------------------------------------------------------------------------
def test_infarct_volumes_geodesic_converge_to_the_exact_values(lv, lv_fine):
    """Core, border zone and fibrotic volume (integral of phi) vs the exact spheroid integrals.

    The reference integrates the wall column under the geodesic disc with its curvature factor (see
    :func:`heartpatch.tissue.reference_infarct_volumes`); the fields represent the distance in P1, whose
    interpolation error (d is a cone at the centre, convex around it) shrinks the core by O(h^2).
    """
    infarct = InfarctSpec()
    ref = T.reference_infarct_volumes(*SPHEROIDS, centre_of(lv[0]), infarct)
    errors = {}
    for name, (g, ms) in {"default": lv, "fine": lv_fine}.items():
        vol = T.tissue_volumes(T.build_tissue(g, ms, infarct))
        errors[name] = {k: vol[k] / ref[k] - 1 for k in ref}
    fine = errors["fine"]
    assert abs(fine["core"]) < 0.035 and abs(fine["border_zone"]) < 0.01 and abs(fine["fibrotic"]) < 0.015
    assert abs(errors["default"]["core"]) < 0.08 and abs(errors["default"]["fibrotic"]) < 0.035
    assert abs(fine["core"]) < 0.6 * abs(errors["default"]["core"])  # ~ (4.1 / 6.4)^2
    assert abs(fine["fibrotic"]) < 0.6 * abs(errors["default"]["fibrotic"])


def test_infarct_volumes_euclidean_match_the_capsule(lv_fine):
    """Euclidean mode: volumes of the capsule around the transmural segment, by grid quadrature."""
    g, ms = lv_fine
    infarct = InfarctSpec(distance="euclidean")
    ref = T.reference_capsule_volumes(*SPHEROIDS, LV.base, centre_of(g), infarct, spacing=0.5)
    vol = T.tissue_volumes(T.build_tissue(g, ms, infarct))
    assert vol["core"] == pytest.approx(ref["core"], rel=0.03)
    assert vol["border_zone"] == pytest.approx(ref["border_zone"], rel=0.01)
    assert vol["fibrotic"] == pytest.approx(ref["fibrotic"], rel=0.015)
    geo = T.tissue_volumes(T.build_tissue(g, ms, InfarctSpec()))
    assert vol["core"] > 1.2 * geo["core"]  # the capsule widens towards the endocardium


def test_region_labels(lv_fine):
    """DG0 labels by the centroid distance: cell volumes of each label near the exact region volumes."""
    g, ms = lv_fine
    infarct = InfarctSpec()
    tissue = T.build_tissue(g, ms, infarct)
    ref = T.reference_infarct_volumes(*SPHEROIDS, centre_of(g), infarct)
    labels = T.region_volumes(tissue)
    assert labels["core"] == pytest.approx(ref["core"], rel=0.05)
    assert labels["border_zone"] == pytest.approx(ref["border_zone"], rel=0.02)
    assert labels["patch"] == 0.0
    total = T.tissue_volumes(tissue)["myocardium"]
    assert sum(labels.values()) == pytest.approx(total, rel=1e-12)
    wall = 2 / 3 * math.pi * (LV.r_short_epi**2 * LV.r_long_epi - LV.r_short_endo**2 * LV.r_long_endo)
    assert total == pytest.approx(wall, rel=0.005)


# --------------------------------------------------------------------------------------------------------------
# the fields
# --------------------------------------------------------------------------------------------------------------
def test_fibrotic_fields_follow_the_spec(lv):
    g, ms = lv
    infarct = InfarctSpec()
    tissue = T.build_tissue(g, ms, infarct)
    arrays = T.gather_mesh(g)
    d = fields.nodal_values(tissue.distance)
    phi = T.fibrosis_profile(d[arrays.cells], 15.0, 30.0)
    np.testing.assert_allclose(cell_node_values(tissue.fibrosis), phi, atol=1e-14)
    np.testing.assert_allclose(cell_node_values(tissue.activation), 1 - phi, atol=1e-14)
    np.testing.assert_allclose(cell_node_values(tissue.scale_b), 1 + 9.7 * phi, atol=1e-12)
    np.testing.assert_allclose(cell_node_values(tissue.scale_b_ff), 1 + 10.94 * phi, atol=1e-12)
    region = fields.cell_values(tissue.region)
    dc = d[arrays.cells].mean(axis=1)
    np.testing.assert_array_equal(region, np.where(dc < 15, T.CORE, np.where(dc < 30, T.BORDER_ZONE, T.HEALTHY)))
    assert phi.max() == 1.0 and (phi == 1.0).any(axis=1).sum() > 10
    # the infarct is transmural: core cells touch both the endo- and the epicardium
    core_nodes = np.unique(arrays.cells[region == T.CORE])
    assert np.isin(arrays.nodes_tagged(g.markers, "LV_ENDO"), core_nodes).any()
    assert np.isin(arrays.nodes_tagged(g.markers, "EPI"), core_nodes).any()
    healthy = T.build_tissue(g, ms, None)
    for name in ("activation", "scale_b", "scale_b_ff"):
        np.testing.assert_array_equal(getattr(healthy, name).x.array, 1.0)
    np.testing.assert_array_equal(healthy.fibrosis.x.array, 0.0)
    assert healthy.e_f is ms.e_f


def test_transmural_patch_replaces_the_fibrotic_tissue(lv):
    g, ms = lv
    infarct, patch = InfarctSpec(), PatchSpec(activation=0.3, stiffness=0.5, fibers="native")
    tissue = T.build_tissue(g, ms, infarct, patch)
    fibrotic = T.build_tissue(g, ms, infarct)
    phi = cell_node_values(fibrotic.fibrosis)
    np.testing.assert_allclose(cell_node_values(tissue.fibrosis), phi)
    np.testing.assert_allclose(cell_node_values(tissue.activation), (1 - phi) + 0.3 * phi, atol=1e-14)
    np.testing.assert_allclose(cell_node_values(tissue.scale_b), (1 - phi) + 0.5 * phi, atol=1e-14)
    np.testing.assert_allclose(cell_node_values(tissue.scale_b_ff), (1 - phi) + 0.5 * phi, atol=1e-14)
    region, before = fields.cell_values(tissue.region), fields.cell_values(fibrotic.region)
    np.testing.assert_array_equal(region, np.where(before > T.HEALTHY, T.PATCH_REGION, T.HEALTHY))
    assert tissue.e_f is ms.e_f  # native fibres are kept
    # the transmural patch volume is the fibrotic volume (border zone weighted by phi), as in paper Fig. 2D
    assert T.tissue_volumes(tissue)["fibrotic"] == pytest.approx(T.tissue_volumes(fibrotic)["fibrotic"])


@pytest.mark.parametrize("orientation", ["circumferential", "longitudinal"])
def test_transmural_patch_fibres(biv, orientation):
    """Orthonormal right-handed frame; e_f = e_c (e_l) where phi = 1, native where phi = 0, rotated by phi theta."""
    g, ms = biv
    tissue = T.build_tissue(g, ms, InfarctSpec(), PatchSpec(fibers=orientation))
    ef, es, en = (fields.nodal_values(getattr(tissue, n)) for n in ("e_f", "e_s", "e_n"))
    for v in (ef, es, en):
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", ef, es), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(ef, es), en, atol=1e-12)
    et = fields.nodal_values(ms.e_t)
    np.testing.assert_allclose(np.einsum("ij,ij->i", ef, et), 0.0, atol=1e-10)  # still in the wall's tangent plane
    np.testing.assert_allclose(es, fields.nodal_values(ms.e_s), atol=1e-10)  # sheet angle 0: e_s = e_t stays
    target = fields.nodal_values(ms.e_c if orientation == "circumferential" else ms.e_l)
    phi = T.fibrosis_profile(fields.nodal_values(tissue.distance), 15.0, 30.0)
    core, healthy, bz = phi == 1.0, phi == 0.0, (phi > 0.05) & (phi < 0.95)
    assert core.sum() > 10 and bz.sum() > 20
    np.testing.assert_allclose(np.einsum("ij,ij->i", ef[core], target[core]), 1.0, atol=1e-12)
    ef0 = fields.nodal_values(ms.e_f)
    np.testing.assert_allclose(ef[healthy], ef0[healthy], atol=1e-12)
    # border zone: the fibre has turned by the fraction phi of the angle from native to target
    full = np.arccos(np.clip(np.einsum("ij,ij->i", ef0[bz], target[bz]), -1, 1))
    turned = np.arccos(np.clip(np.einsum("ij,ij->i", ef0[bz], ef[bz]), -1, 1))
    np.testing.assert_allclose(turned, phi[bz] * full, atol=1e-8)


def test_transmural_patch_fibres_in_a_cell_space(lv):
    """The rotation works in any fibre space (here DG0): e_f . e_c = 1 in core cells, orthonormal frame."""
    g, _ = lv
    ms0 = compute_fibers(g, space="DG0")
    tissue = T.build_tissue(g, ms0, InfarctSpec(), PatchSpec())
    ef = tissue.e_f.x.array.reshape(-1, 3)
    ec = ms0.e_c.x.array.reshape(-1, 3)
    es = tissue.e_s.x.array.reshape(-1, 3)
    np.testing.assert_allclose(np.einsum("ij,ij->i", ef, es), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(ef, axis=1), 1.0, atol=1e-12)
    core = np.all(cell_node_values(tissue.fibrosis) == 1.0, axis=1)
    assert core.sum() > 5
    dofs = ms0.e_f.function_space.dofmap.list[: len(core), 0]
    np.testing.assert_allclose(np.einsum("ij,ij->i", ef[dofs[core]], ec[dofs[core]]), 1.0, atol=1e-12)


def test_surface_patch_fields(lv):
    g, ms = lv
    patched = T.add_surface_patch(g)
    msp = T.surface_patch_microstructure(patched, ms)
    infarct, patch = InfarctSpec(), PatchSpec(kind="surface", activation=1.5, stiffness=0.5)
    tissue = T.build_tissue(patched, msp, infarct, patch)
    a = T.gather_mesh(patched)
    layer = a.cell_values == T.PATCH
    np.testing.assert_array_equal(cell_node_values(tissue.activation)[layer], 1.5)
    np.testing.assert_array_equal(cell_node_values(tissue.scale_b)[layer], 0.5)
    np.testing.assert_array_equal(cell_node_values(tissue.scale_b_ff)[layer], 0.5)
    np.testing.assert_array_equal(cell_node_values(tissue.fibrosis)[layer], 0.0)
    region = fields.cell_values(tissue.region)
    np.testing.assert_array_equal(region[layer], T.PATCH_REGION)
    assert not (region[~layer] == T.PATCH_REGION).any()
    # the myocardium under the layer is the same fibrotic wall as without it (distance on the buried epicardium)
    with_layer = T.tissue_volumes(tissue)
    without = T.tissue_volumes(T.build_tissue(g, ms, infarct))
    for key in ("myocardium", "core", "border_zone", "fibrotic"):
        assert with_layer[key] == pytest.approx(without[key], rel=1e-10)
    assert with_layer["patch_layer"] == pytest.approx(T.patch_volume(patched))
    assert T.region_volumes(tissue)["patch"] == pytest.approx(T.patch_volume(patched))
    # at the interface the layer's material jumps (DG1), the wall's stays fibrotic
    phi_wall = cell_node_values(tissue.fibrosis)[~layer]
    assert phi_wall.max() == 1.0


# --------------------------------------------------------------------------------------------------------------
# errors
# --------------------------------------------------------------------------------------------------------------
def test_errors_name_the_problem(lv, biv):
    g, ms = lv
    with pytest.raises(ConfigError, match="needs an infarct"):
        T.build_tissue(g, ms, None, PatchSpec())
    c = centre_of(g)
    with pytest.raises(ConfigError, match="from the epicardium"):
        T.build_tissue(g, ms, InfarctSpec(centre=tuple(c * 1.3)))
    with pytest.raises(ConfigError, match="base"):
        T.build_tissue(g, ms, InfarctSpec(centre=(29.0, -29.0, -14.0)))
    with pytest.raises(MissingTagError, match="PATCH"):
        T.build_tissue(g, ms, InfarctSpec(), PatchSpec(kind="surface"))
    no_epi = dataclasses.replace(g, markers={k: v for k, v in g.markers.items() if k != "EPI"})
    with pytest.raises(MissingTagError, match="EPI"):
        T.build_tissue(no_epi, ms, InfarctSpec())
    gb, msb = biv
    rv = G.BiVParameters()
    z = -48.0
    y = rv.rv_offset + (rv.rv_endo_r_y + rv.rv_wall) * math.sqrt(1 - (z / (rv.rv_endo_r_long + rv.rv_wall)) ** 2)
    on_rv_epi = (0.0, y, z)  # on the RV free-wall epicardium
    with pytest.raises(ConfigError, match="RV"):
        T.build_tissue(gb, msb, InfarctSpec(centre=on_rv_epi))
    patched = T.add_surface_patch(g)
    with pytest.raises(ConfigError, match="surface-patch layer"):
        T.build_tissue(patched, T.surface_patch_microstructure(patched, ms), InfarctSpec(), PatchSpec())
    with pytest.raises(MeshError, match="another mesh"):
        T.build_tissue(patched, ms, InfarctSpec(), PatchSpec(kind="surface"))
    no_landmark = dataclasses.replace(g, landmarks={})
    with pytest.raises(ConfigError, match="infarct.centre"):
        T.build_tissue(no_landmark, ms, InfarctSpec())


# --------------------------------------------------------------------------------------------------------------
# pictures
# --------------------------------------------------------------------------------------------------------------
def test_render_tissue_writes_pictures_and_paraview_files(lv, tmp_path):
    import matplotlib.image

    from heartpatch.render import REGION_COLOURS, render_tissue

    g, ms = lv
    tissue = T.build_tissue(g, ms, InfarctSpec(), PatchSpec())
    paths = render_tissue(g, tissue, ms, tmp_path)
    names = {p.name for p in paths}
    assert {"regions.png", "patch.png", "fibers.png", "tissue.vtu", "tissue.xdmf"} <= names
    for p in paths:
        assert p.exists() and p.stat().st_size > 1000
    img = matplotlib.image.imread(tmp_path / "regions.png")[..., :3]
    for label in (T.HEALTHY, T.PATCH_REGION):  # both colours are on the picture (shaded, so approximately)
        rgb = np.array([int(REGION_COLOURS[label][i : i + 2], 16) / 255 for i in (1, 3, 5)])
        hue = rgb / rgb.sum()
        close = np.abs(img / np.maximum(img.sum(axis=2, keepdims=True), 1e-6) - hue).sum(axis=2) < 0.05
        assert close.mean() > 0.005
    import pyvista as pv

    grid = pv.read(tmp_path / "tissue.vtu")
    assert set(np.unique(grid.cell_data["region"])) == {T.HEALTHY, T.PATCH_REGION}
    assert grid.n_cells == g.mesh.topology.index_map(3).size_global
