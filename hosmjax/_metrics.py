r"""The Monte Carlo dataset's per-case robustness metrics and its summaries (tables, plots).

The metrics are accumulated on the fly inside the closed-loop scan by the metric classes
of `_accumulators.py` (`monte_carlo_metrics`), per case over the sampling instants
$t_k = k\,dt$ while the case is still running (status OK before the step; a failed case's
frozen state is not counted), with
$e_k = y(t_k) - y_d(t_k)$ and $W = \{k : t_k \ge T_s\}$ the window after `settle_time`
$T_s$:

- `tracking_rms[o]` $= \sqrt{\frac{1}{|W|}\sum_{k \in W} e_{k,o}^2}$ and
  `tracking_peak[o]` $= \max_{k\in W} |e_{k,o}|$ per output $o \in (x_0, y_0, z_0, \psi)$;
  `tracking_rms_position` $= \sqrt{\frac{1}{|W|}\sum_{k\in W} \|e_{k,xyz}\|^2}$;
- `settling_time` $= t_{k^*} + dt$ with $k^*$ the last instant where
  $\max_{xyz} |e_k| >$ `settling_band` (0 if never; `inf` if still outside the band at the
  last instant, a case that does not settle within the horizon, and for a failed case);
- `estimation_rms[o, j]` $= \mathrm{RMS}_{k \in W_d} (\hat y^{(j)}_o - y^{(j)}_o)$ for orders
  $j = 0..3$ (yaw: $j \le 1$, NaN above) and `disturbance_rms[o]`
  $= \mathrm{RMS}_{k\in W_d} (\hat\xi_o - \xi_{d,o})$, on the decimated instants
  $W_d = W \cap$ `decimated_steps(n_logs, every)`: one instant per block of `every` steps,
  at an offset in the block drawn uniformly and once for all (the same instants for every
  case and study). Their ground truth, by nested `jvp`, is the expensive part of a step.
  The offsets are random so that the decimated RMS estimates the full-rate one whatever the
  period of the observer's chattering (about 250 Hz, a few sampling periods, in the
  paper's loop): at a fixed offset, a chattering that locks its phase to the decimation is
  seen at the same phase in every block. Measured on the paper's noise-free case (a) over
  2-4 s: at each fixed offset the RMS of the yaw channel of the disturbance estimate error
  is 0.014 to 1.41 times the full-rate one (the position and derivative errors within 6 %);
- `peak_tilt` $= \max_k \max(|\theta_k|, |\phi_k|)$ (whole horizon);
- `rotor_force_max[i]`, `rotor_force_min[i]` $= \max_k / \min_k F_{i,k}$ and
  `rotor_force_tv[i]` $= \sum_{k \ge 1} |F_{i,k} - F_{i,k-1}|$ over every step;
- `status` and `fail_time` (inf if none) of the loop.

RMS values over an empty window (a case failed before $T_s$) are NaN.
"""

from __future__ import annotations

import json

import numpy as np

from ._accumulators import monte_carlo_metrics
from ._gains import describe_gains
from ._model import OUTPUT_NAMES
from ._plots import colormap, new_figure
from ._status import STATUS_NAMES
from ._turbulence import KNOT, W20_KNOTS


def decimated_steps(n_logs: int, every: int) -> np.ndarray:
    r"""The steps $k_i = i \cdot \text{every} + o_i$, $i = 0 \dots$ `n_logs` $- 1$, at which
    the Monte Carlo metrics take their ground truth: one step per block of `every`, the
    offset $o_i \in \{0, \dots, \text{every} - 1\}$ of block $i$ from a fixed integer hash
    of $i$ (splitmix64's finalizer, modulo `every`), the same on every machine and version.

    Stratified sampling with pseudo-random offsets: across blocks every offset comes up
    equally often and in no periodic order, so a mean over the drawn steps estimates the
    mean over every step whatever the signal's period. A fixed offset sees a signal whose
    period divides `every` (or twice `every`) at one (or two) of its phases only."""
    if every < 1 or n_logs < 0:
        raise ValueError(f"every must be >= 1 and n_logs >= 0; got every={every}, n_logs={n_logs}")
    i = np.arange(n_logs, dtype=np.uint64)
    with np.errstate(over="ignore"):
        h = (i + np.uint64(1)) * np.uint64(0x9E3779B97F4A7C15)
        h ^= h >> np.uint64(30)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(27)
        h *= np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(31)
    return np.arange(n_logs, dtype=np.int64) * every + (h % np.uint64(every)).astype(np.int64)

SCALAR_METRICS = (
    "tracking_rms_position",
    "tracking_peak_position",
    "settling_time",
    "peak_tilt",
    "rotor_force_tv_total",
    "rotor_force_max_all",
    "estimation_rms_position",
    "disturbance_rms_position",
)
"""Scalar summaries derived per case (see `scalar_metrics`)."""


