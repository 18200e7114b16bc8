r"""Steady throughput of the Monte Carlo engine, a study taken end to end.

`hj.run_cases` on one compiled group of N cases of scenario (b) with the full observer loop,
float64, dt = 1e-3, the metrics on (the study's on-the-fly accumulators), no noise (or
``--noise STD``: measurement noise of that standard deviation on every output), the batch
split over every local device: sampling the inputs, building the cases, the simulation and
the metrics' reduction, as `hosmjax montecarlo` runs a chunk. Compilation and the per-call
costs are taken out by differencing two horizons: each horizon's program is compiled and run
once, then timed warm (`repeats` calls, median), and the steady throughput is

$$N\,(n_2 - n_1) / (t_2 - t_1)$$

with $n_i$ the steps of horizon $i$ and $t_i$ its median wall time. Each solver of the
plant (the study key ``simulation.solver``) is measured the same way. Where $t_2 - t_1$ is no
larger than the two horizons' spreads (the range of each one's timed calls, added), the
difference is noise, not the steps between them: the steady throughput is then NaN and the
row says ``steady_resolved: false`` (take longer horizons or a quieter machine).

The roofline line (`step_cost`): XLA's cost analysis of one control step of the same loop
(`control_step` vmapped over the cases, compiled alone, with the unrolled solver so that the
step is straight-line code, whose flops the analysis counts as compiled, recomputation in
fused loops included): flops and bytes per case-step, the achieved GFLOP/s per core at the
measured steady throughput, and the kernels of the step (the instructions of the compiled
entry computation that run code: fusions, dots, custom calls, loops).

Run from the repository root (the host is split into one XLA device per core, and XLA's
multi-output fusion is on unless ``--no-fusion``, before JAX starts):

    .venv/bin/python experiments/benchmarks/bench_montecarlo.py --n 4096 --out mc.json
"""

from __future__ import annotations

import os
import sys

import hosmjax as hj  # noqa: E402  (loads no JAX)

hj.split_host_devices()  # one XLA device per core, before JAX starts
if "--no-fusion" not in sys.argv[1:]:
    hj.use_multi_output_fusion()  # as the command line has it (`hosmjax bench --no-fusion`)

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64

STUDY = """
[study]
name = "throughput"
cases = {n}
seed = 1
scenario = "b"
log_cases = 0

[simulation]
dt = 1e-3
duration = {duration}
solver = "{solver}"

[metrics]
settle_time = {settle}

[plant]
m = {{dist = "uniform", low = 1.8, high = 2.2}}
"""

NOISE = """
[noise]
std = [{std!r}, {std!r}, {std!r}, {std!r}]
"""


def _time_study(
    n: int, duration: float, solver: str, repeats: int, n_devices: int, noise: float | None
) -> dict:
    text = STUDY.format(n=n, duration=duration, solver=solver, settle=min(0.5, duration / 2))
    study = hj.parse_study(text + ("" if noise is None else NOISE.format(std=float(noise))))
    idx = np.arange(n)
    t0 = time.perf_counter()
    hj.run_cases(study, idx, n, n_devices)  # compiles, then runs once
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _, metrics, _ = hj.run_cases(study, idx, n, n_devices)
        times.append(time.perf_counter() - t0)
    status = np.asarray(metrics["status"])
    return dict(
        duration=duration, n_steps=int(round(duration / 1e-3)), first_call_s=first,
        median_s=statistics.median(times), times_s=times, failed=int(np.sum(status != 0)),
    )  # fmt: skip


def step_cost(n: int) -> dict:
    """Flops and bytes per case-step and kernels per step of one control step of the study's
    loop (see the module docstring)."""
    study = hj.parse_study(STUDY.format(n=n, duration=1.0, solver="unrolled_rk4", settle=0.5))
    statics = study.groups()[0]
    inputs = hj.sample_inputs(study, np.arange(n))
    feed = {k: jax.numpy.asarray(v) for k, v in inputs.items() if k != "grid_point"}
    loops, cases = jax.vmap(lambda s: hj.build_case(study.terms, statics, s))(feed)
    config = hj.SimulationConfig(dt=1e-3, duration=1.0, log_every=1,
                                 solver=hj.named_solver("unrolled_rk4"))  # fmt: skip

    carry = jax.vmap(hj.initial_state)(loops, cases)

    def step(lp, cs, cr):
        return jax.vmap(lambda *a: hj.control_step(*a[:2], config, a[2], 1, False)[0])(lp, cs, cr)

    program = jax.jit(step, compiler_options=hj.COMPILER_OPTIONS)
    compiled = program.lower(loops, cases, carry).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    text = compiled.as_text()
    entry = text[text.index("\nENTRY") :]
    entry = entry[: entry.index("\n}")]
    skip = ("parameter(", "constant(", "tuple(", "get-tuple-element(", "bitcast(", "copy(")
    kernels = sum(
        1 for line in entry.splitlines()[1:] if " = " in line and not any(k in line for k in skip)
    )
    return dict(
        flops_per_case_step=float(cost.get("flops", float("nan"))) / n,
        bytes_per_case_step=float(cost.get("bytes accessed", float("nan"))) / n,
        kernels_per_step=kernels,
    )


