"""Solid mechanics of the heart wall: weak form, follower cavity pressures, cavity volumes.

The balance of momentum (SPEC 3), ``rho u_tt = Div(F S)``, in weak form on the reference configuration
(the given mesh, SPEC 1), with the base (valve plane) fixed and a follower pressure ``p_c`` on each
endocardium ``Gamma_c``:

.. math::

    R(u, p; v) = \\int_\\Omega F S : \\nabla v \\, dX
                 + \\sum_c p_c \\int_{\\Gamma_c} J F^{-T} N \\cdot v \\, dA = 0 .

The second term is ``-p_c dV_c/du``: the pressure is the work-conjugate of the cavity volume
(SPEC 7 "cavity volume"),

.. math::

    V_c(u) = -\\frac13 \\int_{\\Gamma_c} (x - x_{0,c}) \\cdot J F^{-T} N \\, dA ,\\qquad x = X + u,

where ``N`` is the outward normal of the wall (pointing into the cavity) and ``x_{0,c}`` is the centroid of the
endocardium's rim on the base. The open base is closed by the fan of triangles from ``x_{0,c}`` to the rim;
for those ``(x - x_0) . n = 0``, so the formula is the exact volume of the closed cavity, and because the rim
is fixed (Dirichlet base) and ``x_0`` moves rigidly with the mesh it does not depend on the mesh's position
or orientation. The pressures are either given (pressure control) or Lagrange multipliers enforcing
``V_c(u) = V_target`` (volume control, 3D-0D coupling); see :mod:`heartpatch.solver`.

The stress ``S`` comes from :mod:`heartpatch.constitutive` as a UFL expression of ``F``; ``S_v`` of the paper's law
is not the derivative of an energy, so the tangent is derived from the residual (non-symmetric).

Incompressibility (``incompressibility``): ``"penalty"`` (default) solves for ``u`` alone with the law's own
volumetric stress (``S_p`` of the paper's law, the penalty ``U(J)`` of the verification laws). ``"mixed"`` is the
Taylor-Hood P2-P1 u-p formulation (SPEC 3 with the hydrostatic pressure as an unknown): the unknown is
``w = (u, p)``, the stress ``S = S_dev - p J C^-1`` with ``S_dev`` the law without its volumetric part, and the
pressure is the Lagrange multiplier of the constraint of :class:`heartpatch.constitutive.VolumetricConstraint`,

.. math::

    \\int_\\Omega q \\, c(J, p) \\, dX = 0, \\qquad c = J - 1 \\ (\\kappa = \\infty) \\quad\\text{or}\\quad
    c = (U'(J) + p) / \\kappa ,

i.e. the same continuous problem as the penalty (``p = -U'(J)``), discretised without volumetric locking
(inf-sup stable). ``u`` stays a Function on the displacement space ``V`` for everything outside the solver
(heartbeat, metrics, checkpoints): :meth:`CardiacMechanics.pull` copies it into ``w`` before a solve and
:meth:`CardiacMechanics.push` copies ``w``'s displacement back after every update (the solver does both).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

import heartpatch  # noqa: F401  (orders MPI before dolfinx)
import heartpatch.jit  # noqa: F401  (FFCx cache: a long wait, no stale entries)
import dolfinx
import dolfinx.fem as fem
import ufl
from mpi4py import MPI

from heartpatch.errors import ConfigError, MissingTagError
from heartpatch.jit import kernel_options

#: Endocardial surface tag of each cavity.
CAVITY_TAGS = {"LV": "LV_ENDO", "RV": "RV_ENDO"}

StressFunction = Callable[[ufl.core.expr.Expr], ufl.core.expr.Expr]


def cavities_of(geometry) -> list[str]:
    """The cavities a geometry has: ``["LV", "RV"]`` for a BiV, ``["LV"]`` for an LV-only mesh."""
    return [name for name, tag in CAVITY_TAGS.items() if tag in geometry.markers]


def _facet_vertices(geometry, name: str) -> np.ndarray:
    """Local indices of the vertices on the facets tagged ``name``."""
    mesh = geometry.mesh
    tdim = mesh.topology.dim
    mesh.topology.create_connectivity(tdim - 1, 0)
    facets = geometry.facet_tags.find(geometry.markers[name])
    return np.unique(dolfinx.mesh.compute_incident_entities(mesh.topology, facets, tdim - 1, 0))


def rim_centroid(geometry, tag: str) -> np.ndarray:
    """Centroid of the rim where the surface ``tag`` meets the base (SPEC 7 cavity closure).

    The rim vertices are those shared by ``tag`` facets and ``BASE`` facets. Each vertex is counted once
    across MPI ranks (owned vertices only).
    """
    mesh = geometry.mesh
    for needed in (tag, "BASE"):
        if needed not in geometry.markers:
            raise MissingTagError(needed, geometry.markers)
    rim = np.intersect1d(_facet_vertices(geometry, tag), _facet_vertices(geometry, "BASE"))
    n_owned = mesh.topology.index_map(0).size_local
    rim = rim[rim < n_owned]
    mesh.topology.create_connectivity(0, mesh.topology.dim)
    v_to_node = dolfinx.mesh.entities_to_geometry(mesh, 0, rim.astype(np.int32)).reshape(-1)
    local = mesh.geometry.x[v_to_node].sum(axis=0) if rim.size else np.zeros(3)
    total = mesh.comm.allreduce(local, op=MPI.SUM)
    count = mesh.comm.allreduce(rim.size, op=MPI.SUM)
    if count == 0:
        raise MissingTagError(f"{tag}/BASE rim (no vertex is shared by the {tag} and BASE surfaces)", geometry.markers)
    return np.asarray(total) / count


@dataclass
class GeneralizedAlpha:
    """Generalized-alpha time integration of ``rho u_tt = Div(F S)`` (Chung & Hulbert 1993), SPEC 3 dynamics.

    With spectral radius at infinite frequency ``rho_inf``: ``alpha_m = (2 rho_inf - 1) / (rho_inf + 1)``,
    ``alpha_f = rho_inf / (rho_inf + 1)``, ``gamma = 1/2 - alpha_m + alpha_f``, ``beta = (1 - alpha_m + alpha_f)^2 / 4``.
    Newmark's update gives ``a_{n+1}`` and ``v_{n+1}`` from ``u_{n+1}``; the balance is taken at
    ``u_{n+1-alpha_f}`` for the stress and the pressure load and at ``a_{n+1-alpha_m}`` for the inertia.
    The cavity volumes (3D-0D constraint) are those of ``u_{n+1}``.

    Parameters
    ----------
    rho : float
        Density, kg/mm^3 (SPEC 3: 1.055e-6); ``rho * a`` is then in kPa/mm.
    rho_inf : float
        High-frequency spectral radius in [0, 1] (1: no numerical dissipation; 0, the default: the highest
        frequencies damped in one step, ``alpha_m = -1, alpha_f = 0``; on the coupled heart 0.8 rings through the
        valves and drifts off the periodic state, benchmarks/results/dynamics_rho_inf_coarse.md).
    """

    rho: float = 1.055e-6
    rho_inf: float = 0.0

    def __post_init__(self):
        r = self.rho_inf
        self.alpha_m = (2 * r - 1) / (r + 1)
        self.alpha_f = r / (r + 1)
        self.gamma = 0.5 - self.alpha_m + self.alpha_f
        self.beta = 0.25 * (1 - self.alpha_m + self.alpha_f) ** 2

    def setup(self, V, u, u_form=None):
        """Create the history fields on ``V`` and return the UFL displacement ``u_{n+1-alpha_f}``.

        ``u`` is the displacement Function on ``V`` (its values drive the Newmark update); ``u_form`` the
        displacement as it enters the forms (``u`` itself, or the displacement component of the mixed unknown
        ``w = (u, p)``, kept equal to ``u`` by :class:`CardiacMechanics`). The pressure of a mixed
        formulation has no history (it is the multiplier of the constraint at ``t_{n+1}``).
        """
        mesh = V.mesh
        self.u = u
        self._u_form = u if u_form is None else u_form
        self.u_n = fem.Function(V, name="u_n")
        self.v_n = fem.Function(V, name="velocity")
        self.a_n = fem.Function(V, name="acceleration")
        self.dt = fem.Constant(mesh, 1e-3)
        self.rho_c = fem.Constant(mesh, float(self.rho))
        return (1 - self.alpha_f) * self._u_form + self.alpha_f * self.u_n

    def _a_new(self, u, u_n, v_n, a_n, dt):
        b = self.beta
        return (u - u_n - dt * v_n) / (b * dt**2) - (1 - 2 * b) / (2 * b) * a_n

    def inertia(self, v, dx):
        """``rho a_{n+1-alpha_m} . v dx`` as a UFL form."""
        a_new = self._a_new(self._u_form, self.u_n, self.v_n, self.a_n, self.dt)
        a_mid = (1 - self.alpha_m) * a_new + self.alpha_m * self.a_n
        return self.rho_c * ufl.inner(a_mid, v) * dx

    @property
    def u_form(self):
        """The displacement ``u_{n+1}`` as it enters the forms (see :meth:`setup`)."""
        return self._u_form

    def set_dt(self, dt: float) -> None:
        self.dt.value = float(dt)

    def pressure_n(self, cavity: str, mesh) -> fem.Constant:
        """The cavity pressure of the previous step, p_n (a Constant updated by :meth:`advance`)."""
        if not hasattr(self, "_p_n"):
            self._p_n = {}
        if cavity not in self._p_n:
            self._p_n[cavity] = fem.Constant(mesh, 0.0)
        return self._p_n[cavity]

    def advance(self, pressures: dict[str, float] | None = None) -> None:
        """After a converged step: Newmark update of velocity and acceleration, then u_n <- u_{n+1}, p_n <- p_{n+1}."""
        for c, p in (pressures or {}).items():
            if c in getattr(self, "_p_n", {}):
                self._p_n[c].value = float(p)
        dt = float(self.dt.value)
        u, u_n, v_n, a_n = (f.x.array for f in (self.u, self.u_n, self.v_n, self.a_n))
        a_new = self._a_new(u, u_n, v_n, a_n, dt)
        v_new = v_n + dt * ((1 - self.gamma) * a_n + self.gamma * a_new)
        self.a_n.x.array[:] = a_new
        self.v_n.x.array[:] = v_new
        self.u_n.x.array[:] = u
        for f in (self.u_n, self.v_n, self.a_n):
            f.x.scatter_forward()

    def history(self) -> dict:
        return {
            "u_n": self.u_n.x.array.copy(),
            "v_n": self.v_n.x.array.copy(),
            "a_n": self.a_n.x.array.copy(),
            "p_n": {c: float(k.value) for c, k in getattr(self, "_p_n", {}).items()},
        }

    def restore(self, hist: dict) -> None:
        for name in ("u_n", "v_n", "a_n"):
            f = getattr(self, name)
            f.x.array[:] = hist[name]
            f.x.scatter_forward()
        for c, p in hist.get("p_n", {}).items():
            self._p_n[c].value = p


@dataclass
class CardiacMechanics:
    """The discretised solid problem: displacement space, residual, tangent, cavity volumes.

    Parameters
    ----------
    geometry : heartpatch.geometry.Geometry
        Mesh with facet tags; needs ``BASE`` and the endocardium of each cavity.
    stress : callable
        ``S = stress(F)``, the second Piola-Kirchhoff stress (kPa) as a UFL expression (SPEC 3).
    degree : int
        Lagrange degree of the displacement (2 = the paper's quadratic elements, 1 for fast/coarse runs).
    quadrature_degree : int
        Quadrature degree of every integral (explicit: the automatic estimate is huge for exponential laws).
    cavities : sequence of str, optional
        Which cavities carry a pressure (default: every cavity the geometry has).
    dynamics : GeneralizedAlpha, optional
        Inertia and time integration (``None``: quasi-static, rho = 0).
    incompressibility : str
        ``"penalty"`` (pure displacement, ``stress`` is the full law) or ``"mixed"`` (Taylor-Hood u-p, degree 2
        only: ``stress`` is the law without its volumetric part and ``volumetric`` its constraint).
    volumetric : heartpatch.constitutive.VolumetricConstraint, optional
        ``"mixed"`` only: the constraint ``c(J, p) = 0`` (default: exact incompressibility, J = 1).
    extra_residual : callable, optional
        ``extra_residual(u, v, dx)`` returns a UFL form added to the residual, e.g. the inertia term
        ``rho a(u) . v dx`` of a time integrator (SPEC 3 dynamics).
    boundary : heartpatch.boundary.BoundaryConditions, optional
        Robin springs and dashpots, and whether the base is clamped (``None``: the clamped base of SPEC 1).
    jit : str
        Compile flags of the residual and tangent kernels, "fast" or "default" (:func:`heartpatch.jit.kernel_options`).
    """

    geometry: object
    stress: StressFunction
    degree: int = 2
    quadrature_degree: int = 4
    cavities: Sequence[str] | None = None
    extra_residual: Callable | None = None
    dynamics: GeneralizedAlpha | None = None
    boundary: object | None = None
    incompressibility: str = "penalty"
    volumetric: object | None = None
    jit: str = "fast"
    # built in __post_init__
    V: fem.FunctionSpace = field(init=False)
    u: fem.Function = field(init=False)
    pressure: dict[str, fem.Constant] = field(init=False)

    def __post_init__(self):
        geo = self.geometry
        mesh = geo.mesh
        geo.require("BASE")
        if self.cavities is None:
            self.cavities = cavities_of(geo)
        self.cavities = list(self.cavities)
        for c in self.cavities:
            geo.require(CAVITY_TAGS[c])
        gdim = mesh.geometry.dim
        self.V = fem.functionspace(mesh, ("Lagrange", self.degree, (gdim,)))
        self.u = fem.Function(self.V, name="displacement")
        if self.incompressibility == "mixed":
            self._mixed_space()  # space, unknown = w = (u, p), test, v, q, du and the u <-> w dof map
        elif self.incompressibility == "penalty":
            self.space, self.unknown, self.p_hydro, self._u_form = self.V, self.u, None, self.u
            self.v = self.test = ufl.TestFunction(self.V)
            self.du = ufl.TrialFunction(self.V)
        else:
            raise ConfigError(f"incompressibility must be 'penalty' or 'mixed' (got {self.incompressibility!r})")
        md = {"quadrature_degree": self.quadrature_degree}
        self.dx = ufl.Measure("dx", domain=mesh, metadata=md)
        self.ds = ufl.Measure("ds", domain=mesh, subdomain_data=geo.facet_tags, metadata=md)
        self.pressure = {c: fem.Constant(mesh, 0.0) for c in self.cavities}
        self.x0 = {c: rim_centroid(geo, CAVITY_TAGS[c]) for c in self.cavities}

        u, v = self._u_form, self.v  # the displacement in the forms: u, or the u of w = (u, p)
        I = ufl.Identity(gdim)
        # the displacement at which the balance is evaluated: u_{n+1} (quasi-static) or u_{n+1-alpha_f}
        u_eval = u if self.dynamics is None else self.dynamics.setup(self.V, self.u, u)
        self.F = ufl.variable(I + ufl.grad(u_eval))
        self.J = ufl.det(self.F)
        self.S = self.stress(self.F)
        N = ufl.FacetNormal(mesh)
        cofN = self.J * ufl.inv(self.F).T * N  # J F^-T N at the evaluation point (pressure load)
        F_np1 = I + ufl.grad(u)
        self.F_np1 = I + ufl.grad(self.u)  # of the Function u, for quantities evaluated outside the solver
        if self.p_hydro is not None:  # mixed: S = S_dev - p J C^-1 (p at t_{n+1}, it has no history)
            self.S = self.S - self.p_hydro * self.J * ufl.inv(self.F.T * self.F)
        cofN_np1 = ufl.det(F_np1) * ufl.inv(F_np1).T * N  # at u_{n+1} (cavity volume)
        X = ufl.SpatialCoordinate(mesh)

        internal = ufl.inner(self.F * self.S, ufl.grad(v)) * self.dx
        if self.p_hydro is not None:  # the incompressibility constraint, at u_{n+1}
            internal = internal + self.q * self.volumetric.constraint(ufl.det(F_np1), self.p_hydro) * self.dx
        if self.dynamics is not None:
            internal = internal + self.dynamics.inertia(v, self.dx)
        if self.extra_residual is not None:
            internal = internal + self.extra_residual(u, v, self.dx)
        robin = None if self.boundary is None else self.boundary.residual(self)  # springs (heartpatch.boundary)
        if robin is not None:
            internal = internal + robin
        # G_c = -dV_c/du : the follower-pressure load vector per unit pressure
        self._G_forms = {}
        self.volume_ufl = {}  # V_c(u) as UFL (the solver differentiates it for the bordered tangent)
        self._volume_eval = self.volume_ufl if self.p_hydro is None else {}
        pressure_work = 0
        for c in self.cavities:
            dsc = self.ds(geo.markers[CAVITY_TAGS[c]])
            self._G_forms[c] = ufl.inner(cofN, v) * dsc
            x0 = fem.Constant(mesh, np.asarray(self.x0[c], dtype=dolfinx.default_scalar_type))
            self.volume_ufl[c] = -1.0 / 3.0 * ufl.inner(X + u - x0, cofN_np1) * dsc
            if self.p_hydro is not None:  # V_c of the Function u, for evaluation outside the solver
                cof_u = ufl.det(self.F_np1) * ufl.inv(self.F_np1).T * N
                self._volume_eval[c] = -1.0 / 3.0 * ufl.inner(X + self.u - x0, cof_u) * dsc
            pressure_work = pressure_work + self._pressure_eval(c) * self._G_forms[c]
        self.residual_form = internal + pressure_work
        self.jacobian_form = ufl.derivative(self.residual_form, self.unknown, self.du)

        # scalar unknowns that may be Lagrange multipliers of a volume constraint, with dR/dm (linear in v)
        self.multiplier = dict(self.pressure)
        w = 1.0 if self.dynamics is None else 1.0 - self.dynamics.alpha_f  # d p_eval / d p_{n+1}
        self.multiplier_load = {c: fem.form(w * f) for c, f in self._G_forms.items()}
        kernels = kernel_options(self.jit)
        self.R = fem.form(self.residual_form, jit_options=kernels)
        self.K = fem.form(self.jacobian_form, jit_options=kernels)
        self.G = {c: fem.form(f) for c, f in self._G_forms.items()}
        self.volume_forms = {c: fem.form(f) for c, f in self._volume_eval.items()}
        self.bcs = [self._fixed_base()] if self.boundary is None or self.boundary.clamped_base else []

    def _mixed_space(self) -> None:
        """Taylor-Hood P2-P1: the unknown ``w = (u, p)`` on a mixed element, its test and trial functions."""
        import basix.ufl

        if self.degree != 2:
            raise ConfigError(
                f"incompressibility = 'mixed' needs degree = 2 (Taylor-Hood P2-P1; P1-P0 is not inf-sup stable), "
                f"got degree = {self.degree}"
            )
        if self.volumetric is None:
            from heartpatch.constitutive import VolumetricConstraint

            self.volumetric = VolumetricConstraint()
        mesh = self.geometry.mesh
        cell = mesh.basix_cell()
        u_el = basix.ufl.element("Lagrange", cell, 2, shape=(mesh.geometry.dim,))
        p_el = basix.ufl.element("Lagrange", cell, 1)
        self.space = fem.functionspace(mesh, basix.ufl.mixed_element([u_el, p_el]))
        self.unknown = fem.Function(self.space, name="displacement_pressure")
        self._u_form, self.p_hydro = ufl.split(self.unknown)
        self.test = ufl.TestFunction(self.space)
        self.v, self.q = ufl.split(self.test)
        self.du = ufl.TrialFunction(self.space)
        # dof of w for every dof of u: V -> collapsed sub-space (same cells, same local dofs) -> w
        V_sub, maps = self.space.sub(0).collapse()
        to_w = np.asarray(maps, dtype=np.int64).reshape(-1)
        bs = self.V.dofmap.index_map_bs
        n_blocks = self.V.dofmap.index_map.size_local + self.V.dofmap.index_map.num_ghosts
        block = np.full(n_blocks, -1, dtype=np.int64)
        block[self.V.dofmap.list.ravel()] = V_sub.dofmap.list.ravel()
        if V_sub.dofmap.index_map_bs != bs or np.any(block < 0) or to_w.size != n_blocks * bs:
            raise RuntimeError("the displacement dofs of the mixed space do not match V")  # pragma: no cover
        self._u_dofs = to_w[(bs * block[:, None] + np.arange(bs)).ravel()]

    @property
    def u_form(self):
        """The displacement as it enters the forms: ``u`` itself ("penalty"), or the displacement part of the mixed
        unknown ``w = (u, p)`` (kept equal to ``u`` by :meth:`pull` / :meth:`push`)."""
        return self._u_form

    def pull(self) -> None:
        """``w <- u``: the displacement of the mixed unknown from the Function ``u`` (no-op for "penalty")."""
        if self.p_hydro is not None:
            self.unknown.x.array[self._u_dofs] = self.u.x.array
            self.unknown.x.scatter_forward()

    def push(self) -> None:
        """``u <- w``: the Function ``u`` from the mixed unknown (no-op for "penalty")."""
        if self.p_hydro is not None:
            self.u.x.array[:] = self.unknown.x.array[self._u_dofs]

    def hydrostatic_pressure(self) -> fem.Function | None:
        """The mixed formulation's pressure p (kPa) as a P1 Function (a copy), None for "penalty"."""
        if self.p_hydro is None:
            return None
        return self.unknown.sub(1).collapse()

    def _pressure_eval(self, c: str):
        """The pressure the balance sees: p_{n+1}, or p_{n+1-alpha_f} with generalized-alpha (loads and stresses
        at the same intermediate time, so the rho -> 0 limit is the quasi-static solution)."""
        if self.dynamics is None:
            return self.pressure[c]
        af = self.dynamics.alpha_f
        return (1.0 - af) * self.pressure[c] + af * self.dynamics.pressure_n(c, self.geometry.mesh)

    def add_multiplier(self, name: str, constant: fem.Constant, load: ufl.Form) -> None:
        """Register a scalar of the residual that can act as a Lagrange multiplier.

        ``load`` must be ``dR/d constant`` as a linear form in the test function (the residual must be linear
        in the constant, as it is in a pressure or in an activation alpha).
        """
        self.multiplier[name] = constant
        self.multiplier_load[name] = fem.form(load)

    # --- boundary conditions -------------------------------------------------------------------------------
    def _fixed_base(self) -> fem.DirichletBC:
        """Base (valve plane) fixed in all directions (SPEC 1)."""
        geo = self.geometry
        facets = geo.facet_tags.find(geo.markers["BASE"])
        if self.p_hydro is not None:  # on the displacement sub-space of w = (u, p)
            sub = self.space.sub(0)
            dofs = fem.locate_dofs_topological((sub, self.V), geo.mesh.topology.dim - 1, facets)
            return fem.dirichletbc(fem.Function(self.V), dofs, sub)
        dofs = fem.locate_dofs_topological(self.V, geo.mesh.topology.dim - 1, facets)
        zero = np.zeros(geo.mesh.geometry.dim, dtype=dolfinx.default_scalar_type)
        return fem.dirichletbc(zero, dofs, self.V)

    # --- quantities ------------------------------------------------------------------------------------------
    def cavity_volume(self, cavity: str) -> float:
        """Current volume of ``cavity`` in mm^3 (SPEC 7), identical on every rank."""
        comm = self.geometry.mesh.comm
        return comm.allreduce(fem.assemble_scalar(self.volume_forms[cavity]), op=MPI.SUM)

    def cavity_volumes(self) -> dict[str, float]:
        """Volumes of all pressurised cavities (mm^3)."""
        return {c: self.cavity_volume(c) for c in self.cavities}

    def set_pressures(self, pressures: dict[str, float]) -> None:
        """Set cavity pressures (kPa)."""
        for c, p in pressures.items():
            self.pressure[c].value = float(p)

    def pressures(self) -> dict[str, float]:
        """Current cavity pressures (kPa)."""
        return {c: float(self.pressure[c].value) for c in self.cavities}

    def fiber_stretch(self, e_f) -> ufl.core.expr.Expr:
        """``lambda_f = sqrt(C : e_f (x) e_f)`` (SPEC 3) as a UFL expression."""
        C = self.F_np1.T * self.F_np1
        return ufl.sqrt(ufl.inner(C * e_f, e_f))

    def min_jacobian(self) -> float:
        """Smallest ``J = det F`` over the quadrature points of a degree-2 rule (inversion check)."""
        mesh = self.geometry.mesh
        if not hasattr(self, "_detF_expr"):
            import basix

            pts, _ = basix.make_quadrature(basix.CellType.tetrahedron, 2)
            self._detF_expr = fem.Expression(ufl.det(self.F_np1), pts)
            self._local_cells = np.arange(mesh.topology.index_map(3).size_local, dtype=np.int32)
        vals = self._detF_expr.eval(mesh, self._local_cells)
        local = float(np.min(vals)) if vals.size else np.inf
        return mesh.comm.allreduce(local, op=MPI.MIN)