_MC = monte_carlo_metrics(0.0, 0.0)
METRIC_DIMS = {"status": (), "fail_time": (), **_MC.value_dims}
"""The Monte Carlo dataset's metric variables and their dimensions beyond ``case``: the
loop's status and failure time, then the values of `monte_carlo_metrics`."""
METRIC_UNITS = {"status": "1", "fail_time": "s", **_MC.value_units}
SCALAR_UNITS = {
    "tracking_rms_position": "m", "tracking_peak_position": "m", "settling_time": "s",
    "peak_tilt": "rad", "rotor_force_tv_total": "N", "rotor_force_max_all": "N",
    "estimation_rms_position": "m", "disturbance_rms_position": "m/s^4",
}  # fmt: skip
"""The units of `scalar_metrics`."""


# --------------------------------------------------------------------------------------
# Summaries
# --------------------------------------------------------------------------------------
def wilson_interval(failures: int, n: int, z: float = 1.96) -> tuple[float, float]:
    r"""Wilson score interval of a binomial proportion $\hat p = k/n$:

    $$\frac{\hat p + z^2/2n \pm z\sqrt{\hat p(1-\hat p)/n + z^2/4n^2}}{1 + z^2/n}.$$"""
    if n == 0:
        return (0.0, 1.0)
    p = failures / n
    den = 1.0 + z**2 / n
    center = (p + z**2 / (2 * n)) / den
    half = z * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / den
    return (max(0.0, center - half), min(1.0, center + half))


def scalar_metrics(ds) -> dict[str, np.ndarray]:
    """Scalar per-case summaries of a Monte Carlo dataset (`SCALAR_METRICS`)."""
    pos = [o for o in OUTPUT_NAMES if o != "psi"]
    return {
        "tracking_rms_position": ds.tracking_rms_position.values,
        "tracking_peak_position": ds.tracking_peak.sel(output=pos).max("output").values,
        "settling_time": ds.settling_time.values,
        "peak_tilt": ds.peak_tilt.values,
        "rotor_force_tv_total": ds.rotor_force_tv.sum("rotor").values,
        "rotor_force_max_all": ds.rotor_force_max.max("rotor").values,
        "estimation_rms_position": np.sqrt(
            (ds.estimation_rms.sel(output=pos, order=0) ** 2).mean("output").values
        ),
        "disturbance_rms_position": np.sqrt(
            (ds.disturbance_rms.sel(output=pos) ** 2).mean("output").values
        ),
    }


PERCENTILES = (5, 25, 50, 75, 95, 99)


def summary_table(ds, percentiles=PERCENTILES) -> str:
    """A text table: failure rate with its 95% Wilson interval, counts per status, and the
    percentiles of the scalar metrics over the cases that did not fail (NaN values, an
    empty window, left out; infinite ones, a case that never settled, kept: a percentile
    among them reads `inf`, and their count is stated)."""
    status = ds.status.values
    n = status.size
    nf = int(np.sum(status != 0))
    lo, hi = wilson_interval(nf, n)
    lines = [
        f"study {ds.attrs.get('study_name', '?')}: {n} cases, hosmjax "
        f"{ds.attrs.get('hosmjax_version', '?')}",
        f"failure rate {nf}/{n} = {nf / max(n, 1):.4f}  (95% Wilson CI [{lo:.4f}, {hi:.4f}])",
        "status counts: "
        + ", ".join(f"{name} {int(np.sum(status == c))}" for c, name in enumerate(STATUS_NAMES)),
    ]
    if ds.attrs.get("gains"):
        lines.insert(1, f"gains: tuned, from {ds.attrs.get('gains_source') or '?'}: "
                        f"{describe_gains(json.loads(ds.attrs['gains']))}")  # fmt: skip
    ok = status == 0
    head = f"{'metric (ok cases) [unit]':<34}" + "".join(f"{'p' + str(p):>11}" for p in percentiles)
    lines += ["", head + f"{'max':>11}", "-" * len(head + " " * 11)]
    notes = []
    for name, values in scalar_metrics(ds).items():
        v = values[ok]
        v = v[~np.isnan(v)]
        if v.size == 0:
            cells = "".join(f"{'-':>11}" for _ in (*percentiles, 0))
        else:
            # linear interpolation between two infinite values gives NaN: the value is inf
            with np.errstate(invalid="ignore"):
                q = np.percentile(v, percentiles)
            q = np.where(np.isnan(q), np.inf, q)
            cells = "".join(f"{x:>11.4g}" for x in q) + f"{v.max():>11.4g}"
        if np.any(np.isinf(v)):
            notes.append(f"{name}: {int(np.sum(np.isinf(v)))} of {v.size} ok cases inf"
                         + (" (not settled within the horizon)" if name == "settling_time"
                            else ""))  # fmt: skip
        lines.append(f"{name + ' [' + SCALAR_UNITS[name] + ']':<34}" + cells)
    lines += notes
    if "grid_point" in ds and np.unique(ds.grid_point.values).size > 1:
        lines += ["", "failure rate per grid point:"]
        grid_vars = [str(v) for v in ds.attrs.get("grid_quantities", "").split(",") if v]
        for p in np.unique(ds.grid_point.values):
            sel = ds.grid_point.values == p
            k, m = int(np.sum(status[sel] != 0)), int(np.sum(sel))
            a, b = wilson_interval(k, m)
            label = ", ".join(
                f"{g}={_fmt(ds[g].values[sel][0], g)}" for g in grid_vars if g in ds
            )
            lines.append(f"  point {int(p)} ({label}): {k}/{m}  CI [{a:.3f}, {b:.3f}]")
    return "\n".join(lines)


