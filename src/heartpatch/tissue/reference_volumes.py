"""Reference infarct, thinning and patch volumes on the idealized (spheroidal) LV, for verification (SPEC 4, 5).

Closed-form or quadrature values the mesh-based volumes of :mod:`heartpatch.tissue.regions` and the
surgery of :mod:`heartpatch.tissue.surgery` are checked against: geodesic discs on a spheroid in geodesic
polar coordinates (:func:`geodesic_disc_rule`), columns of wall under them, lenses on them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from heartpatch.config import InfarctSpec
from heartpatch.tissue.regions import fibrosis_profile
from heartpatch.tissue.surgery import cosine_taper, lens_thickness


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
        return np.array(
            [np.cos(ang) / m(eta), np.sin(ang) / (a * np.sin(eta)), -np.sin(ang) * np.cos(eta) / (m(eta) * np.sin(eta))]
        )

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
        np.cross(P11 - P00, P01 - P00), axis=-1
    )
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
        s=s_c.ravel(),
        points=points.reshape(-1, 3),
        normals=normals.reshape(-1, 3),
        kappa1=(a * c / mc**3).ravel(),
        kappa2=(c / (a * mc)).ravel(),
        weights=area.ravel(),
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
    a_endo: float,
    c_endo: float,
    a_epi: float,
    c_epi: float,
    centre: np.ndarray,
    infarct: InfarctSpec,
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
    return {
        "core": float(column[core].sum()),
        "border_zone": float(column[~core].sum()),
        "fibrotic": float((phi * column).sum()),
    }


def reference_thinning_volume(
    a_endo: float,
    c_endo: float,
    a_epi: float,
    c_epi: float,
    centre: np.ndarray,
    infarct: InfarctSpec,
    fraction: float = 0.378,
) -> float:
    """Exact cavity-volume gain [mm^3] of :func:`heartpatch.tissue.surgery.thin_infarct` on a spheroidal LV.

    The endocardium under the epicardial point at geodesic distance s moves along the wall normal from depth
    T to T (1 - fraction w(s)) (w the cosine taper), so the wall loses, and the cavity gains,
    integral over the geodesic disc of F(T) - F(T (1 - fraction w)), F(t) = t - H t^2/2 + K t^3/3.
    """
    rule = geodesic_disc_rule(a_epi, c_epi, centre, infarct.border_radius)
    T = _ray_spheroid(rule.points, -rule.normals, a_endo, c_endo)
    H, K = rule.kappa1 + rule.kappa2, rule.kappa1 * rule.kappa2

    def F(t):
        return t - H * t**2 / 2 + K * t**3 / 3

    w = cosine_taper(rule.s, infarct.core_radius, infarct.border_radius)
    return float(((F(T) - F(T * (1.0 - fraction * w))) * rule.weights).sum())


def reference_lens_volume(a_epi: float, c_epi: float, centre: np.ndarray, thickness: float, radius: float) -> float:
    """Exact volume [mm^3] of the lens h(s) = thickness (1 - (s/R)^2) on a spheroidal epicardium.

    integral over the geodesic disc of int_0^h (1 + kappa1 t)(1 + kappa2 t) dt = h + H h^2/2 + K h^3/3
    (outward normal offsets grow). On a flat surface this is pi R^2 thickness / 2 (:func:`flat_lens_volume`).
    """
    rule = geodesic_disc_rule(a_epi, c_epi, centre, radius)
    h = lens_thickness(rule.s, thickness, radius)
    H, K = rule.kappa1 + rule.kappa2, rule.kappa1 * rule.kappa2
    return float(((h + H * h**2 / 2 + K * h**3 / 3) * rule.weights).sum())


def flat_lens_volume(thickness: float, radius: float) -> float:
    """pi R^2 h0 / 2: volume of the paraboloid lens h0 (1 - (r/R)^2) on a plane [mm^3]."""
    return math.pi * radius**2 * thickness / 2.0


def reference_capsule_volumes(
    a_endo: float,
    c_endo: float,
    a_epi: float,
    c_epi: float,
    base: float,
    centre: np.ndarray,
    infarct: InfarctSpec,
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
        inside = (
            (np.sum((P[:, :2] / a_epi) ** 2, 1) + (P[:, 2] / c_epi) ** 2 <= 1)
            & (np.sum((P[:, :2] / a_endo) ** 2, 1) + (P[:, 2] / c_endo) ** 2 >= 1)
            & (P[:, 2] <= base)
        )
        P = P[inside]
        ab = B - A
        t = np.clip((P - A) @ ab / (ab @ ab), 0, 1)
        d = np.linalg.norm(P - (A + t[:, None] * ab), axis=1)
        core += dv * np.count_nonzero(d < infarct.core_radius)
        bz += dv * np.count_nonzero((d >= infarct.core_radius) & (d < rb))
        fib += dv * fibrosis_profile(d, infarct.core_radius, rb).sum()
    return {"core": core, "border_zone": bz, "fibrotic": fib}
