"""The coupled heartbeat: 3D ventricles + closed-loop 0D circulation, monolithic in every time step (SPEC 7).

At each step ``t_n -> t_{n+1}`` the unknowns are the displacement ``u_{n+1}``, the cavity pressures
``p = (p_LV, p_RV)`` and the 0D state ``x_{n+1}``. The 0D step is solved exactly for given ``p``
(:meth:`heartpatch.circulation.SysPulModel.coupled_step`), which returns the 0D ventricular volumes
``V_0D(p)`` and their exact sensitivities ``dV_0D/dp``; the solid is solved with the pressures as Lagrange
multipliers of ``V_3D(u_{n+1}) = V_0D(p)`` by the bordered Newton method of :mod:`heartpatch.solver`. One
Newton iteration therefore updates ``u``, ``p`` and ``x`` together (monolithic, as in the paper); the 0D block
is condensed into the 2x2 multiplier block of the bordered tangent.

Time step: ``dt_active`` while the ventricles contract and relax (the activation window plus margins, where
the valves open and close), ``dt_passive`` in diastole; a failed step is retried with half the step (down to
``dt_min``) from the last converged state, after which the step grows back; optionally a step across a valve
opening is taken again to end at it (:mod:`heartpatch.timestepping`). Cycles are run until the 0D state is periodic
(SPEC 7) or ``max_cycles``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from heartpatch.activation import ActivationTable
from heartpatch.circulation import IDX, P_VEN_SYS, V_V_L, V_V_R, SysPulModel, integrate
from heartpatch.errors import ConfigError, SolverError
from heartpatch.surrogate import fit_elastance, fitted_surrogate, plausible_fixed_point, predicted_distance
from heartpatch.timestepping import TimeStepping, ValveEvent

__all__ = ["CoupledHeartbeat", "HeartbeatResult", "TimeStepping"]


@dataclass
class HeartbeatResult:
    """Traces of a coupled run (solver units) and per-cycle bookkeeping."""

    t: list[float] = field(default_factory=list)
    p: dict[str, list[float]] = field(default_factory=lambda: {"LV": [], "RV": []})
    V3d: dict[str, list[float]] = field(default_factory=lambda: {"LV": [], "RV": []})
    alpha: dict[str, list[float]] = field(default_factory=lambda: {"LV": [], "RV": []})
    states: list[np.ndarray] = field(default_factory=list)
    newton_iterations: list[int] = field(default_factory=list)
    cycle_start_index: list[int] = field(default_factory=list)
    periodicity_errors: list[float] = field(default_factory=list)
    cycle_seconds: list[float] = field(default_factory=list)
    step_cuts: int = 0
    landings: int = 0  # steps taken again, shorter, around a valve event (TimeStepping.land_events)
    prefit: dict | None = None
    acceleration: dict | None = None

    def record(self, t, p, V, alpha, x, its):
        self.t.append(float(t))
        for c in ("LV", "RV"):
            if c in p:
                self.p[c].append(float(p[c]))
                self.V3d[c].append(float(V[c]))
                self.alpha[c].append(float(alpha[c]))
        self.states.append(np.array(x, dtype=float))
        self.newton_iterations.append(int(its))


class CoupledHeartbeat:
    """Run cardiac cycles of a 3D heart coupled to the syspul circulation.

    Parameters
    ----------
    mechanics : heartpatch.mechanics.CardiacMechanics
        The BiV (LV and RV cavities) solid, quasi-static or with :class:`~heartpatch.mechanics.GeneralizedAlpha`.
    solver : heartpatch.solver.BorderedNewton
    alpha : dict of dolfinx Constants
        ``{"LV": c, "RV": c}``: the active-stress magnitudes the material reads (kPa).
    activation : ActivationTable
        alpha_LV(t), alpha_RV(t).
    circulation : SysPulModel
        Built with ``ventricles="coupled"``.
    stepping : TimeStepping
    """

    def __init__(
        self,
        mechanics,
        solver,
        alpha: dict,
        activation: ActivationTable,
        circulation: SysPulModel,
        stepping: TimeStepping | None = None,
    ):
        if not circulation.coupled:
            raise ConfigError("the coupled heartbeat needs a circulation built with ventricles='coupled'")
        if sorted(mechanics.cavities) != ["LV", "RV"]:
            raise ConfigError(f"the closed-loop heartbeat needs an LV and an RV cavity (mesh has {mechanics.cavities})")
        self.mech = mechanics
        self.solver = solver
        self.alpha = alpha
        self.activation = activation
        self.circ = circulation
        self.stepping = stepping or TimeStepping()
        P = circulation.params
        if abs(activation.T - P.T) > 1e-12:
            raise ConfigError(f"activation period {activation.T} s differs from the circulation period {P.T} s")
        self.T = P.T
        self.t = 0.0
        V0 = mechanics.cavity_volumes()
        self.x = circulation.initial_state(V_v=(V0["LV"], V0["RV"]))
        self.first_step = True
        self.at_rest = True  # False once a checkpoint was loaded
        self._previous = None  # (u, p, dt) of the step before the current state, for the predictor
        self._before_previous = None  # (u, p, dt) of the step before that (quadratic predictor)
        self._x_previous = None  # 0D state at the start of the last step: where a valve opening is extrapolated from
        #: "quadratic" (default) or "linear" (the earlier default) extrapolation in time of u and the pressures
        #: from the last converged steps; the converged states agree to the solver tolerance (calibrated coarse
        #: heart, 3 beats: metrics within 5e-10), the quadratic one needs 17 % fewer Newton iterations
        self.predictor = "quadratic"
        #: the surrogate's ventricles follow "syspul" (default: SPEC 7's y_v(t)) or "activation" (the shape of this
        #: heart's alpha(t): 1e-3 a beat or two sooner, but its basic patch then ends 10x further from periodic in
        #: SV by the surrogate's prediction, benchmarks/results/periodic_start_coarse_predicted.md)
        self.surrogate_activation = "syspul"
        self.stops: list[float] = []  # times within the cycle (s) that steps must land on (field output)
        self.result = HeartbeatResult()

    # ------------------------------------------------------------------------------------------------------
    def active_window(self) -> tuple[float, float]:
        P = self.circ.params
        m = self.stepping.margin
        return P.t_ed - m, P.t_ed + 1.8 * (P.t_es - P.t_ed) + m

    def nominal_dt(self, t: float) -> float:
        """Phase-dependent step: ``dt_active`` inside the activation window, ``dt_passive`` outside."""
        a, b = self.active_window()
        tm = t % self.T
        s = self.stepping
        if a <= tm < b:
            dt = s.dt_active
        else:
            dt = s.dt_passive
            # do not step over the start of the active window or the cycle end
            nxt = a if tm < a else self.T
            dt = min(dt, max(nxt - tm, s.dt_active))
        # land exactly on the requested output times and on the cycle end
        for stop in sorted(self.stops):
            if tm + 1e-12 < stop < tm + dt - 1e-12:
                dt = stop - tm
                break
        to_end = self.T - tm
        if dt > to_end - 1e-12 or to_end - dt < 0.25 * s.dt_active:
            dt = to_end
        return dt

    def _save(self):
        hist = self.mech.dynamics.history() if self.mech.dynamics is not None else None
        return self.mech.u.x.array.copy(), self.mech.pressures(), self.x.copy(), hist

    def _restore(self, saved, fresh: bool = True):
        self._previous = self._before_previous = None
        u, p, x, hist = saved
        self.mech.u.x.array[:] = u
        self.mech.u.x.scatter_forward()
        self.mech.set_pressures(p)
        self.x = x
        if hist is not None:
            self.mech.dynamics.restore(hist)
        if fresh:  # a failed step's tangent is no start; a converged one's serves the step taken again
            self.solver.invalidate_jacobian()

    def step(self, dt: float) -> int:
        """One monolithic 3D-0D step of size ``dt`` from the current state; returns Newton iterations. With
        ``stepping.land_events``, a step longer than ``event_dt`` across a valve event raises ``ValveEvent``."""
        t_new = self.t + dt
        for c in ("LV", "RV"):
            self.alpha[c].value = self.activation(t_new, c)
        if self.mech.dynamics is not None:
            self.mech.dynamics.set_dt(dt)
        if self.mech.boundary is not None:  # quasi-static dashpots: (u - u_n)/dt over this step
            self.mech.boundary.begin_step(dt)
        theta = 1.0 if self.first_step else 0.5
        x_n, t_n = self.x, self.t
        last = {}
        u_n = self.mech.u.x.array.copy()
        p_n = self.mech.pressures()
        self._predict(dt)

        def target(p):
            res = self.circ.coupled_step(x_n, t_n, dt, p, theta=theta, guess=last.get("x"))
            last["x"] = res.state_np1
            return res.V_v, res.dV_dp

        its = self.solver.solve(["LV", "RV"], target)
        p = self.mech.pressures()
        final = self.circ.coupled_step(x_n, t_n, dt, (p["LV"], p["RV"]), theta=theta, guess=last.get("x"))
        if self.stepping.land_events:
            prev = (self._x_previous, self._previous[2]) if self._previous is not None else (None, dt)
            event, f = self.circ.valve_event(prev[0], x_n, final.state_np1, prev[1], dt)
            if event and (shorter := self.stepping.landing(f, dt)) is not None:
                raise ValveEvent(shorter, t_n + dt)  # taken again, shorter (run_cycle)
        if self.mech.min_jacobian() <= 0:
            raise SolverError("an element inverted (det F <= 0)")
        V = self.mech.cavity_volumes()
        if min(V.values()) <= 0:
            raise SolverError(f"a cavity volume became non-positive ({V})")
        self.x = final.state_np1
        self.t = t_new
        self.first_step = False
        self._before_previous = self._previous
        self._previous = (u_n, p_n, dt)
        self._x_previous = x_n
        if self.mech.dynamics is not None:
            self.mech.dynamics.advance(self.mech.pressures())
        if self.mech.boundary is not None:
            self.mech.boundary.end_step()
        return its

    def _predict(self, dt: float) -> None:
        """Extrapolation of u and p in time from the last converged steps: a start close to the solution.

        ``predictor = "linear"``: from the last two states; "quadratic": the Lagrange parabola through the last
        three (linear while only two are known).
        """
        if self._previous is None:
            return
        u_prev, p_prev, dt_prev = self._previous
        u = self.mech.u.x.array
        p = self.mech.pressures()
        if self.predictor == "quadratic" and self._before_previous is not None:
            u_pp, p_pp, dt_pp = self._before_previous
            # times relative to t_n: t_{n-2} = -(dt_prev + dt_pp), t_{n-1} = -dt_prev, t_n = 0; evaluate at dt
            t0, t1, t2 = -(dt_prev + dt_pp), -dt_prev, 0.0
            w0 = (dt - t1) * (dt - t2) / ((t0 - t1) * (t0 - t2))
            w1 = (dt - t0) * (dt - t2) / ((t1 - t0) * (t1 - t2))
            w2 = (dt - t0) * (dt - t1) / ((t2 - t0) * (t2 - t1))
            u[:] = w2 * u + w1 * u_prev + w0 * u_pp
            self.mech.set_pressures({c: w2 * p[c] + w1 * p_prev[c] + w0 * p_pp[c] for c in p})
        else:
            r = dt / dt_prev
            u[:] = u + r * (u - u_prev)
            self.mech.set_pressures({c: p[c] + r * (p[c] - p_prev[c]) for c in p})
        self.mech.u.x.scatter_forward()

    # --- restart ---------------------------------------------------------------------------------------------
    def save(self, path, **extra) -> None:
        """Checkpoint the current state (3D fields, pressures, 0D state, time) and the traces so far, atomically.

        ``extra`` JSON-able entries are stored too (e.g. the hash of the configuration that produced it).
        """
        from heartpatch.checkpoint import save_checkpoint

        fields = {"u": self.mech.u}
        if self.mech.dynamics is not None:
            d = self.mech.dynamics
            fields.update(u_n=d.u_n, v_n=d.v_n, a_n=d.a_n)
        state = {
            "t": self.t,
            "pressures": self.mech.pressures(),
            "pressures_n": self.mech.dynamics.history()["p_n"] if self.mech.dynamics is not None else {},
            "x": np.asarray(self.x),
            "cycles_done": len(self.result.cycle_start_index),
            "first_step": self.first_step,
            **extra,
        }
        r = self.result
        for c in ("LV", "RV"):
            state[f"trace_p_{c}"] = np.asarray(r.p[c])
            state[f"trace_V_{c}"] = np.asarray(r.V3d[c])
            state[f"trace_alpha_{c}"] = np.asarray(r.alpha[c])
        state["trace_t"] = np.asarray(r.t)
        state["trace_states"] = np.asarray(r.states).reshape(len(r.states), -1)
        state["trace_newton"] = np.asarray(r.newton_iterations, dtype=int)
        state["cycle_start_index"] = np.asarray(r.cycle_start_index, dtype=int)
        state["periodicity_errors"] = np.asarray(r.periodicity_errors, dtype=float)
        state["cycle_seconds"] = np.asarray(r.cycle_seconds, dtype=float)
        state["step_cuts"], state["landings"] = int(r.step_cuts), int(r.landings)
        save_checkpoint(path, fields, state, self.mech.geometry.mesh.comm)

    def _restart_point(self) -> None:
        """Go on with what a checkpoint holds and nothing else: no predictor history, a fresh tangent (:meth:`load`
        and every cycle end, so that a resumed run and the run that wrote the checkpoint take the same steps)."""
        self._previous = self._before_previous = None
        self.solver.invalidate_jacobian()

    def load(self, path, resume: bool = False) -> dict:
        """Continue from a checkpoint written by :meth:`save`; returns its state dict.

        ``resume=False``: a new run from that state (e.g. a variant from a periodic healthy beat), the clock at 0,
        no traces; a dynamic run from a quasi-static checkpoint starts with the wall at rest in it (u_n = u, v_n =
        a_n = 0). ``resume=True``: the same run continued (after a crash, or to add cycles), traces and cycles kept.
        """
        from heartpatch.checkpoint import inspect_checkpoint, load_checkpoint

        fields = {"u": self.mech.u}
        d = self.mech.dynamics
        # a dynamic run may start from a quasi-static state (no u_n, v_n, a_n): the wall at rest in that state
        from_static = d is not None and not resume and "v_n" not in inspect_checkpoint(path).fields
        if d is not None and not from_static:
            fields.update(u_n=d.u_n, v_n=d.v_n, a_n=d.a_n)
        state = load_checkpoint(path, fields)
        self.mech.set_pressures(state["pressures"])
        if from_static:
            d.u_n.x.array[:] = self.mech.u.x.array
            d.v_n.x.array[:] = 0.0
            d.a_n.x.array[:] = 0.0
            for f in (d.u_n, d.v_n, d.a_n):
                f.x.scatter_forward()
            state["pressures_n"] = dict(state["pressures"])
        if d is not None:
            for c, p in state.get("pressures_n", {}).items():
                d.pressure_n(c, self.mech.geometry.mesh).value = p
        self.x = np.asarray(state["x"], dtype=float)
        # a checkpoint is taken at a cycle end: time restarts from 0 (the 0D state carries the history)
        self.t = 0.0
        self.first_step = bool(state.get("first_step", False))
        self.at_rest = False
        self._restart_point()
        if resume:
            r = self.result = HeartbeatResult()
            r.t = [float(v) for v in state["trace_t"]]
            for c in ("LV", "RV"):
                r.p[c] = [float(v) for v in state[f"trace_p_{c}"]]
                r.V3d[c] = [float(v) for v in state[f"trace_V_{c}"]]
                r.alpha[c] = [float(v) for v in state[f"trace_alpha_{c}"]]
            r.states = [np.array(v) for v in state["trace_states"]]
            r.newton_iterations = [int(v) for v in state["trace_newton"]]
            r.cycle_start_index = [int(v) for v in state["cycle_start_index"]]
            r.periodicity_errors = [float(v) for v in state["periodicity_errors"]]
            r.cycle_seconds = [float(v) for v in state["cycle_seconds"]]
            r.step_cuts, r.landings = int(state.get("step_cuts", 0)), int(state.get("landings", 0))
            self.t = len(r.cycle_start_index) * self.T
        return state

    def phase(self, t: float) -> str:
        """A label of the cardiac phase at ``t`` from the valve flows of the current 0D state."""
        x = self.x
        if x[IDX["q_av"]] > 1.0:
            return "ejection"
        if x[IDX["q_mv"]] > 1.0:
            return "filling"
        a, b = self.active_window()
        tm = t % self.T
        return "isovolumic contraction" if a <= tm < 0.5 * (a + b) else "isovolumic relaxation"

    def run_cycle(self, progress: Callable[[float, str], None] | None = None) -> None:
        """Integrate one cycle from the current time (assumed at a cycle start)."""
        r = self.result
        if not r.t:
            V = self.mech.cavity_volumes()
            r.record(self.t, self.mech.pressures(), V, {c: self.activation(self.t, c) for c in V}, self.x, 0)
        r.cycle_start_index.append(len(r.t) - 1)
        # the state this cycle starts from: the recorded end of the previous cycle, unless a prefit or correction
        # moved the circulation and the 3D ventricles since; the periodicity error compares with the state the
        # cycle really began with, the 0D state and the 3D cavity pressures (the recorded sample is the old end)
        x_start = self.x.copy()
        p_start = self.mech.pressures()
        self._cycle_start_state = x_start
        t_start = time.perf_counter()
        t_end = (round(self.t / self.T) + 1) * self.T
        s = self.stepping
        scale, landing, t_by = 1.0, None, None  # a valve event lies before t_by (bisection bracket)
        while self.t < t_end - 1e-10:
            dt = landing or min(self.nominal_dt(self.t) * scale, t_end - self.t, (t_by or t_end) - self.t)
            saved, history = self._save(), (self._previous, self._before_previous, self.first_step)
            try:
                its = self.step(dt)
            except ValveEvent as event:  # the state before the step, its predictor history and its tangent
                self._restore(saved, fresh=False)
                self._previous, self._before_previous, self.first_step = history
                landing, t_by, r.landings = event.dt, event.t_by, r.landings + 1
                continue
            except SolverError as exc:
                self._restore(saved)
                r.step_cuts, landing = r.step_cuts + 1, None
                if dt * 0.5 < s.dt_min:
                    raise SolverError(
                        f"heartbeat failed at t = {self.t + dt:.4f} s (cycle {len(r.cycle_start_index)}, "
                        f"phase: {self.phase(self.t)}) even with dt = {dt:.2e} s: {exc}"
                    ) from exc
                scale *= 0.5
                continue
            scale, landing = min(1.0, scale * 2.0), None
            t_by = None if t_by is None or self.t >= t_by - 1e-12 else t_by
            p, V = self.mech.pressures(), self.mech.cavity_volumes()
            r.record(self.t, p, V, {c: float(self.alpha[c].value) for c in ("LV", "RV")}, self.x, its)
            if progress is not None:
                progress(self.t, self.phase(self.t))
        self.t = t_end
        self._cycle_end_state = self.x.copy()
        r.cycle_seconds.append(time.perf_counter() - t_start)
        p_prev = (p_start["LV"], p_start["RV"])
        p_now = (r.p["LV"][-1], r.p["RV"][-1])
        r.periodicity_errors.append(self.circ.periodicity_error(self.x, x_start, self.t, p_now, p_prev))

    def surrogate(self, fits: dict | None = None) -> SysPulModel:
        """A 0D-only model of this circulation, its ventricles elastances fitted to the last 3D cycle or given as
        ``fits`` (``{"LV": (E_min, E_max, V_u), "RV": ...}``), activated like :attr:`surrogate_activation` says
        (:func:`heartpatch.surrogate.fitted_surrogate`)."""
        return fitted_surrogate(self.circ, self.activation, self.result, fits, self.surrogate_activation)

    def predicted_distance(self) -> tuple[dict | None, str]:
        """How far the last cycle's metrics are from the periodic state's, as the surrogate fitted to that cycle
        predicts (:func:`heartpatch.surrogate.predicted_distance`); ``(None, why)`` if it cannot say."""
        if getattr(self, "_cycle_end_state", None) is None:
            return None, "the last cycle was not run by this process (a resumed run that had finished)"
        S = self.surrogate()
        y_k, z_k = self._cycle_start_state, self._cycle_end_state
        return predicted_distance(
            S, y_k, z_k, lambda a, b: S.periodicity_error(a, b, self.T), {"LV": V_V_L, "RV": V_V_R}
        )

    def _conserve_blood_volume(self, x: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """Put any change of total blood volume of ``x`` against ``reference`` into the systemic veins."""
        dB = self.circ.total_blood_volume(x) - self.circ.total_blood_volume(reference)
        x = x.copy()
        x[P_VEN_SYS] -= dB / self.circ.params.C_ven_sys
        return x

    def prefit_circulation(self, ed_pressures_mmHg=(12.0, 5.0), steps: int = 4) -> dict:
        """Start the first beat near its periodic state: fit the 0D surrogate to quasi-static 3D PV tests.

        On the heart at rest (quasi-static only): (1) passive inflation to the end-diastolic pressures
        ``ed_pressures_mmHg`` (LV, RV) at the activation of t = 0, each load step a point of the EDPVR;
        (2) at the volumes reached, an isovolumic contraction to the peak of each ventricle's activation table
        (the pressures are the multipliers of the fixed volumes), and (3) at peak activation an isovolumic
        deflation by 30 % of the filled volume, two points of the end-systolic PVR. A time-varying elastance
        per ventricle (y = 0 passive, y = 1 at peak) is fitted to all these points (:func:`fit_elastance`). Its
        one V_u is a compromise between the EDPVR and the ESPVR; fitting the EDPVR alone instead (V_u its
        intercept) starts the first beat with a worse stroke volume and the later corrections converge more
        slowly (calibrated coarse heart: 5 beats instead of 4 to 1e-3, measured before the periodicity error compared
        with the corrected start). The
        surrogate (:meth:`surrogate`) is run to its periodic state from the current 0D state (the same
        total blood volume) and the 3D heart, back at its passive state, is brought to the surrogate's
        ventricular volumes at t = 0 (:meth:`move_ventricles`). Costs about a tenth of a beat; the later
        corrections (:meth:`correct_circulation`) remove what the fit misses.
        """
        if self.mech.dynamics is not None:
            raise ConfigError("the PV prefit of the circulation needs the quasi-static heartbeat")
        from heartpatch.inflation import inflate, inflate_to_volume, ramp_at_fixed_volumes
        from heartpatch.units import MMHG_TO_KPA

        t_start = time.perf_counter()
        chambers = ("LV", "RV")
        a0 = {c: self.activation(self.t, c) for c in chambers}
        a_peak = {c: float(np.max(self.activation.alpha[c])) for c in chambers}
        for c in chambers:
            self.alpha[c].value = a0[c]
        rest = self._save()
        points = {c: ([], [], []) for c in chambers}  # (p, V, y)

        def add(res, y, last=None):
            arr = res.as_arrays()
            sl = slice(None if last is None else -last, None)
            for c in chambers:
                points[c][0].extend(arr[f"p_{c}"][sl])
                points[c][1].extend(arr[f"V_{c}"][sl])
                points[c][2].extend([y] * len(arr[f"p_{c}"][sl]))

        try:
            add(
                inflate(
                    self.mech,
                    self.solver,
                    {c: p * MMHG_TO_KPA for c, p in zip(chambers, ed_pressures_mmHg)},
                    steps=steps,
                ),
                0.0,
            )
            end_diastole, V_ed = self._save(), self.mech.cavity_volumes()

            def apply(lam):
                for c in chambers:
                    self.alpha[c].value = a0[c] + lam * (a_peak[c] - a0[c])

            add(ramp_at_fixed_volumes(self.mech, self.solver, apply, chambers, steps=steps), 1.0, last=1)
            V_rest = {c: points[c][1][0] for c in chambers}
            deflated = {c: V_ed[c] - 0.3 * (V_ed[c] - V_rest[c]) for c in chambers}
            add(inflate_to_volume(self.mech, self.solver, deflated, steps=2), 1.0, last=1)
        finally:
            for c in chambers:
                self.alpha[c].value = a0[c]
            self._restore(rest)
        fits = {}
        for c in chambers:
            p, V, y = (np.asarray(a, dtype=float) for a in points[c])
            fits[c] = fit_elastance(np.zeros_like(p), p, V, y)
        surrogate = self.surrogate(fits)
        res = integrate(surrogate, self.x, t0=0.0, dt=1e-3, until_periodic=True, tol=1e-9, max_cycles=200)
        y = np.array(res.cycle_end_states[-1], dtype=float)
        self._restore(end_diastole)
        self.start_at(y, steps=steps)
        self.first_step = True
        return {
            "method": "PV prefit",
            "elastance_fits": fits,
            "surrogate_cycles": res.n_cycles,
            "seconds": time.perf_counter() - t_start,
        }

    def correct_circulation(
        self, history=(), move_ventricles: bool = True, tol: float = 1e-9, max_cycles: int = 200, dt: float = 1e-3
    ) -> dict:
        """Start the next cycle from the fixed point of the defect-corrected surrogate (output space mapping).

        With ``y_k`` the 0D state the last cycle started from, ``F(y_k)`` the state the 3D model ended it in and
        ``S`` the one-cycle map of the 0D surrogate fitted to that cycle (:meth:`surrogate`), the next cycle
        starts from the fixed point of ``y -> S(y) + d_k + B (y - y_k)``, ``d_k = F(y_k) - S(y_k)``, with ``B``
        the multi-secant fit of the defects of the earlier cycles ``history``: a quasi-Newton method on
        ``F(y) = y`` with the surrogate's Jacobian (exact at the periodic state), improved by the secants. An
        implausible fixed point is retried without them, else not applied (:func:`plausible_fixed_point`).

        With ``move_ventricles`` (quasi-static only) the 3D cavities are brought to the fixed point's
        ventricular volumes (:meth:`move_ventricles`); otherwise, or if that fails, they keep their volumes and
        the difference goes to the systemic veins. Total blood volume is kept either way.
        """
        surrogate = self.surrogate()
        y_k, z_k = self._cycle_start_state, self._cycle_end_state

        def S(y):
            return integrate(surrogate, y, t0=0.0, dt=dt, n_cycles=1).cycle_end_states[-1]

        def change(a, b):
            return surrogate.periodicity_error(a, b, self.T)

        volumes = {"LV": V_V_L, "RV": V_V_R}
        y, n, err, why = plausible_fixed_point(S, y_k, z_k, history, change, volumes, tol=tol, max_cycles=max_cycles)
        if why:  # no correction: the next cycle starts where this one ended (the plain fixed-point iteration)
            return {"method": "defect-corrected surrogate", "rejected": why, "secants": len(history)}
        moved = self.start_at(y, reference=z_k, move=move_ventricles and self.mech.dynamics is None)
        return {
            "method": "defect-corrected surrogate",
            "elastance_fits": surrogate.fits,
            "surrogate_cycles": n,
            "surrogate_error": float(err),
            "secants": len(history),
            "ventricles_moved": moved,
            "dV": [float(y[V_V_L] - z_k[V_V_L]), float(y[V_V_R] - z_k[V_V_R])],
        }

    def start_at(self, y: np.ndarray, reference=None, move: bool = True, steps: int = 2) -> bool:
        """The 0D state becomes ``y``, the 3D cavities moved to its ventricular volumes (:meth:`move_ventricles`;
        unless ``move`` is False or that fails: they keep theirs) and the total blood volume that of ``reference``
        (default ``y``). Returns whether the cavities moved."""
        moved = move and self.move_ventricles({"LV": float(y[V_V_L]), "RV": float(y[V_V_R])}, steps=steps)
        V, x = self.mech.cavity_volumes(), np.array(y, dtype=float)
        x[V_V_L], x[V_V_R] = V["LV"], V["RV"]
        self.x = self._conserve_blood_volume(x, y if reference is None else reference)
        return moved

    def move_ventricles(self, volumes: dict[str, float], steps: int = 2) -> bool:
        """Bring the 3D cavities to ``volumes`` (mm^3) at the current time (quasi-static, pressures as multipliers).

        Returns False (and leaves the state as it was) if the solve fails.
        """
        from heartpatch.inflation import inflate_to_volume

        saved = self._save()
        try:
            inflate_to_volume(self.mech, self.solver, volumes, steps=steps)
        except SolverError:
            self._restore(saved)
            return False
        self._previous = self._before_previous = None
        return True

    def run(
        self,
        max_cycles: int = 10,
        tol: float = 1e-3,
        min_cycles: int = 1,
        progress: Callable[[int, float, str], None] | None = None,
        on_cycle: Callable[[int], None] | None = None,
        prefit: bool = True,
        accelerate: bool = True,
    ) -> HeartbeatResult:
        """Run cycles until the 0D state is periodic to ``tol`` (SPEC 7) or ``max_cycles`` cycles.

        The closed loop on its own relaxes slowly (blood moving between the compartments: the systemic venous
        R C time is ~6 s, i.e. ~6 beats per e-fold), so two things start each beat closer to the periodic state:

        - ``prefit`` (quasi-static runs from rest): :meth:`prefit_circulation` fits the 0D surrogate to
          quasi-static PV tests of the 3D heart and starts the first beat from the surrogate's periodic state;
        - ``accelerate``: after each cycle that is not periodic, :meth:`correct_circulation` starts the next one
          from the fixed point of the defect-corrected surrogate, with secants from the earlier cycles of this
          run (except a first cycle from rest, far from the periodic state and not in the linear range).
          Quasi-static only, like the prefit: it moves the 0D state, not the wall's velocity, and a dynamic heart
          then failed at the next cycle's first step (benchmarks/results/dynamics_coarse.md).

        Calibrated coarse heart (benchmarks/heartbeat.py): periodic to 1e-3 in 3 beats with both, 4 without the
        prefit, more than 7 with neither; the default heart (P2) in 3 with both.
        """
        done = len(self.result.cycle_start_index)
        if done >= min_cycles and self.result.periodicity_errors and self.result.periodicity_errors[-1] < tol:
            return self.result  # a resumed run that had already reached its periodic state
        from_rest = done == 0 and self.at_rest
        if from_rest and prefit and self.mech.dynamics is None:
            try:
                self.result.prefit = self.prefit_circulation()
                from_rest = False
            except SolverError as exc:  # the heart is back at rest: start from there
                self.result.prefit = {"method": "PV prefit", "failed": str(exc)}
        history = []  # (start, end) 0D states of the cycles run here, for the secants
        for k in range(done, max_cycles):
            cb = None if progress is None else (lambda t, ph, k=k: progress(k, t, ph))
            self.run_cycle(cb)
            periodic = k + 1 >= min_cycles and self.result.periodicity_errors[-1] < tol
            if not periodic and accelerate and self.mech.dynamics is None and k + 1 < max_cycles:
                self.result.acceleration = self.correct_circulation(history=history, move_ventricles=True)
            if not (from_rest and k == 0):
                history.append((self._cycle_start_state, self._cycle_end_state))
            # a cycle end is a restart point, so a run resumed from its checkpoint continues as this one does (with
            # single-precision factors a stale tangent carried on decided step cuts otherwise: 16 vs 17 steps)
            self._restart_point()
            if on_cycle is not None:
                on_cycle(k)  # e.g. a checkpoint: taken after the correction, so a resumed run continues alike
            if periodic:
                break
        return self.result
