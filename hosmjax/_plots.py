"""Plots of simulated datasets.

Figures are `matplotlib.figure.Figure` objects made without pyplot (`new_figure`): no
backend is chosen and no global state is touched, so importing hosmjax changes no
matplotlib setting, plotting works headless, and a figure is freed when it is no longer
referenced. Show one in a notebook by returning it, or save it with `save_figure`.
"""

from __future__ import annotations

import matplotlib
import numpy as np
import xarray as xr
from matplotlib.figure import Figure

OUTPUT_LABELS = {"x0": "$x_0$", "y0": "$y_0$", "z0": "$z_0$", "psi": r"$\psi$"}


def new_figure(nrows: int = 1, ncols: int = 1, *, figsize=None, **subplots_kw):
    """A figure (constrained layout) and its axes, `Figure.subplots(nrows, ncols, ...)`."""
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.subplots(nrows, ncols, **subplots_kw)


def colormap(name: str):
    """A registered matplotlib colour map by name."""
    return matplotlib.colormaps[name]


def thin(n: int, max_points: int = 2000) -> slice:
    """A stride that keeps at most `max_points` samples for drawing (not for computing)."""
    return slice(None, None, max(1, int(np.ceil(n / max_points))))


def plot_overview(ds: xr.Dataset, case=0, title: str | None = None):
    """Four panels of one case: tracking errors, estimation errors (log scale), rotor forces,
    and the disturbance estimate against the lumped ground truth."""
    c = ds.isel(case=case) if isinstance(case, int) else ds.sel(case=case)
    t = c.time.values
    s = thin(t.size)
    fig, axes = new_figure(2, 2, figsize=(10, 6.5), sharex=True)
    ax = axes[0, 0]
    for o in c.output.values:
        ax.plot(t[s], c.tracking_error.sel(output=o).values[s], label=OUTPUT_LABELS[o], lw=1)
    ax.set_ylabel("tracking error [m, rad]")
    ax.legend(ncols=4, fontsize=8)
    ax = axes[0, 1]
    err = np.abs(c.estimate - c.true_derivative)
    for k, o in ((1, "x0"), (2, "x0"), (3, "x0"), (1, "psi")):
        lab = f"{OUTPUT_LABELS[o]} derivative {k}"
        ax.semilogy(t[s], np.maximum(err.sel(order=k, output=o).values[s], 1e-12), label=lab, lw=1)
    ax.set_ylabel("|estimation error|")
    ax.legend(fontsize=8)
    ax = axes[1, 0]
    for r in c.rotor.values:
        ax.plot(t[s], c.rotor_forces.sel(rotor=r).values[s], label=f"${r[0]}_{r[1]}$", lw=1)
    ax.set_ylabel("rotor force [N]")
    ax.set_xlabel("time [s]")
    ax.legend(ncols=4, fontsize=8)
    ax = axes[1, 1]
    for o, col in zip(c.output.values, ("C0", "C1", "C2", "C3"), strict=True):
        ax.plot(t[s], c.lumped_disturbance.sel(output=o).values[s], color=col, lw=1.5, alpha=0.5)
        ax.plot(
            t[s], c.disturbance_estimate.sel(output=o).values[s], color=col, lw=0.8, ls="--",
            label=OUTPUT_LABELS[o],
        )  # fmt: skip
    ax.set_ylabel("disturbance [m/s$^4$, rad/s$^2$]")
    ax.set_xlabel("time [s]")
    ax.legend(title="estimate (dashed) vs truth", fontsize=8, title_fontsize=8, ncols=2)
    name = str(c.case.values)
    fig.suptitle(title or f"closed loop, {name}")
    return fig


def save_figure(fig, path_stem, formats=("png", "pdf"), dpi=150):
    """Save `fig` as `path_stem.png` and `.pdf`; returns the paths."""
    paths = []
    for fmt in formats:
        p = f"{path_stem}.{fmt}"
        fig.savefig(p, dpi=dpi)
        paths.append(p)
    return paths
