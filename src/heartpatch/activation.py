"""Active-stress timing alpha_LV(t), alpha_RV(t) (SPEC 6).

``alpha(t)`` is uniform in each ventricle (the local activation fraction of infarct / border zone / patch
multiplies it, :mod:`heartpatch.tissue`). It is stored as a periodic table over one cycle and linearly
interpolated. The calibration (SPEC 8) finds the table that makes the healthy 3D heart reproduce target
pressure and volume traces; until a calibrated table is given, :func:`default_activation` provides a smooth
twitch of the same timing as the 0D ventricles' elastance ``y_v(t)`` (SPEC 7), scaled to a peak value per
ventricle. That default is a documented starting shape, not a calibrated result.

:class:`SystolicTwitch` is the parametric shape of the paper calibration (SPEC 8: "alpha is zero outside
systole"): a raised-cosine rise from the onset to the peak and a quarter-cosine relaxation that reaches zero at
``t_off`` (one time, or one per ventricle) with a finite slope, exactly zero from ``t_off`` to the next onset.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from heartpatch.errors import ConfigError


@dataclass(frozen=True)
class ActivationTable:
    """Periodic tables of alpha (kPa) per ventricle over one cycle of period ``T`` (s).

    Attributes
    ----------
    t : array
        Increasing times in [0, T].
    alpha : dict
        ``{"LV": array, "RV": array}`` in kPa, same length as ``t``.
    T : float
        Cycle period (s).
    source : str
        How the table was obtained (e.g. "default twitch", "calibrated: <record>").
    """

    t: np.ndarray
    alpha: dict
    T: float
    source: str = "table"

    def __post_init__(self):
        t = np.asarray(self.t, dtype=float)
        if t.ndim != 1 or t.size < 2 or np.any(np.diff(t) <= 0):
            raise ConfigError("activation table: times must be a strictly increasing list of >= 2 values")
        if t[0] < 0 or t[-1] > self.T + 1e-12:
            raise ConfigError(f"activation table: times must lie in [0, T = {self.T}] s")
        for name, a in self.alpha.items():
            a = np.asarray(a, dtype=float)
            if a.shape != t.shape:
                raise ConfigError(f"activation table: alpha_{name} has {a.size} values for {t.size} times")
            if np.any(a < 0) or not np.all(np.isfinite(a)):
                raise ConfigError(f"activation table: alpha_{name} must be finite and >= 0 kPa")

    def __call__(self, t: float, ventricle: str) -> float:
        """alpha of ``ventricle`` at time ``t`` (periodic in T), kPa."""
        tm = float(t) % self.T
        return float(np.interp(tm, self.t, self.alpha[ventricle], period=self.T))

    def scaled(self, factors: dict) -> ActivationTable:
        """A copy with each ventricle's alpha multiplied by ``factors[ventricle]``."""
        return ActivationTable(
            self.t, {k: np.asarray(v) * factors.get(k, 1.0) for k, v in self.alpha.items()}, self.T, self.source
        )

    def write_csv(self, path: str | Path) -> Path:
        path = Path(path)
        names = list(self.alpha)
        tmp = path.with_suffix(path.suffix + ".tmp")
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["t_s"] + [f"alpha_{n}_kPa" for n in names])
            for i, ti in enumerate(self.t):
                w.writerow([f"{ti:.8g}"] + [f"{self.alpha[n][i]:.8g}" for n in names])
        tmp.replace(path)
        return path

    @classmethod
    def read_csv(cls, path: str | Path, T: float, source: str | None = None) -> ActivationTable:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"activation table not found: {path}")
        with open(path) as fh:
            rows = list(csv.reader(fh))
        header, data = rows[0], np.array(rows[1:], dtype=float)
        alpha = {}
        for j, name in enumerate(header[1:], start=1):
            key = name.removeprefix("alpha_").removesuffix("_kPa")
            alpha[key] = data[:, j]
        return cls(data[:, 0], alpha, T, source or f"table {path.name}")


def twitch(t, t_ed: float, t_es: float, T: float):
    """The 0D ventricles' activation shape y_v(t) of SPEC 7: a raised cosine on [t_ed, t_ed + 1.8 (t_es - t_ed)]."""
    tm = np.mod(t, T)
    width = 1.8 * (t_es - t_ed)
    s = (tm - t_ed) / width
    return np.where((s >= 0) & (s <= 1), 0.5 * (1 - np.cos(2 * np.pi * s)), 0.0)


def default_activation(
    alpha_max_lv: float = 100.0,
    alpha_max_rv: float = 60.0,
    t_ed: float = 0.2,
    t_es: float = 0.53,
    T: float = 1.0,
    n: int = 201,
) -> ActivationTable:
    """Default (uncalibrated) alpha(t): the SPEC 7 twitch scaled to ``alpha_max`` per ventricle (kPa).

    The peak values are order-of-magnitude estimates for the paper's law (whose length dependence
    ``tanh^2(3.75 (lambda_f - 0.8))`` is ~0.4 at lambda_f = 1), to be replaced by the calibrated table
    (SPEC 8) once available.
    """
    if not (0 <= t_ed < t_es < T):
        raise ConfigError(f"activation timing needs 0 <= t_ed < t_es < T (got {t_ed}, {t_es}, {T})")
    if t_ed + 1.8 * (t_es - t_ed) > T:
        raise ConfigError("activation: the twitch t_ed + 1.8 (t_es - t_ed) must end within the period T")
    t = np.linspace(0.0, T, n)
    y = twitch(t, t_ed, t_es, T)
    return ActivationTable(t, {"LV": alpha_max_lv * y, "RV": alpha_max_rv * y}, T, "default twitch (uncalibrated)")