def _fmt(v, name: str = ""):
    """A grid value for a label: a turbulence intensity by its name where it is one."""
    v = np.asarray(v)
    if name == "disturbance.turbulence.intensity" and v.ndim == 0:
        for level, knots in W20_KNOTS.items():
            if np.isclose(float(v), knots * KNOT, rtol=1e-12):
                return f"{level} (W20 {float(v):.4g} m/s)"
    if v.dtype.kind in "fc":
        return np.array2string(v, precision=4) if v.ndim else f"{float(v):g}"
    return str(v)


# --------------------------------------------------------------------------------------
# Plots
# --------------------------------------------------------------------------------------
def plot_distributions(ds):
    """Histograms (top) and empirical CDFs (bottom) of the scalar metrics, ok cases."""
    metrics = scalar_metrics(ds)
    ok = ds.status.values == 0
    n = len(metrics)
    fig, axes = new_figure(2, n, figsize=(2.6 * n, 5))
    for j, (name, values) in enumerate(metrics.items()):
        v = values[ok]
        v = v[~np.isnan(v)]
        n_all = v.size  # the CDF of the infinite values (never settled) stays below 1
        v = np.sort(v[np.isfinite(v)])
        ax_h, ax_c = axes[0, j], axes[1, j]
        if v.size:
            ax_h.hist(v, bins=min(50, max(5, v.size // 5)))
            ax_c.plot(v, np.arange(1, v.size + 1) / n_all, lw=1)
        ax_h.set_title(name, fontsize=8)
        ax_c.set_xlabel(f"[{SCALAR_UNITS[name]}]", fontsize=8)
        ax_c.set_ylim(0, 1)
    axes[0, 0].set_ylabel("cases")
    axes[1, 0].set_ylabel("CDF")
    return fig


def plot_error_bands(traces, percentiles=(5, 25, 50, 75, 95)):
    """Percentile bands over the logged cases of $|e_{xyz}|$ against time."""
    e = np.linalg.norm(traces.tracking_error.sel(output=["x0", "y0", "z0"]).values, axis=-1)
    t = traces.trace_time.values
    q = np.nanpercentile(e, percentiles, axis=0)
    fig, ax = new_figure(figsize=(7, 3.5))
    half = len(percentiles) // 2
    for i in range(half):  # the outer band lightest, each inner one darker
        shade = colormap("Blues")(0.25 + 0.45 * (i + 1) / half)
        ax.fill_between(t, q[i], q[-1 - i], color=shade, lw=0,
                        label=f"p{percentiles[i]}-p{percentiles[-1 - i]}")  # fmt: skip
    ax.plot(t, q[half], color="navy", lw=1.2, label=f"p{percentiles[half]}")
    ax.set_yscale("log")
    ax.set_xlabel("t [s]")
    ax.set_ylabel(r"$\|e_{xyz}\|$ [m]")
    ax.set_title(f"tracking error over {e.shape[0]} logged cases")
    ax.legend(fontsize=8)
    return fig


def plot_failure_map(ds, x: str, y: str, xi: int = 0, yi: int = 0):
    """Cases over two inputs (component `xi`/`yi` of vector inputs), failed ones in red."""
    def comp(name, i):
        v = ds[name].values
        return v.reshape(v.shape[0], -1)[:, i] if v.ndim > 1 else v

    vx, vy = comp(x, xi), comp(y, yi)
    failed = ds.status.values != 0
    fig, ax = new_figure(figsize=(5, 4.5))
    ax.scatter(vx[~failed], vy[~failed], s=10, c="C2", label="ok")
    ax.scatter(vx[failed], vy[failed], s=14, c="C3", marker="x", label="failed")
    def label(name, i):
        unit = ds[name].attrs.get("units")
        return name + (f"[{i}]" if ds[name].ndim > 1 else "") + (f" [{unit}]" if unit else "")

    ax.set_xlabel(label(x, xi))
    ax.set_ylabel(label(y, yi))
    ax.set_title(f"failures: {int(failed.sum())}/{failed.size}")
    ax.legend(fontsize=8)
    return fig
