"""The report's figures: PV loops by group, metrics and fractional recovery against the patch activation
(matplotlib), fiber stretch lambda_f at t = fiber_stretch_time * T (pyvista, off screen) (SPEC 9, 10)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from heartpatch.output import save_figure
from heartpatch.report.findings import FR_METRICS, LABELS, UNITS, fractional_recoveries
from heartpatch.report.results import VariantResult
from heartpatch.study.spec import Study, Variant
from heartpatch.units import KPA_TO_MMHG, MM3_TO_ML


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    return save_figure(fig, path, dpi=110)


def pv_loop(traces: dict[str, np.ndarray], chamber: str) -> tuple[np.ndarray, np.ndarray]:
    """Volume [mL] and pressure [mmHg] of ``chamber`` ("LV", "RV") from traces in solver units (mm^3, kPa)."""
    return traces[f"V_{chamber}"] * MM3_TO_ML, traces[f"p_{chamber}"] * KPA_TO_MMHG


def plot_pv_groups(study: Study, results: dict[str, VariantResult], fig_dir: Path) -> dict[str, Path]:
    """LV and RV PV loops of each group's variants, with the healthy case and the members' references dashed."""
    plt = _plt()
    groups: dict[str, list[str]] = {}
    for n, v in study.variants.items():
        for g in v.groups:
            groups.setdefault(g, []).append(n)
    cache: dict[str, dict | None] = {}

    def traces(n):
        if n not in cache:
            cache[n] = results[n].run.last_cycle_traces() if results[n].state == "done" else None
        return cache[n]

    out = {}
    for g, members in groups.items():
        refs = [study.healthy] if study.healthy else []
        refs += [study.variants[n].reference for n in members if study.variants[n].reference]
        refs = [r for r in dict.fromkeys(refs) if r not in members]
        drawn = [n for n in members + refs if traces(n) is not None]
        if not drawn:
            continue
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
        colours = plt.cm.viridis(np.linspace(0.0, 0.9, max(1, len(members))))
        for ax, c in zip(axes, ("LV", "RV"), strict=True):
            for i, n in enumerate(members):
                tr = traces(n)
                if tr is not None:
                    ax.plot(*pv_loop(tr, c), color=colours[i], lw=1.8, label=study.variants[n].label)
            for j, n in enumerate(refs):
                tr = traces(n)
                if tr is not None:
                    style = "-" if n == study.healthy else "--"
                    ax.plot(
                        *pv_loop(tr, c),
                        style,
                        color="black" if j == 0 else "0.5",
                        lw=1.2,
                        label=study.variants[n].label,
                    )
            ax.set_xlabel(f"{c} volume [mL]")
            ax.set_ylabel(f"{c} pressure [mmHg]")
            ax.grid(alpha=0.3)
        axes[0].legend(fontsize=8, loc="upper right")
        fig.suptitle(study.groups.get(g, g))
        fig.tight_layout()
        out[g] = _save(fig, fig_dir / f"pv_{g}.png")
    return out


def _activation_series(study: Study, values: dict) -> dict[str, list[Variant]]:
    """Patched variants with values, as series differing only in activation (label -> sorted variants)."""
    series: dict[str, list[Variant]] = {}
    for n, v in study.variants.items():
        t = v.traits
        if t.patch is None or n not in values:
            continue
        label = f"{t.patch} {t.fibers}" if t.patch == "transmural" else f"surface, {t.morphology}"
        if t.stiffness != 1.0:
            label += f", stiffness x{t.stiffness:g}"
        series.setdefault(label, []).append(v)
    return {k: sorted(s, key=lambda v: v.traits.activation) for k, s in series.items()}


def _u(unc: dict, name: str, metric: str) -> float:
    """The error bar of one value: its uncertainty, 0 (no bar) where unknown."""
    u = unc.get(name, {}).get(metric)
    return 0.0 if u is None else u


_LINESTYLES = ("-", "--", ":", "-.", (0, (5, 1)), (0, (3, 1, 1, 1)))


def plot_metrics_vs_activation(study: Study, values: dict, path: Path, unc: dict | None = None) -> Path | None:
    """LV SV, SW, EF and peak pressure against patch activation, one line per series; references as lines.
    ``unc`` (name -> metric -> u, None where unknown): error bars of +-u, and a band for the references."""
    series = _activation_series(study, values)
    if not series:
        return None
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    refs = [n for n, v in study.variants.items() if v.traits.patch is None and n in values]
    for ax, m in zip(axes.ravel(), FR_METRICS, strict=True):
        for i, (label, s) in enumerate(series.items()):
            yerr = None if unc is None else [_u(unc, v.name, m) for v in s]
            ax.errorbar(
                [100 * v.traits.activation for v in s],
                [values[v.name][m] for v in s],
                yerr=yerr,
                fmt="o",
                ls=_LINESTYLES[i % len(_LINESTYLES)],
                capsize=2,
                label=label,
            )
        for j, n in enumerate(refs):
            colour = ("black", "0.4", "0.7")[min(j, 2)]
            ax.axhline(values[n][m], color=colour, lw=1, ls=(":" if j else "-"), label=study.variants[n].label)
            if unc is not None and _u(unc, n, m) > 0:
                ax.axhspan(values[n][m] - _u(unc, n, m), values[n][m] + _u(unc, n, m), color=colour, alpha=0.1)
        ax.set_xlabel("patch activation [% of healthy]")
        ax.set_ylabel(f"LV {LABELS[m]}" + (f" [{UNITS[m]}]" if UNITS[m] else ""))
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{study.name}: LV function against patch activation")
    fig.tight_layout()
    return _save(fig, path)


def plot_recovery_vs_activation(study: Study, values: dict, path: Path, paper: dict | None = None) -> Path | None:
    """FR of SV, SW, EF, peak pressure against activation: transmural and surface panels (colour = metric,
    line style = series), this model on top and, if given, the paper's Table 3 below (as in its Fig. 6)."""
    rows = [("this model", values)] + ([("paper, Table 3", paper)] if paper else [])
    fr_rows = []
    for title, vals in rows:
        fr, series = fractional_recoveries(study, vals), _activation_series(study, vals)
        if any(fr[v.name][m] is not None for s in series.values() for v in s for m in FR_METRICS):
            fr_rows.append((title, vals, fr, series))
    if not fr_rows:
        return None
    plt = _plt()
    colours = dict(zip(FR_METRICS, ("tab:blue", "tab:orange", "tab:green", "tab:red"), strict=True))
    fig, axes = plt.subplots(len(fr_rows), 2, figsize=(11, 4.2 * len(fr_rows)), squeeze=False)
    for r, (title, _vals, fr, series) in enumerate(fr_rows):
        for c, kind in enumerate(("transmural", "surface")):
            ax = axes[r, c]
            i = 0
            for label, s in series.items():
                if not label.startswith(kind):
                    continue
                for m in FR_METRICS:
                    ys = [fr[v.name][m] for v in s]
                    if all(y is None for y in ys):
                        continue
                    ax.plot(
                        [100 * v.traits.activation for v in s],
                        [np.nan if y is None else y for y in ys],
                        "o",
                        color=colours[m],
                        ls=_LINESTYLES[i % len(_LINESTYLES)],
                        ms=4,
                        label=f"{LABELS[m]}, {label}",
                    )
                i += 1
            ax.axhline(0.0, color="0.5", lw=0.8)
            ax.set_title(f"{kind} patches ({title})")
            ax.set_xlabel("patch activation [% of healthy]")
            ax.set_ylabel("fractional recovery")
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    return _save(fig, path)


