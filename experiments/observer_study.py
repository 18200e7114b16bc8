"""Numbers for the observer in the loop (scenarios a, b, c): estimation-error convergence,
disturbance-estimate accuracy, and the observer's loss of bound after the force switches.

    .venv/bin/python experiments/observer_study.py [--duration 60] [--dts 1e-3 1e-4]
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

import hosmjax as hj

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64


def estimation_errors(ds, case, times):
    c = ds.sel(case=case)
    err = np.abs(c.estimate - c.true_derivative)
    rows = {}
    for t in times:
        w = err.sel(time=slice(t - 0.5, t + 0.5)).max("time")
        rows[t] = {
            f"{o}^({k})": float(w.sel(order=k, output=o))
            for o in ("x0", "y0", "z0")
            for k in range(4)
        } | {f"psi^({k})": float(w.sel(order=k, output="psi")) for k in range(2)}
    return rows


def relative_error(ds, case, t0, t1):
    c = ds.sel(case=case).sel(time=slice(t0, t1))
    truth = c.lumped_disturbance.values
    est = c.disturbance_estimate.values
    return float(np.sqrt(np.mean((est - truth) ** 2)) / np.sqrt(np.mean(truth**2)))


def outside_bound(ds, case, alpha=1.1):
    c = ds.sel(case=case)
    xi = np.abs(c.lumped_disturbance.sel(output=["x0", "y0", "z0"]).values)
    t = c.time.values
    dt = t[1] - t[0]
    out = {}
    for t_on in (10.0, 20.0, 40.0):
        m = (t >= t_on) & (t < t_on + 10.0)
        out[f"after {t_on:g} s"] = float(np.sum(np.max(xi[m], axis=1) > alpha) * dt)
    return out


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--dts", type=float, nargs="+", default=[1e-3, 1e-4])
    p.add_argument("--out", default="experiments/results/observer_study.json")
    a = p.parse_args(argv)
    report = {}
    scen = [("a", "literal"), ("b", "literal"), ("b", "delayed"), ("c", "literal")]
    for dt in a.dts:
        every = max(1, int(round(1e-2 / dt)))
        cfg = hj.paper_config(duration=a.duration, dt=dt, log_every=every)
        _, ds = hj.run_scenarios(scen, config=cfg)
        r = {"status": ds.final_status.values.tolist()}
        r["a_estimation_errors"] = estimation_errors(ds, "a-literal", [1.0, 5.0, 10.0, 30.0])
        r["a_tracking_final"] = float(np.abs(ds.tracking_error.sel(case="a-literal")
                                             .sel(time=slice(a.duration - 5, None))).max())
        r["c_relative_error_after_transients"] = {
            "10.5-60 s": relative_error(ds, "c-literal", 10.5, a.duration)
        }
        for case in ("b-literal", "b-delayed"):
            e = np.abs(ds.tracking_error.sel(case=case).sel(output=["x0", "y0", "z0"]))
            r[case] = {
                "peak_after_5s": float(e.sel(time=slice(5, None)).max()),
                "final_5s": float(e.sel(time=slice(a.duration - 5, None)).max()),
                "time_outside_bound_s": outside_bound(ds, case),
            }
        report[f"dt={dt:g}"] = r
        print(json.dumps({f"dt={dt:g}": r}, indent=1), flush=True)
    from pathlib import Path

    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
