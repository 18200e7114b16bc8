r"""The plant solver of the tuning surrogate: its gradients against the RK4 surrogate's, and
their cost against the exact loop's forward pass.

The tuner's gradient is that of a surrogate loop (the observer's powers smoothed); its
exact loop, on which every step is accepted or rejected, steps the plant by RK4. This script
builds the surrogate with another plant solver (`--solvers`: diffrax's `Euler`, `Midpoint`,
`Heun`, or `rk4`, the tableau the exact loop uses) and measures, on the training batch of a
tuning study (`sweeps/tuning.toml`: 128 cases x 8 s at dt = 1e-3, batches over every local
device):

- **agreement**: at the paper's gains and at `--points` random designs around them (log
  gains moved by `--spread` standard deviations), the batch gradients of the tracking
  objective $\sum_i w_i J_i$ and of the mean chattering, in the tuned coordinates, with the
  cosine and the relative norm of the difference against the RK4 surrogate's; the
  surrogate's objectives too;
- **cost**: the per-case gradient the tuner computes (`Tuner.case_gradients`, reverse mode,
  two cotangents) with each solver, as a multiple of the exact objective's forward pass (RK4,
  not smoothed) of the same batch, compiled once each, median of `--repeats`.

Prints a table and writes JSON. Run from the repository root:

    .venv/bin/python experiments/surrogate_solver.py --out results/surrogate_solver.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import hosmjax as hj

hj.split_host_devices()  # one XLA host device per core, as `hosmjax tune` has them

import diffrax  # noqa: E402  (after the device count is set)
import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.flatten_util  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64

sys.path.insert(0, str(Path(__file__).resolve().parent / "benchmarks"))
from timing import compile_and_time  # noqa: E402  (experiments/benchmarks/timing.py)

SOLVERS = {"rk4": None, "unrolled_rk4": hj.UnrolledRK4, "euler": diffrax.Euler,
           "midpoint": diffrax.Midpoint, "heun": diffrax.Heun}  # fmt: skip


def _timed(fn, *args, repeats: int):
    return compile_and_time(fn, *args, repeats=repeats,
                            compiler_options=hj.backend_compiler_options())  # fmt: skip


def _cos(a, b) -> float:
    return float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--study", default="sweeps/tuning.toml")
    p.add_argument("--solvers", nargs="+", default=["rk4", "euler", "midpoint"],
                   choices=sorted(SOLVERS))  # fmt: skip
    p.add_argument("--train-cases", type=int, default=None)
    p.add_argument("--duration", type=float, default=None, help="horizon [s] (default: study)")
    p.add_argument("--points", type=int, default=3)
    p.add_argument("--spread", type=float, default=0.2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default="surrogate_solver.json")
    a = p.parse_args()
    problem = hj.tuning_problem(a.study, train_cases=a.train_cases)
    config = problem.config
    if a.duration is not None:
        config = dataclasses.replace(config, duration=a.duration)
    cases = problem.train
    n = int(jax.tree_util.tree_leaves(cases)[0].shape[0])
    steps = n * config.n_steps
    print(f"{n} training cases x {config.duration:g} s, {jax.local_device_count()} device(s)",
          flush=True)  # fmt: skip
    params, frozen = eqx.partition(problem.start, problem.mask)
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    w = jnp.full(n, 1.0 / n)
    rng = np.random.default_rng(0)
    points = [np.asarray(flat)] + [
        np.asarray(flat) * np.exp(a.spread * rng.standard_normal(flat.shape))
        for _ in range(a.points)
    ]
    exact_tuner = dataclasses.replace(problem.tuner(), config=config)
    _, exact_s, exact_compile = _timed(
        lambda v, cs: exact_tuner.exact_loss(eqx.combine(unravel(v), frozen), cs),
        flat, cases, repeats=a.repeats,
    )  # fmt: skip
    print(f"  exact objective (rk4): {1e9 * exact_s / steps:7.0f} ns/case-step, "
          f"compile {exact_compile:5.1f} s", flush=True)  # fmt: skip
    rows, grads = [], {}
    for name in a.solvers:
        solver = SOLVERS[name]
        cfg = config if solver is None else dataclasses.replace(config, solver=solver())
        tuner = dataclasses.replace(exact_tuner, config=cfg)
        compiled, med, comp = _timed(
            lambda v, cs, tuner=tuner: tuner.case_gradients(v, unravel, frozen, cs, w),
            flat, cases, repeats=a.repeats,
        )  # fmt: skip
        grads[name] = []
        for v in points:
            out = compiled(jnp.asarray(v), cases)
            grads[name].append(dict(
                objective=float(jnp.sum(w * out["values"])),
                chattering=float(jnp.mean(out["chattering"])),
                g=np.asarray(jnp.mean(out["rows"], axis=0)),
                gc=np.asarray(jnp.mean(out["chattering_rows"], axis=0)),
            ))  # fmt: skip
        row = dict(solver=name, ns_per_case_step=1e9 * med / steps,
                   multiple_of_exact=med / exact_s, compile_s=comp)  # fmt: skip
        print(f"  gradient, {name:8s}: {row['ns_per_case_step']:7.0f} ns/case-step, "
              f"{row['multiple_of_exact']:5.2f} x exact, compile {comp:5.1f} s", flush=True)
        rows.append(row)
    agreement = []
    if "rk4" in grads:
        ref = grads["rk4"]
        for name in a.solvers:
            for i, (g, r) in enumerate(zip(grads[name], ref, strict=True)):
                agreement.append(dict(
                    solver=name, point=i,
                    objective=g["objective"], objective_rk4=r["objective"],
                    chattering=g["chattering"], chattering_rk4=r["chattering"],
                    cos_objective=_cos(g["g"], r["g"]),
                    rel_objective=float(np.linalg.norm(g["g"] - r["g"]) / np.linalg.norm(r["g"])),
                    cos_chattering=_cos(g["gc"], r["gc"]),
                    rel_chattering=float(np.linalg.norm(g["gc"] - r["gc"])
                                         / np.linalg.norm(r["gc"])),
                ))  # fmt: skip
                x = agreement[-1]
                print(f"  {name:8s} point {i}: J {x['objective']:.6e} "
                      f"(rk4 {x['objective_rk4']:.6e})"
                      f"  TV {x['chattering']:.6e} (rk4 {x['chattering_rk4']:.6e})"
                      f"  cos {x['cos_objective']:.6f} rel {x['rel_objective']:.2e}"
                      f"  chattering cos {x['cos_chattering']:.6f} rel {x['rel_chattering']:.2e}",
                      flush=True)  # fmt: skip
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(dict(
        cases=n, duration=config.duration, devices=jax.local_device_count(),
        exact_ns_per_case_step=1e9 * exact_s / steps, exact_compile_s=exact_compile,
        cost=rows, agreement=agreement, spread=a.spread,
    ), indent=2))  # fmt: skip
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
