"""The Klotz end-diastolic pressure-volume relationship (Klotz et al. 2006), the passive target (SPEC 8).

From one measured end-diastolic point (EDV_m, EDP_m) the Klotz EDPVR is

.. math::

    V_0 = V_m (0.6 - 0.006 P_m),\\qquad V_{30} = V_0 + \\frac{V_m - V_0}{(P_m / A_n)^{1/B_n}},\\qquad
    P(V) = A_n \\Big(\\frac{V - V_0}{V_{30} - V_0}\\Big)^{B_n}

with A_n = 27.78 mmHg, B_n = 2.76 (P in mmHg, V in mL).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from heartpatch.errors import ConfigError

KLOTZ_A_N = 27.78
"""Klotz et al. 2006 normalised-curve coefficient A_n [mmHg]."""
KLOTZ_B_N = 2.76
"""Klotz et al. 2006 normalised-curve exponent B_n [-]."""


def klotz_v0_v30(EDV_m: float, EDP_m: float) -> tuple[float, float]:
    """Klotz's V_0 and V_30 [mL] from one end-diastolic point (SPEC 8).

    ``V0 = V_m (0.6 - 0.006 P_m)``, ``V30 = V0 + (V_m - V0) / (P_m / A_n)^(1/B_n)``.

    Parameters
    ----------
    EDV_m : float
        Measured end-diastolic volume [mL].
    EDP_m : float
        Measured end-diastolic pressure [mmHg], > 0.
    """
    if not (EDV_m > 0 and EDP_m > 0):
        raise ConfigError(f"Klotz EDPVR needs EDV > 0 mL and EDP > 0 mmHg (got {EDV_m}, {EDP_m})")
    V0 = EDV_m * (0.6 - 0.006 * EDP_m)
    if V0 <= 0:
        raise ConfigError(f"Klotz EDPVR: EDP = {EDP_m} mmHg gives V0 <= 0 (needs EDP < 100 mmHg)")
    V30 = V0 + (EDV_m - V0) / (EDP_m / KLOTZ_A_N) ** (1.0 / KLOTZ_B_N)
    return V0, V30


def klotz_curve(V, EDV_m: float, EDP_m: float):
    """Klotz EDPVR ``P(V) = A_n ((V - V0) / (V30 - V0))^B_n`` [mmHg] for volumes ``V`` [mL] (SPEC 8).

    ``P(V_m) = P_m`` exactly and ``P(V30) = A_n`` (Klotz named V30 after 30 mmHg; the normalised fit gives
    27.78 mmHg there). Below V0 the pressure is 0.
    """
    V0, V30 = klotz_v0_v30(EDV_m, EDP_m)
    x = np.clip((np.asarray(V, dtype=float) - V0) / (V30 - V0), 0.0, None)
    return KLOTZ_A_N * x**KLOTZ_B_N


def klotz_volume(P, EDV_m: float, EDP_m: float):
    """Inverse of :func:`klotz_curve`: ``V(P) = V0 + (V30 - V0) (P / A_n)^(1/B_n)`` [mL] for ``P`` [mmHg] >= 0."""
    V0, V30 = klotz_v0_v30(EDV_m, EDP_m)
    P = np.clip(np.asarray(P, dtype=float), 0.0, None)
    return V0 + (V30 - V0) * (P / KLOTZ_A_N) ** (1.0 / KLOTZ_B_N)


@dataclass(frozen=True)
class EDPoint:
    """An end-diastolic point: volume ``edv_ml`` [mL] at pressure ``edp_mmhg`` [mmHg]."""

    edv_ml: float
    edp_mmhg: float

    def __post_init__(self):
        if not (self.edv_ml > 0 and self.edp_mmhg > 0):
            raise ConfigError(f"an end-diastolic point needs EDV > 0 mL and EDP > 0 mmHg (got {self})")


DEFAULT_ED = {"LV": EDPoint(200.0, 12.0), "RV": EDPoint(160.0, 5.0)}
"""Default ED targets of the default (dilated post-MI) heart.

LV: 200 mL at 12 mmHg - a dilated LV (the paper's healthy row, SV 66.8 mL at EF 0.31, implies EDV = 214 mL) with a
mildly raised filling pressure, as after an infarct. RV: 160 mL at 5 mmHg - a normal adult RV (MRI reference
volumes of adult men are ~150-190 mL; normal RV end-diastolic pressure 2-8 mmHg), since the study's infarct is in
the LV. The geometry's unloaded cavities (133 / 119 mL on the coarse mesh) lie below both.
"""
