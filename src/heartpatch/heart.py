"""Assemble the model of a validated case: geometry -> fibers -> material fields -> solid problem, and the
closed-loop circulation and activation it beats against.

This is the one place where the pieces of SPEC 1-7 meet:

1. geometry (SPEC 1): the built-in idealized BiV, the LV ellipsoid, or a user's mesh;
2. microstructure (SPEC 2): rule-based fibers e_f, e_s, e_n and the ventricle label;
3. material (SPEC 3): the paper's law with its coefficients as spatial fields: the RV multiplier R on every
   b_ab and a (SPEC 3), the Klotz multipliers (SPEC 8), and - when a tissue description is given - the
   infarct's and patch's stiffness multipliers (SPEC 4, 5);
4. active stress (SPEC 3, 6): ``alpha_LV(t)`` / ``alpha_RV(t)`` as constants per ventricle times the local
   activation fraction field;
5. the solid problem (:class:`heartpatch.mechanics.CardiacMechanics`), supported as ``[boundary]`` says
   (:mod:`heartpatch.boundary`), and its Newton solver;
6. the closed-loop syspul circulation (SPEC 7) and the activation ``alpha_LV(t)``, ``alpha_RV(t)`` (SPEC 6)
   of a coupled run: :func:`build_circulation`, :func:`build_activation`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

import heartpatch  # noqa: F401
import dolfinx.fem as fem
import ufl
from mpi4py import MPI

from heartpatch import constitutive
from heartpatch.activation import ActivationTable, default_activation
from heartpatch.boundary import BoundaryConditions
from heartpatch.circulation import SysPulModel, SysPulParameters, ValveLaw
from heartpatch.config import (
    CaseConfig,
    FiberConfig,
    GeometryConfig,
    MaterialConfig,
    NumericsConfig,
    reject_unknown_names,
)
from heartpatch.errors import ConfigError
from heartpatch.fiberfile import file_microstructure
from heartpatch.heartbeat import CoupledHeartbeat, TimeStepping
from heartpatch.geometry import (
    PARAMETER_CLASSES,
    biv_ellipsoid,
    load_mesh,
    lv_ellipsoid,
    refine_around,
    user_refinement,
)
from heartpatch.mechanics import CardiacMechanics, GeneralizedAlpha
from heartpatch.microstructure import REGION_RV, FiberAngles, compute_fibers, function_spaces, laplace_coordinates
from heartpatch.solver import BorderedNewton, NewtonOptions
from heartpatch.tissue import (
    add_surface_patch,
    build_tissue,
    default_infarct_centre,
    surface_patch_fibers,
    surface_patch_microstructure,
    thin_infarct,
)


def build_geometry(cfg: GeometryConfig, comm=MPI.COMM_WORLD, cache_dir=None):
    """The geometry a ``[geometry]`` section asks for (SPEC 1)."""
    if cfg.kind == "file":
        geometry = load_mesh(
            cfg.path,
            markers=cfg.markers,
            comm=comm,
            boundary_path=cfg.boundary_path,
            units=cfg.units,
            landmarks=cfg.landmarks.given() if cfg.landmarks is not None else None,
        )
        if cfg.resolution != "graded":
            return geometry
        return refine_around(
            geometry, user_refinement(geometry, cfg.infarct_size, cfg.graded_radius, cfg.refine_centre)
        )
    cls = PARAMETER_CLASSES[cfg.kind]
    reject_unknown_names(
        "geometry.parameters", cfg.parameters, [f.name for f in dataclasses.fields(cls)], f"{cfg.kind} parameter"
    )
    params = cls(**cfg.parameters)
    builder = biv_ellipsoid if cfg.kind == "biv" else lv_ellipsoid
    return builder(params, resolution=cfg.resolution, comm=comm, cache_dir=cache_dir, grading=cfg.grading_options())


def fiber_angles(cfg: FiberConfig) -> FiberAngles:
    """The helix and sheet angles of ``[fibers]`` (SPEC 2)."""
    return FiberAngles(
        alpha_endo_lv=cfg.lv_endo,
        alpha_epi_lv=cfg.lv_epi,
        alpha_endo_rv=cfg.rv_endo,
        alpha_epi_rv=cfg.rv_epi,
        beta_endo_lv=cfg.sheet_endo,
        beta_epi_lv=cfg.sheet_epi,
        beta_endo_rv=cfg.sheet_endo,
        beta_epi_rv=cfg.sheet_epi,
    )


def fiber_space(cfg: FiberConfig, quadrature_degree: int = 4) -> str:
    """The microstructure space of ``[fibers]``: "Q<quadrature_degree>" for "quadrature", else as given."""
    return f"Q{quadrature_degree}" if cfg.space == "quadrature" else cfg.space


def build_microstructure(geometry, cfg: FiberConfig, quadrature_degree: int = 4, coords=None):
    """Rule-based fibers for ``geometry`` (SPEC 2).

    The default space is the quadrature space of the solid's integrals: the paper's ``S_v`` vanishes at
    ``F = I`` only where ``e_f, e_s, e_n`` are exactly orthonormal (``I_ff = 1``, ``I_fs = 0``), which
    interpolated P1 fields are not between nodes. ``coords``: the Laplace potentials of ``geometry``, if solved.
    ``source = "file"``: e_f (and e_s) from ``cfg.path`` (``cfg.sheet_path``) on the rule-based basis
    (:func:`heartpatch.fiberfile.file_microstructure`).
    """
    ms = compute_fibers(geometry, angles=fiber_angles(cfg), space=fiber_space(cfg, quadrature_degree), coords=coords)
    if cfg.source == "file":
        ms = file_microstructure(ms, cfg.path, cfg.sheet_path)
    return ms


def rv_indicator(geometry, microstructure) -> fem.Function:
    """DG0 indicator of the RV free wall (1) versus LV free wall and septum (0), from the rule-based regions.

    The septum belongs to the LV (it is LV myocardium in the idealized BiV and carries the LV's material).
    """
    V0 = fem.functionspace(geometry.mesh, ("DG", 0))
    chi = fem.Function(V0, name="rv_indicator")
    chi.interpolate(microstructure.region)
    chi.x.array[:] = np.where(np.isclose(chi.x.array, REGION_RV), 1.0, 0.0)
    chi.x.scatter_forward()
    return chi


def passive_law(cfg: MaterialConfig, linear_field=1.0, ff_field=None):
    """The passive law of ``[material]`` with spatial multipliers.

    ``linear_field`` multiplies every b_ab and a (RV factor R, Klotz linear multiplier, infarct/patch
    stiffness); ``ff_field`` additionally multiplies b_ff (the infarct's ``(kappa + k_f)/kappa`` excess), SPEC 4.
    """
    if cfg.law == "nordsletten2021":
        law = constitutive.Nordsletten2021(
            b1=cfg.b1,
            b2=cfg.b2,
            b_ff=cfg.b_ff,
            b_ss=cfg.b_ss,
            b_nn=cfg.b_nn,
            b_fs=cfg.b_fs,
            b_fn=cfg.b_fn,
            b_sn=cfg.b_sn,
            a=cfg.a,
            K1=cfg.K1,
            K2=cfg.K2,
        )
        law = law.scaled(linear=linear_field, exponential=cfg.exponential_scale)
        if ff_field is not None:
            law = dataclasses.replace(law, b_ff=law.b_ff * ff_field)
        return law
    classes = {
        "guccione": constitutive.Guccione,
        "holzapfel_ogden": constitutive.HolzapfelOgden,
        "neo_hookean": constitutive.NeoHookean,
    }
    try:
        return classes[cfg.law](**cfg.parameters)
    except TypeError as exc:
        raise ConfigError(f"material.parameters for law '{cfg.law}': {exc}") from None


@dataclass
class HeartModel:
    """A ready-to-solve heart: geometry, fibers, fields, the solid problem and its solver.

    Attributes
    ----------
    alpha : dict of dolfinx Constants
        Active-stress magnitude per ventricle (kPa), set in time by the heartbeat (SPEC 6).
    fields : dict of dolfinx Functions
        Spatial fields used by the material (rv indicator, activation fraction, stiffness multipliers).
    """

    case: CaseConfig
    geometry: object
    microstructure: object
    tissue: object
    mechanics: CardiacMechanics
    solver: BorderedNewton
    alpha: dict
    fields: dict = field(default_factory=dict)
    active_fiber_stress: object = 0.0  # UFL: S_a : e_f (x) e_f (kPa), for output
    passive_scales: dict = field(default_factory=dict)
    """With ``klotz_multipliers=True``: the Klotz multipliers as Constants, ``{"LV": k_LV, "RV": k_RV,
    "exponential": k_e}`` (SPEC 8); ``k_LV``, ``k_RV`` are the solver multipliers ``"k_LV"``, ``"k_RV"``."""


def fibers_in_space(ms, space: str):
    """The microstructure's frames re-sampled in another space (e.g. P1 -> quadrature), orthonormalised there.

    Vectors are evaluated at the new space's points, then ``e_f`` normalised, ``e_s`` Gram-Schmidt
    orthogonalised against it and ``e_n = e_f x e_s``, so the frame is exactly orthonormal at those points.
    """
    if ms.space == space:
        return ms
    Vv, Vs = function_spaces(ms.mesh, space)

    def sample(f, V):
        g = fem.Function(V, name=f.name)
        g.interpolate(fem.Expression(f, V.element.interpolation_points))
        return g

    vec = {name: sample(getattr(ms, name), Vv) for name in ms.VECTORS}
    arr = {k: v.x.array.reshape(-1, 3) for k, v in vec.items()}

    def unit(a):
        return a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-300)

    ef = unit(arr["e_f"])
    es = unit(arr["e_s"] - np.sum(arr["e_s"] * ef, axis=1, keepdims=True) * ef)
    arr["e_f"][:], arr["e_s"][:], arr["e_n"][:] = ef, es, np.cross(ef, es)
    for k in ("e_c", "e_l", "e_t"):
        arr[k][:] = unit(arr[k])
    scal = {name: sample(getattr(ms, name), Vs) for name in ("alpha", "transmural", "apex_base", "ventricle")}
    return dataclasses.replace(ms, **vec, **scal, space=space)


def surface_patch_fibers_of(case: CaseConfig, heart, merged):
    """The fibres of ``merged`` = ``heart`` + a surface-patch layer (SPEC 2, 5), by ``case.patch.transfer``.

    "quadrature" (default): the reference heart's fibres (``heart``, exactly as :func:`build_microstructure`
    computes them for the case without the patch) copied cell by cell to the myocardial cells, the projected
    epicardial frame at the layer's own points (:func:`heartpatch.tissue.transfer.surface_patch_fibers`); a "P1"
    fiber space is transferred node by node, which is exact there. "nodal" (legacy): P1 fibres of ``heart``
    transferred node by node (:func:`heartpatch.tissue.surface_patch_microstructure`) and re-sampled in the
    fiber space (:func:`fibers_in_space`): between the nodes they differ from the reference heart's.
    """
    qdeg = case.numerics.quadrature_degree
    space = fiber_space(case.fibers, qdeg)
    if case.patch.transfer == "nodal" or space == "P1":
        ms_p1 = build_microstructure(heart, case.fibers.model_copy(update={"space": "P1"}), qdeg)
        return fibers_in_space(surface_patch_microstructure(merged, ms_p1), space)
    coords = laplace_coordinates(heart)
    reference = build_microstructure(heart, case.fibers, qdeg, coords=coords)
    return surface_patch_fibers(merged, reference, coords)


def build_anatomy(case: CaseConfig, comm=MPI.COMM_WORLD, cache_dir=None):
    """Geometry, fibers and tissue of a case: acute or thinned morphology, with or without a patch (SPEC 1-5).

    Returns ``(geometry, microstructure, tissue)``; ``tissue`` is None for a healthy heart.
    """
    qdeg = case.numerics.quadrature_degree
    geo = build_geometry(case.geometry, comm, cache_dir=cache_dir)
    infarct, patch = case.infarct, case.patch
    if infarct is not None and infarct.morphology == "thinned":
        geo = thin_infarct(geo, infarct, fraction=infarct.thinning)
    if patch is not None and patch.kind == "surface":
        centre = infarct.centre if infarct.centre is not None else default_infarct_centre(geo)
        merged = add_surface_patch(
            geo, centre=centre, thickness=patch.thickness, radius=patch.radius, layers=patch.layers
        )
        ms = surface_patch_fibers_of(case, geo, merged)
        geo = merged
    else:
        ms = build_microstructure(geo, case.fibers, qdeg)
    tissue = build_tissue(geo, ms, infarct, patch) if infarct is not None else None
    return geo, ms, tissue


def build_heart(
    case: CaseConfig,
    comm=MPI.COMM_WORLD,
    geometry=None,
    microstructure=None,
    tissue=None,
    dynamics: GeneralizedAlpha | None = None,
    active: bool = True,
    cache_dir=None,
    klotz_multipliers: bool = False,
) -> HeartModel:
    """Build the heart model of ``case``.

    Parameters
    ----------
    geometry, microstructure, tissue : optional
        Reuse already built anatomy (:func:`build_anatomy`); by default it is built from the case, including
        its ``[infarct]`` and ``[patch]`` sections.
    dynamics : GeneralizedAlpha, optional
        Inertia (None: quasi-static).
    active : bool
        Include the active stress S_a (off for passive inflation: it is zero there anyway).
    klotz_multipliers : bool
        The three Klotz multipliers as ``dolfinx.fem.Constant`` (:attr:`HeartModel.passive_scales`) for the
        calibration (SPEC 8): ``k_LV (1 - chi_RV) + k_RV chi_RV`` on every b_ab and a, ``k_e`` on b1 and b2, and
        ``k_LV``, ``k_RV`` registered as multipliers of the bordered Newton solver (the residual is linear in them:
        S_p is not scaled). The healthy paper's law only.
    """
    if geometry is None:
        geo, ms, tissue = build_anatomy(case, comm, cache_dir=cache_dir)
    else:
        geo = geometry
        ms = (
            microstructure
            if microstructure is not None
            else build_microstructure(geo, case.fibers, case.numerics.quadrature_degree)
        )
    mat = case.material
    mesh = geo.mesh
    fields = {}
    chi_rv = rv_indicator(geo, ms)
    fields["rv_indicator"] = chi_rv
    # RV multiplier R and the Klotz LV multiplier on every b_ab and a (SPEC 3, 8)
    linear = mat.linear_scale * (1.0 - chi_rv) + mat.rv_scale * chi_rv
    ff = None
    e_f, e_s, e_n = ms.e_f, ms.e_s, ms.e_n
    activation_fraction = 1.0
    if tissue is not None:
        linear = linear * tissue.scale_b
        ff = tissue.scale_b_ff / tissue.scale_b
        activation_fraction = tissue.activation
        e_f, e_s, e_n = tissue.e_f, tissue.e_s, tissue.e_n
        fields.update({k: getattr(tissue, k) for k in ("fibrosis", "activation", "scale_b", "scale_b_ff", "region")})
    scales = {}
    if klotz_multipliers:
        if mat.law != "nordsletten2021" or tissue is not None:
            raise ConfigError(
                f"the Klotz calibration fits the healthy heart with the paper's law: material.law must "
                f"be 'nordsletten2021' (got '{mat.law}') and no [infarct] (SPEC 8)"
            )
        scales = {
            c: fem.Constant(mesh, float(v))
            for c, v in (("LV", mat.linear_scale), ("RV", mat.rv_scale), ("exponential", mat.exponential_scale))
        }
        region = {"LV": 1.0 - chi_rv, "RV": chi_rv}
        unit = passive_law(mat.model_copy(update={"exponential_scale": 1.0}), 1.0)  # Table-2 values, unscaled

        def klotz_law(linear):
            return unit.scaled(linear=linear, exponential=scales["exponential"])

        law = klotz_law(scales["LV"] * region["LV"] + scales["RV"] * region["RV"])
    else:
        law = passive_law(mat, linear, ff)
    alpha = {"LV": fem.Constant(mesh, 0.0), "RV": fem.Constant(mesh, 0.0)}
    active_law = None
    if active:
        alpha_field = (alpha["LV"] * (1.0 - chi_rv) + alpha["RV"] * chi_rv) * activation_fraction
        active_law = constitutive.LengthDependentActiveStress(alpha=alpha_field)
    material = constitutive.Myocardium(passive=law, active=active_law)
    num: NumericsConfig = case.numerics
    volumetric = None
    if num.incompressibility == "mixed":  # S_p becomes the constraint of the hydrostatic pressure (SPEC 3)
        material, volumetric = constitutive.split_volumetric(material)

    def stress(F):
        return material.S(F, e_f, e_s, e_n)

    support = BoundaryConditions.from_config(case.boundary)  # [boundary]: clamped base and/or springs
    mech = CardiacMechanics(
        geo,
        stress,
        degree=num.degree,
        quadrature_degree=num.quadrature_degree,
        dynamics=dynamics,
        incompressibility=num.incompressibility,
        volumetric=volumetric,
        boundary=support,
        jit=num.jit,
    )
    options = NewtonOptions(
        rtol=num.rtol,
        atol=num.atol,
        max_iterations=num.max_iterations,
        reuse_jacobian=num.reuse_jacobian,
        linear_solver=num.linear_solver,
        acceleration=num.acceleration,
        newton=num.newton,
        refresh=num.refresh,
        factor_precision=num.factor_precision,
    )
    if active_law is not None:
        # the activations as possible multipliers (SPEC 8 activation inverse): S_a is linear in alpha
        S_a = active_law.S(mech.F, e_f)
        active_work = ufl.inner(mech.F * S_a, ufl.grad(mech.v)) * mech.dx
        for c in ("LV", "RV"):
            other = "RV" if c == "LV" else "LV"
            load = ufl.replace(active_work, {alpha[c]: ufl.as_ufl(1.0), alpha[other]: ufl.as_ufl(0.0)})
            mech.add_multiplier(f"alpha_{c}", alpha[c], load)
    for c in mech.cavities if klotz_multipliers else ():
        # dR/dk_c: the S_v + S_e of the region of ventricle c at unit multiplier (S_p is not scaled)
        part = klotz_law(region[c])
        S_c = part.S_v(mech.F, e_f, e_s, e_n) + part.S_e(mech.F)
        mech.add_multiplier(f"k_{c}", scales[c], ufl.inner(mech.F * S_c, ufl.grad(mech.v)) * mech.dx)
    solver = BorderedNewton(mech, options)
    S_a_ff = ufl.inner(S_a * e_f, e_f) if active_law is not None else ufl.as_ufl(0.0)
    return HeartModel(case, geo, ms, tissue, mech, solver, alpha, fields, S_a_ff, scales)


def circulation_parameters(case: CaseConfig) -> SysPulParameters:
    """The syspul parameters of ``[circulation]``: the defaults of SPEC 7 with the case's overrides."""
    return SysPulParameters.from_dict(case.circulation.parameters)


def build_circulation(case: CaseConfig, ventricles: str = "coupled") -> SysPulModel:
    """The syspul model of ``[circulation]`` (SPEC 7).

    ``ventricles="coupled"``: the 3D ventricles give its p_v, V_v; ``"elastance"``: the 0D-only heart with
    time-varying elastance ventricles (the calibration's target traces, ``heartpatch circulation``).
    """
    valve = ValveLaw(kind=case.circulation.valve, eps=case.circulation.valve_eps)
    return SysPulModel(params=circulation_parameters(case), valve=valve, ventricles=ventricles)


def build_activation(case: CaseConfig, params: SysPulParameters) -> ActivationTable:
    """alpha_LV(t), alpha_RV(t) of ``[activation]`` (SPEC 6): a calibrated table or the documented default twitch."""
    a = case.activation
    if a.table is not None:
        return ActivationTable.read_csv(a.table, T=params.T)
    return default_activation(a.alpha_max_lv, a.alpha_max_rv, params.t_ed, params.t_es, params.T)


def cell_average(expr, mesh, quadrature_degree: int, name: str) -> tuple[fem.Function, Callable[[], None]]:
    """A DG0 Function holding the cell averages of a UFL expression, and a function that updates it.

    Cell averages are the L2 projection onto DG0; they work for any expression, including ones built from
    quadrature-space fibers that cannot be interpolated into a nodal space.
    """
    V0 = fem.functionspace(mesh, ("DG", 0))
    out = fem.Function(V0, name=name)
    w = ufl.TestFunction(V0)
    dx = ufl.dx(domain=mesh, metadata={"quadrature_degree": quadrature_degree})
    numerator = fem.form(expr * w * dx)
    volume = fem.assemble_vector(fem.form(w * dx)).array.copy()

    def update() -> None:
        out.x.array[:] = 0.0
        b = fem.assemble_vector(numerator)
        n = volume.size
        out.x.array[:n] = b.array[:n] / volume[:n]
        out.x.scatter_forward()

    return out, update


def lambda_f_function(heart: HeartModel) -> tuple[fem.Function, Callable[[], None]]:
    """Cell-averaged fiber stretch lambda_f = sqrt(C : e_f (x) e_f) (SPEC 3) and its updater (patch fibers included)."""
    mech = heart.mechanics
    e_f = heart.tissue.e_f if heart.tissue is not None else heart.microstructure.e_f
    return cell_average(mech.fiber_stretch(e_f), heart.geometry.mesh, mech.quadrature_degree, "lambda_f")


def coupled_heartbeat(case: CaseConfig, heart: HeartModel) -> CoupledHeartbeat:
    """The coupled 3D-0D cycles of ``heart`` with the case's circulation, activation and time steps (SPEC 7)."""
    circ = build_circulation(case)
    h = case.heartbeat
    stepping = TimeStepping(h.dt_active, h.dt_passive, h.dt_min, land_events=h.valve_events == "land")
    hb = CoupledHeartbeat(
        heart.mechanics, heart.solver, heart.alpha, build_activation(case, circ.params), circ, stepping
    )
    hb.surrogate_activation = h.surrogate
    return hb
