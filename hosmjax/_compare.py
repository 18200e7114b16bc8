r"""Comparison studies: the same sampled cases through several designs.

A comparison file is a study file (`hosmjax._study`'s format) with a ``[compare]`` table::

    [compare]
    designs = ["observer", "high_gain", "extended_state"]   # derivative sources, or
    # [compare.designs.NAME] tables of [loop] keys, e.g.
    # [compare.designs.eso_fast]
    # derivative_source = "extended_state"
    # eso_bandwidth = [80.0, 80.0]

Each design is the study with its ``[loop]`` table updated by the design's keys (a name in
the list is ``derivative_source = NAME``). Every other table, the seed and the number of
cases are shared, and a case's inputs are drawn from its own key whatever the design
(`hosmjax._study`), so case $i$ has the same plant, disturbance, noise and turbulence in
every design. Each design is run as a Monte Carlo study of its own (`run_study`, resumable,
under ``OUT/NAME``); the report compares them per value of each grid input: failure rate
with its 95 % Wilson interval, and the p50 and p95 over the cases that did not fail of the
position tracking RMS error, the position estimation RMS error, the disturbance-estimate
RMS error and the rotor forces' total variation (chattering).
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path

import numpy as np
import xarray as xr

from ._metrics import _fmt, scalar_metrics, wilson_interval
from ._montecarlo import read_results, run_study
from ._plots import new_figure, save_figure
from ._scenarios import DERIVATIVE_SOURCES
from ._study import BY_NAME, Study, parse_study
from ._tuning import _dump_toml
from ._validation import check_output_dir

COMPARED = (
    ("tracking_rms_position", "tracking RMS, position", "m"),
    ("estimation_rms_position", "estimation RMS, position", "m"),
    ("disturbance_rms_position", "disturbance-estimate RMS, position", "m/s^4"),
    ("rotor_force_tv_total", "rotor-force total variation", "N"),
)
"""The metrics a comparison reports (`scalar_metrics` names, label, unit)."""


def parse_compare(text: str, where: str = "compare file") -> dict[str, Study]:
    """The design studies of a comparison file (module docstring), by design name, in the
    file's order. Errors name the file, the table and the allowed values."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{where}: {e}") from e
    table = doc.pop("compare", None)
    if not isinstance(table, dict) or "designs" not in table:
        raise ValueError(f"{where}: a comparison needs a [compare] table with `designs`")
    unknown = set(table) - {"designs"}
    if unknown:
        raise ValueError(
            f"{where}: unknown keys in [compare]: {sorted(unknown)} (allowed: designs)"
        )
    designs = table["designs"]
    if isinstance(designs, list):
        bad = [d for d in designs if d not in DERIVATIVE_SOURCES]
        if bad:
            raise ValueError(
                f"{where}: compare.designs lists {bad}; a name in the list must be one of "
                f"{list(DERIVATIVE_SOURCES)} (or give [compare.designs.NAME] tables of [loop] keys)"
            )
        designs = {d: {"derivative_source": d} for d in designs}
    if not isinstance(designs, dict) or len(designs) < 2:
        raise ValueError(f"{where}: compare.designs must name at least two designs")
    base_loop = dict(doc.get("loop", {}))
    out = {}
    for name, keys in designs.items():
        if not isinstance(keys, dict):
            raise ValueError(f"{where}: compare.designs.{name} must be a table of [loop] keys")
        for k in keys:
            if f"loop.{k}" not in BY_NAME:
                allowed = sorted(n[5:] for n in BY_NAME if n.startswith("loop."))
                raise ValueError(
                    f"{where}: compare.designs.{name}.{k} is not a [loop] key; allowed: {allowed}"
                )
        study_doc = {**doc, "loop": {**base_loop, **keys}}
        out[name] = parse_study(_dump_toml(study_doc))
    return out


