"""Time steps of the coupled heartbeat (SPEC 7): the phase step sizes and the landing on valve openings.

``dt_active`` while the ventricles contract and relax (the activation window plus margins, where the valves open
and close), ``dt_passive`` in diastole, ``dt_min`` the smallest step of the cut-back after a failed step. With
``land_openings``, a step in which a valve opened is taken again, ending at the opening: an opening makes the valve
flow jump (the ventricle joins its outflow or inflow compartment), and a step across a jump integrates it to first
order only (:meth:`heartpatch.circulation.SysPulModel.opening_fraction` locates it).
"""

from __future__ import annotations

from dataclasses import dataclass

from heartpatch.errors import ConfigError


class ValveOpening(Exception):
    """A step crossed a valve opening: take it again with ``dt``, to end at the opening
    (:meth:`heartpatch.heartbeat.CoupledHeartbeat.step`)."""

    def __init__(self, dt: float):
        self.dt = dt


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
    land_openings : bool
        Take a step in which a valve opened again, ending at the opening
        (:meth:`~heartpatch.circulation.SysPulModel.opening_fraction`; ``heartbeat.valve_openings = "land"``).
    """

    dt_active: float = 5e-3
    dt_passive: float = 2e-2
    dt_min: float = 2.5e-4
    margin: float = 0.03
    land_openings: bool = False

    def landing(self, f: float | None, dt: float) -> float | None:
        """The step to take again instead of a step ``dt`` across a valve opening, which extrapolates to the fraction
        ``f`` of it (None: unknown): ``f dt``, or half the step where the extrapolation says nothing or puts the
        opening at the step's end (it underestimates the opening as often as not, so the opening is bracketed
        step by step); None (keep the step) if the opening lies within the first tenth of the step already, or
        the landing would be shorter than ``dt_min``."""
        f = 0.5 if f is None or f >= 0.9 else f
        return f * dt if f >= 0.1 and f * dt >= self.dt_min else None

    def __post_init__(self):
        if not (0 < self.dt_min <= self.dt_active <= self.dt_passive):
            raise ConfigError(
                "time stepping needs 0 < dt_min <= dt_active <= dt_passive "
                f"(got {self.dt_min}, {self.dt_active}, {self.dt_passive})"
            )