@dataclass(frozen=True)
class SystolicTwitch:
    """alpha(t) exactly zero outside systole (SPEC 8): onset ``t_on``, peak at ``t_peak``, zero again at ``t_off``.

    ``alpha_c(t) = peak_c * s_c(t)`` with ``s_c = 0.5 (1 - cos(pi (t - t_on) / (t_peak - t_on)))`` on the rise
    [t_on, t_peak], ``s_c = cos(pi/2 (t - t_peak) / (t_off_c - t_peak))`` on the relaxation [t_peak, t_off_c] and
    ``s_c = 0`` elsewhere in the period (times modulo ``T``). The relaxation ends with a finite slope (a quarter
    cosine, not a raised cosine whose slow quadratic tail would carry active tension into early filling).

    ``t_off`` is one time for both ventricles (the shape of the calibrations stored before per-ventricle ends
    existed) or ``{"LV": s, "RV": s}``: each ventricle's relaxation then ends at its own time (SPEC 6: alpha is
    separate for LV and RV), the onset and the peak staying common. A dict with equal entries is the one-time
    shape.

    Attributes
    ----------
    peak : ``{"LV": kPa, "RV": kPa}``.
    t_on, t_peak : s, ``0 <= t_on < t_peak``.
    t_off : s, or ``{"LV": s, "RV": s}``; every end ``t_peak < t_off_c <= T``.
    T : period (s).
    """

    peak: dict
    t_on: float = 0.2
    t_peak: float = 0.38
    t_off: float | dict = 0.6
    T: float = 1.0

    def __post_init__(self):
        ends = self.t_off.values() if isinstance(self.t_off, dict) else [self.t_off]
        for t_off in ends:
            if not (0.0 <= self.t_on < self.t_peak < t_off <= self.T):
                raise ConfigError(
                    f"systolic twitch needs 0 <= t_on < t_peak < t_off <= T (got {self.t_on}, {self.t_peak}, "
                    f"{t_off}, {self.T})"
                )
        if isinstance(self.t_off, dict):
            missing = sorted(set(self.peak) - set(self.t_off))
            if missing:
                raise ConfigError(f"systolic twitch: per-ventricle t_off has no entry for {', '.join(missing)}")
        for name, v in self.peak.items():
            if not (np.isfinite(v) and v >= 0.0):
                raise ConfigError(f"systolic twitch: peak_{name} must be finite and >= 0 kPa, got {v!r}")

    @property
    def per_ventricle(self) -> bool:
        """Whether the relaxation ends differ between the ventricles."""
        return isinstance(self.t_off, dict) and len(set(self.t_off.values())) > 1

    def end(self, ventricle: str | None = None) -> float:
        """The end of the relaxation of ``ventricle`` (s); ``None`` only for one common ``t_off``."""
        if not isinstance(self.t_off, dict):
            return float(self.t_off)
        if ventricle is None:
            if len(set(self.t_off.values())) == 1:
                return float(next(iter(self.t_off.values())))
            raise ConfigError("systolic twitch with per-ventricle t_off: name the ventricle ('LV' or 'RV')")
        return float(self.t_off[ventricle])

    def ends(self) -> dict:
        """``{ventricle: t_off}`` for every ventricle of ``peak``."""
        return {c: self.end(c) for c in self.peak}

    def shape(self, t, ventricle: str | None = None):
        """The normalised shape s_c(t) in [0, 1] (1 at ``t_peak``)."""
        t_off = self.end(ventricle)
        tm = np.mod(np.asarray(t, dtype=float), self.T)
        rise = (tm >= self.t_on) & (tm < self.t_peak)
        fall = (tm >= self.t_peak) & (tm < t_off)
        s = np.zeros_like(tm)
        s[rise] = 0.5 * (1.0 - np.cos(np.pi * (tm[rise] - self.t_on) / (self.t_peak - self.t_on)))
        s[fall] = np.cos(0.5 * np.pi * (tm[fall] - self.t_peak) / (t_off - self.t_peak))
        return s

    def value(self, t: float, ventricle: str | None = None) -> float:
        """s_c(t) at one time (the scalar path of :meth:`shape`, for time stepping)."""
        t_off = self.end(ventricle)
        tm = float(t) % self.T
        if self.t_on <= tm < self.t_peak:
            return 0.5 * (1.0 - math.cos(math.pi * (tm - self.t_on) / (self.t_peak - self.t_on)))
        if self.t_peak <= tm < t_off:
            return math.cos(0.5 * math.pi * (tm - self.t_peak) / (t_off - self.t_peak))
        return 0.0

    def __call__(self, t, ventricle: str):
        """alpha of ``ventricle`` [kPa] at ``t`` (a scalar or an array)."""
        if np.ndim(t) == 0:
            return self.peak[ventricle] * self.value(t, ventricle)
        return self.peak[ventricle] * self.shape(t, ventricle)

    def table(self, dt: float = 1e-3, source: str = "systolic twitch") -> ActivationTable:
        """The shape sampled every ``dt`` on [0, T] with the breakpoints included (every ventricle's ``t_off``:
        linear interpolation between samples keeps each exactly zero outside [t_on, t_off_c])."""
        n = int(round(self.T / dt))
        grid = np.linspace(0.0, self.T, n + 1)
        breaks = np.array([self.t_on, self.t_peak, *self.ends().values()])
        # a breakpoint on the grid (up to rounding) replaces its grid point: no two times closer than 1e-9 s
        near = np.abs(grid[:, None] - breaks[None, :]).min(axis=1) < 1e-9
        t = np.union1d(grid[~near], breaks)
        return ActivationTable(t, {c: p * self.shape(t, c) for c, p in self.peak.items()}, self.T, source)
