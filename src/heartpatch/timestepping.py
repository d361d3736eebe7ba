"""Time steps of the coupled heartbeat (SPEC 7): the phase step sizes and the bracketing of valve events.

``dt_active`` while the ventricles contract and relax (the activation window plus margins, where the valves open
and close), ``dt_passive`` in diastole, ``dt_min`` the smallest step of the cut-back after a failed step. With
``land_events``, a step in which a valve opened or closed is taken again, shorter, until the step that holds the
event is at most ``event_dt`` long: an opening makes the valve flow jump (the ventricle joins its outflow or inflow
compartment), a closure at the onset of contraction stops an inflow within a fraction of a step, and a step across
either integrates a kink to first order only (:meth:`heartpatch.circulation.SysPulModel.valve_event` finds it).
"""

from __future__ import annotations

from dataclasses import dataclass

from heartpatch.errors import ConfigError


class ValveEvent(Exception):
    """A step crossed a valve event: take it again with ``dt`` (:meth:`heartpatch.heartbeat.CoupledHeartbeat.step`);
    the event lies before ``t_by``."""

    def __init__(self, dt: float, t_by: float):
        self.dt, self.t_by = dt, t_by


@dataclass
class TimeStepping:
    """Step sizes (s) of the coupled heartbeat.

    Attributes
    ----------
    dt_active : float
        Step during contraction and relaxation (``[t_ed - margin, t_end_twitch + margin]``).
    dt_passive : float
        Step during diastolic filling.
    dt_min : float
        Smallest step the automatic cut-back may take before giving up.
    margin : float
        Time added on both sides of the activation window, s.
    land_events : bool
        Take a step in which a valve opened or closed again, shorter, until the step holding the event is at most
        ``event_dt`` long (``heartbeat.valve_events = "land"``).
    event_dt : float or None
        The longest step that may hold a valve event (default ``dt_active / 8``).
    """

    dt_active: float = 5e-3
    dt_passive: float = 2e-2
    dt_min: float = 2.5e-4
    margin: float = 0.03
    land_events: bool = False
    event_dt: float | None = None

    def landing(self, f: float | None, dt: float) -> float | None:
        """The step to take instead of a step ``dt`` that holds a valve event at the fraction ``f`` of it (None:
        unknown): None (keep it) once ``dt <= event_dt``; else ``f dt`` but at least ``event_dt`` (an opening
        extrapolated from its closed side: the step ends at it or holds it in ``event_dt``), or half the step where
        ``f`` is unknown or at the step's end (bisection: the event lies in the half taken or in the next one)."""
        if dt <= self.event_dt * (1.0 + 1e-9):
            return None
        return 0.5 * dt if f is None or f >= 0.9 else max(f * dt, self.event_dt)

    def __post_init__(self):
        if not (0 < self.dt_min <= self.dt_active <= self.dt_passive):
            raise ConfigError(
                "time stepping needs 0 < dt_min <= dt_active <= dt_passive "
                f"(got {self.dt_min}, {self.dt_active}, {self.dt_passive})"
            )
        if self.event_dt is None:
            self.event_dt = max(self.dt_active / 8.0, self.dt_min)
        if not self.dt_min <= self.event_dt <= self.dt_active:
            raise ConfigError(f"event_dt must lie in [dt_min, dt_active] (got {self.event_dt})")
