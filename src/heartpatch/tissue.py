"""Tissue composition: infarct core, border zone and patches as spatial coefficient fields (SPEC 4, 5).

Infarct (SPEC 4)
----------------
Around a centre on the LV free-wall epicardium, with d the distance along the wall
(:func:`heartpatch.patch_mesh.wall_distance`: geodesic on the epicardium carried transmurally, or
Euclidean to the transmural segment through the centre), the *degree of fibrosis* is::

    phi(d) = 1                                    d <= r_core          (core, 15 mm)
           = (r_border - d) / (r_border - r_core)  r_core < d < r_border (border zone, to 30 mm)
           = 0                                    d >= r_border        (healthy)

Fibrosis stiffens every S_v coefficient and removes activation, linearly in phi (so the border zone varies
linearly with distance from the core value to healthy)::

    b_ab = [1 + (kappa - 1) phi] b_ab0          (scale_b,    kappa = 10.7)
    b_ff = [1 + (kappa + k_f - 1) phi] b_ff0    (scale_b_ff, k_f = 1.24)
    alpha(t, X) = (1 - phi) alpha(t)            (activation)

a, b1, b2, K1, K2 are unchanged. ``scale_b_ff`` multiplies b_ff, ``scale_b`` the other five b_ab.

Patches (SPEC 5)
----------------
*Transmural*: the fibrotic fraction phi of the tissue is replaced by patch tissue, the rest is native::

    activation = (1 - phi) + phi a_p,   scale_b = scale_b_ff = (1 - phi) + phi s_p

with a_p = ``patch.activation`` (multiplier of the healthy alpha) and s_p = ``patch.stiffness``. Patch
fibres are native, circumferential (e_c) or longitudinal (e_l): the native frame (e_f, e_s, e_n) is rotated
rigidly about the wall normal e_t by phi times the angle from e_f to the patch direction, so the fibres are
exactly along +e_c / +e_l in the core, turn continuously through the border zone (weighted by its degree
of fibrosis, like the material) and are untouched in healthy tissue; the frame stays orthonormal and
right-handed (:func:`rotated_frame`).

*Surface*: a separate layer of cells (cell tag PATCH = 2, built by
:func:`heartpatch.patch_mesh.add_surface_patch`) with activation a_p and all b_ab scaled by s_p; the
myocardium under it stays fibrotic.

Representation
--------------
``fibrosis``, ``activation``, ``scale_b`` and ``scale_b_ff`` are discontinuous piecewise-linear (DG1)
Functions whose values at the vertices of every cell are phi(d(vertex)) of that cell's material: linear in
each cell, so the 15 mm border-zone ramp is resolved as finely as the mesh allows (a DG0 field would turn
it into a staircase); continuous inside the myocardium; and free to jump at the myocardium/surface-patch
interface, which a continuous P1 field could not (it would smear the 2 mm layer's properties into the wall).
``region`` is DG0: HEALTHY = 0, BORDER_ZONE = 1, CORE = 2, PATCH = 3 (by the wall distance at the cell
centroid; transmural patch: core and border-zone cells; surface patch: the layer cells). ``distance`` is
the P1 wall distance d (mm).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

import heartpatch  # noqa: F401  (orders MPI before dolfinx)
import dolfinx
import ufl
from mpi4py import MPI

from heartpatch import patch_mesh as pm
from heartpatch.config import InfarctSpec, PatchSpec
from heartpatch.errors import ConfigError, MeshError, MissingTagError

if TYPE_CHECKING:
    from heartpatch.geometry import Geometry
    from heartpatch.microstructure import Microstructure

HEALTHY, BORDER_ZONE, CORE, PATCH_REGION = 0, 1, 2, 3
"""Values of :attr:`Tissue.region`."""
REGION_NAMES = {HEALTHY: "healthy", BORDER_ZONE: "border_zone", CORE: "core", PATCH_REGION: "patch"}


# ==============================================================================================================
# Profiles (SPEC 4)
# ==============================================================================================================
def fibrosis_profile(d: np.ndarray, core_radius: float, border_radius: float) -> np.ndarray:
    """Degree of fibrosis phi(d): 1 in the core, linear to 0 across the border zone, 0 outside (SPEC 4)."""
    return np.clip((border_radius - np.asarray(d, dtype=float)) / (border_radius - core_radius), 0.0, 1.0)


def fibrotic_scalings(phi: np.ndarray, kappa: float, k_f: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(activation, scale_b, scale_b_ff) of fibrotic tissue of degree phi (SPEC 4)."""
    return 1.0 - phi, 1.0 + (kappa - 1.0) * phi, 1.0 + (kappa + k_f - 1.0) * phi


