"""A surface-patch heart is its reference heart plus a layer (SPEC 2, 4, 5, 9).

Outside the layer, a surface-patch heart and its reference (same case without [patch], same morphology) must be
the same material at the same material points: fibres, fibrosis, stiffness and activation multipliers, RV
indicator and region labels; their cavities are the same at u = 0; and the layer can only stiffen the wall, the
more the stiffer it is. The legacy "nodal" fibre transfer breaks the first and the last of these.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy.spatial import cKDTree

import heartpatch  # noqa: F401
import dolfinx
import ufl
from basix.ufl import blocked_element, quadrature_element

from heartpatch import meshkit as mk
from heartpatch import tissue as T
from heartpatch.config import CaseConfig
from heartpatch.heart import build_anatomy, build_heart, rv_indicator
from heartpatch.inflation import inflate
from heartpatch.study.spec import load_study
from heartpatch.units import MMHG_TO_KPA

QDEG = 4


def _case(morphology="acute", patch=None, degree=1, **numerics):
    data = {
        "geometry": {"resolution": "coarse"},
        "numerics": {"degree": degree, **numerics},
        "infarct": {"morphology": morphology},
    }
    if patch is not None:
        data["patch"] = {"kind": "surface", **patch}
    return CaseConfig.model_validate(data)


def at_quadrature_points(expr, mesh, shape=()):
    """(cells, points, *shape) values of a UFL expression at the degree-QDEG quadrature points of every cell, and
    the points (cells, points, 3) (an evaluation independent of heartpatch's transfer)."""
    cell = mesh.basix_cell()
    q = quadrature_element(cell, value_shape=(), degree=QDEG)

    def evaluate(e, shp):
        el = blocked_element(q, shape=shp) if shp else q
        V = dolfinx.fem.functionspace(mesh, el)
        f = dolfinx.fem.Function(V)
        f.interpolate(dolfinx.fem.Expression(e, V.element.interpolation_points))
        n = mesh.topology.index_map(3).size_local
        bs = int(np.prod(shp)) if shp else 1
        return f.x.array.reshape(-1, bs)[V.dofmap.list[:n]]

    return evaluate(expr, shape), evaluate(ufl.SpatialCoordinate(mesh), (3,))


def compare_by_cell(ref, ref_pts, other, other_pts):
    """The largest difference of two cellwise point fields over the cells they share, matched by centroid and,
    inside a cell, by point position; also the number of cells matched."""
    dist, which = cKDTree(ref_pts.mean(axis=1)).query(other_pts.mean(axis=1))
    shared = np.flatnonzero(dist < 1e-9)
    a_pts, b_pts = other_pts[shared], ref_pts[which[shared]]
    d = np.linalg.norm(a_pts[:, :, None] - b_pts[:, None, :], axis=3)
    pick = np.argmin(d, axis=2)
    assert np.take_along_axis(d, pick[:, :, None], axis=2).max() < 1e-9  # the same physical points
    b = np.take_along_axis(ref[which[shared]], pick[:, :, None], axis=1)
    return float(np.abs(other[shared] - b).max()), len(shared)


def material_fields(geo, ms, tissue):
    """Everything the material law sees, at the quadrature points (SPEC 3-5)."""
    out = {k: (getattr(tissue, k), (3,)) for k in ("e_f", "e_s", "e_n")}
    for k in ("fibrosis", "activation", "scale_b", "scale_b_ff", "region"):
        out[k] = (getattr(tissue, k), ())
    out["rv_indicator"] = (rv_indicator(geo, ms), ())
    return {k: at_quadrature_points(f, geo.mesh, shp) for k, (f, shp) in out.items()}


@pytest.fixture(scope="module")
def acute_reference(biv_coarse):
    return build_anatomy(_case("acute"))


@pytest.mark.parametrize("morphology", ["acute", "thinned"])
def test_outside_the_layer_the_patch_heart_is_its_reference(biv_coarse, acute_reference, morphology):
    ref = acute_reference if morphology == "acute" else build_anatomy(_case(morphology))
    pat = build_anatomy(_case(morphology, {"activation": 1.5, "stiffness": 0.5}))
    n_ref = ref[0].mesh.topology.index_map(3).size_local
    want, got = material_fields(*ref), material_fields(*pat)
    for name in want:
        diff, shared = compare_by_cell(*want[name], *got[name])
        assert shared == n_ref, name  # every cell of the reference heart is in the patch heart
        assert diff < 1e-12, f"{name} differs by {diff:g} outside the layer"


def test_the_legacy_nodal_transfer_changes_the_myocardium(biv_coarse, acute_reference):
    """The old path (P1 node values re-sampled at the quadrature points) moves the fibres of the whole heart:
    the equality above is a test that can fail."""
    pat = build_anatomy(_case("acute", {"fiber_transfer": "nodal"}))
    want, got = material_fields(*acute_reference), material_fields(*pat)
    diff, _ = compare_by_cell(*want["e_f"], *got["e_f"])
    assert diff > 0.05
    for name in ("fibrosis", "scale_b", "rv_indicator"):  # the tissue fields were never the problem
        assert compare_by_cell(*want[name], *got[name])[0] < 1e-12


def test_layer_fibres_follow_the_epicardium(biv_coarse):
    """In the layer: an orthonormal right-handed frame at every quadrature point, the sheet along the epicardial
    normal, the fibre tangent to the epicardium and along the epicardial helix (SPEC 2, 5)."""
    geo, ms, tissue = build_anatomy(_case("acute", {}))
    ef, pts = at_quadrature_points(ms.e_f, geo.mesh, (3,))
    es, _ = at_quadrature_points(ms.e_s, geo.mesh, (3,))
    en, _ = at_quadrature_points(ms.e_n, geo.mesh, (3,))
    alpha, _ = at_quadrature_points(ms.alpha, geo.mesh)
    a = T.gather_mesh(geo)
    layer = a.cell_values == T.PATCH
    assert layer.sum() > 50
    ef, es, en, alpha, pts = (v[layer].reshape(-1, v.shape[-1]) for v in (ef, es, en, alpha, pts))
    for v in (ef, es, en):
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", ef, es), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.cross(ef, es), en, atol=1e-12)
    epi = T.myocardial_epicardium(a, geo.markers)
    proj = mk.project_to_surface(pts, a.points, epi)
    n = proj.interpolate(epi, mk.vertex_normals(a.points, epi))
    n /= np.linalg.norm(n, axis=1)[:, None]
    np.testing.assert_allclose(np.einsum("ij,ij->i", es, n), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", ef, n), 0.0, atol=1e-12)
    # the epicardial helix: -60 deg on the LV, towards the RV's -25 deg where the wall nears the RV insertion
    assert np.all((alpha > -61.0) & (alpha < -25.0))
    assert np.median(np.abs(alpha + 60.0)) < 1.0


def test_cellwise_transfer_rejects_other_meshes(biv_coarse, lv_coarse):
    from heartpatch.errors import MeshError
    from heartpatch.microstructure import compute_fibers, function_spaces

    ms = compute_fibers(lv_coarse, space="Q2")
    V, _ = function_spaces(biv_coarse.mesh, "Q2")
    with pytest.raises(MeshError, match="source cells"):
        T.transfer_cellwise({"e_f": ms.e_f}, V)


# ----------------------------------------------------------------------------------------------------------
# passive filling: the layer can only stiffen the wall (SPEC 5; the quick preset's calibrated coarse P2 heart)
# ----------------------------------------------------------------------------------------------------------
ED_PRESSURES = {"LV": 12.0 * MMHG_TO_KPA, "RV": 5.0 * MMHG_TO_KPA}


def _variant(name, **patch):
    data = copy.deepcopy(load_study("paper", preset="quick").variants[name].data)
    if patch:
        data["patch"].update(patch)
    return CaseConfig.model_validate(data)


def _filling(case, active=False):
    heart = build_heart(case, active=active)
    v0 = heart.mechanics.cavity_volumes()
    res = inflate(heart.mechanics, heart.solver, ED_PRESSURES, steps=3)
    return v0, {c: res.volume[c][-1] for c in res.volume}


@pytest.fixture(scope="module")
def fibrotic_filling(biv_coarse):
    return _filling(_variant("fibrotic"))


def test_a_native_inactive_layer_never_fills_more_than_its_reference(fibrotic_filling):
    """Same cavities at u = 0 (the endocardia are untouched), and less (never more) volume at the same end-diastolic
    pressures, with the whole material (active law included, at zero activation)."""
    v0_ref, v_ref = fibrotic_filling
    v0, v = _filling(_variant("surface", activation=0.0, stiffness=1.0), active=True)
    for c in ("LV", "RV"):
        assert v0[c] == pytest.approx(v0_ref[c], rel=1e-12)
        assert v[c] < v_ref[c]


def test_filling_falls_as_the_layer_stiffens(fibrotic_filling):
    _, v_ref = fibrotic_filling
    lv = [_filling(_variant("surface", stiffness=s))[1]["LV"] for s in (0.5, 1.0, 4.0, 10.0)]
    assert all(b < a for a, b in zip([v_ref["LV"], *lv], lv, strict=False)), lv
    # a layer as stiff as the infarct core (x10 native) restricts filling measurably (> 0.05 mL)
    assert v_ref["LV"] - lv[-1] > 50.0
