"""Closed-loop throughput: case-steps per second for batches of N cases.

Prints a table and writes JSON. Run from the repository root:

    .venv/bin/python experiments/benchmarks/bench_loop.py --sizes 1 256 4096 --out results.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import numpy as np

import hosmjax as hj


def _cases(n: int):
    rng = np.random.default_rng(0)
    cases = []
    for _ in range(n):
        params = hj.QuadrotorParams(
            m=2.0 * (1 + 0.1 * rng.uniform(-1, 1)),
            Ix=1.2416 * (1 + 0.2 * rng.uniform(-1, 1)),
            Iy=1.2416 * (1 + 0.2 * rng.uniform(-1, 1)),
            Iz=1.2416 * (1 + 0.2 * rng.uniform(-1, 1)),
        )
        cases.append(hj.paper_case("b", params=params))
    return hj.stack_cases(cases)


def run(sizes, loops, duration, dt, log_every, repeats):
    rows = []
    config = hj.SimulationConfig(dt=dt, duration=duration, log_every=log_every)
    for loop_name in loops:
        if loop_name == "observer":
            loop = hj.paper_loop()
        else:
            loop = hj.paper_loop(derivative_source="true", inner_state="true")
        for n in sizes:
            cases = _cases(n)
            t0 = time.perf_counter()
            jax.block_until_ready(hj.simulate_batch(loop, cases, config))
            first = time.perf_counter() - t0
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(hj.simulate_batch(loop, cases, config))
                times.append(time.perf_counter() - t0)
            med = statistics.median(times)
            rate = n * config.n_steps / med
            rows.append(
                dict(
                    loop=loop_name,
                    n_cases=n,
                    n_steps=config.n_steps,
                    median_s=med,
                    times_s=times,
                    first_call_s=first,
                    case_steps_per_s=rate,
                    ns_per_case_step=1e9 / rate,
                )
            )
            print(
                f"{loop_name:9s} N={n:6d}  {rate / 1e6:8.3f} M case-steps/s  "
                f"{1e9 / rate:9.0f} ns/case-step  (median of {repeats}, first call {first:.1f} s)",
                flush=True,
            )
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 256, 4096])
    p.add_argument("--loops", nargs="+", default=["true", "observer"], choices=["true", "observer"])
    p.add_argument("--duration", type=float, default=0.5)
    p.add_argument("--dt", type=float, default=1e-3)
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="experiments/benchmarks/results/loop.json")
    a = p.parse_args(argv)
    rows = run(
        sizes=a.sizes, loops=a.loops, duration=a.duration, dt=a.dt, log_every=a.log_every,
        repeats=a.repeats,
    )  # fmt: skip
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(
        jax=jax.__version__,
        backend=jax.default_backend(),
        devices=[str(d) for d in jax.devices()],
        cpu_count=os.cpu_count(),
        machine=platform.machine(),
        hosmjax=hj.__version__,
    )
    out.write_text(json.dumps(dict(meta=meta, rows=rows), indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
