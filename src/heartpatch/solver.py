"""Newton solver for the solid with cavity pressures as Lagrange multipliers (bordered system).

Unknowns: the displacement ``u`` and the pressures ``p_c`` of the *volume-controlled* cavities (the other cavities have
a given pressure). With the residual of :mod:`heartpatch.mechanics` ``R(u, p) = R_int(u) + sum_c p_c G_c(u)`` and the
volume constraint ``g_c(u, p) = V_c(u) - W_c(p) = 0``, where ``W_c`` is a fixed target volume (volume control) or the 0D
model's ventricular volume as a function of the pressures (3D-0D coupling, SPEC 7), Newton's linear system is bordered:

.. math::

    \\begin{bmatrix} K & G \\\\ D^T & -W' \\end{bmatrix}
    \\begin{bmatrix} \\delta u \\\\ \\delta p \\end{bmatrix} = -\\begin{bmatrix} R \\\\ g \\end{bmatrix},
    \\qquad D_c = \\partial V_c / \\partial u .

It is solved by the Schur complement on the few multipliers, reusing the solid's factorization of ``K``:
``y = K^{-1} R``, ``X = K^{-1} G`` (one back-solve per cavity), ``(D^T X + W') \\delta p = g - D^T y``,
``\\delta u = -(y + X \\delta p)``.

Where the time goes: assembling ``K`` costs ~30x a residual and factorizing it ~100x, a back-solve ~3x
(measured, P2). So by default ``K`` and its factorization are kept across Newton iterations *and* solves
(modified Newton) and refreshed only when the contraction of the residual gets poor, when the residual grows,
or after ``max_reuse`` solves; the bordered Schur step is always exact in the constraint. As the factors serve a
stale ``K`` anyway, they may be single-precision ones (``factor_precision``: half the memory and factorization time).

``newton="full"`` is Newton's method proper: a fresh tangent (assembly, factorization, ``K^-1 G``) at every
iteration, quadratic near the solution at one factorization per iteration; the mode for stiff problems where the
stale tangent of modified Newton contracts poorly (the volumetric penalty).

Mixed u-p (``incompressibility = "mixed"``): the solver works on the unknown ``w = (u, p)`` unchanged (the pressure
rows are part of ``K``, the Schur complement is on the cavity multipliers only); MUMPS factorizes the saddle-point
``K`` (zero pressure block for J = 1) with its default threshold pivoting.

``line_search="energy"`` (with ``newton="full"``) accepts a step by the energy's slope along it, not the residual
norm: for the pure-displacement penalty (Land et al. 2015 ellipsoid, kappa = 1000 C) the Newton step raises |R|
~50-500x although it leads to the solution, and residual backtracking stalls on short fractions of it (problem 2:
0.031 kPa increments against 0.25 kPa, 238 factorizations; benchmarks/results/land_ellipsoid.md). Off by default.

``acceleration="anderson"`` keeps that iteration and its cost (one residual and one back-solve per iteration)
but combines each step with the last few (Anderson acceleration, type II): on a linear problem this is GMRES
preconditioned by the last factorization, on the nonlinear one a multisecant quasi-Newton update of the stale
tangent. The secant pairs stay valid while the factorization does, so they are carried from one load or time
step to the next; the factorization is then refreshed only when a solve needed more than
``refresh_iterations`` iterations or an iteration stalls. The converged state is the same (the residual and the
tolerances do not change); calibrated coarse heart, prefit + one beat: see benchmarks/results/heartbeat_paths.md.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

import heartpatch  # noqa: F401
import dolfinx.fem as fem
import dolfinx.fem.petsc as fem_petsc
from petsc4py import PETSc

from heartpatch.errors import ConvergenceError, SolverError

#: ``target(p) -> (W, dW/dp)``: target cavity volumes (mm^3) as a function of the multiplier pressures (kPa).
VolumeTarget = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


#: precisions of the tangent's factorization (:class:`NewtonOptions` ``factor_precision``)
FACTOR_PRECISIONS = ("double", "single")


@dataclass
class NewtonOptions:
    """Settings of the bordered Newton solver.

    Attributes
    ----------
    rtol, atol : float
        Converged when ``||R|| <= max(atol, rtol * ||R_0||)`` (``R_0``: residual at the start of the solve, or
        ``residual_scale`` or the norm of a 1 kPa endocardial load if larger) and every volume constraint holds.
    vtol : float
        Relative tolerance of the volume constraints ``|V_c - W_c| <= vtol * max(W_c, 1 mm^3)``.
    max_iterations : int
        Newton iterations per solve before :class:`ConvergenceError`.
    reuse_jacobian, refresh_ratio, max_reuse : bool, float, int
        Modified Newton: keep ``K`` and its factorization across iterations and solves, refreshed when
        ``||R_{k+1}|| / ||R_k||`` exceeds ``refresh_ratio`` and at least every ``max_reuse`` solves.
    linear_solver : str
        PETSc direct solver package for ``K`` ("mumps" or "superlu_dist").
    acceleration : str
        "none": modified Newton, ``z_{k+1} = z_k + M^{-1}(-F(z_k))`` with ``M`` the bordered tangent of the last
        factorization. "anderson": Anderson acceleration of that iteration (type II, depth
        ``anderson_depth``): the step combines the last steps so that the linearised preconditioned residual is
        least squares, i.e. GMRES preconditioned by the last LU factorization for a linear problem (Walker &
        Ni 2011), built from the residuals Newton evaluates anyway (no extra residual or back-solve per
        iteration). The tangent is then refreshed only when a solve needs ``refresh_iterations`` iterations or an
        accelerated step fails to decrease the residual.
    anderson_depth : int
        Number of earlier steps the Anderson step combines.
    refresh_iterations : int
        With acceleration: a solve that needed more iterations than this refreshes ``K`` for the next one
        (a refresh costs ~20 accelerated iterations: it is not worth taking inside a solve that converges).
    refresh : str
        With acceleration, when a solve's iterations make the next solve refresh ``K``. "iterations" (default):
        more than ``refresh_iterations``. "renewal": more than the average cost per solve since the last refresh,
        that refresh counted as ``refresh_cost`` iterations (the optimal replacement rule when each solve with an
        ageing tangent costs more than the last: a refresh pays once the current cost exceeds the average).
    refresh_cost : float
        ``refresh = "renewal"``: the cost of a refresh (assembly + factorization) in iterations (residual +
        back-solve); 0 (default): ``30 sqrt(N / 43 200)`` for N unknowns, at least 4, the ratio measured on the
        coarse (~16, 12k unknowns) and default (~30, 43k) P2 hearts. A model, not this run's timings, so that
        the refreshes (and with them the converged states, to the Newton tolerance) are the same on every rank,
        in every run and after a resume; :meth:`BorderedNewton.measured_refresh_cost` gives the timed ratio.
    stall_ratio : float
        With acceleration: refresh ``K`` inside a solve when ``||R_{k+1}|| / ||R_k||`` exceeds this (or a step
        is rejected, or half of ``max_iterations`` is used).
    blr_tolerance : float
        MUMPS only: > 0 factorizes ``K`` block low-rank with this dropping tolerance (CNTL(7)); an approximate
        factorization, i.e. a preconditioner for the accelerated path (default heart: 1e-5 gives a relative
        solve error of ~3e-3 at 2/3 of the factorization and 1/2 of the back-solve time of the exact LU).
    factor_precision : str
        "double" (default) or "single": ``K`` factorized in single precision (:func:`factor_precision`), a
        preconditioner of the double-precision ``K`` that modified Newton (a stale ``K`` already) absorbs: the same
        residual, tolerances and converged state, half the factors' memory (benchmarks/results/factorization_*.md).
    anderson_keep : bool
        Keep the Anderson history across solves while the tangent is kept (the secant pairs are pairs of
        iterates of one solve; they carry the tangent's change to the next load step).
    newton : str
        "modified" (default): the tangent is kept across iterations and solves (``reuse_jacobian`` and the
        refresh rules above). "full": a fresh tangent at every iteration (quadratic convergence; no
        acceleration).
    line_search : str
        Acceptance of a step along a fresh tangent. "residual" (default): backtracking by halving (down to 1/16)
        until the merit ``|R|^2`` (+ the weighted volume mismatch) decreases. "energy": for pressure-driven
        solves (no volume-controlled cavity) along a descent direction of the energy (otherwise "residual"),
        the step ``s`` where the energy's slope along the Newton direction, ``phi'(s) = R(u + s du) . du``, has
        dropped to ``search_tolerance |phi'(0)|``, found by regula falsi on its sign change (at most 8 trials;
        the full step is taken while ``phi'(1) < 0``): the residual may grow while the energy falls (module
        docstring).
    search_tolerance : float
        ``line_search = "energy"``: accept when ``|phi'(s)| <= search_tolerance |phi'(0)|`` (0.8: Crisfield's value).
    """

    rtol: float = 1e-7
    atol: float = 1e-9
    vtol: float = 1e-8
    max_iterations: int = 30
    reuse_jacobian: bool = True
    refresh_ratio: float = 0.3
    max_reuse: int = 50
    linear_solver: str = "mumps"
    residual_scale: float = 0.0
    acceleration: str = "none"
    anderson_depth: int = 5
    refresh_iterations: int = 4
    stall_ratio: float = 0.7
    refresh: str = "iterations"
    refresh_cost: float = 0.0
    anderson_keep: bool = True
    blr_tolerance: float = 0.0
    factor_precision: str = "double"
    newton: str = "modified"
    line_search: str = "residual"
    search_tolerance: float = 0.8

    def __post_init__(self):
        for name, allowed in (
            ("acceleration", ("none", "anderson")),
            ("newton", ("modified", "full")),
            ("refresh", ("iterations", "renewal")),
            ("factor_precision", FACTOR_PRECISIONS),
            ("line_search", ("residual", "energy")),
        ):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed} (got {getattr(self, name)!r})")
        if self.newton == "full" and self.acceleration != "none":
            raise ValueError("newton = 'full' takes a fresh tangent at every iteration: acceleration must be 'none'")


@contextmanager
def factor_precision(pc: PETSc.PC, precision: str):
    """Factorize ``pc`` (LU or Cholesky, its solver type set) in ``precision``, "double" or "single", in this context.

    PETSc reads a direct solver's precision (MUMPS' smumps, SuperLU_DIST's single) only from its options database,
    ``-pc_precision`` under the factor matrix's prefix, when it factorizes: the option lives for the context alone."""
    if precision == "double":  # PETSc's default: the path before, untouched
        yield
        return
    pc.setFactorSetUpSolverType()  # the factor matrix exists, with its prefix
    opts = PETSc.Options()
    key = f"{pc.getFactorMatrix().getOptionsPrefix() or ''}pc_precision"
    before = opts.getString(key) if opts.hasName(key) else None
    opts[key] = precision
    try:
        yield
    finally:
        if before is None:
            opts.delValue(key)
        else:
            opts[key] = before


@dataclass
class SolverStats:
    """Counters and wall-clock seconds spent in each part of the solve."""

    solves: int = 0
    iterations: int = 0
    residual_assemblies: int = 0
    jacobian_assemblies: int = 0
    back_solves: int = 0
    factorizations: int = 0
    accelerated_steps: int = 0
    rejected_steps: int = 0
    t_residual: float = 0.0
    t_jacobian: float = 0.0
    t_factor: float = 0.0
    t_solve: float = 0.0
    t_factor_solve: float = 0.0
    t_total: float = 0.0
    iterations_per_solve: list[int] = field(default_factory=list)

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["iterations_per_solve"] = list(self.iterations_per_solve)
        return d


class BorderedNewton:
    """Newton's method for ``R(u, p) = 0, V(u) = W(p)`` on a :class:`~heartpatch.mechanics.CardiacMechanics`."""

    def __init__(self, mechanics, options: NewtonOptions | None = None):
        self.mech = mechanics
        self.options = options or NewtonOptions()
        comm = mechanics.geometry.mesh.comm
        V = mechanics.space  # the unknown's space: V, or the mixed space of w = (u, p)
        self.A = fem_petsc.create_matrix(mechanics.K)
        self.b = fem_petsc.create_vector(V)
        self.y = fem_petsc.create_vector(V)
        self.du = fem_petsc.create_vector(V)
        self._G: dict = {}  # dR/dm per multiplier, created on first use
        self._X: dict = {}  # K^-1 dR/dm
        self._D = {c: fem_petsc.create_vector(V) for c in mechanics.cavities}
        import ufl

        self._D_forms = {
            c: fem.form(ufl.derivative(mechanics.volume_ufl[c], mechanics.unknown, mechanics.test))
            for c in mechanics.cavities
        }
        self.ksp = PETSc.KSP().create(comm)
        self.ksp.setOptionsPrefix("heartpatch_solid_")
        self.ksp.setOperators(self.A)
        self.ksp.setType("preonly")
        pc = self.ksp.getPC()
        pc.setType("lu")
        pc.setFactorSolverType(self.options.linear_solver)
        self.ksp.setFromOptions()
        self._factor_configured = False
        self._have_jacobian = False
        self._solves_since_refresh = 0
        self._scale: float | None = None
        self._X_for: tuple = ()
        self._multipliers: tuple = ()
        self._anderson_history: list = []
        self._renewal = [0, 0]  # solves and their iterations since the last refresh
        self._anderson_for: tuple = ()
        self.trace: list | None = None  # set to [] to record (iteration, fresh, step, |R|, |R_new|, |g|)
        self.stats = SolverStats()

    # ------------------------------------------------------------------------------------------------------
    def invalidate_jacobian(self) -> None:
        """Force a fresh tangent at the next iteration (e.g. after a change of time step or material)."""
        self._have_jacobian = False
        self._X_for = ()

    def _assemble_vector(self, vec: PETSc.Vec, form) -> None:
        with vec.localForm() as loc:
            loc.set(0.0)
        fem_petsc.assemble_vector(vec, form)
        vec.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        fem_petsc.set_bc(vec, self.mech.bcs)

    def _residual(self, controlled: list[str], target: VolumeTarget | None, p: np.ndarray):
        t0 = time.perf_counter()
        self.mech.push()  # the Function u from the unknown (mixed; the volumes are evaluated on u)
        self._assemble_vector(self.b, self.mech.R)
        for c in controlled:
            self._assemble_vector(self._D[c], self._D_forms[c])
        if controlled:
            V = np.array([self.mech.cavity_volume(c) for c in controlled])
            W, dW = target(p)
            g = V - np.asarray(W, dtype=float)
        else:
            g, W, dW = np.zeros(0), np.zeros(0), np.zeros((0, 0))
        self.stats.residual_assemblies += 1
        self.stats.t_residual += time.perf_counter() - t0
        rnorm = self.b.norm()
        return rnorm, g, np.asarray(W, dtype=float), np.atleast_2d(np.asarray(dW, dtype=float))

    def _jacobian(self) -> None:
        t0 = time.perf_counter()
        self.A.zeroEntries()
        fem_petsc.assemble_matrix(self.A, self.mech.K, bcs=self.mech.bcs)
        self.A.assemble()
        if not self._factor_configured:
            self._configure_factor()
        t1 = time.perf_counter()
        self.stats.t_jacobian += t1 - t0
        with factor_precision(self.ksp.getPC(), self.options.factor_precision):
            self.ksp.getPC().setUp()  # the numeric factorization (symbolic once, the pattern is fixed)
        dt = time.perf_counter() - t1
        self.stats.t_factor += dt
        self.stats.t_factor_solve += dt
        self.stats.factorizations += 1
        self._have_jacobian = True
        self._X_for = ()  # K^-1 G must be recomputed with the new factorization
        self._solves_since_refresh = 0
        self._renewal = [0, 0]
        self.stats.jacobian_assemblies += 1

    def _configure_factor(self) -> None:
        """MUMPS settings: a generous workspace margin and null-pivot detection instead of a crash."""
        pc = self.ksp.getPC()
        if self.options.linear_solver == "mumps":
            pc.setFactorSetUpSolverType()
            F = pc.getFactorMatrix()
            F.setMumpsIcntl(14, 200)
            F.setMumpsIcntl(24, 1)
            if self.options.blr_tolerance > 0:
                # block low-rank factorization (ICNTL(35) = 2: automatic BLR variant), dropping at CNTL(7)
                F.setMumpsIcntl(35, 2)
                F.setMumpsCntl(7, float(self.options.blr_tolerance))
        self._factor_configured = True

    def _solve(self, rhs: PETSc.Vec, out: PETSc.Vec) -> None:
        t0 = time.perf_counter()
        self.ksp.solve(rhs, out)
        reason = self.ksp.getConvergedReason()
        if reason < 0:
            raise SolverError(f"linear solve of the solid tangent failed (PETSc reason {reason})")
        out.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
        self.stats.back_solves += 1
        dt = time.perf_counter() - t0
        self.stats.t_solve += dt
        self.stats.t_factor_solve += dt

    def _bordered_step(self, controlled: list[str], g: np.ndarray, dW: np.ndarray):
        """Newton increment ``(du, dp)`` of the bordered system via the Schur complement (module docstring)."""
        self._solve(self.b, self.y)
        self.y.copy(self.du)
        dp = np.zeros(len(controlled))
        if controlled:
            # X_c = K^-1 G_c is kept with the factorization it was computed with (modified Newton in the
            # multiplier block too): one back-solve per iteration instead of 1 + n_cavities
            names = self._multipliers
            if self._X_for != tuple(names):
                for m in names:
                    if m not in self._G:
                        self._G[m] = fem_petsc.create_vector(self.mech.space)
                        self._X[m] = fem_petsc.create_vector(self.mech.space)
                    self._assemble_vector(self._G[m], self.mech.multiplier_load[m])
                    self._solve(self._G[m], self._X[m])
                self._X_for = tuple(names)
            schur = np.array([[self._D[ci].dot(self._X[mj]) for mj in names] for ci in controlled])
            schur = schur + dW.reshape(len(controlled), len(controlled))
            Dy = np.array([self._D[c].dot(self.y) for c in controlled])
            dp = np.linalg.solve(schur, g - Dy)
            for m, dpm in zip(names, dp, strict=True):
                self.du.axpy(dpm, self._X[m])
        self.du.scale(-1.0)
        return self.du, dp

    def _anderson(self, history: list, previous, du: PETSc.Vec, dp: np.ndarray, p: np.ndarray):
        """Replace the modified-Newton step ``f = (du, dp)`` at ``z = (u, p)`` by the Anderson step (type II).

        ``history`` holds the differences ``(dz, df)`` of the last iterates and steps of this tangent,
        ``previous`` the last ``(z, f)``. With ``dF`` the matrix of step differences, ``gamma`` minimises
        ``|f - dF gamma|`` and the step becomes ``f - (dZ + dF) gamma``. The multipliers enter the inner product
        weighted by ``|K^-1 G_m|``, the displacement a unit of each produces, so both parts are displacements.
        Updates ``du`` in place; returns the new ``previous`` and the multiplier step.
        """
        o = self.options
        z_u = self.mech.unknown.x.petsc_vec.getArray(readonly=True).copy()
        f_u = du.getArray(readonly=True).copy()
        z_p, f_p = p.copy(), np.asarray(dp, dtype=float).copy()
        if previous is not None:
            history.append((z_u - previous[0], z_p - previous[1], f_u - previous[2], f_p - previous[3]))
            del history[: max(len(history) - o.anderson_depth, 0)]
        new_previous = (z_u, z_p, f_u, f_p)
        if not history:
            return new_previous, dp
        w2 = np.array([self._X[m].norm() ** 2 for m in self._multipliers]) if len(z_p) else np.zeros(0)
        n = len(history)
        local = np.empty((n, n + 1))
        for i, hi in enumerate(history):
            for j, hj in enumerate(history[: i + 1]):
                local[i, j] = local[j, i] = float(hi[2] @ hj[2])
            local[i, n] = float(hi[2] @ f_u)
        comm = self.mech.geometry.mesh.comm
        gram_b = comm.allreduce(local) if comm.size > 1 else local
        for i, hi in enumerate(history):
            for j, hj in enumerate(history):
                gram_b[i, j] += float(np.sum(w2 * hi[3] * hj[3]))
            gram_b[i, n] += float(np.sum(w2 * hi[3] * f_p))
        gamma = np.linalg.pinv(gram_b[:, :n], rcond=1e-12, hermitian=True) @ gram_b[:, n]
        step_u, step_p = f_u.copy(), f_p.copy()
        for gi, (dz_u, dz_p, df_u, df_p) in zip(gamma, history, strict=True):
            step_u -= gi * (dz_u + df_u)
            step_p -= gi * (dz_p + df_p)
        du.getArray()[:] = step_u
        du.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
        self.stats.accelerated_steps += 1
        return new_previous, step_p

    def refresh_cost(self) -> float:
        """The cost of a tangent refresh in iterations: ``refresh_cost``, or the size model (:class:`NewtonOptions`).

        Deterministic: a rule that reads this run's clock would refresh at other steps on another rank, in
        another run or after a resume (the fresh process has no timings), and so converge to other states."""
        if self.options.refresh_cost > 0:
            return self.options.refresh_cost
        dofmap = self.mech.space.dofmap
        unknowns = dofmap.index_map.size_global * dofmap.index_map_bs
        return max(4.0, 30.0 * np.sqrt(unknowns / 43_200.0))

    def measured_refresh_cost(self) -> float:
        """The refresh cost in iterations as this solver's timings so far have it (diagnostic; NaN before any
        refresh): (tangent assembly + factorization) per refresh over (residual + back-solve) per iteration."""
        st = self.stats
        if st.factorizations == 0 or st.residual_assemblies == 0 or st.back_solves == 0:
            return float("nan")
        refresh = (st.t_jacobian + st.t_factor) / st.factorizations
        iteration = st.t_residual / st.residual_assemblies + st.t_solve / st.back_solves
        return refresh / max(iteration, 1e-12)

    def _load_scale(self) -> float:
        """Norm of the load vector of 1 kPa on every endocardium at u = 0: the residual's natural scale (at the first
        solve's state, a follower load's, it gave a resumed run another tolerance than the run that wrote it)."""
        if self._scale is None:
            w = self.mech.unknown
            now, total = w.x.array.copy(), 0.0
            w.x.array[:] = 0.0  # the reference configuration
            work = fem_petsc.create_vector(self.mech.space)
            for c in self.mech.cavities:
                self._assemble_vector(work, self.mech.G[c])
                total += work.norm()
            work.destroy()
            w.x.array[:] = now
            self._scale = total if total > 0 else 1.0
        return self._scale

    def _set_multipliers(self, controlled: list[str], p: np.ndarray) -> None:
        for m, pm in zip(self._multipliers, p, strict=True):
            self.mech.multiplier[m].value = float(pm)

    # ------------------------------------------------------------------------------------------------------
    def solve(
        self,
        controlled: list[str] | None = None,
        target: VolumeTarget | None = None,
        multipliers: list[str] | None = None,
    ) -> int:
        """Solve the current problem in place; return the number of Newton iterations.

        Parameters
        ----------
        controlled : list of str
            Cavities whose pressure is a Lagrange multiplier (volume control). The others keep the pressure
            set in ``mechanics.pressure``.
        target : callable
            ``target(p) -> (W, dW/dp)``; required when ``controlled`` is non-empty.
        multipliers : list of str, optional
            The unknown conjugate to each controlled volume (default: the cavity pressures themselves).
            Any scalar registered with :meth:`~heartpatch.mechanics.CardiacMechanics.add_multiplier` can take
            that role, e.g. the activation alpha_LV when the pressure is prescribed (SPEC 8 activation
            inverse).

        Raises
        ------
        ConvergenceError
            No convergence within ``max_iterations`` or a diverging residual after a fresh tangent.
        SolverError
            NaN/Inf in the state.
        """
        o = self.options
        t_start = time.perf_counter()
        controlled = list(controlled or [])
        if controlled and target is None:
            raise ValueError("volume-controlled cavities need a target")
        names = list(multipliers) if multipliers is not None else controlled
        if len(names) != len(controlled):
            raise ValueError("one multiplier per controlled volume")
        if tuple(names) != self._multipliers:
            self._X_for = ()
        self._multipliers = tuple(names)
        self.mech.pull()  # the unknown from the Function u (mixed), which the caller may have set
        u = self.mech.unknown
        p = np.array([float(self.mech.multiplier[m].value) for m in names])
        if self._solves_since_refresh >= o.max_reuse or not o.reuse_jacobian:
            self._have_jacobian = False
        rnorm, g, W, dW = self._residual(controlled, target, p)
        r_ref = max(rnorm, o.residual_scale, self._load_scale())

        def converged(rn, g_, W_):
            return rn <= max(o.atol, o.rtol * r_ref) and np.all(np.abs(g_) <= o.vtol * np.maximum(np.abs(W_), 1.0))

        def merit(rn, g_, W_):
            # residual and constraint violation, each relative to its tolerance scale
            return (rn / r_ref) ** 2 + o.rtol**2 / o.vtol**2 * float(np.sum((g_ / np.maximum(np.abs(W_), 1.0)) ** 2))

        accelerate = o.acceleration == "anderson"
        # secant pairs of earlier solves stay valid while the tangent (the preconditioner) is the same
        if not (o.anderson_keep and self._have_jacobian) or tuple(names) != self._anderson_for:
            self._anderson_history = []
        self._anderson_for = tuple(names)
        anderson, previous = (self._anderson_history if accelerate else None), None
        it = 0
        while True:
            if not np.isfinite(rnorm) or not np.all(np.isfinite(g)):
                raise SolverError("NaN/Inf in the residual (the state has diverged)")
            if converged(rnorm, g, W):
                break
            old_merit = merit(rnorm, g, W)
            if it >= o.max_iterations:
                raise ConvergenceError(
                    f"Newton did not converge in {o.max_iterations} iterations "
                    f"(|R| = {rnorm:.3e}, volume mismatch = {np.abs(g).max(initial=0):.3e} mm^3)"
                )
            fresh = not self._have_jacobian or o.newton == "full"
            if fresh:
                self._jacobian()
                self._anderson_history = []  # the steps of another tangent do not mix
                anderson = self._anderson_history if accelerate else None
                previous = None
            du, dp = self._bordered_step(controlled, g, dW)
            if accelerate:
                previous, dp = self._anderson(anderson, previous, du, dp, p)
            # --- update; a stale tangent that fails is refreshed, a fresh one backtracks ---------------------
            u_old = u.x.petsc_vec.copy()
            p_old = p.copy()
            step = 1.0
            # line_search = "energy": phi'(s) = R(u + s du) . du, the energy's slope along a descent step
            slope0 = self.b.dot(du) if fresh and o.line_search == "energy" and not controlled else 0.0
            energy = slope0 < 0.0
            trials = 0
            lo, hi = (0.0, slope0), None  # bracket of the slope's sign change: (step, phi') with phi' < 0, > 0
            while True:
                u.x.petsc_vec.waxpy(step, du, u_old)
                u.x.scatter_forward()
                p = p_old + step * dp
                self._set_multipliers(controlled, p)
                new_rnorm, g, W, dW = self._residual(controlled, target, p)
                it += 1
                if self.trace is not None:
                    self.trace.append((it, fresh, step, rnorm, new_rnorm, np.abs(g).max(initial=0.0)))
                finite = np.isfinite(new_rnorm) and np.all(np.isfinite(g))
                new_merit = merit(new_rnorm, g, W)
                if energy and finite:
                    slope = self.b.dot(du)
                    if converged(new_rnorm, g, W) or abs(slope) <= o.search_tolerance * abs(slope0):
                        break
                    if slope < 0.0 and step == 1.0:
                        break  # the energy still decreases at the full step: take it
                    if slope < 0.0:
                        lo = (step, slope)
                    else:
                        hi = (step, slope)
                elif finite and (new_merit < old_merit or converged(new_rnorm, g, W)):
                    break
                elif energy:
                    hi = None  # NaN (an inverted element): bisect toward the last admissible step
                trials += 1
                exhausted = step < 1.0 / 16 if not energy else trials >= 8
                if not fresh or exhausted or it >= o.max_iterations:
                    # revert to the last iterate
                    u_old.copy(u.x.petsc_vec)
                    u.x.scatter_forward()
                    p = p_old
                    self._set_multipliers(controlled, p)
                    if fresh:
                        u_old.destroy()
                        self.mech.push()
                        raise ConvergenceError(
                            f"Newton diverged: the residual {rnorm:.3e} did not decrease along a fresh tangent"
                        )
                    new_rnorm, g, W, dW = self._residual(controlled, target, p)
                    break
                if energy and hi is not None:
                    # regula falsi for phi'(s) = 0 in [lo, hi], kept 10 % inside the bracket
                    (s0, f0), (s1, f1) = lo, hi
                    step = float(np.clip(s0 - f0 * (s1 - s0) / (f1 - f0), s0 + 0.1 * (s1 - s0), s1 - 0.1 * (s1 - s0)))
                elif energy:
                    step = 0.5 * (lo[0] + step)
                else:
                    step *= 0.5
            u_old.destroy()
            # poor contraction (or a rejected stale step): fresh tangent at the next iteration
            ratio = merit(new_rnorm, g, W) / old_merit
            if not accelerate and ratio > o.refresh_ratio**2:
                self._have_jacobian = False
            elif accelerate and (ratio > o.stall_ratio**2 or it >= o.max_iterations // 2):
                self._have_jacobian = False  # stalled (or rejected) accelerated step: fresh tangent now
            if ratio >= 1.0 and not energy:  # (the energy line search takes steps that raise |R|)
                self.stats.rejected_steps += 1
            rnorm = new_rnorm
        self._solves_since_refresh += 1
        self._renewal[0] += 1
        self._renewal[1] += it
        if accelerate and self._have_jacobian:
            n, total = self._renewal
            if o.refresh == "renewal":
                # renewal rule: refresh once a solve costs more than the average per solve since the last
                # refresh, the refresh itself counted as refresh_cost iterations
                if it > (self.refresh_cost() + total) / n:
                    self._have_jacobian = False
            elif it > o.refresh_iterations:
                self._have_jacobian = False  # the tangent has aged: a fresh one for the next solve
        self.stats.solves += 1
        self.stats.iterations += it
        self.stats.iterations_per_solve.append(it)
        self.stats.t_total += time.perf_counter() - t_start
        return it