def patch_replacement(
    phi: np.ndarray, activation: float, stiffness: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(activation, scale_b, scale_b_ff) where the fraction phi is patch tissue, 1 - phi native (SPEC 5)."""
    a = (1.0 - phi) + phi * activation
    s = (1.0 - phi) + phi * stiffness
    return a, s, s.copy()


# ==============================================================================================================
# The tissue fields
# ==============================================================================================================
@dataclass
class Tissue:
    """Spatial coefficient fields of one heart variant (SPEC 4, 5); see the module docstring.

    Attributes
    ----------
    geometry, infarct, patch
        What the fields were built from (``infarct``/``patch`` None: healthy / no patch).
    wall_point : heartpatch.patch_mesh.WallPoint or None
        The infarct centre on the epicardium, its normal, the wall thickness there.
    distance : Function (P1)
        Wall distance d from the infarct centre [mm] (1e6 where no infarct).
    fibrosis : Function (DG1)
        Degree of fibrosis phi of the infarct (for a transmural patch: the fraction replaced by patch
        tissue); 0 in surface-patch cells.
    activation : Function (DG1)
        Multiplier of the ventricle's alpha(t).
    scale_b, scale_b_ff : Function (DG1)
        Multipliers of b_fs, b_fn, b_sn, b_ss, b_nn and of b_ff.
    region : Function (DG0)
        HEALTHY, BORDER_ZONE, CORE or PATCH_REGION.
    e_f, e_s, e_n : Function
        Fibre, sheet, sheet-normal to use (in the microstructure's space).
    """

    geometry: Geometry
    infarct: InfarctSpec | None
    patch: PatchSpec | None
    wall_point: pm.WallPoint | None
    distance: dolfinx.fem.Function
    fibrosis: dolfinx.fem.Function
    activation: dolfinx.fem.Function
    scale_b: dolfinx.fem.Function
    scale_b_ff: dolfinx.fem.Function
    region: dolfinx.fem.Function
    e_f: dolfinx.fem.Function
    e_s: dolfinx.fem.Function
    e_n: dolfinx.fem.Function

    FIELDS = ("distance", "fibrosis", "activation", "scale_b", "scale_b_ff", "region")


def _cell_markers(geometry: Geometry) -> dict[str, int]:
    return dict(getattr(geometry, "cell_markers", None) or {"MYOCARDIUM": pm.MYOCARDIUM})


def _missing_cell_tag(geometry: Geometry, name: str, hint: str) -> MissingTagError:
    available = _cell_markers(geometry)
    err = MissingTagError(name, available, geometry_source(geometry))
    present = ", ".join(f"{k}={v}" for k, v in available.items()) or "none"
    err.args = (f"{geometry_source(geometry)} has no cell tag '{name}' ({hint}); cell tags present: {present}",)
    return err


def geometry_source(geometry: Geometry) -> str:
    """How messages name a geometry."""
    return getattr(geometry, "source", None) or "the mesh"


def build_tissue(
    geometry: Geometry,
    microstructure: Microstructure,
    infarct: InfarctSpec | None = None,
    patch: PatchSpec | None = None,
) -> Tissue:
    """The coefficient fields of a healthy, fibrotic or patched heart (SPEC 4, 5).

    Parameters
    ----------
    geometry
        The heart; LV_ENDO, EPI and BASE tags are needed for an infarct, cells tagged PATCH (from
        :func:`heartpatch.patch_mesh.add_surface_patch`) for a surface patch.
    microstructure
        Fibres on this mesh (for a surface patch: :func:`heartpatch.patch_mesh.surface_patch_microstructure`).
    infarct, patch
        ``None``: healthy tissue / no patch.

    Raises
    ------
    ConfigError
        A patch without an infarct; a centre more than 5 mm from the LV epicardium or on the RV; a border
        zone reaching the base plane; a surface-patch layer without a ``[patch]``.
    MissingTagError
        The needed facet or cell tags are absent.
    MeshError
        The microstructure lives on another mesh.
    """
    mesh = geometry.mesh
    if microstructure.e_f.function_space.mesh is not mesh:
        raise MeshError(
            "build_tissue: the fibres belong to another mesh than the geometry (after add_surface_patch use "
            "heartpatch.patch_mesh.surface_patch_microstructure; after thin_infarct recompute them)"
        )
    arrays = pm.gather_mesh(geometry)
    cm = _cell_markers(geometry)
    patch_id = cm.get("PATCH", pm.PATCH)
    patch_cells = arrays.cell_values == patch_id
    if patch is not None and infarct is None:
        raise ConfigError(
            "patch: a patch needs an infarct (it replaces or covers the fibrotic region); add an [infarct] "
            "section or remove [patch]"
        )
    if patch_cells.any() and (patch is None or patch.kind != "surface"):
        raise ConfigError(
            "this geometry carries a surface-patch layer (cells tagged PATCH) but the case has "
            + ("no [patch]" if patch is None else f"patch.kind = '{patch.kind}'")
            + "; use patch.kind = 'surface' or the geometry without the layer"
        )
    if patch is not None and patch.kind == "surface" and not patch_cells.any():
        raise _missing_cell_tag(geometry, "PATCH", "the surface-patch layer; build it with "
                                "heartpatch.patch_mesh.add_surface_patch")

    n_nodes = len(arrays.points)
    wp = None
    if infarct is None:
        d = np.full(n_nodes, 1e6)
    else:
        pm.require_facet_tags(geometry, arrays, "LV_ENDO", "EPI", "BASE", source=geometry_source(geometry))
        centre = pm.default_infarct_centre(geometry) if infarct.centre is None else np.asarray(infarct.centre)
        wp = pm.locate_on_lv_wall(arrays, geometry.markers, centre)
        d = pm.wall_distance(arrays, geometry.markers, wp, infarct.distance, reach=infarct.border_radius)
        pm.check_inside_heart(arrays, geometry.markers, d, infarct.border_radius, "infarct.border_radius")
        if patch is not None and patch.kind == "surface":
            pc = geometry.parameters.get("surface_patch", {}).get("centre")
            if pc is not None and np.linalg.norm(np.asarray(pc) - centre) > pm.MAX_CENTRE_OFFSET:
                warnings.warn("the surface patch is not centred on the infarct centre", stacklevel=2)

    # nodal values of each cell's material, shape (M, 4)
    cells = arrays.cells
    phi = np.zeros(cells.shape)
    if infarct is not None:
        phi = fibrosis_profile(d[cells], infarct.core_radius, infarct.border_radius)
    if patch is not None and patch.kind == "transmural":
        act, sb, sbf = patch_replacement(phi, patch.activation, patch.stiffness)
    elif infarct is not None:
        act, sb, sbf = fibrotic_scalings(phi, infarct.kappa, infarct.k_f)
    else:
        act, sb, sbf = np.ones(cells.shape), np.ones(cells.shape), np.ones(cells.shape)
    if patch_cells.any():
        phi[patch_cells] = 0.0
        act[patch_cells] = patch.activation
        sb[patch_cells] = patch.stiffness
        sbf[patch_cells] = patch.stiffness

    # region labels from the wall distance at the cell centroid
    region = np.full(len(cells), HEALTHY, dtype=float)
    if infarct is not None:
        dc = d[cells].mean(axis=1)
        region[dc < infarct.border_radius] = BORDER_ZONE
        region[dc < infarct.core_radius] = CORE
        if patch is not None and patch.kind == "transmural":
            region[region > HEALTHY] = PATCH_REGION
    region[patch_cells] = PATCH_REGION

    DG1 = dolfinx.fem.functionspace(mesh, ("DG", 1))
    DG0 = dolfinx.fem.functionspace(mesh, ("DG", 0))
    P1 = dolfinx.fem.functionspace(mesh, ("Lagrange", 1))
    fields = {}
    for name, values in (("fibrosis", phi), ("activation", act), ("scale_b", sb), ("scale_b_ff", sbf)):
        f = dolfinx.fem.Function(DG1, name=name)
        pm.set_cellwise_nodal_values(f, values)
        fields[name] = f
    fields["region"] = dolfinx.fem.Function(DG0, name="region")
    pm.set_cell_values(fields["region"], region)
    fields["distance"] = dolfinx.fem.Function(P1, name="distance")
    pm.set_nodal_values(fields["distance"], d)

    e_f, e_s, e_n = microstructure.e_f, microstructure.e_s, microstructure.e_n
    if patch is not None and patch.kind == "transmural" and patch.fiber_orientation != "native":
        target = microstructure.e_c if patch.fiber_orientation == "circumferential" else microstructure.e_l
        e_f, e_s, e_n = rotated_frame(microstructure, target, fields["fibrosis"])
    return Tissue(geometry, infarct, patch, wp, e_f=e_f, e_s=e_s, e_n=e_n, **fields)


def _unit(v):
    return v / ufl.sqrt(ufl.dot(v, v))


def rotated_frame(microstructure: Microstructure, target, weight) -> tuple[dolfinx.fem.Function, ...]:
    """Fibre frame of a transmural patch: (e_f, e_s, e_n) rotated about e_t towards ``target`` (SPEC 5).

    The rotation angle is ``weight`` times the signed angle theta in (-pi, pi) about e_t from e_f to
    +target, applied rigidly (Rodrigues) to e_f, e_s and e_n, so the frame stays orthonormal and
    right-handed: e_f = +target where weight = 1, unchanged where weight = 0. Turning always towards +target
    (a continuous field: e_c and e_l are) keeps e_f continuous as a *vector*, which the interpolated fibres
    need; turning each point to the nearer of +-target would make the fibres of a longitudinal patch flip
    sign at mid-wall (where the native fibre is circumferential) and vanish in the elements between.
    The price: where the native fibre is more than 90 deg from +target (longitudinal patch, epicardial
    half, helix < 0) the border-zone fibres turn the long way, through circumferential.
    The results live in the microstructure's vector space (P1, DG0 or quadrature).
    """
    k = _unit(microstructure.e_t)
    f0 = _unit(microstructure.e_f)
    f0 = _unit(f0 - ufl.dot(f0, k) * k)
    t = _unit(target)
    t = _unit(t - ufl.dot(t, k) * k)
    theta = ufl.atan2(ufl.dot(ufl.cross(f0, t), k), ufl.dot(f0, t))  # signed angle e_f -> +target, (-pi, pi]
    angle = weight * theta
    c, s = ufl.cos(angle), ufl.sin(angle)

    def rotate(v):
        return c * v + s * ufl.cross(k, v) + (1.0 - c) * ufl.dot(k, v) * k

    e_f = _unit(rotate(f0))
    s_rot = rotate(_unit(microstructure.e_s))
    e_s = _unit(s_rot - ufl.dot(s_rot, e_f) * e_f)
    e_n = ufl.cross(e_f, e_s)
    V = microstructure.e_f.function_space
    out = []
    for name, expr in (("e_f", e_f), ("e_s", e_s), ("e_n", e_n)):
        g = dolfinx.fem.Function(V, name=name)
        g.interpolate(dolfinx.fem.Expression(expr, V.element.interpolation_points))
        out.append(g)
    return tuple(out)


# ==============================================================================================================
# Volumes
# ==============================================================================================================
def _integrate(form_expr) -> float:
    form = dolfinx.fem.form(form_expr)
    local = dolfinx.fem.assemble_scalar(form)
    mesh = form.mesh
    return float(mesh.comm.allreduce(local, op=MPI.SUM))


def tissue_volumes(tissue: Tissue, quadrature_degree: int = 6) -> dict[str, float]:
    """Volumes [mm^3] of the infarct regions, from the wall-distance field (SPEC 4, 5; paper Fig. 2D).

    ``core`` = |{d < r_core}| and ``border_zone`` = |{r_core <= d < r_border}| in the myocardium (the
    indicator of the P1 distance at the quadrature points, so the boundaries cut through cells);
    ``fibrotic`` = integral of phi over the myocardium (the fibrotic volume with the border zone weighted by
    its degree of fibrosis; also the volume of a transmural patch); ``patch_layer`` = volume of the PATCH
    cells; ``myocardium`` = volume of all other cells.
    """
    g = tissue.geometry
    mesh = g.mesh
    patch_id = _cell_markers(g).get("PATCH", pm.PATCH)
    dx = ufl.Measure("dx", domain=mesh, subdomain_data=g.cell_tags, metadata={"quadrature_degree": quadrature_degree})
    one = dolfinx.fem.Constant(mesh, 1.0)
    has_patch = mesh.comm.allreduce(int(np.any(g.cell_tags.values == patch_id)), op=MPI.MAX) > 0
    total = _integrate(one * dx)
    patch_layer = _integrate(one * dx(patch_id)) if has_patch else 0.0
    myo_indicator = 1.0 - _indicator_of_tag(g, patch_id) if has_patch else 1.0
    out = {"myocardium": total - patch_layer, "patch_layer": patch_layer}
    if tissue.infarct is None:
        out.update(core=0.0, border_zone=0.0, fibrotic=0.0)
        return out
    d = tissue.distance
    rc, rb = tissue.infarct.core_radius, tissue.infarct.border_radius
    in_core = ufl.conditional(ufl.lt(d, rc), 1.0, 0.0)
    in_bz = ufl.conditional(ufl.And(ufl.ge(d, rc), ufl.lt(d, rb)), 1.0, 0.0)
    phi = ufl.max_value(ufl.min_value((rb - d) / (rb - rc), 1.0), 0.0)
    out["core"] = _integrate(in_core * myo_indicator * dx)
    out["border_zone"] = _integrate(in_bz * myo_indicator * dx)
    out["fibrotic"] = _integrate(phi * myo_indicator * dx)
    return out


def _indicator_of_tag(geometry: Geometry, value: int) -> dolfinx.fem.Function:
    Z = dolfinx.fem.functionspace(geometry.mesh, ("DG", 0))
    f = dolfinx.fem.Function(Z)
    cells = geometry.cell_tags.find(value)
    f.x.array[Z.dofmap.list[cells, 0]] = 1.0
    f.x.scatter_forward()
    return f


def region_volumes(tissue: Tissue) -> dict[str, float]:
    """Volume [mm^3] of the cells of each :attr:`Tissue.region` label (healthy, border_zone, core, patch)."""
    mesh = tissue.geometry.mesh
    dx = ufl.dx(domain=mesh, metadata={"quadrature_degree": 0})
    return {
        name: _integrate(ufl.conditional(ufl.eq(tissue.region, float(label)), 1.0, 0.0) * dx)
        for label, name in REGION_NAMES.items()
    }


# ==============================================================================================================
# Reference values on the idealized (spheroidal) LV, for verification
# ==============================================================================================================
@dataclass
class GeodesicDiscRule:
    """A quadrature rule on a geodesic disc of a spheroid, in geodesic polar coordinates (s, psi).

    ``s`` (n,) geodesic distance from the centre [mm], ``points`` (n, 3), outward unit ``normals`` (n, 3),
    principal curvatures ``kappa1``, ``kappa2`` (n,) [1/mm] and area weights ``weights`` (n,) [mm^2].
    """

    s: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    kappa1: np.ndarray
    kappa2: np.ndarray
    weights: np.ndarray


def geodesic_disc_rule(
    a: float, c: float, centre: np.ndarray, radius: float, n_s: int = 300, n_psi: int = 720
) -> GeodesicDiscRule:
    """Quadrature on the geodesic disc of ``radius`` around ``centre`` on the spheroid (x^2+y^2)/a^2 + z^2/c^2 = 1.

    Geodesics are shot from the centre in ``n_psi`` directions (Clairaut form of the geodesic equations
    on a surface of revolution, RK4 in arc length); the disc is the image of the polar grid (valid below
    the cut locus, i.e. for radii well under half the circumference). Cell areas come from the mapped grid
    (exact in the limit), curvatures from the closed forms kappa_meridian = a c / m^3,
    kappa_parallel = c / (a m), m = sqrt(a^2 cos^2 eta + c^2 sin^2 eta), with the parametrisation
    x = a sin(eta) (cos phi, sin phi), z = -c cos(eta).
    """
    centre = np.asarray(centre, dtype=float)
    rho0 = math.hypot(centre[0], centre[1])
    eta0 = math.atan2(rho0 / a, -centre[2] / c)
    phi0 = math.atan2(centre[1], centre[0])
    psi = (np.arange(n_psi) + 0.5) * 2 * math.pi / n_psi
    ds = radius / n_s

    def m(eta):
        return np.sqrt((a * np.cos(eta)) ** 2 + (c * np.sin(eta)) ** 2)

    def rhs(y):
        eta, _, ang = y
        return np.array([np.cos(ang) / m(eta), np.sin(ang) / (a * np.sin(eta)),
                         -np.sin(ang) * np.cos(eta) / (m(eta) * np.sin(eta))])

    y = np.array([np.full(n_psi, eta0), np.full(n_psi, phi0), psi])
    grid = [y.copy()]
    for _ in range(n_s):
        k1 = rhs(y)
        k2 = rhs(y + 0.5 * ds * k1)
        k3 = rhs(y + 0.5 * ds * k2)
        k4 = rhs(y + ds * k3)
        y = y + ds / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        grid.append(y.copy())
    grid = np.array(grid)  # (n_s + 1, 3, n_psi)
    eta, phi = grid[:, 0], grid[:, 1]
    X = np.stack([a * np.sin(eta) * np.cos(phi), a * np.sin(eta) * np.sin(phi), -c * np.cos(eta)], axis=-1)
    # quads (i, j) -> (i+1, j+1), psi periodic: area by the two triangles
    P00, P10 = X[:-1], X[1:]
    P01, P11 = np.roll(X[:-1], -1, axis=1), np.roll(X[1:], -1, axis=1)
    area = 0.5 * np.linalg.norm(np.cross(P10 - P00, P11 - P00), axis=-1) + 0.5 * np.linalg.norm(
        np.cross(P11 - P00, P01 - P00), axis=-1)
    # evaluate at quad centres (parameter midpoints)
    eta_c = 0.25 * (eta[:-1] + eta[1:] + np.roll(eta[:-1], -1, 1) + np.roll(eta[1:], -1, 1))
    phis = np.unwrap(phi, axis=1)
    phi_c = 0.25 * (phis[:-1] + phis[1:] + np.roll(phis[:-1], -1, 1) + np.roll(phis[1:], -1, 1))
    wrap = np.abs(np.roll(phis[:-1], -1, 1) - phis[:-1]) > math.pi
    phi_c[wrap] = 0.5 * (phis[:-1][wrap] + phis[1:][wrap])
    s_c = np.repeat(((np.arange(n_s) + 0.5) * ds)[:, None], n_psi, axis=1)
    mc = m(eta_c)
    points = np.stack([a * np.sin(eta_c) * np.cos(phi_c), a * np.sin(eta_c) * np.sin(phi_c), -c * np.cos(eta_c)], -1)
    normals = np.stack([points[..., 0] / a**2, points[..., 1] / a**2, points[..., 2] / c**2], -1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    return GeodesicDiscRule(
        s=s_c.ravel(), points=points.reshape(-1, 3), normals=normals.reshape(-1, 3),
        kappa1=(a * c / mc**3).ravel(), kappa2=(c / (a * mc)).ravel(), weights=area.ravel(),
    )


def _ray_spheroid(p: np.ndarray, v: np.ndarray, a: float, c: float) -> np.ndarray:
    """Smallest positive t with p + t v on the spheroid (x^2+y^2)/a^2 + z^2/c^2 = 1 (inf if none)."""
    w = np.array([1 / a**2, 1 / a**2, 1 / c**2])
    A = np.sum(w * v * v, axis=1)
    B = 2 * np.sum(w * p * v, axis=1)
    C = np.sum(w * p * p, axis=1) - 1
    disc = B * B - 4 * A * C
    t = np.full(len(p), np.inf)
    ok = disc >= 0
    sq = np.sqrt(np.where(ok, disc, 0))
    t1, t2 = (-B - sq) / (2 * A), (-B + sq) / (2 * A)
    t1 = np.where(t1 > 1e-9, t1, np.inf)
    t2 = np.where(t2 > 1e-9, t2, np.inf)
    t[ok] = np.minimum(t1, t2)[ok]
    return t


def reference_infarct_volumes(
    a_endo: float, c_endo: float, a_epi: float, c_epi: float, centre: np.ndarray, infarct: InfarctSpec,
) -> dict[str, float]:
    """Exact infarct volumes [mm^3] on a spheroidal LV shell, geodesic mode (verification reference).

    The region under the geodesic disc D_r is the set of normal segments from the epicardium to the
    endocardium, so its volume is the integral over D_r of int_0^T (1 - kappa1 t)(1 - kappa2 t) dt
    = T - (kappa1 + kappa2) T^2/2 + kappa1 kappa2 T^3/3, with T the wall thickness along the normal, by the
    rule of :func:`geodesic_disc_rule`. Returns core, border_zone and fibrotic (integral of phi).
    """
    rule = geodesic_disc_rule(a_epi, c_epi, centre, infarct.border_radius)
    T = _ray_spheroid(rule.points, -rule.normals, a_endo, c_endo)
    H, K = rule.kappa1 + rule.kappa2, rule.kappa1 * rule.kappa2
    column = (T - H * T**2 / 2 + K * T**3 / 3) * rule.weights
    phi = fibrosis_profile(rule.s, infarct.core_radius, infarct.border_radius)
    core = rule.s < infarct.core_radius
    return {"core": float(column[core].sum()), "border_zone": float(column[~core].sum()),
            "fibrotic": float((phi * column).sum())}


def reference_thinning_volume(
    a_endo: float, c_endo: float, a_epi: float, c_epi: float, centre: np.ndarray, infarct: InfarctSpec,
    fraction: float = 0.378,
) -> float:
    """Exact cavity-volume gain [mm^3] of :func:`heartpatch.patch_mesh.thin_infarct` on a spheroidal LV.

    The endocardium under the epicardial point at geodesic distance s moves along the wall normal from depth
    T to T (1 - fraction w(s)) (w the cosine taper), so the wall loses, and the cavity gains,
    integral over the geodesic disc of F(T) - F(T (1 - fraction w)), F(t) = t - H t^2/2 + K t^3/3.
    """
    rule = geodesic_disc_rule(a_epi, c_epi, centre, infarct.border_radius)
    T = _ray_spheroid(rule.points, -rule.normals, a_endo, c_endo)
    H, K = rule.kappa1 + rule.kappa2, rule.kappa1 * rule.kappa2

    def F(t):
        return t - H * t**2 / 2 + K * t**3 / 3

    w = pm.cosine_taper(rule.s, infarct.core_radius, infarct.border_radius)
    return float(((F(T) - F(T * (1.0 - fraction * w))) * rule.weights).sum())


def reference_lens_volume(a_epi: float, c_epi: float, centre: np.ndarray, thickness: float, radius: float) -> float:
    """Exact volume [mm^3] of the lens h(s) = thickness (1 - (s/R)^2) on a spheroidal epicardium.

    integral over the geodesic disc of int_0^h (1 + kappa1 t)(1 + kappa2 t) dt = h + H h^2/2 + K h^3/3
    (outward normal offsets grow). On a flat surface this is pi R^2 thickness / 2 (:func:`flat_lens_volume`).
    """
    rule = geodesic_disc_rule(a_epi, c_epi, centre, radius)
    h = pm.lens_thickness(rule.s, thickness, radius)
    H, K = rule.kappa1 + rule.kappa2, rule.kappa1 * rule.kappa2
    return float(((h + H * h**2 / 2 + K * h**3 / 3) * rule.weights).sum())


def flat_lens_volume(thickness: float, radius: float) -> float:
    """pi R^2 h0 / 2: volume of the paraboloid lens h0 (1 - (r/R)^2) on a plane [mm^3]."""
    return math.pi * radius**2 * thickness / 2.0


def reference_capsule_volumes(
    a_endo: float, c_endo: float, a_epi: float, c_epi: float, base: float, centre: np.ndarray, infarct: InfarctSpec,
    spacing: float = 0.35,
) -> dict[str, float]:
    """Infarct volumes [mm^3] on a spheroidal LV shell, Euclidean mode, by midpoint quadrature on a grid.

    The region is {x in the wall: distance to the transmural segment < r}, the segment running from the
    centre (on the epicardium) along the inward normal to the endocardium. Grid spacing ``spacing`` mm
    (error well below 0.1 %).
    """
    centre = np.asarray(centre, float)
    n = centre * np.array([1 / a_epi**2, 1 / a_epi**2, 1 / c_epi**2])
    n /= np.linalg.norm(n)
    T = _ray_spheroid(centre[None], -n[None], a_endo, c_endo)[0]
    A, B = centre, centre - T * n
    rb = infarct.border_radius
    lo = np.minimum(A, B) - rb - spacing
    hi = np.maximum(A, B) + rb + spacing
    axes = [np.arange(lo[i], hi[i], spacing) + spacing / 2 for i in range(3)]
    core = bz = fib = 0.0
    dv = spacing**3
    for xv in axes[0]:
        Y, Z = np.meshgrid(axes[1], axes[2], indexing="ij")
        P = np.column_stack([np.full(Y.size, xv), Y.ravel(), Z.ravel()])
        inside = (np.sum((P[:, :2] / a_epi) ** 2, 1) + (P[:, 2] / c_epi) ** 2 <= 1) & (
            np.sum((P[:, :2] / a_endo) ** 2, 1) + (P[:, 2] / c_endo) ** 2 >= 1) & (P[:, 2] <= base)
        P = P[inside]
        ab = B - A
        t = np.clip((P - A) @ ab / (ab @ ab), 0, 1)
        d = np.linalg.norm(P - (A + t[:, None] * ab), axis=1)
        core += dv * np.count_nonzero(d < infarct.core_radius)
        bz += dv * np.count_nonzero((d >= infarct.core_radius) & (d < rb))
        fib += dv * fibrosis_profile(d, infarct.core_radius, rb).sum()
    return {"core": core, "border_zone": bz, "fibrotic": fib}
