"""Figures of the calibration (SPEC 8): the Klotz fit and the activation inverse (matplotlib, Agg)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from heartpatch.output import save_figure
from heartpatch.units import KPA_TO_MMHG, MM3_TO_ML

if TYPE_CHECKING:
    from heartpatch.calibration.activation import ActivationFit
    from heartpatch.calibration.passive import PassiveFit


def plot_passive_fit(fit: PassiveFit, path: Path) -> Path:
    """Target (Klotz) and fitted PV curves in mL, mmHg."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    colors = {"LV": "tab:red", "RV": "tab:blue"}
    p_max = max(e.edp_mmhg for e in fit.targets.ed.values()) * 1.15
    lv = fit.targets.ed["LV"]
    pp = np.linspace(0.0, p_max, 200)
    ax.plot(fit.targets.lv_edpvr(pp), pp, "k--", lw=1.2, label="LV target EDPVR")
    for c, e in fit.targets.ed.items():
        ax.plot(
            fit.curve[f"V_{c}"] * MM3_TO_ML,
            fit.curve[f"p_{c}"] * KPA_TO_MMHG,
            "o-",
            ms=3,
            color=colors[c],
            label=f"{c} fitted",
        )
        ax.plot([e.edv_ml], [e.edp_mmhg], "*", ms=12, color=colors[c], mec="k", label=f"{c} ED target")
    cp = fit.curve_points
    ax.plot(cp["V_target"] * MM3_TO_ML, cp["p_LV"] * KPA_TO_MMHG, "kx", label="LV fit points")
    prm = fit.parameters
    ax.set_title(
        f"Klotz fit: k_LV {prm.linear_scale:.3g}, k_RV {prm.rv_scale:.3g}, k_e {prm.exponential_scale:.3g}", fontsize=10
    )
    ax.set_xlabel("cavity volume [mL]")
    ax.set_ylabel("pressure [mmHg]")
    ax.set_ylim(0, p_max)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.text(0.02, 0.97, f"LV ED {lv.edv_ml:g} mL @ {lv.edp_mmhg:g} mmHg", transform=ax.transAxes, va="top", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, dpi=120)


def plot_activation_fit(fit: ActivationFit, path: Path, coupled: dict | None = None) -> Path:
    """alpha(t), and achieved vs target pressure and volume per ventricle (mmHg, mL); optionally a coupled run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tg = fit.targets
    cav = list(fit.alpha)
    fig, axes = plt.subplots(3, len(cav), figsize=(5 * len(cav), 8.5), sharex=True, squeeze=False)
    for j, c in enumerate(cav):
        ax = axes[0, j]
        ax.plot(fit.t, fit.alpha[c], "-", color="tab:green")
        cl = fit.clamped[c]
        if cl.any():
            ax.plot(fit.t[cl], fit.alpha[c][cl], "rx", ms=4, label="clamped at 0")
            ax.legend(fontsize=8)
        ax.set_ylabel(f"alpha_{c} [kPa]")
        ax.set_title(c)
        for i, (q, unit, conv) in enumerate((("p", "mmHg", KPA_TO_MMHG), ("V", "mL", MM3_TO_ML)), start=1):
            ax = axes[i, j]
            ax.plot(tg.t, getattr(tg, q)[c] * conv, "k-", lw=2.5, alpha=0.35, label="target")
            ax.plot(fit.t, getattr(fit, q)[c] * conv, "-", lw=1.2, label="inverse (3D)")
            if coupled is not None:
                ax.plot(coupled["t"], coupled[f"{q}_{c}"] * conv, "--", lw=1.2, label="coupled run")
            ax.set_ylabel(f"{q}_{c} [{unit}]")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        axes[-1, j].set_xlabel("t [s]")
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)
