"""Figures 3-13 of the paper's section V, each drawn from one small dataset (``figNN.nc``)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

OUT_LAB = {"x0": "$x_0$", "y0": "$y_0$", "z0": "$z_0$", "psi": r"$\psi$"}
OUT_UNIT = {"x0": "m", "y0": "m", "z0": "m", "psi": "rad"}
DIST_UNIT = {"x0": "m/s$^4$", "y0": "m/s$^4$", "z0": "m/s$^4$", "psi": "rad/s$^2$"}
ORDER_NAME = {0: "", 1: "'", 2: "''", 3: "'''"}
DER_UNIT = {0: "m", 1: "m/s", 2: "m/s$^2$", 3: "m/s$^3$"}
READING_TITLE = {
    "literal": r"literal switch-on: $A = a\sin 0.1t$, $t\geq t_k$",
    "delayed": r"delayed switch-on: $A = a\sin 0.1(t-t_k)$",
}

plt.rcParams.update(
    {
        "font.size": 8,
        "axes.titlesize": 8,
        "axes.labelsize": 8,
        "legend.fontsize": 7,
        "xtick.labelsize": 7,
        "ytick.labelsize": 7,
        "lines.linewidth": 0.9,
        "axes.grid": True,
        "grid.alpha": 0.3,
    }
)

# The chattering signals' extremes over every sampling step of each logging block
# (`hosmjax.Signals`): the bands of Figs. 10-13 are drawn from them, not from the logged
# samples, which see the 250 Hz chattering stroboscopically at the 100 Hz logging rate.
_EXTREMES = {
    name: (f"{name}_min", f"{name}_max") for name in ("rotor_forces", "disturbance_estimate")
}

# Which cases and variables each figure needs (the figure's dataset keeps only these).
FIGURE_DATA = {
    "fig03": (["a-literal"], ["reference", "true_state"]),
    "fig04": (["a-literal", "a-literal-noisy"], ["estimate", "true_derivative"]),
    # the paper shows figures 5 to 11 under scenario (b) (section V, b))
    "fig05": (["b-literal"], ["estimate", "true_derivative"]),
    "fig06": (["b-literal"], ["estimate", "true_derivative"]),
    "fig07": (["b-literal"], ["estimate", "true_derivative"]),
    "fig08": (["b-literal", "b-delayed"], ["reference", "true_state", "tracking_error"]),
    "fig09": (["b-literal", "b-delayed"], ["tracking_error"]),
    "fig10": (["b-literal", "b-delayed"], ["rotor_forces", *_EXTREMES["rotor_forces"]]),
    "fig11": (
        ["b-literal", "b-delayed"],
        ["disturbance_estimate", *_EXTREMES["disturbance_estimate"], "lumped_disturbance"],
    ),
    "fig12": (["c-literal", "c-delayed"], ["rotor_forces", *_EXTREMES["rotor_forces"]]),
    "fig13": (
        ["c-literal", "c-delayed"],
        ["disturbance_estimate", *_EXTREMES["disturbance_estimate"], "lumped_disturbance"],
    ),
}
CAPTIONS = {
    "fig03": "Fig. 3: reference trajectories",
    "fig04": "Fig. 4: estimation errors",
    "fig05": "Fig. 5: $x_0$ and its derivatives",
    "fig06": "Fig. 6: $y_0$ and its derivatives",
    "fig07": "Fig. 7: $z_0$ and its derivatives",
    "fig08": r"Fig. 8: $\psi$ under (b)",
    "fig09": "Fig. 9: tracking errors under (b)",
    "fig10": "Fig. 10: rotor forces under (b)",
    "fig11": "Fig. 11: disturbance estimate under (b)",
    "fig12": "Fig. 12: rotor forces under (c)",
    "fig13": "Fig. 13: disturbance estimate under (c)",
}


def figure_dataset(main, name):
    """The subset of the ``main`` batch that figure `name` is drawn from."""
    cases, variables = FIGURE_DATA[name]
    ds = main[variables].sel(case=cases)
    ds.attrs = dict(main.attrs, figure=name, caption=CAPTIONS[name])
    return ds


def _thin(n, max_points=1500):
    return slice(None, None, max(1, int(np.ceil(n / max_points))))


def _extremes(ds, name, **sel):
    """The block extremes `(low, high)` of variable `name` (see `_EXTREMES`), selected."""
    missing = [v for v in _EXTREMES[name] if v not in ds]
    if missing:
        raise ValueError(
            f"the figure dataset lacks {', '.join(missing)} (the extremes of {name} over "
            "every sampling step); it was written by an older version: simulate again "
            "(without --redraw)"
        )
    return tuple(ds[v].sel(**sel).values for v in _EXTREMES[name])


def _envelope(ax, t, y, color, low, high, label=None, bins=700, lw=0.6):
    """Draw a chattering signal as a band from the extremes over every sampling step
    (`low`, `high`: per logged sample, the minimum and maximum over its logging block),
    binned, plus the bin mean of the logged samples `y`."""
    n = t.size
    if n <= 2 * bins:  # each sample's band covers its block: from it to the next sample
        ax.fill_between(t, low, high, step="post", color=color, alpha=0.3, lw=0)
        ax.plot(t, y, color=color, lw=lw, label=label)
        return
    edges = np.linspace(0, n, bins + 1).astype(int)
    spans = list(zip(edges[:-1], edges[1:], strict=True))
    tb = np.array([t[a:b].mean() for a, b in spans])
    lo = np.array([low[a:b].min() for a, b in spans])
    hi = np.array([high[a:b].max() for a, b in spans])
    mu = np.array([y[a:b].mean() for a, b in spans])
    ax.fill_between(tb, lo, hi, color=color, alpha=0.3, lw=0)
    ax.plot(tb, mu, color=color, lw=lw, label=label)


def _reading(case):
    return case.split("-")[1]


def _reading_title(case):
    return READING_TITLE[_reading(case)]


def _case_columns(ds, rows, height, title=_reading_title):
    """A figure of `rows` rows and one column per case of `ds`, each row sharing its y axis:
    every column titled `title(case)`, its bottom axes labelled with time."""
    fig, axes = plt.subplots(rows, len(ds.case.values), figsize=(7, height), sharex=True,
                             sharey="row", constrained_layout=True, squeeze=False)  # fmt: skip
    for j, case in enumerate(ds.case.values):
        axes[0, j].set_title(title(case))
        axes[-1, j].set_xlabel("time [s]")
    return fig, axes


def fig03(ds):
    c = ds.sel(case="a-literal")
    t = c.time.values
    s = _thin(t.size)
    fig = plt.figure(figsize=(7, 4.2), constrained_layout=True)
    gs = fig.add_gridspec(2, 3)
    ref = c.reference.sel(order=0)
    for i, o in enumerate(("x0", "y0", "z0", "psi")):
        ax = fig.add_subplot(gs[i // 2, i % 2])
        ax.plot(t[s], ref.sel(output=o).values[s], "k", label="reference")
        ax.plot(t[s], c.true_state.sel(state=o).values[s], "C1--", label="(a) response")
        ax.set_ylabel(f"{OUT_LAB[o]}, {OUT_LAB[o]}$_d$ [{OUT_UNIT[o]}]")  # response and reference
        ax.set_xlabel("time [s]")
        if i == 0:
            ax.legend(loc="lower left")
    ax = fig.add_subplot(gs[:, 2], projection="3d")
    ax.plot(ref.sel(output="x0").values, ref.sel(output="y0").values,
            -ref.sel(output="z0").values, "k")  # fmt: skip
    ax.set_xlabel("$x_d$ [m]")
    ax.set_ylabel("$y_d$ [m]")
    ax.set_zlabel("altitude $-z_d$ [m]")
    ax.set_title("path (z axis down: altitude $-z$)")
    fig.suptitle(CAPTIONS["fig03"] + " (z axis points down)")
    return fig


def fig04(ds):
    t = ds.time.values
    s = _thin(t.size)
    err = np.abs(ds.estimate - ds.true_derivative)
    fig, axes = _case_columns(ds, 4, 7.5, lambda case: "(a), measurement noise 1e-4 m, "
                              "1e-4 rad" if "noisy" in case else "(a), noise-free")  # fmt: skip
    for j, case in enumerate(ds.case.values):
        for i, o in enumerate(("x0", "y0", "z0", "psi")):
            ax = axes[i, j]
            orders = (0, 1) if o == "psi" else (0, 1, 2, 3)
            for k in orders:
                e = err.sel(case=case, output=o, order=k).values
                ax.semilogy(t[s], np.maximum(e[s], 1e-13), color=f"C{k}",
                            label=f"{OUT_LAB[o][:-1]}{ORDER_NAME[k]}$")  # fmt: skip
            ax.set_ylim(1e-13, 10)
            if j == 0:
                ax.set_ylabel(f"|error| of {OUT_LAB[o]} derivs\n[{OUT_UNIT[o]}/s$^k$]")
            ax.legend(ncols=4, loc="upper right", fontsize=6)
    fig.suptitle(CAPTIONS["fig04"] + r": $|\hat y^{(k)} - y^{(k)}|$ (log scale)")
    return fig


def _fig_derivs(ds, o, name):
    c = ds.sel(case="b-literal", output=o)
    t = c.time.values
    s = _thin(t.size)
    z = t <= 2.0
    fig, axes = plt.subplots(4, 2, figsize=(7, 6.5), constrained_layout=True,
                             gridspec_kw={"width_ratios": [2, 1]})  # fmt: skip
    for k in range(4):
        y = c.true_derivative.sel(order=k).values
        yh = c.estimate.sel(order=k).values
        for j, (tt, yy, yyh) in enumerate(((t[s], y[s], yh[s]), (t[z], y[z], yh[z]))):
            ax = axes[k, j]
            ax.plot(tt, yy, "k", lw=1.4, label="true")
            ax.plot(tt, yyh, "C3--", lw=0.9, label="estimated")
            if j == 0:
                ax.set_ylabel(f"{OUT_LAB[o][:-1]}{ORDER_NAME[k]}$ [{DER_UNIT[k]}]")
        if k == 0:
            axes[k, 0].legend(loc="upper right")
    axes[0, 0].set_title("whole run, scenario (b), literal reading")
    axes[0, 1].set_title("first 2 s (observer convergence)")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(CAPTIONS[name] + ": true and estimated")
    return fig


def fig05(ds):
    return _fig_derivs(ds, "x0", "fig05")


def fig06(ds):
    return _fig_derivs(ds, "y0", "fig06")


def fig07(ds):
    return _fig_derivs(ds, "z0", "fig07")


def fig08(ds):
    t = ds.time.values
    s = _thin(t.size)
    fig, axes = plt.subplots(2, 1, figsize=(3.5, 4.0), sharex=True, constrained_layout=True)
    axes[0].plot(t[s], ds.reference.sel(case=ds.case.values[0], order=0, output="psi")[s],
                 "k", lw=1.6, label=r"$\psi_d$")  # fmt: skip
    for j, case in enumerate(ds.case.values):
        axes[0].plot(t[s], ds.true_state.sel(case=case, state="psi").values[s], f"C{j}--",
                     label=rf"$\psi$, {_reading(case)}")  # fmt: skip
        axes[1].plot(t[s], ds.tracking_error.sel(case=case, output="psi").values[s], f"C{j}",
                     alpha=0.8, label=_reading(case))  # fmt: skip
    axes[0].set_ylabel(r"$\psi$ [rad]")
    axes[0].legend(loc="lower left", ncols=1)
    axes[1].set_ylabel(r"$\psi - \psi_d$ [rad]")
    axes[1].set_xlabel("time [s]")
    axes[1].legend(loc="upper right")
    fig.suptitle(CAPTIONS["fig08"])
    return fig


def fig09(ds):
    t = ds.time.values
    s = _thin(t.size)
    fig, axes = _case_columns(ds, 2, 4.2)
    for j, case in enumerate(ds.case.values):
        for i, o in enumerate(("x0", "y0", "z0")):
            axes[0, j].plot(t[s], ds.tracking_error.sel(case=case, output=o).values[s],
                            f"C{i}", label=f"$e_{{{o[0]}}}$")  # fmt: skip
        axes[1, j].plot(t[s], ds.tracking_error.sel(case=case, output="psi").values[s], "C3",
                        label=r"$e_\psi$")  # fmt: skip
        for ts in (10, 20, 40):
            for ax in axes[:, j]:
                ax.axvline(ts, color="0.5", lw=0.5, ls=":")
    axes[0, 0].set_ylabel("position error [m]")
    axes[1, 0].set_ylabel("yaw error [rad]")
    axes[0, 0].legend(loc="lower right", ncols=3)
    axes[1, 0].legend(loc="upper right")
    fig.suptitle(CAPTIONS["fig09"] + " (dotted: switch-on times 10, 20, 40 s)")
    return fig


def _clip_time(t) -> float:
    """Start of the time range the y limits are fitted to: 3 s, or half of a shorter run."""
    return min(3.0, 0.5 * float(t[-1]))


def _fig_forces(ds, name):
    t = ds.time.values
    clip = _clip_time(t)
    fig, axes = _case_columns(ds, 4, 6.5)
    for j, case in enumerate(ds.case.values):
        for i, r in enumerate(ds.rotor.values):
            ax = axes[i, j]
            f = ds.rotor_forces.sel(case=case, rotor=r).values
            f_lo, f_hi = _extremes(ds, "rotor_forces", case=case, rotor=r)
            _envelope(ax, t, f, f"C{i}", f_lo, f_hi,
                      label="logged-sample mean (band: min-max, every step)")
            if j == len(ds.case.values) - 1:  # rows share y: one range over every column
                late = t >= clip
                all_lo, all_hi = _extremes(ds, "rotor_forces", rotor=r)
                lo = np.nanpercentile(all_lo[:, late], 0.5)  # a failed case's band: NaN
                hi = np.nanpercentile(all_hi[:, late], 99.5)
                pad = 0.1 * (hi - lo) + 0.05
                ax.set_ylim(lo - pad, hi + pad)
            if j == 0:
                ax.set_ylabel(f"${r[0]}_{r[1]}$ [N]")
            if i == 0 and j == 0:
                ax.legend(loc="upper right")
            if i == 0 and t[-1] > 30:
                ins = ax.inset_axes([0.55, 0.08, 0.4, 0.35])
                z = (t >= 30) & (t <= 30.5)
                ins.fill_between(t[z], f_lo[z], f_hi[z], step="post", color=f"C{i}", alpha=0.3,
                                 lw=0)  # fmt: skip
                ins.plot(t[z], f[z], f"C{i}.-", ms=1.5, lw=0.5)
                ins.set_title("30-30.5 s: logged samples,\nband: min-max of the next 10 steps",
                              fontsize=5, pad=1)  # fmt: skip
                ins.tick_params(labelsize=5)
                ins.set_xticks([30.0, 30.25, 30.5])
    fig.suptitle(CAPTIONS[name] + " (logged every 10 ms)\n"
                 f"y range: 0.5-99.5 % of t > {clip:g} s; the literal reading's switch transients\n"
                 "are clipped (their size is in the claims report)", fontsize=10)
    return fig


def fig10(ds):
    return _fig_forces(ds, "fig10")


def fig12(ds):
    return _fig_forces(ds, "fig12")


def _fig_dist(ds, name):
    t = ds.time.values
    s = _thin(t.size)
    clip = _clip_time(t)
    fig, axes = _case_columns(ds, 4, 6.5)
    for j, case in enumerate(ds.case.values):
        for i, o in enumerate(ds.output.values):
            ax = axes[i, j]
            est = ds.disturbance_estimate.sel(case=case, output=o).values
            est_lo, est_hi = _extremes(ds, "disturbance_estimate", case=case, output=o)
            tru = ds.lumped_disturbance.sel(case=case, output=o).values
            _envelope(ax, t, est, "C0", est_lo, est_hi,
                      label=r"estimate $z_f$, logged samples (band: min-max, every step)")
            ax.plot(t[s], tru[s], "k", lw=0.8, label=r"lumped $\xi_d = y^{(r)} - v$")
            # scale to the signal after the initial transient (the first seconds reach +-4)
            late = t >= clip
            spread = np.maximum(np.abs(est_lo[late]), np.abs(est_hi[late]))
            lim = 1.15 * max(np.abs(tru[late]).max(), np.nanpercentile(spread, 99.5))
            ax.set_ylim(-lim, lim)
            if j == 0:
                ax.set_ylabel(rf"$\xi_{{{i + 1}}}$ ({OUT_LAB[o]}) [{DIST_UNIT[o]}]")
            if i == 0 and j == 0:
                ax.legend(loc="lower left", fontsize=6)
    fig.suptitle(
        CAPTIONS[name] + f" vs the lumped ground truth (y range clips the first {clip:g} s)"
    )
    return fig


def fig11(ds):
    return _fig_dist(ds, "fig11")


def fig13(ds):
    return _fig_dist(ds, "fig13")


DRAW = {n: globals()[n] for n in FIGURE_DATA}