def load_compare(path: str | os.PathLike) -> dict[str, Study]:
    """The design studies of the comparison file `path` (`parse_compare`; errors name it)."""
    path = Path(path)
    return parse_compare(path.read_text(encoding="utf-8"), where=str(path))


def run_compare(
    compare: str | os.PathLike | dict[str, Study],
    out: str | os.PathLike,
    *,
    chunk_size: int = 256,
    resume: bool = False,
    force: bool = False,
    progress: bool = False,
) -> dict[str, xr.Dataset]:
    """Run every design of a comparison (a file's path, or its `load_compare` studies) into
    ``OUT/DESIGN`` (`run_study` with its resume and overwrite rules) and return the datasets
    by design."""
    designs = compare if isinstance(compare, dict) else load_compare(compare)
    out = check_output_dir(out, "out")
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for name, study in designs.items():
        if progress:
            print(f"design {name}:", flush=True)
        results[name] = run_study(
            study, out / name, chunk_size=chunk_size, resume=resume, force=force,
            progress=progress,
        )  # fmt: skip
    return results


def read_compare(out: str | os.PathLike, names) -> dict[str, xr.Dataset]:
    """The merged datasets of a comparison directory, by design."""
    return {n: read_results(Path(out) / n) for n in names}


def _grid_inputs(ds: xr.Dataset) -> list[str]:
    return [g for g in ds.attrs.get("grid_quantities", "").split(",") if g and g in ds]


