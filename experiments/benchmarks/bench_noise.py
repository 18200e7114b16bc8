r"""What measurement noise costs in the closed loop, and what its random stream costs alone.

1. The loop: `hj.control_step` of the full observer loop (scenario (b), float64,
   dt = 1e-3) vmapped over N cases and iterated in one jitted `lax.fori_loop`, without
   noise and with `noise_std` on every output, timed interleaved (median of `--rounds`);
   the difference is the noise's cost per case-step. The same program's compiled text
   gives the number of XLA fusions that evaluate the normal draw's inverse error function
   (one: the loop carries the draw, `LoopState.noise`).
2. The stream alone: a standard normal (and a uniform) draw of 4 float64 per case and step,
   $\mathrm{fold\_in}(k_i, k)$ of each case's key, for each of JAX's PRNG implementations,
   and the same normal draws taken one block of `--block` steps at a time.

Prints a table and writes JSON. Run from the repository root:

    .venv/bin/python experiments/benchmarks/bench_noise.py --n 4096 --out noise.json
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
from bench_fusion import fused_computations, paper_cases

import hosmjax as hj

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64


def loop_programs(n: int, steps: int, noise_std: float) -> dict:
    """`(program, carry0)` of the loop without and with noise."""
    loop = hj.paper_loop()
    config = hj.paper_config(duration=1.0)
    out = {}
    for name, std in (("no noise", None), (f"noise {noise_std:g}", noise_std)):
        cases = paper_cases(n, std)
        carry0 = jax.vmap(lambda c: hj.initial_state(loop, c))(cases)

        @functools.partial(jax.jit, compiler_options=hj.backend_compiler_options())
        def run(carry, cases=cases):
            def step(k, c):
                return jax.vmap(
                    lambda cs, cr: hj.control_step(loop, cs, config, cr, k, False)[0]
                )(cases, c)

            return jax.lax.fori_loop(0, steps, step, carry)

        out[name] = (run, carry0)
    return out


def draw_programs(n: int, steps: int, block: int) -> dict:
    """`(program, keys)` of the stream alone, per implementation and draw."""
    out = {}

    def per_step(impl, draw):
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(7, impl=impl), i))(
            jnp.arange(n, dtype=jnp.uint32)
        )

        @jax.jit
        def run(keys):
            def body(acc, k):
                return acc + jax.vmap(lambda key: draw(jax.random.fold_in(key, k)))(keys), None

            return jax.lax.scan(body, jnp.zeros((n, 4)), jnp.arange(steps, dtype=jnp.uint32))[0]

        return run, keys

    def normal(key):
        return jax.random.normal(key, (4,), jnp.float64)

    def uniform(key):
        return jax.random.uniform(key, (4,), jnp.float64)

    for impl in ("threefry2x32", "rbg", "unsafe_rbg"):
        out[f"{impl}, normal"] = per_step(impl, normal)
        out[f"{impl}, uniform"] = per_step(impl, uniform)

    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(7), i))(
        jnp.arange(n, dtype=jnp.uint32)
    )

    @jax.jit
    def blocks(keys):
        def body(acc, b):
            z = jax.vmap(lambda key: jax.random.normal(jax.random.fold_in(key, b), (block, 4)))(
                keys
            )
            return jax.lax.scan(lambda a, j: (a + z[:, j], None), acc, jnp.arange(block))[0], None

        xs = jnp.arange(steps // block, dtype=jnp.uint32)
        return jax.lax.scan(body, jnp.zeros((n, 4)), xs)[0]

    out[f"threefry2x32, normal, one draw per {block} steps"] = (blocks, keys)
    return out


def _interleaved(programs: dict, rounds: int) -> dict:
    for fn, arg in programs.values():
        jax.block_until_ready(fn(arg))  # compile
    times = {k: [] for k in programs}
    for _ in range(rounds):
        for k, (fn, arg) in programs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(arg))
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def erfinv_fusions(program, carry) -> int:
    """Fused computations of the compiled program that evaluate `erf_inv`."""
    return sum("erf_inv" in c for c in fused_computations(program.lower(carry).compile().as_text()))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, default=4096)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--noise", type=float, default=1e-4, help="noise std [m, rad]")
    p.add_argument("--block", type=int, default=10)
    p.add_argument("--out", default="experiments/benchmarks/results/noise.json")
    a = p.parse_args(argv)
    if not a.noise > 0:
        p.error(f"--noise must be > 0 (m, rad); got {a.noise}")
    if a.steps % a.block:
        p.error(f"--steps ({a.steps}) must be a multiple of --block ({a.block})")
    rows = []
    loops = loop_programs(a.n, a.steps, a.noise)
    print(f"closed loop, N = {a.n}, {a.steps} steps, median of {a.rounds} interleaved rounds:")
    timed = _interleaved(loops, a.rounds)
    base = None
    for name, t in timed.items():
        ns = 1e9 * t / (a.n * a.steps)
        base = ns if base is None else base
        fusions = erfinv_fusions(*loops[name])
        rows.append(dict(part="loop", name=name, ns_per_case_step=ns, erfinv_fusions=fusions))
        print(f"  {name:44s} {ns:8.1f} ns/case-step  (+{ns - base:6.1f})  "
              f"erf_inv in {fusions} fusion(s)")  # fmt: skip
    print(f"random stream alone, N = {a.n}, {a.steps} steps:")
    for name, t in _interleaved(draw_programs(a.n, a.steps, a.block), a.rounds).items():
        ns = 1e9 * t / (a.n * a.steps)
        rows.append(dict(part="stream", name=name, ns_per_case_step=ns))
        print(f"  {name:44s} {ns:8.1f} ns/case-step")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(jax=jax.__version__, n=a.n, steps=a.steps, rows=rows), indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
