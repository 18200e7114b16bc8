r"""Where XLA's CPU backend evaluates a part of the loop step more than once.

XLA fuses an elementwise producer into each of its consumers instead of writing it to
memory once, unless it counts the producer as expensive; the project's polynomial `sincos`
and `cbrt` (`hosmjax/_fastmath.py`) and the inverse error function of a normal draw are made
of cheap operations, so a value with many consumers can be recomputed in every fused loop
that reads it. This script compiles one control step of the full observer loop (scenario
(b), float64, dt = 1e-3, `control_step` vmapped over N cases, compiled alone) and groups the
operations of its fused loops by the source scope in their metadata (the `op_name` without
its last primitive, e.g. ``vmap(jit(_quadrotor_rhs_parts))/jit(_sincos)``). For each scope:
the fused loops it appears in, its operations in all of them, and the most in one. Where a
scope is one computation, operations beyond the most in one fused loop are recomputation;
a scope that the source calls several times (the four stages of RK4, the three axes of the
observer) legitimately appears in several fused loops, so the column is an upper bound, to
be read with the source.

Prints a table and writes JSON. Run from the repository root:

    .venv/bin/python experiments/benchmarks/bench_fusion.py --out fusion.json
    .venv/bin/python experiments/benchmarks/bench_fusion.py --noise 1e-4   # a noisy case
"""

from __future__ import annotations

import argparse
import collections
import json
import re
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp

import hosmjax as hj

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64


def paper_cases(n: int, noise_std: float | None):
    """`n` copies of the paper's case (b), each with a key (a noise stream) of its own."""
    one = hj.stack_cases([hj.paper_case("b", noise_std=noise_std)])
    cases = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a, (n,) + a.shape[1:]) if eqx.is_array(a) else a, one
    )
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(3), i))(
        jnp.arange(n, dtype=jnp.uint32)
    )
    return eqx.tree_at(lambda c: c.key, cases, keys)


def fused_computations(text: str) -> list[str]:
    """The fused computations of a compiled program's text, one string each."""
    return [c for c in re.split(r"\n(?=\S)", text) if c.lstrip("%").startswith("fused")]


def compiled_step(n: int, solver: str, noise_std: float | None) -> str:
    """The compiled text of one control step over `n` cases."""
    loop = hj.paper_loop()
    config = hj.SimulationConfig(dt=1e-3, duration=1.0, log_every=1,
                                 solver=hj.named_solver(solver))  # fmt: skip
    cases = paper_cases(n, noise_std)
    carry = jax.vmap(lambda c: hj.initial_state(loop, c))(cases)

    def step(cs, cr):
        return jax.vmap(lambda c, r: hj.control_step(loop, c, config, r, 1, False)[0])(cs, cr)

    program = jax.jit(step, compiler_options=hj.backend_compiler_options())
    return program.lower(cases, carry).compile().as_text()


def scopes(text: str) -> tuple[int, list[dict]]:
    """The number of fused computations and one row per source scope, most repeated first."""
    comps = fused_computations(text)
    per_scope = collections.defaultdict(collections.Counter)
    for i, comp in enumerate(comps):
        for m in re.finditer(r'op_name="([^"]+)"', comp):
            scope = m.group(1).rsplit("/", 1)[0]
            scope = re.sub(r"^jit\(step\)/", "", scope)
            per_scope[scope][i] += 1
    rows = []
    for scope, per in per_scope.items():
        total, most = sum(per.values()), max(per.values())
        rows.append(dict(scope=scope, fusions=len(per), ops=total, most_in_one=most,
                         beyond_most=total - most))  # fmt: skip
    rows.sort(key=lambda r: -r["beyond_most"])
    return len(comps), rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, default=4096)
    p.add_argument("--solver", default="unrolled_rk4", choices=list(hj.SOLVERS))
    p.add_argument("--noise", type=float, default=None, help="noise std [m, rad] (default none)")
    p.add_argument("--rows", type=int, default=15)
    p.add_argument("--out", default="experiments/benchmarks/results/fusion.json")
    a = p.parse_args(argv)
    if a.noise is not None and not a.noise >= 0:
        p.error(f"--noise must be >= 0 (m, rad); got {a.noise}")
    n_fused, rows = scopes(compiled_step(a.n, a.solver, a.noise))
    total = sum(r["ops"] for r in rows)
    print(f"one control step, N = {a.n}, solver {a.solver}, noise {a.noise}: {n_fused} fused "
          f"computations, {total} operations")  # fmt: skip
    print(f"  {'fusions':>7s} {'ops':>6s} {'most in one':>11s} {'beyond':>6s}  scope")
    for r in rows[: a.rows]:
        print(f"  {r['fusions']:7d} {r['ops']:6d} {r['most_in_one']:11d} {r['beyond_most']:6d}"
              f"  {r['scope'][-100:]}")  # fmt: skip
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(jax=jax.__version__, n=a.n, solver=a.solver, noise=a.noise,
                                   fused_computations=n_fused, rows=rows), indent=2))  # fmt: skip
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