def _points(ds: xr.Dataset, name: str) -> list[tuple[str, np.ndarray]]:
    """The values of grid input `name` (labels; a vector with equal components by that
    value) and the cases at each."""
    values = ds[name].values
    flat = values.reshape(values.shape[0], -1)
    keys, first, inverse = np.unique(flat, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # the file's order

    def label(v):
        v = np.asarray(v)
        return _fmt(v.flat[0] if v.ndim and np.all(v == v.flat[0]) else v, name)

    return [(label(values[first[i]]), inverse.ravel() == i) for i in order]


def comparison_rows(datasets: dict[str, xr.Dataset], others: str = "first") -> list[dict]:
    """One row per grid input value and design (one row per design if there is no grid):
    failure rate with its Wilson interval, and the p50 and p95 of each `COMPARED` metric over
    the cases that did not fail. `others`: the other grid inputs at their first value
    (`"first"`, one factor at a time: e.g. no noise while the turbulence varies) or every
    case (`"pooled"`)."""
    if others not in ("first", "pooled"):
        raise ValueError(f"others must be 'first' or 'pooled'; got {others!r}")
    rows = []
    first = next(iter(datasets.values()))
    grids = _grid_inputs(first) or [None]
    for grid in grids:
        for design, ds in datasets.items():
            metrics = scalar_metrics(ds)
            status = ds.status.values
            keep = np.ones(status.size, bool)
            if others == "first":
                for g in grids:
                    if g is not None and g != grid:
                        keep &= _points(ds, g)[0][1]
            points = [("all", keep)] if grid is None else [
                (label, sel & keep) for label, sel in _points(ds, grid)]  # fmt: skip
            for label, sel in points:
                n, k = int(sel.sum()), int(np.sum(status[sel] != 0))
                lo, hi = wilson_interval(k, n)
                row = dict(input=grid or "", value=label, design=design, n=n, failed=k,
                           failure_rate=k / max(n, 1), failure_ci=(lo, hi))  # fmt: skip
                ok = sel & (status == 0)
                for m, _, _ in COMPARED:
                    v = metrics[m][ok]
                    v = v[np.isfinite(v)]
                    row[m] = tuple(np.percentile(v, (50, 95))) if v.size else (np.nan, np.nan)
                rows.append(row)
    return rows


def comparison_table(rows: list[dict]) -> str:
    """The rows as a Markdown table (p50 / p95 per metric)."""
    head = ["input", "value", "design", "failures"] + [f"{label} [{u}] p50 / p95"
                                                      for _, label, u in COMPARED]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lo, hi = r["failure_ci"]
        cells = [r["input"], r["value"], r["design"],
                 f"{r['failed']}/{r['n']} [{lo:.2f}, {hi:.2f}]"]  # fmt: skip
        cells += [f"{r[m][0]:.3g} / {r[m][1]:.3g}" for m, _, _ in COMPARED]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_comparison(rows: list[dict], grid: str):
    """Failure rate and the p50 (solid) and p95 (dashed) of each compared metric against
    the values of grid input `grid`, one colour per design."""
    sub = [r for r in rows if r["input"] == grid]
    designs = list(dict.fromkeys(r["design"] for r in sub))
    labels = list(dict.fromkeys(r["value"] for r in sub))
    x = np.arange(len(labels))
    fig, axes = new_figure(1, len(COMPARED) + 1, figsize=(3.4 * (len(COMPARED) + 1), 3.6))
    for j, design in enumerate(designs):
        rs = {r["value"]: r for r in sub if r["design"] == design}
        color = f"C{j}"
        fail = [rs[v]["failure_rate"] for v in labels]
        axes[0].plot(x, fail, "o-", color=color, label=design)
        for ax, (m, _, _) in zip(axes[1:], COMPARED, strict=True):
            p50 = [rs[v][m][0] for v in labels]
            p95 = [rs[v][m][1] for v in labels]
            ax.plot(x, p50, "o-", color=color)
            ax.plot(x, p95, "s--", color=color, alpha=0.7)
    axes[0].set_ylabel("failure rate")
    axes[0].set_ylim(-0.03, 1.03)
    for ax, (_, label, unit) in zip(axes[1:], COMPARED, strict=True):
        # one line per part: a label longer than the panel runs off the figure
        ax.set_ylabel(f"{label} [{unit}]".replace(", ", ",\n"))
        ax.set_yscale("log")
    unit = BY_NAME[grid].units if grid in BY_NAME else ""
    for ax in axes:
        ax.set_xticks(x, labels, rotation=30, ha="right", fontsize=7)
        ax.grid(alpha=0.3)
    fig.supxlabel(f"{grid} [{unit}]" if unit else grid)  # the panels share it
    # one legend, in the failure panel: the designs' colours and the two line styles
    axes[0].plot([], [], "o-", color="k", label="p50 (other panels)")
    axes[0].plot([], [], "s--", color="k", alpha=0.7, label="p95 (other panels)")
    axes[0].legend(fontsize=7)
    fig.suptitle("designs on the same cases (the other grid inputs at their first value)")
    return fig


def compare_report(out: str | os.PathLike, datasets: dict[str, xr.Dataset], *,
                   plots: bool = True) -> tuple[str, list[str]]:  # fmt: skip
    """The comparison tables, one factor at a time (the other grid inputs at their first
    value) and pooled over the other grid inputs, written as ``OUT/comparison.md``, and,
    with `plots`, one figure per grid input, one factor at a time
    (``OUT/comparison_INPUT.png``/``.pdf``)."""
    out = Path(out)
    rows = comparison_rows(datasets, "first")
    table = comparison_table(rows)
    grids = _grid_inputs(next(iter(datasets.values())))
    if len(grids) > 1:
        table = ("one factor at a time (the other grid inputs at their first value):\n\n"
                 f"{table}\n\npooled over the other grid inputs:\n\n"
                 f"{comparison_table(comparison_rows(datasets, 'pooled'))}")  # fmt: skip
    (out / "comparison.md").write_text(table + "\n", encoding="utf-8")
    paths = [str(out / "comparison.md")]
    if plots:
        for grid in dict.fromkeys(r["input"] for r in rows):
            if not grid:
                continue
            fig = plot_comparison(rows, grid)
            paths += save_figure(fig, str(out / f"comparison_{grid.replace('.', '_')}"))
    return table, paths