def roofline(n: int, steady_rate: float, cores: int | None = None) -> dict:
    """`step_cost` at the measured steady throughput: achieved GFLOP/s and GB/s per core."""
    cores = cores or os.cpu_count() or 1
    cost = step_cost(n)
    row = dict(
        n_cases=n, cores=cores, case_steps_per_s=steady_rate, **cost,
        gflops_per_core=cost["flops_per_case_step"] * steady_rate / cores / 1e9,
        gbytes_per_core=cost["bytes_per_case_step"] * steady_rate / cores / 1e9,
    )  # fmt: skip
    print(
        f"  roofline: {row['flops_per_case_step']:.0f} flops and "
        f"{row['bytes_per_case_step']:.0f} bytes per case-step, {row['kernels_per_step']} "
        f"kernels per step; at {steady_rate / 1e6:.2f} M case-steps/s "
        f"{row['gflops_per_core']:.2f} GFLOP/s and {row['gbytes_per_core']:.2f} GB/s per core",
        flush=True,
    )
    return row


def measure(
    n: int, solvers, horizons, repeats: int, n_devices: int | None = None, noise=None
) -> list[dict]:
    """One row per solver: the two horizons' timings and the differenced throughput."""
    n_devices = n_devices or jax.local_device_count()
    rows = []
    for solver in solvers:
        short, long = (_time_study(n, h, solver, repeats, n_devices, noise) for h in horizons)
        steps = long["n_steps"] - short["n_steps"]
        diff = long["median_s"] - short["median_s"]
        spread = sum(max(h["times_s"]) - min(h["times_s"]) for h in (short, long))
        resolved = steps > 0 and diff > spread
        rate = n * steps / diff if resolved else math.nan
        end_to_end = n * long["n_steps"] / long["median_s"]
        rows.append(dict(
            solver=solver, n_cases=n, n_devices=n_devices, horizons=list(horizons), noise_std=noise,
            steady_case_steps_per_s=rate, steady_resolved=resolved,
            end_to_end_case_steps_per_s=end_to_end, short=short, long=long,
        ))  # fmt: skip
        note = "" if resolved else (f"  (unresolved: {diff * 1e3:.1f} ms between the horizons, "
                                    f"their spread {spread * 1e3:.1f} ms)")  # fmt: skip
        print(
            f"  {solver:13s} N={n} ({n_devices} dev)  steady {rate / 1e6:6.3f} M case-steps/s{note}"
            f"  end to end ({horizons[1]:g} s) {end_to_end / 1e6:6.3f} M"
            f"  first call {long['first_call_s']:5.1f} s  failed {long['failed']}",
            flush=True,
        )
    return rows


def fastest(rows: list[dict]) -> float:
    """The highest resolved steady throughput of `rows` (NaN where none is resolved)."""
    rates = [r["steady_case_steps_per_s"] for r in rows if r["steady_resolved"]]
    return max(rates, default=math.nan)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter,
                                allow_abbrev=False)  # "--no-fusion" is read before parsing
    p.add_argument("--n", type=int, default=4096)
    p.add_argument("--horizons", type=float, nargs=2, default=[1.0, 5.0])
    p.add_argument("--solvers", nargs="+", default=list(hj.SOLVERS))
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--noise", type=float, default=None,
                   help="measurement noise std on every output [m, rad] (default none)")
    p.add_argument("--out", default="experiments/benchmarks/results/montecarlo.json")
    p.add_argument("--no-fusion", action="store_true",
                   help="leave XLA's multi-output fusion off (read before JAX starts)")
    a = p.parse_args(argv)
    if a.noise is not None and not a.noise >= 0:
        p.error(f"--noise must be >= 0 (m, rad); got {a.noise}")
    print(f"Monte Carlo engine, steady state ({a.horizons[1]:g} s minus {a.horizons[0]:g} s):")
    rows = measure(a.n, a.solvers, tuple(a.horizons), a.repeats, noise=a.noise)
    line = roofline(a.n, fastest(rows))
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(jax=jax.__version__, rows=rows, roofline=line,
                                   xla_multi_output_fusion=hj.multi_output_fusion()), indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
