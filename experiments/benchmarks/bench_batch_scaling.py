r"""How the loop's cost per case-step changes with the batch: is the step bound by memory?

`hj.simulate_batch` of the full observer loop (the paper's case (b) for every case, float64,
dt = 1e-3, the unrolled RK4 plant solver, one sample logged every 100 steps) at several batch
sizes N, split over one XLA host device per core (unless ``XLA_FLAGS`` sets the count), each
compiled for two horizons and timed warm in interleaved rounds (every N and horizon once per
round, so that the machine's drift reaches all of them alike). The steady cost per case-step
is the difference of the two horizons' median times over $N\,(n_2 - n_1)$, which takes
compilation and the per-call costs out.

The step's memory traffic comes from XLA's cost analysis (``bytes accessed`` of one
compiled control step, `bench_montecarlo.step_cost`): per step and device it is
$N_\mathrm{dev}$ times the bytes per case-step. A step bound by memory traffic costs more per
case once that traffic no longer fits the last-level cache; a step bound by the work of its
kernels costs the same or less per case as N grows (the fixed cost of each kernel is shared
by more cases).

Prints a table and writes JSON. Run from the repository root:

    .venv/bin/python experiments/benchmarks/bench_batch_scaling.py --out scaling.json
    XLA_FLAGS=--xla_force_host_platform_device_count=1 \
        .venv/bin/python experiments/benchmarks/bench_batch_scaling.py   # one device
"""

from __future__ import annotations

import hosmjax as hj  # noqa: E402  (loads no JAX)

hj.split_host_devices()  # one XLA device per core, before JAX starts

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
from bench_fusion import paper_cases  # noqa: E402
from bench_montecarlo import step_cost  # noqa: E402

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64


def measure(ns: list[int], horizons: tuple[float, float], rounds: int) -> list[dict]:
    """One row per batch size: the steady ns per case-step and the step's traffic."""
    loop = hj.paper_loop()
    configs = [
        hj.SimulationConfig(dt=1e-3, duration=h, log_every=100, solver=hj.UnrolledRK4())
        for h in horizons
    ]
    devices = jax.local_device_count()
    batches = {n: hj.shard_cases(paper_cases(n, None)) for n in ns}
    for n in ns:  # compile every program and run it once
        for c in configs:
            jax.block_until_ready(hj.simulate_batch(loop, batches[n], c))
    times = {(n, i): [] for n in ns for i in range(2)}
    for _ in range(rounds):
        for n in ns:
            for i, c in enumerate(configs):
                t0 = time.perf_counter()
                jax.block_until_ready(hj.simulate_batch(loop, batches[n], c))
                times[n, i].append(time.perf_counter() - t0)
    steps = [round(h / 1e-3) for h in horizons]
    rows = []
    for n in ns:
        t1, t2 = (statistics.median(times[n, i]) for i in range(2))
        per_step = (t2 - t1) / (steps[1] - steps[0])
        cost = step_cost(n)
        rows.append(dict(
            n_cases=n, n_devices=devices, cases_per_device=n // devices,
            ns_per_case_step=per_step / n * 1e9, s_per_step=per_step,
            traffic_per_device_step_mb=cost["bytes_per_case_step"] * n / devices / 1e6,
            bytes_per_case_step=cost["bytes_per_case_step"], times_s=[times[n, 0], times[n, 1]],
        ))  # fmt: skip
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, nargs="+", default=[256, 1024, 4096, 16384])
    p.add_argument("--horizons", type=float, nargs=2, default=[0.5, 1.5])
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--out", default="experiments/benchmarks/results/batch_scaling.json")
    a = p.parse_args(argv)
    devices = jax.local_device_count()
    if any(n <= 0 or n % devices for n in a.n):
        p.error(f"--n: every batch size must be a positive multiple of the {devices} devices")
    if not 0 < a.horizons[0] < a.horizons[1]:
        p.error(f"--horizons: 0 < short < long [s]; got {a.horizons}")
    rows = measure(a.n, tuple(a.horizons), a.rounds)
    print(f"full observer loop, {devices} device(s), steady ({a.horizons[1]:g} s minus "
          f"{a.horizons[0]:g} s, median of {a.rounds} interleaved rounds):")  # fmt: skip
    print("| N | cases per device | ns per case-step | step traffic per device (XLA) |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r['n_cases']} | {r['cases_per_device']} | {r['ns_per_case_step']:.0f} | "
              f"{r['traffic_per_device_step_mb']:.1f} MB |")  # fmt: skip
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(rows=rows, horizons=a.horizons, rounds=a.rounds,
                                   devices=devices), indent=2))  # fmt: skip
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
