"""The case file's schema: every section of a case, the case itself, and reading it (:func:`load_case`).

A *case* is one heart (geometry, fibers, material) with its loading; every section is a pydantic model that
forbids unknown keys (:class:`heartpatch.config.base.Section`). Units are those of the solver unless a key says
otherwise: mm, s, kPa; ``*_mmHg`` and ``*_mL`` keys are converted on use.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator, model_validator

from heartpatch.config.base import Section, read_toml, validate


class LandmarksConfig(Section):
    """``[geometry.landmarks]``: points of a user's mesh, in the mesh file's units (``geometry.units``).

    Each one given replaces the one heartpatch finds from the surface tags
    (:func:`heartpatch.geometry.landmarks_from_surfaces`): ``apex`` (the epicardial apex; the long axis then
    runs from the base centre to it, and the rule-based fibres' apex-to-base problem starts there),
    ``lv_free_wall`` (a point on the LV free-wall epicardium: the default infarct centre) and ``septum`` (a
    point in the septum: it sets the septal / free-wall direction, which an LV-only mesh has no RV to give).
    """

    apex: tuple[float, float, float] | None = None
    lv_free_wall: tuple[float, float, float] | None = None
    septum: tuple[float, float, float] | None = None

    def given(self) -> dict[str, list[float]]:
        """The landmarks that are set, as lists."""
        return {k: list(v) for k, v in self.model_dump().items() if v is not None}


class GeometryConfig(Section):
    """``[geometry]``: which heart (SPEC 1).

    ``kind = "biv"`` is the built-in idealized biventricular heart, ``"lv"`` the truncated LV ellipsoid,
    ``"file"`` a user's mesh (``path``: gmsh .msh v2/v4, XDMF, VTU/VTK or a directory written by
    ``heartpatch mesh``, with LV_ENDO/RV_ENDO/EPI/BASE tags; ``boundary_path``: the separate boundary XDMF of a
    domain + boundary pair, whose cell attribute holds the facet tags). ``units`` ("mm", "cm", "m") is the
    length unit of the file: its coordinates are scaled to mm once, on reading. ``[geometry.landmarks]``
    gives the apex, a point on the LV free wall and one on the septum (:class:`LandmarksConfig`) where the
    tags and shape do not determine them.
    ``parameters`` overrides geometry parameters by name (mm), e.g. ``{ rv_wall = 6.0 }`` (see
    :class:`heartpatch.geometry.BiVParameters` / ``LVParameters``; checked by :mod:`heartpatch.validation`).

    ``resolution = "graded"``: elements of ``infarct_size`` mm (default 2, the paper's 1.3-1.9 mm) within
    ``graded_radius`` mm of ``refine_centre`` (default: the default infarct border zone and surface patch plus
    5 mm), growing to ``remote_size`` (default: the "default" resolution's size) over ``grading_distance`` mm
    (:class:`heartpatch.geometry.Grading`). ``refine_centre`` defaults to the default infarct centre; a case
    whose ``[infarct]`` has a ``centre`` sets ``refine_centre`` to the same point (checked before a run). The
    mesh depends on ``[geometry]`` only, so a study's healthy, fibrotic and transmural variants share it. With
    ``kind = "file"`` the user's mesh is refined locally instead (edge bisection, :mod:`heartpatch.geometry.refine`):
    ``infarct_size`` within ``graded_radius`` of ``refine_centre`` (default: the mesh's infarct-centre landmark),
    the target growing by the same slope beyond; the file's own sizes are kept elsewhere, so ``remote_size`` and
    ``grading_distance`` do not apply.
    """

    kind: Literal["biv", "lv", "file"] = "biv"
    resolution: Literal["coarse", "default", "fine", "xfine", "graded"] = "default"
    path: Path | None = None
    boundary_path: Path | None = Field(
        None, description="kind = 'file': the boundary XDMF (facet tags as its cell attribute) of an XDMF pair"
    )
    units: Literal["mm", "cm", "m"] = Field("mm", description="kind = 'file': the length unit of the mesh file")
    landmarks: LandmarksConfig | None = None
    parameters: dict[str, float] = Field(default_factory=dict)
    markers: dict[str, int] | None = None
    infarct_size: float | None = Field(None, gt=0.0, description="mm, graded mesh: size over the infarct")
    remote_size: float | None = Field(None, gt=0.0, description="mm, graded mesh: size away from it")
    graded_radius: float | None = Field(None, gt=0.0, description="mm, graded mesh: radius of the refined ball")
    grading_distance: float | None = Field(None, gt=0.0, description="mm, graded mesh: from fine to remote size")
    refine_centre: tuple[float, float, float] | None = Field(
        None, description="mm, graded mesh: centre of the refined ball (default: the default infarct centre)"
    )

    @model_validator(mode="after")
    def _path_for_file(self):
        if self.kind == "file" and self.path is None:
            raise ValueError("geometry.kind = 'file' needs geometry.path (a .msh, .xdmf or .vtu mesh)")
        if self.kind == "file" and not Path(self.path).exists():
            raise ValueError(f"geometry.path: file not found: {self.path}")
        if self.kind != "file":
            given = [k for k in ("boundary_path", "landmarks") if getattr(self, k) is not None]
            given += ["units"] if "units" in self.model_fields_set and self.units != "mm" else []
            if given:
                raise ValueError(
                    f"geometry.{given[0]} applies to a mesh file (kind = 'file'); the built-in hearts are in mm "
                    f"with known landmarks: remove {', '.join(given)} or set kind = 'file'"
                )
        if self.boundary_path is not None:
            if Path(self.boundary_path).suffix.lower() != ".xdmf" or Path(self.path).suffix.lower() != ".xdmf":
                raise ValueError(
                    f"geometry.boundary_path = {self.boundary_path}: a boundary file goes with an XDMF pair (path "
                    "and boundary_path both .xdmf); a .msh, .vtu or .vtk mesh holds its facet tags itself"
                )
            if not Path(self.boundary_path).is_file():
                raise ValueError(f"geometry.boundary_path: file not found: {self.boundary_path}")
        return self

    @model_validator(mode="after")
    def _grading_keys(self):
        given = sorted(k for k, v in self.grading_options().items() if v is not None)
        if given and self.resolution != "graded":
            raise ValueError(
                f"geometry.{given[0]} applies to resolution = 'graded' only (this case has kind = '{self.kind}', "
                f"resolution = '{self.resolution}'); set resolution = 'graded' or remove " + ", ".join(given)
            )
        remote = [k for k in ("remote_size", "grading_distance") if k in given]
        if self.kind == "file" and remote:
            raise ValueError(
                f"geometry.{remote[0]}: a user's mesh is refined around the infarct and keeps its own sizes "
                "elsewhere (no remote size to grade to); remove " + ", ".join(remote)
            )
        if None not in (self.infarct_size, self.remote_size) and self.infarct_size > self.remote_size:
            raise ValueError(
                f"geometry.infarct_size = {self.infarct_size:g} mm must not exceed geometry.remote_size = "
                f"{self.remote_size:g} mm (the mesh is refined over the infarct, coarser elsewhere)"
            )
        return self

    def grading_options(self) -> dict[str, Any]:
        """The graded-mesh keys as given (None: the default), named as :class:`heartpatch.geometry.Grading`."""
        names = ("infarct_size", "remote_size", "graded_radius", "grading_distance", "refine_centre")
        return {name: getattr(self, name) for name in names}


class FiberConfig(Section):
    """``[fibers]``: rule-based helix angles in degrees, endocardium to epicardium (SPEC 2), or fibres from a file.

    ``source = "file"``: the fibre field of ``path`` (VTU/VTK or XDMF point or cell data, or a ``.npy`` per node or
    cell in the mesh file's order) and the sheet field of ``sheet_path`` (or of ``path``; default: the
    rule-based sheet), on the rule-based local basis e_c, e_l, e_t (:mod:`heartpatch.fiberfile`); the helix
    angles are then unused (the basis does not depend on them), the sheet angles only shape the default sheet.
    """

    source: Literal["rule", "file"] = "rule"
    path: Path | None = Field(None, description="source = 'file': the fibre field (.vtu, .vtk, .xdmf, .npy)")
    sheet_path: Path | None = Field(None, description="source = 'file': the sheet field, if not in path")

    lv_endo: float = Field(60.0, ge=-90, le=90)
    lv_epi: float = Field(-60.0, ge=-90, le=90)
    rv_endo: float = Field(90.0, ge=-90, le=90)
    rv_epi: float = Field(-25.0, ge=-90, le=90)
    sheet_endo: float = Field(0.0, ge=-90, le=90)
    sheet_epi: float = Field(0.0, ge=-90, le=90)
    space: str = Field(
        "quadrature",
        pattern=r"^(quadrature|P1|DG0|Q[1-9][0-9]?)$",
        description=(
            "'quadrature' (default): the quadrature points of numerics.quadrature_degree, where the fibers are "
            "exactly orthonormal - the paper's S_v is stress-free at F = I only if they are; P1, DG0 or Q<degree>"
        ),
    )

    @model_validator(mode="after")
    def _file_fields(self):
        given = [k for k in ("path", "sheet_path") if getattr(self, k) is not None]
        if self.source == "rule" and given:
            raise ValueError(f"fibers.{given[0]} applies to source = 'file' (set fibers.source = 'file' or remove it)")
        if self.source == "file" and self.path is None:
            raise ValueError("fibers.source = 'file' needs fibers.path (a .vtu, .vtk, .xdmf or .npy fibre field)")
        for key in given:
            if not Path(getattr(self, key)).is_file():
                raise ValueError(f"fibers.{key}: file not found: {getattr(self, key)}")
        return self


class MaterialConfig(Section):
    """``[material]``: the paper's law (SPEC 3, healthy LV values of Table 2) and the RV scaling.

    The coefficients are the healthy LV values; each ventricle has its own linear multiplier of every ``b_ab``
    and ``a``: ``linear_scale`` in the LV (and septum), ``rv_scale`` in the RV free wall (paper: R = 28.9, with
    the LV at 1). ``exponential_scale`` multiplies b1 and b2 in both. The three are the Klotz-calibration
    unknowns (SPEC 8).
    """

    law: Literal["nordsletten2021", "guccione", "holzapfel_ogden", "neo_hookean"] = "nordsletten2021"
    b1: float = Field(4.61, ge=0)
    b2: float = Field(0.533, ge=0)
    b_ff: float = Field(0.331, ge=0)
    b_ss: float = Field(0.181, ge=0)
    b_nn: float = Field(0.0827, ge=0)
    b_fs: float = Field(1.25, ge=0)
    b_fn: float = Field(0.711, ge=0)
    b_sn: float = Field(0.585, ge=0)
    a: float = Field(0.0841, ge=0)
    K1: float = Field(100.0, gt=0)
    K2: float = Field(100.0, ge=0)
    rv_scale: float = Field(28.9, gt=0)
    linear_scale: float = Field(1.0, gt=0)
    exponential_scale: float = Field(1.0, gt=0)
    parameters: dict[str, float] = Field(
        default_factory=dict, description="parameters of a verification law (guccione, holzapfel_ogden, neo_hookean)"
    )


class NumericsConfig(Section):
    """``[numerics]``: discretisation and Newton settings."""

    degree: Literal[1, 2] = 2
    quadrature_degree: int = Field(4, ge=1, le=12)
    rtol: float = Field(1e-7, gt=0, lt=1)
    atol: float = Field(1e-9, gt=0)
    max_iterations: int = Field(30, ge=1)
    reuse_jacobian: bool = True
    linear_solver: Literal["mumps", "superlu_dist"] = "mumps"
    #: "anderson" (default): Anderson-accelerated modified Newton (GMRES-like, preconditioned by the last LU: the same
    #: state with ~1/3 fewer iterations, heartbeat_paths.md); "none": plain modified Newton. Hashed as "none" (HASH_AS).
    acceleration: Literal["none", "anderson"] = "anderson"
    #: "penalty": pure displacement with the law's own volumetric stress (S_p); "mixed": Taylor-Hood P2-P1 u-p with
    #: the hydrostatic pressure the multiplier of the same volumetric law (no volumetric locking; degree 2 only)
    incompressibility: Literal["penalty", "mixed"] = "penalty"
    #: "modified": tangent kept across iterations and solves; "full": a fresh tangent every iteration (quadratic)
    newton: Literal["modified", "full"] = "modified"
    #: compile flags of the residual and tangent kernels: "fast" (default; -O3 for this CPU and the value-safe
    #: fast-math flags: the tangent in ~0.6x the time, the same converged state) or "default" (DOLFINx's -O2, the
    #: path before). Hashed as "default" (:data:`HASH_AS`).
    jit: Literal["fast", "default"] = "fast"
    #: with acceleration, when the tangent is refreshed: "renewal" (default; once a solve costs more than the average
    #: since the last refresh, a modelled refresh cost included; -7 % run time on the default heart) or "iterations"
    #: (after a solve of > 4 iterations, the rule before). Hashed as "iterations" (HASH_AS), as both converge alike.
    refresh: Literal["iterations", "renewal"] = "renewal"
    #: the tangent's LU factors in "single" (default; -35 % factorization time) or "double" (hashed as "double")
    factor_precision: Literal["double", "single"] = "single"

    @model_validator(mode="after")
    def _mixed_needs_p2(self):
        if self.incompressibility == "mixed" and self.degree != 2:
            raise ValueError("numerics.incompressibility = 'mixed' needs degree = 2 (Taylor-Hood P2-P1)")
        if self.newton == "full" and "acceleration" in self.model_fields_set and self.acceleration != "none":
            raise ValueError(
                "numerics.newton = 'full' takes a fresh tangent every iteration: set acceleration = 'none'"
            )
        if self.newton == "full":
            object.__setattr__(self, "acceleration", "none")  # the default acceleration does not apply to full Newton
        return self


class InflationConfig(Section):
    """``[inflation]``: quasi-static passive filling, by pressures (kPa or mmHg) or by cavity volumes (mL)."""

    lv_pressure_mmHg: float | None = Field(None, ge=0, le=200)
    rv_pressure_mmHg: float | None = Field(None, ge=0, le=200)
    lv_volume_mL: float | None = Field(None, gt=0)
    rv_volume_mL: float | None = Field(None, gt=0)
    steps: int = Field(10, ge=1, le=10000)


class CirculationConfig(Section):
    """``[circulation]``: the closed-loop 0D model (SPEC 7).

    ``parameters`` overrides :class:`heartpatch.circulation.SysPulParameters` by name (kg-mm-s units: kPa, mm^3,
    s), e.g. ``{ R_ar_sys = 1.2e-4 }``. ``valve`` is the valve law ("smooth": tanh blend of width
    ``valve_eps`` kPa, robust for Newton; "diode": piecewise).
    """

    parameters: dict[str, float] = Field(default_factory=dict)
    valve: Literal["smooth", "diode"] = "smooth"
    valve_eps: float = Field(1e-3, gt=0, le=1.0)


class ActivationConfig(Section):
    """``[activation]``: alpha_LV(t), alpha_RV(t) (SPEC 6).

    ``table``: a CSV (``t_s, alpha_LV_kPa, alpha_RV_kPa``) from the calibration; without it, the default
    (uncalibrated) twitch of the 0D ventricles' timing scaled to ``alpha_max_lv`` / ``alpha_max_rv`` kPa.
    """

    table: Path | None = None
    alpha_max_lv: float = Field(100.0, ge=0, le=1e4)
    alpha_max_rv: float = Field(60.0, ge=0, le=1e4)

    @field_validator("table")
    @classmethod
    def _table_exists(cls, v):
        if v is not None and not Path(v).is_file():
            raise ValueError(
                f"activation.table: file not found: {v} (a CSV with columns t_s, alpha_LV_kPa, alpha_RV_kPa)"
            )
        return v


class HeartbeatConfig(Section):
    """``[heartbeat]``: time integration and cycles of the coupled run (SPEC 3, 7)."""

    mode: Literal["quasistatic", "dynamic"] = "quasistatic"
    rho: float = Field(1.055e-6, gt=0, description="density, kg/mm^3")
    rho_inf: float = Field(
        0.0,
        ge=0,
        le=1,
        description="generalized-alpha spectral radius (0: the default since 2026-12-17; 0.8, the value before, "
        "rings through the valves on the coupled heart: benchmarks/results/dynamics_rho_inf_coarse.md)",
    )
    dt_active: float = Field(5e-3, gt=0, le=0.1, description="s, during contraction/relaxation")
    dt_passive: float = Field(2e-2, gt=0, le=0.2, description="s, during diastolic filling")
    dt_min: float = Field(2.5e-4, gt=0, description="s, smallest step of the automatic cut-back")
    valve_events: Literal["step", "land"] = Field(
        "step", description="'land': steps across valve events are shortened to dt_active / 8 (timestepping)"
    )
    lead_in: Literal["quasistatic", "none"] = Field(
        "quasistatic",
        description="dynamic runs not started from a checkpoint: first the same case quasi-static to its periodic "
        "state (PV prefit, corrected 0D; in <out>/lead_in), the dynamic beats then start from it with the wall at "
        "rest; 'none': from rest (the closed loop relaxes over tens of cycles without the prefit)",
    )
    max_cycles: int = Field(6, ge=1, le=100)
    min_cycles: int = Field(1, ge=1, le=100)
    periodicity_tol: float = Field(1e-3, gt=0, lt=1)
    prefit: bool = Field(
        True,
        description="quasi-static runs from rest: fit the 0D surrogate to quasi-static PV tests of the 3D heart and "
        "start the first beat from its periodic state",
    )
    accelerate: bool = Field(
        True,
        description="quasi-static runs: after each cycle that is not periodic, start the next from the fixed point "
        "of the defect-corrected 0D surrogate (quasi-Newton on the cycle map)",
    )
    surrogate: Literal["activation", "syspul"] = Field(
        "syspul",
        description="what activates the elastance ventricles of the 0D surrogate (prefit and between-beat "
        "correction): 'syspul', SPEC 7's y_v(t) (default); 'activation', the shape of the heart's own alpha(t) (a "
        "fibrotic heart from the healthy state reaches 1e-3 a beat sooner, benchmarks/results/periodic_start_coarse.md; "
        "not the default: the basic patch then stops 10x further from periodic in SV by the surrogate's prediction, "
        "periodic_start_coarse_predicted.md). Either converges to "
        "the periodic state: hashed as 'syspul'",
    )
    start_state: Path | None = Field(
        None,
        description="the 0D state the first beat starts from, the heart at rest inflated to its ventricular volumes, "
        "instead of the PV prefit and of a study's start_from: a checkpoint.npz of another run (any mesh, e.g. a "
        'coarser one of the same heart) or a JSON file {"x": [...]} holding the state alone',
    )
    output_times: list[float] = Field(
        default_factory=lambda: [0.0, 0.2, 0.3, 0.4, 0.6],
        description="fractions of the period T at which 3D fields of the last cycle are written",
    )

    @model_validator(mode="after")
    def _order(self):
        if not self.dt_min <= self.dt_active <= self.dt_passive:
            raise ValueError(
                f"heartbeat needs dt_min <= dt_active <= dt_passive (got {self.dt_min}, {self.dt_active}, "
                f"{self.dt_passive})"
            )
        if self.min_cycles > self.max_cycles:
            raise ValueError(f"heartbeat.min_cycles ({self.min_cycles}) exceeds max_cycles ({self.max_cycles})")
        if any(not 0 <= f < 1 for f in self.output_times):
            raise ValueError("heartbeat.output_times are fractions of the period, each in [0, 1)")
        if self.start_state is not None and not Path(self.start_state).is_file():
            raise ValueError(f"heartbeat.start_state: file not found: {self.start_state}")
        if self.start_state is not None and self.mode == "dynamic" and self.lead_in == "none":
            raise ValueError(
                "heartbeat.start_state moves the heart quasi-statically: a dynamic case needs lead_in = 'quasistatic' "
                "(its quasi-static lead-in starts from the state)"
            )
        return self


class InfarctSpec(Section):
    """``[infarct]``: the fibrotic region (SPEC 4). Lengths in mm.

    ``centre`` is a point on the LV free-wall epicardium (default: the mesh's mid-ventricular anterolateral
    free-wall landmark ``lv_free_wall_mid``). ``distance`` = "geodesic" measures d along the epicardium
    (the region is the wall under a geodesic disc), "euclidean" as the straight-line distance to the
    transmural segment through the centre.
    """

    centre: tuple[float, float, float] | None = None
    core_radius: float = Field(15.0, gt=0.0, le=100.0, description="mm, fully fibrotic core")
    border_radius: float = Field(30.0, gt=0.0, le=150.0, description="mm, outer radius of the border zone")
    kappa: float = Field(10.7, gt=0.0, le=1000.0, description="fibrotic scaling of every b_ab")
    k_f: float = Field(1.24, ge=0.0, le=1000.0, description="extra fibrotic scaling of b_ff")
    distance: Literal["geodesic", "euclidean"] = "geodesic"

    @model_validator(mode="after")
    def _border_outside_core(self):
        if self.border_radius <= self.core_radius:
            raise ValueError(
                f"infarct.border_radius = {self.border_radius} mm must exceed infarct.core_radius = "
                f"{self.core_radius} mm (the border zone lies between them)"
            )
        return self


class PatchSpec(Section):
    """``[patch]``: a tissue-engineered patch (SPEC 5).

    ``activation`` multiplies the healthy alpha(t) in patch tissue (0.1 = 10 %); ``stiffness`` multiplies the
    S_v coefficients b_ab of native myocardium. ``fibers`` (transmural patches only; default
    "circumferential") is "native", "circumferential" (e_c) or "longitudinal" (e_l); a surface patch follows
    the local epicardial fibre direction. ``fiber_angle`` (transmural patches only, degrees, instead of
    ``fibers``) is the helix angle of the patch fibres, from e_c towards e_l in the wall plane with the sign
    convention of SPEC 2 (e_f = cos(a) e_c + sin(a) e_l): 0 is "circumferential", 90 "longitudinal", so the
    alignments become points of one continuous axis (``heartpatch design``); giving both is an error. ``thickness`` (at the centre) and ``radius`` (along the epicardium)
    shape a surface patch's lens, ``layers`` its elements through the thickness. ``fiber_transfer`` (surface
    patches only) is how the merged mesh gets its fibres: "quadrature" (default) copies the reference heart's
    quadrature-point fibres cell by cell, so outside the layer patch and reference heart are the same material
    (:mod:`heartpatch.tissue.transfer`); "nodal" is the legacy path (P1 node values of the unpatched heart,
    re-sampled and renormalised at the quadrature points), kept for comparison.
    """

    kind: Literal["transmural", "surface"] = "transmural"
    activation: float = Field(0.1, ge=0.0, le=10.0, description="multiplier of the healthy alpha(t)")
    stiffness: float = Field(1.0, gt=0.0, le=100.0, description="multiplier of the native b_ab")
    fibers: Literal["native", "circumferential", "longitudinal"] | None = None
    fiber_angle: float | None = Field(
        None, ge=-90.0, le=90.0, description="deg, helix angle of the patch fibres from e_c towards e_l"
    )
    thickness: float = Field(2.0, gt=0.0, le=20.0, description="mm, surface patch thickness at its centre")
    radius: float = Field(30.0, gt=0.0, le=150.0, description="mm, surface patch radius along the epicardium")
    layers: int = Field(2, ge=1, le=8, description="element layers of a surface patch")
    fiber_transfer: Literal["quadrature", "nodal"] | None = Field(
        None, description='surface patch: fibres of the merged mesh, "quadrature" (default) or legacy "nodal"'
    )

    @model_validator(mode="after")
    def _fields_of_kind(self):
        given = self.model_fields_set
        for key in ("fibers", "fiber_angle"):
            if self.kind == "surface" and getattr(self, key) is not None:
                raise ValueError(
                    f"patch.{key} applies to transmural patches only; a surface patch follows the local "
                    f"epicardial fibre direction (remove patch.{key})"
                )
        if self.fibers is not None and self.fiber_angle is not None:
            raise ValueError(
                f"patch.fibers = '{self.fibers}' and patch.fiber_angle = {self.fiber_angle:g} both set the patch "
                "fibres: give one (fiber_angle 0 is 'circumferential', 90 'longitudinal')"
            )
        surface_only = {"thickness", "radius", "layers", "fiber_transfer"}
        if self.kind == "transmural" and given & surface_only:
            raise ValueError(
                f"patch.{sorted(given & surface_only)[0]} applies to surface patches only "
                "(a transmural patch fills the infarct region)"
            )
        return self

    @property
    def transfer(self) -> str:
        """How a surface patch's merged mesh gets its fibres: "quadrature" (default) or "nodal" (legacy)."""
        return self.fiber_transfer or "quadrature"

    @property
    def fiber_orientation(self) -> str:
        """ "native", "circumferential" or "longitudinal" (transmural; a ``fiber_angle`` of 0 or 90 deg is the
        same), "helix <a> deg" (another ``fiber_angle``), "epicardial" (surface)."""
        if self.kind == "surface":
            return "epicardial"
        if self.fiber_angle is not None:
            named = {0.0: "circumferential", 90.0: "longitudinal"}
            return named.get(float(self.fiber_angle), f"helix {self.fiber_angle:g} deg")
        return self.fibers or "circumferential"

    @property
    def fiber_helix_angle(self) -> float | None:
        """The helix angle [deg] the transmural patch fibres are turned to (0 circumferential, 90 longitudinal),
        None for native fibres or a surface patch."""
        if self.kind == "surface" or self.fiber_orientation == "native":
            return None
        if self.fiber_angle is not None:
            return float(self.fiber_angle)
        return 0.0 if self.fiber_orientation == "circumferential" else 90.0


class InfarctConfig(InfarctSpec):
    """``[infarct]``: the fibrotic region (SPEC 4) and its morphology.

    ``morphology = "thinned"`` is the chronically thinned wall: the fibrotic region thinned by
    ``thinning`` (fraction of the wall thickness, 0.378 in the paper) from the endocardium.
    """

    morphology: Literal["acute", "thinned"] = "acute"
    thinning: float = Field(0.378, gt=0.0, lt=0.9)


class SpringConfig(Section):
    """A Robin spring-dashpot on one surface, ``[boundary.epi_spring]`` or ``[boundary.base_spring]`` (SPEC 1).

    Traction ``-(k u_n + c du_n/dt) N`` on the surface (``direction = "normal"``, ``u_n = u . N`` with the
    reference outward normal ``N``) or ``-(k u + c du/dt)`` (``"all"``); :mod:`heartpatch.boundary`.
    """

    stiffness: float = Field(0.0, ge=0.0, le=1e6, description="kPa/mm, spring stiffness k")
    viscosity: float = Field(0.0, ge=0.0, le=1e6, description="kPa s/mm, dashpot viscosity c")
    direction: Literal["normal", "all"] = "normal"


class BoundaryConfig(Section):
    """``[boundary]``: how the heart is supported (SPEC 1; :mod:`heartpatch.boundary`).

    ``base = "clamped"`` (default, the paper's): the base fixed in all directions. ``"free"``: no Dirichlet
    condition; springs must then hold the heart (``base_spring`` and/or ``epi_spring`` with stiffness > 0).
    ``epi_spring`` on the epicardium is the pericardial constraint (normal direction), ``base_spring`` a
    spring on the base instead of clamping it (free base only: on a clamped base it would do nothing, and is
    refused). A spring with stiffness and viscosity 0 (the default) is absent.
    """

    base: Literal["clamped", "free"] = "clamped"
    epi_spring: SpringConfig = Field(default_factory=SpringConfig)
    base_spring: SpringConfig = Field(default_factory=SpringConfig)

    @model_validator(mode="after")
    def _supported(self):
        if self.base == "free" and not any(s.stiffness > 0 for s in self.springs().values()):
            raise ValueError(
                "boundary.base = 'free' leaves the heart unsupported (rigid-body motions make the system "
                "singular); give boundary.base_spring or boundary.epi_spring a stiffness > 0 (kPa/mm), or set "
                "boundary.base = 'clamped'"
            )
        if self.base == "clamped" and "BASE" in self.springs():
            raise ValueError(
                "boundary.base_spring acts on a free base only (a clamped base does not move, the spring would do "
                "nothing); set boundary.base = 'free' or remove boundary.base_spring"
            )
        return self

    def springs(self) -> dict[str, SpringConfig]:
        """The springs that act (stiffness or viscosity > 0), by surface tag (``{"EPI": ..., "BASE": ...}``)."""
        given = {"EPI": self.epi_spring, "BASE": self.base_spring}
        return {tag: s for tag, s in given.items() if s.stiffness > 0 or s.viscosity > 0}

    def is_default(self) -> bool:
        """The paper's clamped base and no spring or dashpot (the case hash then leaves ``[boundary]`` out)."""
        return self.base == "clamped" and not self.springs()


class CaseConfig(Section):
    """A whole case file."""

    name: str = "case"
    geometry: GeometryConfig = Field(default_factory=GeometryConfig)
    fibers: FiberConfig = Field(default_factory=FiberConfig)
    material: MaterialConfig = Field(default_factory=MaterialConfig)
    numerics: NumericsConfig = Field(default_factory=NumericsConfig)
    inflation: InflationConfig = Field(default_factory=InflationConfig)
    circulation: CirculationConfig = Field(default_factory=CirculationConfig)
    activation: ActivationConfig = Field(default_factory=ActivationConfig)
    heartbeat: HeartbeatConfig = Field(default_factory=HeartbeatConfig)
    boundary: BoundaryConfig = Field(default_factory=BoundaryConfig)
    infarct: InfarctConfig | None = None
    patch: PatchSpec | None = None

    @model_validator(mode="after")
    def _patch_needs_infarct(self):
        if self.patch is not None and self.infarct is None:
            raise ValueError(
                "patch: a patch needs an infarct (it replaces or covers the fibrotic region); add an [infarct] "
                "section or remove [patch]"
            )
        return self

    @model_validator(mode="after")
    def _free_lv_needs_tangential_support(self):
        b = self.boundary
        normal_only = all(s.direction == "normal" for s in b.springs().values() if s.stiffness > 0)
        if b.base == "free" and normal_only and self.geometry.kind == "lv":
            raise ValueError(
                "boundary: the LV ellipsoid is axisymmetric, so with boundary.base = 'free' normal springs leave "
                "the rotation about its long axis free (a singular system); give one spring direction = 'all' "
                "(e.g. boundary.base_spring) or set boundary.base = 'clamped'"
            )
        return self

    @field_validator("name")
    @classmethod
    def _name(cls, v: str) -> str:
        if not v or any(ch in v for ch in "/\\"):
            raise ValueError("name must be a non-empty string without path separators")
        return v


#: the case keys that name files: relative to the file that sets them (the case, a study, a base case)
PATH_KEYS = (
    ("geometry", "path"),
    ("geometry", "boundary_path"),
    ("activation", "table"),
    ("fibers", "path"),
    ("fibers", "sheet_path"),
    ("heartbeat", "start_state"),
)


def resolve_paths(data: dict, root: Path) -> dict:
    """``data`` (a case as a dict) with its relative :data:`PATH_KEYS` made absolute against ``root``, in place."""
    for section, key in PATH_KEYS:
        sec = data.get(section)
        if isinstance(sec, dict) and isinstance(sec.get(key), str) and not Path(sec[key]).is_absolute():
            sec[key] = str((Path(root) / sec[key]).resolve())
    return data


def load_case(path: str | Path) -> CaseConfig:
    """Read and validate a case TOML file (its relative file names, :data:`PATH_KEYS`, are relative to it)."""
    path = Path(path)
    return validate(CaseConfig, resolve_paths(read_toml(path), path.parent), source=str(path))


def with_overrides(cfg: CaseConfig, overrides: dict, source: str = "options") -> CaseConfig:
    """A copy of ``cfg`` with dotted-key overrides (``{"geometry.resolution": "coarse"}``), re-validated.

    Only the values the case set explicitly are carried over (plus the overrides), so section validators that
    look at which keys were given keep working; ``None`` values in ``overrides`` are ignored.
    """
    data = cfg.model_dump(mode="json", exclude_unset=True)
    for dotted, value in overrides.items():
        if value is None:
            continue
        *parents, key = dotted.split(".")
        node = data
        for name in parents:
            node = node.setdefault(name, {})
        node[key] = value
    return validate(CaseConfig, data, source=source)
