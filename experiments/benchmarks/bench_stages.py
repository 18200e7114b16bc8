"""Per-stage cost of one closed-loop step, each stage measured in isolation.

Each stage is `jax.vmap`-ed over N cases and iterated `--steps` times in one jitted
`lax.fori_loop` whose carry feeds the stage's output back into its input (so XLA can neither
hoist nor drop it); the time per case-step is the wall time over N * steps. Prints a table and
writes JSON. Run from the repository root:

    .venv/bin/python experiments/benchmarks/bench_stages.py --n 4096 --out stages.json
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import hosmjax as hj
from hosmjax import _simulation as sim  # the loop's internals, measured one by one

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64


def _states(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = np.tile(np.asarray(hj.hover_state(hj.QuadrotorParams())), (n, 1))
    x[:, :12] += 0.05 * rng.standard_normal((n, 12))
    return jnp.asarray(x)


def _timed(fn, carry, steps: int, repeats: int):
    @functools.partial(jax.jit, compiler_options=hj.backend_compiler_options())
    def run(c):
        return jax.lax.fori_loop(0, steps, lambda i, c_: fn(i, c_), c)

    t0 = time.perf_counter()
    jax.block_until_ready(run(carry))
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(carry))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), compile_s


def stages(n: int):
    """The stages as `(name, step(i, carry) -> carry, carry0)` for N cases."""
    loop = hj.paper_loop()
    cases = hj.stack_cases([hj.paper_case("b")] * 1)
    case1 = jax.tree_util.tree_map(lambda a: a[0], cases)
    config = hj.paper_config(duration=1.0)
    dt = config.dt
    nominal = loop.nominal
    x = _states(n)
    u = jnp.tile(jnp.array([0.0, 0.01, -0.01, 0.001]), (n, 1))
    plants = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,)), case1.plant)
    dist = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), case1.disturbance)
    small = 1e-300  # feeds an output back without changing the input

    def plant(i, c):
        t = jnp.asarray(i, jnp.float64) * dt

        def one(xi, ui, p, d):
            args = hj.PlantArgs(disturbance=d, wind=jnp.zeros(3))
            return hj.plant_step(config.solver, p, xi, ui, t, dt, args)

        return jax.vmap(one)(c, u, plants, dist)

    def rhs(i, c):
        t = jnp.asarray(i, jnp.float64) * dt

        def one(xi, ui, p, d):
            args = hj.PlantArgs(disturbance=d, wind=jnp.zeros(3))
            return xi + small * p.vector_field(t, xi, ui, args)

        return jax.vmap(one)(c, u, plants, dist)

    def lie(i, c):
        def one(xi):
            b, delta = hj.decoupling_terms(
                hj.quadrotor_lie_derivatives(xi, nominal), hj.RELATIVE_DEGREE
            )
            return xi.at[:4].add(small * (b + delta.sum(0)))

        return jax.vmap(one)(c)

    delta0 = jax.vmap(lambda xi: hj.lie_terms(xi, nominal)[1])(x)

    def solve(i, c):
        def one(d, ci):
            return ci + small * hj.inner_loop(ci, d, ci, jnp.asarray(True))

        return jax.vmap(one)(delta0, c)

    obs0 = jax.vmap(lambda xi: loop.observer.init(hj.output(xi)))(x)
    y = jax.vmap(hj.output)(x)
    v = jnp.zeros((n, 4))

    def observer(i, c):
        return jax.vmap(lambda o, yi, vi: loop.observer.step(o, yi, vi, dt)[0])(c, y, v)

    est = jax.vmap(lambda o: o.output_derivatives())(obs0)
    est = est.at[:, :3, 2].set(0.3).at[:, :3, 3].set(0.1)

    def recon(i, c):
        def one(e, xi):
            xh, ok = hj.reconstruct_state(e[:3, :4], e[3, :2], xi[12], xi[13], nominal)
            return xi.at[:12].add(small * xh[:12])

        return jax.vmap(one)(est, c)

    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(n))

    def measure(i, c):
        def one(k, xi):
            case = hj.Case(x0=xi, key=k, noise_std=1e-4)
            return xi.at[:4].add(small * sim._measure(case, xi, sim._noise(case, i)))

        return jax.vmap(one)(keys, c)

    def reference(i, c):
        t = jnp.asarray(i, jnp.float64) * dt
        yd = loop.reference.derivatives(t, 4)
        return c.at[:, :4].add(small * yd[4])

    full_cases = jax.tree_util.tree_map(  # n copies of case (b), without a Python loop
        lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)) if eqx.is_array(a) else a, case1
    )
    process = None
    carry0 = jax.vmap(lambda cs: sim.initial_state(loop, cs, process))(full_cases)

    def step(i, c):
        return jax.vmap(
            lambda cs, ci: sim.control_step(loop, cs, config, ci, i, False, process)[0]
        )(full_cases, c)

    # The Monte Carlo metrics (`case_metrics`): the accumulator update of every step (from
    # the step's `StepSummary`), and the ground truth of a logged step (its `Signals`, with
    # y^(k) by nested jvp, from the step's record, then `update_logged`), which the study does
    # once every `metrics.every` steps. Both from the first step of the full loop below.
    _, summary0, record0 = jax.vmap(lambda cs, ci: sim._step(loop, cs, config, ci, 0, process))(
        full_cases, carry0
    )
    settle, band = 1.0, 0.05
    metric = hj.monte_carlo_metrics(settle, band)
    acc0 = jax.vmap(lambda _: metric.init())(jnp.arange(n))

    def metrics_update(i, c):
        t = jnp.asarray(i, jnp.float64) * dt

        def one(a, s):
            e = s.tracking_error + small * a[0]["sum_e2"]  # `TrackingError`'s sums
            s = eqx.tree_at(lambda s_: s_.tracking_error, s, e)
            return metric.update(a, s, t, jnp.asarray(True))

        return jax.vmap(one)(c, summary0)

    def metrics_logged(i, c):
        t = jnp.asarray(i, jnp.float64) * dt

        def one(a, cs, r):
            r = eqx.tree_at(lambda r_: r_.x, r, r.x.at[0].add(small * a[2]["sum_dist2"][0]))
            signals = sim._signals(loop, cs, config, i, r)
            return metric.update_logged(a, signals, t, jnp.asarray(True))

        return jax.vmap(one)(c, full_cases, record0)

    true_loop = hj.paper_loop(derivative_source="true", inner_state="true")

    def step_true(i, c):
        return jax.vmap(
            lambda cs, ci: sim.control_step(true_loop, cs, config, ci, i, False, process)[0]
        )(full_cases, c)

    return [
        ("plant step (RK4, 4 rhs)", plant, x),
        ("plant rhs (one evaluation)", rhs, x),
        ("Lie terms b, Delta", lie, x),
        ("inner-loop solve", solve, jnp.ones((n, 4))),
        ("observer step", observer, obs0),
        ("reconstruction", recon, x),
        ("measurement (noise)", measure, x),
        ("reference (once, all cases)", reference, x),
        ("metrics update (every step)", metrics_update, acc0),
        ("metrics, logged step (per log)", metrics_logged, acc0),
        ("full step, observer loop", step, carry0),
        ("full step, true-state loop", step_true, carry0),
    ]


def measure(n: int, steps: int, repeats: int, only=None) -> list[dict]:
    """Time every stage (or those whose name contains one of `only`); prints a line each."""
    rows = []
    for name, fn, c0 in stages(n):
        if only and not any(s in name for s in only):
            continue
        med, comp = _timed(fn, c0, steps, repeats)
        ns = 1e9 * med / (n * steps)
        rows.append(dict(stage=name, ns_per_case_step=ns, compile_s=comp, n=n, steps=steps))
        print(f"  {name:32s} {ns:9.1f} ns/case-step   (compile+first {comp:5.1f} s)", flush=True)
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--n", type=int, default=4096)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--only", nargs="*", default=None)
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    rows = measure(a.n, a.steps, a.repeats, a.only)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