# -------------------------------------------------------------------------------------------------------------
# fiber stretch at t = 0.2 T
# -------------------------------------------------------------------------------------------------------------
def _infarct_view(grids: dict[str, object]) -> np.ndarray:
    """Unit view direction from the long axis (z) towards the centroid of the infarct / patch cells."""
    for g in grids.values():
        if "region" in g.cell_data and np.any(np.asarray(g.cell_data["region"]) > 0):
            c = g.cell_centers().points[np.asarray(g.cell_data["region"]) > 0].mean(axis=0)
            d = np.array([c[0], c[1], 0.0]) - np.array([*g.center[:2], 0.0])
            if np.linalg.norm(d) > 1e-9:
                return d / np.linalg.norm(d)
    return np.array([0.0, -1.0, 0.0])


def render_fiber_stretch(
    study: Study, results: dict[str, VariantResult], fig_dir: Path
) -> tuple[dict[str, Path], list[str]]:
    """lambda_f at ``study.fiber_stretch_time`` of the selected variants (deformed, seen from the infarct, and a
    long-axis section through it), one PNG each with a common colour range; the healthy shape in light grey.

    Returns (pictures, notes about variants that could not be drawn).
    """
    import pyvista as pv

    f = study.fiber_stretch_time
    grids, notes = {}, []
    for n in study.fiber_stretch:
        r = results.get(n)
        if r is None or r.state != "done":
            notes.append(f"{study.variants[n].label}: no finished result")
            continue
        snap = r.run.last_snapshot(f)
        if snap is None:
            notes.append(f"{study.variants[n].label}: no field snapshot at t = {f:g} T ({r.run.snapshot_pattern(f)})")
            continue
        g = pv.read(str(snap))
        if "displacement" in g.point_data:
            g = g.warp_by_vector("displacement")
        if "lambda_f" not in g.cell_data and "lambda_f" not in g.point_data:
            notes.append(f"{study.variants[n].label}: {snap.name} has no lambda_f")
            continue
        grids[n] = g
    if not grids:
        return {}, notes
    lam = np.concatenate([np.asarray(g["lambda_f"]).ravel() for g in grids.values()])
    clim = (float(np.percentile(lam, 2)), float(np.percentile(lam, 98)))
    view = _infarct_view(grids)
    healthy = grids.get(study.healthy) if study.healthy else None
    out = {}
    for n, g in grids.items():
        p = pv.Plotter(off_screen=True, window_size=(1200, 560), shape=(1, 2))
        p.set_background("white")
        size = float(np.ptp(g.points, axis=0).max())
        centre = np.asarray(g.center)
        section = np.cross([0.0, 0.0, 1.0], view)
        for col, (title, normal, cut) in enumerate(
            (
                ("epicardium, seen from the infarct", view, False),
                ("long-axis section through the infarct", section, True),
            )
        ):
            p.subplot(0, col)
            p.add_text(f"{study.variants[n].label}: {title}", font_size=10, color="black")
            mesh = g.clip(normal=normal, origin=centre) if cut else g.extract_surface(algorithm=None)
            p.add_mesh(
                mesh,
                scalars="lambda_f",
                cmap="coolwarm",
                clim=clim,
                scalar_bar_args={"title": "fiber stretch", "color": "black"},
            )
            if healthy is not None and n != study.healthy:  # the healthy shape, traced in light grey
                outline = healthy.clip(normal=normal, origin=centre) if cut else healthy
                p.add_mesh(outline.extract_feature_edges(), color="lightgrey", line_width=1)
            p.camera_position = [tuple(centre + 1.8 * size * normal), tuple(centre), (0.0, 0.0, 1.0)]
            p.reset_camera()
        path = fig_dir / f"fiber_stretch_{n}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        p.screenshot(str(path))
        p.close()
        out[n] = path
    return out, notes
