"""Benchmark the AD Lie terms `hosmjax.lie_terms` against a jitted sympy closed form.

For each batch size N, reports the run time per case (median of several repeats), the XLA
compile time (XLA, after lowering), the size of the lowered HLO (StableHLO) text and XLA's
flop count of

- `ad`: `jax.vmap(hosmjax.lie_terms)` (automatic differentiation of the model), and
- `closed_form`: the sympy derivation of `tests/test_lie.py`, lambdified with
  `modules="jax"` and jitted,

and their ratio. Writes a table to stdout and the numbers as JSON.

    python experiments/benchmarks/bench_lie.py --out experiments/benchmarks/results/lie.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import hosmjax as hj

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
from symbolic_quadrotor import symbolic_lie_terms  # noqa: E402  (the test's derivation)

PRM = dict(m=1.7, Ix=0.93, Iy=1.31, Iz=2.05, d=0.13, g=9.81)


def symbolic_terms(*, cse: bool = True):
    """b(x) and Delta(x) by symbolic differentiation (tests/symbolic_quadrotor.py), as a jax fn."""
    fn = symbolic_lie_terms(modules="jax", cse=cse)

    def terms(x, params):
        prm = (params.m, params.Ix, params.Iy, params.Iz, params.d, params.g)
        bb, dd = fn(tuple(x[i] for i in range(14)), prm)

        def scalar(v):  # constant entries come back as Python numbers
            return jnp.asarray(v, x.dtype) * jnp.ones((), x.dtype)

        bb = jnp.stack([scalar(v) for v in bb])
        dd = jnp.stack([jnp.stack([scalar(v) for v in row]) for row in dd])
        return bb, dd

    return terms


def random_states(*, n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, size=(n, 14))
    x[:, 4:6] *= 1.2
    x[:, 12] = rng.uniform(5.0, 40.0, size=n)
    return x


def measure(*, fn, xs, params, repeats: int, min_time: float) -> dict:
    """Compile time, HLO size and median run time per case of `jax.vmap(fn)` over `xs`."""
    batched = jax.jit(jax.vmap(fn, in_axes=(0, None)))
    t0 = time.perf_counter()
    lowered = batched.lower(xs, params)
    t_lower = time.perf_counter() - t0
    hlo = lowered.as_text()
    t0 = time.perf_counter()
    compiled = lowered.compile()
    t_compile = time.perf_counter() - t0
    cost = compiled.cost_analysis()
    cost = (cost[0] if isinstance(cost, list) else cost) or {}
    jax.block_until_ready(compiled(xs, params))
    # Calibrate the inner loop so one repeat lasts at least `min_time`.
    loops = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(loops):
            out = compiled(xs, params)
        jax.block_until_ready(out)
        if time.perf_counter() - t0 >= min_time or loops >= 1 << 20:
            break
        loops *= 2
    times, cpu_times = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(loops):
            out = compiled(xs, params)
        jax.block_until_ready(out)
        times.append((time.perf_counter() - t0) / loops)
        cpu_times.append((time.process_time() - c0) / loops)
    n = xs.shape[0]
    return {
        "ns_per_case": statistics.median(times) / n * 1e9,
        "ns_per_case_min": min(times) / n * 1e9,
        # CPU time of this process: less sensitive to other load on a shared machine.
        "cpu_ns_per_case": statistics.median(cpu_times) / n * 1e9,
        "lower_s": t_lower,
        "compile_s": t_compile,
        "hlo_chars": len(hlo),
        "optimized_hlo_chars": len(compiled.as_text()),
        "flops_per_case": float(cost.get("flops", float("nan"))) / n,
    }


def check_agreement(*, ad, closed, xs, params) -> float:
    b_a, d_a = jax.jit(jax.vmap(ad, in_axes=(0, None)))(xs, params)
    b_c, d_c = jax.jit(jax.vmap(closed, in_axes=(0, None)))(xs, params)
    rel_b = np.max(np.abs(b_a - b_c), axis=1) / np.max(np.abs(b_c), axis=1)
    rel_d = np.max(np.abs(d_a - d_c), axis=(1, 2)) / np.max(np.abs(d_c), axis=(1, 2))
    return float(max(rel_b.max(), rel_d.max()))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("experiments/benchmarks/results/lie.json"))
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 1024, 4096])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--min-time", type=float, default=0.05, help="seconds per repeat")
    args = parser.parse_args(argv)

    params = hj.QuadrotorParams(**PRM)
    ad = hj.lie_terms
    closed = symbolic_terms()
    max_rel = check_agreement(
        ad=ad, closed=closed, xs=jnp.asarray(random_states(n=64, seed=1)), params=params
    )

    rows = []
    for n in args.sizes:
        xs = jnp.asarray(random_states(n=n, seed=2))
        res_ad = measure(fn=ad, xs=xs, params=params, repeats=args.repeats, min_time=args.min_time)
        res_cf = measure(
            fn=closed, xs=xs, params=params, repeats=args.repeats, min_time=args.min_time
        )
        rows.append(
            {
                "N": n,
                "ad": res_ad,
                "closed_form": res_cf,
                "ratio_ad_to_closed_form": res_ad["ns_per_case"] / res_cf["ns_per_case"],
            }
        )

    header = (
        f"{'N':>6} {'AD ns/case':>11} {'CF ns/case':>11} {'AD/CF':>7} "
        f"{'AD compile s':>12} {'CF compile s':>12} {'AD HLO kB':>10} {'CF HLO kB':>10}"
    )
    print(header)
    print("-" * len(header))
    for r in rows:
        a, c = r["ad"], r["closed_form"]
        print(
            f"{r['N']:>6} {a['ns_per_case']:>11.1f} {c['ns_per_case']:>11.1f} "
            f"{r['ratio_ad_to_closed_form']:>7.2f} {a['compile_s']:>12.3f} "
            f"{c['compile_s']:>12.3f} {a['hlo_chars'] / 1e3:>10.1f} {c['hlo_chars'] / 1e3:>10.1f}"
        )
    print(f"max relative difference AD vs closed form (64 states): {max_rel:.2e}")

    result = {
        "benchmark": "lie_terms",
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "cpu_count": os.cpu_count(),
        "machine": platform.machine(),
        "repeats": args.repeats,
        "max_relative_difference": max_rel,
        "rows": rows,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
