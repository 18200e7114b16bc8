"""Where the cost of the tuning gradient is: the same program with parts taken out.

For a batch of the default tuning study (`sweeps/tuning.toml`), times the exact objective,
the surrogate's forward pass, the per-case reverse-mode gradient with one cotangent (the
objective alone) and with the two the tuner computes (the objective and the chattering),
and, with `--variants`, the same programs with the plant's RK4 replaced by explicit Euler
(one stage instead of four: the solver's share), with the unrolled RK4, and without
rematerialisation (every step's intermediates stored). Prints a table (ns per case-step and
multiples of the exact pass) and writes JSON. Run from the repository root:

    .venv/bin/python experiments/benchmarks/bench_tuning_parts.py --out parts.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

import diffrax
import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp

import hosmjax as hj

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64
HERE = Path(__file__).resolve().parent


def _problem(n_cases: int, duration: float, solver=None):
    opts, study = hj.parse_tuning((HERE.parents[1] / "sweeps" / "tuning.toml").read_text())
    study = dataclasses.replace(study, cases=max(study.cases, -(-n_cases // study.n_points)))
    base, cases, config = hj.study_batch(study, hj.split_indices(study, n_cases))
    kw = {} if solver is None else {"solver": solver}
    config = hj.SimulationConfig(dt=config.dt, duration=duration, log_every=1, **kw)
    weights = hj.ObjectiveWeights(settle=min(opts["settle"], duration / 2),
                                  chattering_limit=900.0, chattering_penalty=1.0)  # fmt: skip
    return base, hj.shard_cases(cases), config, weights


def measure(variant: str, n_cases: int, duration: float, repeats: int) -> list[dict]:
    solver = {"euler": diffrax.Euler(), "unrolled": hj.UnrolledRK4()}.get(variant)
    base, cases, config, weights = _problem(n_cases, duration, solver)
    # the tuner rematerialises every step in reverse mode; its forward mode does not
    mode = "forward" if variant == "stored" else "reverse"
    tuner = hj.Tuner(base=base, config=config, weights=weights, mode=mode)
    params, frozen = eqx.partition(hj.TunableGains.paper(), hj.tune_mask())
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    w = jnp.full(n_cases, 1.0 / n_cases)

    def objectives(v_rows, cs):
        designs = jax.vmap(lambda v: eqx.combine(unravel(v), frozen))(v_rows)
        j, m = tuner.objectives(designs, cs, smooth=True, batched=True)
        return jnp.stack([jnp.sum(w * j), jnp.mean(m.chattering)])

    def rows(v):
        return jnp.broadcast_to(v, (n_cases, v.shape[0]))

    programs = {
        "exact objective": lambda v, cs: tuner.exact_loss(eqx.combine(unravel(v), frozen), cs),
        "surrogate forward pass": lambda v, cs: objectives(rows(v), cs),
        "gradient, one cotangent": lambda v, cs: jax.grad(
            lambda r: objectives(r, cs)[0])(rows(v)),  # fmt: skip
        "gradient, two cotangents": lambda v, cs: jax.jacrev(
            lambda r: objectives(r, cs))(rows(v)),  # fmt: skip
    }
    if variant == "stored":
        programs = {k: programs[k] for k in ("exact objective", "gradient, two cotangents")}
    steps = n_cases * config.n_steps
    out, base_s = [], None
    for name, fn in programs.items():
        t0 = time.perf_counter()
        compiled = jax.jit(fn, compiler_options=hj.backend_compiler_options()).lower(
            flat, cases).compile()  # fmt: skip
        compile_s = time.perf_counter() - t0
        jax.block_until_ready(compiled(flat, cases))
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(flat, cases))
            times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        base_s = med if base_s is None else base_s
        row = dict(variant=variant, program=name, ns_per_case_step=1e9 * med / steps,
                   multiple_of_exact=med / base_s, compile_s=compile_s)  # fmt: skip
        print(f"  {variant:9s} {name:26s} {row['ns_per_case_step']:8.0f} ns/case-step "
              f"{row['multiple_of_exact']:6.2f} x exact  compile {compile_s:5.1f} s", flush=True)
        out.append(row)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", type=int, default=128)
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--variants", nargs="+", default=["rk4", "euler", "unrolled", "stored"],
                   choices=["rk4", "euler", "unrolled", "stored"])  # fmt: skip
    p.add_argument("--out", default="tuning_parts.json")
    a = p.parse_args()
    print(f"{a.cases} cases x {a.duration} s, {jax.local_device_count()} device(s)", flush=True)
    rows = [r for v in a.variants for r in measure(v, a.cases, a.duration, a.repeats)]
    Path(a.out).write_text(json.dumps(dict(cases=a.cases, duration=a.duration,
                                           devices=jax.local_device_count(), rows=rows),
                                      indent=2))  # fmt: skip
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
