"""The plant step's cost with each RK4 solver: forward, forward-mode and reverse-mode.

One control period of the plant (`hj.plant_step`, the paper's disturbances switched on, the
input held) is `jax.vmap`-ed over N cases, for `RK4(scan_kind="bounded")` (diffrax's stage
loop, the loop's default; the other scan kinds cannot be differentiated in both modes) and
`UnrolledRK4()` (the same tableau with its stages written out). For each: the step itself,
its JVP in one tangent, and its VJP with one cotangent (the primal included, as in a
gradient). The solvers are measured in turn, `--rounds` times over, and the median of every
round's median is reported, so a machine's drift affects them alike. Prints a table and
writes JSON. Run from the repository root:

    .venv/bin/python experiments/benchmarks/bench_solvers.py --n 4096 --out solvers.json
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from timing import median_time  # experiments/benchmarks/timing.py, beside this script

import hosmjax as hj

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64

SOLVERS = {
    "RK4, diffrax stage loop (bounded)": lambda: hj.RK4(scan_kind="bounded"),
    "UnrolledRK4": lambda: hj.UnrolledRK4(),
}


def programs(n: int, seed: int = 0) -> tuple[dict, tuple]:
    """The compiled programs `{(solver, kind): fn}` and their arguments `(x, u)`."""
    case = hj.paper_case("b")
    args = hj.PlantArgs(disturbance=case.disturbance, wind=jnp.zeros(3))
    rng = np.random.default_rng(seed)
    x = np.tile(np.asarray(case.plant.default_state()), (n, 1))
    x[:, :12] += 0.1 * rng.standard_normal((n, 12))
    u = np.array([0.3, 0.02, -0.01, 0.005]) + 1e-3 * rng.standard_normal((n, 4))
    xs, us = jnp.asarray(x), jnp.asarray(u)
    t0 = jnp.asarray(45.0)  # every disturbance switched on
    out = {}
    for name, make in SOLVERS.items():
        solver = make()

        def step(x_, u_, solver=solver):
            return hj.plant_step(solver, case.plant, x_, u_, t0, 1e-3, args)

        def jvp(x_, u_, step=step):
            return jax.jvp(step, (x_, u_), (jnp.ones_like(x_), jnp.ones_like(u_)))

        def vjp(x_, u_, step=step):
            y, pullback = jax.vjp(step, x_, u_)
            return y, pullback(jnp.ones_like(y))

        for kind, fn in (("step", step), ("jvp", jvp), ("vjp", vjp)):
            out[name, kind] = (
                jax.jit(jax.vmap(fn), compiler_options=hj.backend_compiler_options())
                .lower(xs, us)
                .compile()
            )
    return out, (xs, us)


def measure(n: int = 4096, repeats: int = 20, rounds: int = 3) -> list[dict]:
    compiled, args = programs(n)
    samples = {key: [] for key in compiled}
    for _ in range(rounds):
        for key, fn in compiled.items():
            samples[key].append(median_time(fn, *args, repeats=repeats))
    rows = []
    for name in SOLVERS:
        ns = {k: 1e9 * statistics.median(samples[name, k]) / n for k in ("step", "jvp", "vjp")}
        rows.append(dict(solver=name, n=n, **{f"{k}_ns_per_case": v for k, v in ns.items()},
                         vjp_over_step=ns["vjp"] / ns["step"]))  # fmt: skip
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=4096, help="cases (default 4096)")
    p.add_argument("--repeats", type=int, default=20, help="timed calls per round")
    p.add_argument("--rounds", type=int, default=3, help="rounds over all programs")
    p.add_argument("--out", type=Path, default=None, help="JSON file to write")
    a = p.parse_args(argv)
    rows = measure(n=a.n, repeats=a.repeats, rounds=a.rounds)
    print(f"plant step, N = {a.n}, ns per case (median of {a.rounds} rounds)")
    print(f"  {'solver':36s} {'step':>8s} {'jvp':>8s} {'vjp':>8s} {'vjp/step':>9s}")
    for r in rows:
        print(f"  {r['solver']:36s} {r['step_ns_per_case']:8.0f} {r['jvp_ns_per_case']:8.0f} "
              f"{r['vjp_ns_per_case']:8.0f} {r['vjp_over_step']:9.2f}")  # fmt: skip
    if a.out is not None:
        a.out.write_text(json.dumps(dict(device=jax.devices()[0].device_kind, rows=rows), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
