"""How much a finished Monte Carlo study's per-case metrics move under a rounding-level change.

The sliding-mode observer switches at every step, so the closed loop amplifies any
difference in the last bits (a reordered sum, a replaced library function) until it
saturates at the size of the chattering: per-case metrics of two runs that differ only by
rounding agree to about 1e-3, not to 1e-15. This script measures that floor for a study
(the first `--cases` cases rerun with the initial position moved by `--delta` m, about 36
ulp of 0.2 m for 1e-15) and, given `--before` (a dataset or study directory computed by
another version of the code), compares the two versions' per-case metrics with the floor:
a code change is "rounding only" when its differences are no larger than the floor's.

    python experiments/rounding_sensitivity.py results/mc10k --before results/mc10k_before
"""

from __future__ import annotations

import argparse
import glob
import json
from pathlib import Path

import hosmjax as hj  # noqa: E402  (loads no JAX)

hj.split_host_devices()  # one XLA device per core, before JAX starts

import jax  # noqa: E402
import numpy as np  # noqa: E402
import xarray as xr  # noqa: E402

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64

METRICS = ("tracking_rms_position", "tracking_peak_position", "peak_tilt", "settling_time")


def _open(path: Path) -> xr.Dataset:
    if (path / "results.nc").is_file():
        return hj.read_results(path)
    files = sorted(glob.glob(str(path / "chunks" / "cases_*.nc")))
    if not files:
        raise SystemExit(f"{path}: no results.nc and no chunks")
    return xr.concat([xr.open_dataset(f) for f in files], dim="case")


def _stats(a, b) -> dict:
    ok = np.isfinite(a) & np.isfinite(b) & (b != 0)
    rel = np.abs(a[ok] - b[ok]) / np.abs(b[ok])
    return dict(median=float(np.median(rel)), p95=float(np.percentile(rel, 95)),
                max=float(rel.max()), n=int(ok.sum()))  # fmt: skip


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("study_dir", type=Path, help="a finished `hosmjax montecarlo` directory")
    p.add_argument("--before", type=Path, default=None, help="the same study, other code")
    p.add_argument("--cases", type=int, default=256)
    p.add_argument("--delta", type=float, default=1e-15, help="initial x0 shift [m]")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    ds = _open(a.study_dir)
    study = hj.parse_study((a.study_dir / "study.toml").read_text())
    idx = np.arange(min(a.cases, ds.case.size))
    ref = ds.sel(case=idx)
    text = (a.study_dir / "study.toml").read_text()
    if "[initial]" in text:
        raise SystemExit("study.toml has its own [initial] table: shift it by hand")
    x0 = float(study.specs["initial.x0"].value)
    text += f"\n[initial]\nx0 = {x0 + a.delta!r}\n"
    shifted = hj.parse_study(text)
    _, metrics, _ = hj.run_cases(
        shifted, idx, chunk_size=len(idx), n_devices=len(jax.local_devices())
    )
    result = {"cases": len(idx), "delta": a.delta, "floor": {}, "before_vs_after": {}}
    for m in METRICS:
        if m in metrics:
            result["floor"][m] = _stats(np.asarray(metrics[m]), ref[m].values)
    if a.before is not None:
        before = _open(a.before)
        common = np.intersect1d(before.case.values, idx)
        for m in METRICS:
            if m in before:
                result["before_vs_after"][m] = _stats(
                    before[m].sel(case=common).values, ds[m].sel(case=common).values
                )
        result["before_status_equal"] = bool(
            (before.status.sel(case=common).values == ds.status.sel(case=common).values).all()
        )
    print(f"per-case relative differences, {len(idx)} cases (median / p95 / max):")
    for m, s in result["floor"].items():
        line = f"  {m:24s} x0 + {a.delta:g} m: {s['median']:.1e} / {s['p95']:.1e} / {s['max']:.1e}"
        if m in result["before_vs_after"]:
            b = result["before_vs_after"][m]
            line += f"   before vs after: {b['median']:.1e} / {b['p95']:.1e} / {b['max']:.1e}"
        print(line)
    if "before_status_equal" in result:
        print(f"  status codes equal before and after: {result['before_status_equal']}")
    if a.out:
        a.out.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
