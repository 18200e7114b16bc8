"""The benchmark suite behind `hosmjax bench`: prints a table per section and writes JSON.

Sections (each measured in this process, float64):

1. `loop`: case-steps per second of the full closed loop (observer in the loop, and the
   true-state loop) for N cases, the batch split over every local device (shard_map);
   compile time (tracing, lowering and compiling) and XLA's peak memory estimate of the
   compiled program. Beside it, two bounds measured the same way (`bound_programs`): the
   loop's diffrax solver on a trivial right-hand side, and the plant step alone: no loop
   step can be faster than its own plant step.
2. `stages`: the per-stage breakdown of one step, each stage in isolation
   (`bench_stages.py`).
3. `lie`: the AD Lie terms against a closed form of the same terms (the sympy derivation of
   `tests/symbolic_quadrotor.py`, `bench_lie.py`).
4. `tuning`: the cost of the tuning gradients (the surrogate's first-order gradient in
   reverse and forward mode, the exact loop's zeroth-order samples) as multiples of one exact
   forward pass of the same batch, with compile times and XLA's memory estimates.
5. `numpy`: the NumPy implementation of the same loop batched over cases
   (`numpy_loop.py`), the yardstick.
6. `montecarlo`: the Monte Carlo engine's own steady throughput, a study taken end to end
   with its metrics on, compilation excluded by differencing two horizons, for each plant
   solver; and the roofline line of its step (flops and bytes per case-step from XLA's cost
   analysis, achieved GFLOP/s per core, kernels per step; `bench_montecarlo.py`).

On a CPU-only machine the host is split into one XLA device per core, and XLA's multi-output
fusion is on unless ``--no-fusion`` (both set before JAX starts). Where JAX sees a GPU the
loop section runs there too.

    .venv/bin/python experiments/benchmarks/suite.py --out experiments/benchmarks/results/suite.json
    .venv/bin/python experiments/benchmarks/suite.py --quick     # small sizes, a smoke run
"""

from __future__ import annotations

import os
import sys

import hosmjax as hj  # noqa: E402  (loads no JAX)

hj.split_host_devices()  # one XLA device per core, before JAX starts
if "--no-fusion" not in sys.argv[1:]:
    hj.use_multi_output_fusion()  # as the command line has it (`hosmjax bench --no-fusion`)

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.flatten_util  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, PartitionSpec  # noqa: E402

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parents[1]))

from timing import compile_and_time  # noqa: E402  (experiments/benchmarks/timing.py)


# --------------------------------------------------------------------------------------
# 1. The loop
# --------------------------------------------------------------------------------------
def batch_cases(n: int, seed: int = 0) -> hj.Case:
    """N cases of scenario (b) with perturbed mass (+-10 %) and inertias (+-20 %): the cases
    the NumPy yardstick simulates too (`numpy_loop.hosmjax_cases`)."""
    import numpy_loop

    return numpy_loop.hosmjax_cases(n, seed)


def _sharded(run_one, n_devices: int, devices=None):
    """`run_one(case) -> final state` vmapped over a batch of cases, the batch split over
    `n_devices` devices (shard_map), jitted with the library's compiler options on the CPU."""

    def run(cases):
        return jax.vmap(run_one)(cases)

    if n_devices > 1:
        mesh = Mesh(np.array((devices or jax.local_devices())[:n_devices]), ("case",))
        spec = PartitionSpec("case")
        run = jax.shard_map(run, mesh=mesh, in_specs=(spec,), out_specs=spec, check_vma=False)
    on_cpu = (devices or jax.local_devices())[0].platform == "cpu"
    return jax.jit(run, compiler_options=hj.COMPILER_OPTIONS if on_cpu else {})


def _sharded_simulate(loop, config, n_devices: int, devices=None):
    return _sharded(lambda c: hj.simulate(loop, c, config).final.x, n_devices, devices)


def _measure_program(fn, cases, n_steps: int, repeats: int) -> dict:
    """Compile `fn` for `cases` (timed), then time `repeats` warm calls."""
    t0 = time.perf_counter()
    compiled = fn.lower(cases).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    peak = (
        None
        if mem is None
        else int(mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes)
    )
    jax.block_until_ready(compiled(cases))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(cases))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    rate = cases.x0.shape[0] * n_steps / med
    return dict(
        n_steps=n_steps, median_s=med, times_s=times, compile_s=compile_s, peak_bytes=peak,
        case_steps_per_s=rate, ns_per_case_step=1e9 / rate,
    )  # fmt: skip


def _devices_for(n: int, devices) -> int:
    """The most devices that split `n` cases evenly."""
    return max(d for d in range(1, len(devices) + 1) if n % d == 0)


def _loop_config(duration: float) -> hj.SimulationConfig:
    return hj.SimulationConfig(dt=1e-3, duration=duration, log_every=int(round(duration / 1e-3)))


def bench_loop(sizes, duration, repeats, devices=None, label="cpu"):
    devices = devices or jax.local_devices()
    config = _loop_config(duration)
    loops = {
        "observer": hj.paper_loop(),
        "true-state": hj.paper_loop(derivative_source="true", inner_state="true"),
    }
    rows = []
    for name, loop in loops.items():
        for n in sizes:
            nd = _devices_for(n, devices)
            cases = batch_cases(n)
            if label != "cpu":
                cases = jax.device_put(cases, devices[0])
            fn = _sharded_simulate(loop, config, nd, devices)
            row = _measure_program(fn, cases, config.n_steps, repeats)
            rows.append(dict(device=label, loop=name, n_cases=n, n_devices=nd, **row))
            rate, peak_mib = row["case_steps_per_s"] / 1e6, (row["peak_bytes"] or 0) / 2**20
            print(
                f"  {label:4s} {name:10s} N={n:6d} ({nd} dev)  {rate:7.3f} M case-steps/s"
                f"  {row['ns_per_case_step']:8.0f} ns/case-step"
                f"  compile {row['compile_s']:5.1f} s  peak {peak_mib:8.1f} MiB",
                flush=True,
            )
    return rows


def bound_programs(config: hj.SimulationConfig) -> dict:
    r"""What bounds the loop's throughput from above, whatever the controller and observer
    cost: `name -> run_one(case) -> final state`, each stepped `config.n_steps` times.

    - `"diffrax RK4, trivial field"`: the loop's solver (`config.solver`, diffrax) on the
      14-component state tuple with $x' = -10^{-3} x$: diffrax's stage machinery with an
      almost free right-hand side.
    - `"plant step alone"`: `hj.plant_step` of the case's true model and disturbance with
      the input held at zero: the plant part of every loop step (four right-hand sides,
      the disturbance inside them) and nothing else.
    """
    import diffrax
    import jax.numpy as jnp

    solver, dt, steps = config.solver, config.dt, config.n_steps
    trivial = diffrax.ODETerm(lambda t, xs, args: tuple(-1e-3 * x for x in xs))

    def machinery(case):
        def body(x, k):
            t = jnp.asarray(k, jnp.float64) * dt
            xs = tuple(x[i] for i in range(x.shape[0]))
            state = solver.init(trivial, t, t + dt, xs, None)
            xs = solver.step(trivial, t, t + dt, xs, None, state, made_jump=False)[0]
            return jnp.stack(xs), None

        return jax.lax.scan(body, case.x0, jnp.arange(steps))[0]

    def plant(case):
        args = hj.PlantArgs(disturbance=case.disturbance, wind=jnp.zeros(3))
        u = jnp.zeros(4)

        def body(x, k):
            t = jnp.asarray(k, jnp.float64) * dt
            return hj.plant_step(solver, case.plant, x, u, t, dt, args, config.substeps), None

        return jax.lax.scan(body, case.x0, jnp.arange(steps))[0]

    return {"diffrax RK4, trivial field": machinery, "plant step alone": plant}


def bench_bounds(sizes, duration, repeats, devices=None, label="cpu"):
    """Throughput of `bound_programs` for N cases, split over the devices as the loop is."""
    devices = devices or jax.local_devices()
    config = _loop_config(duration)
    rows = []
    for name, run_one in bound_programs(config).items():
        for n in sizes:
            nd = _devices_for(n, devices)
            cases = batch_cases(n)
            if label != "cpu":
                cases = jax.device_put(cases, devices[0])
            row = _measure_program(_sharded(run_one, nd, devices), cases, config.n_steps, repeats)
            rows.append(dict(device=label, bound=name, n_cases=n, n_devices=nd, **row))
            print(
                f"  {label:4s} {name:27s} N={n:6d} ({nd} dev)"
                f"  {row['case_steps_per_s'] / 1e6:7.3f} M case-steps/s"
                f"  {row['ns_per_case_step']:8.0f} ns/case-step",
                flush=True,
            )
    return rows


# --------------------------------------------------------------------------------------
# 2-5. Stages, Lie terms, tuning objective, NumPy yardstick
# --------------------------------------------------------------------------------------
def bench_stage_breakdown(n, steps, repeats):
    import bench_stages

    return bench_stages.measure(n, steps, repeats)


def bench_lie_terms(n, repeats):
    import bench_lie

    params = hj.QuadrotorParams(Ix=1.1, Iy=1.3, Iz=1.7)
    xs = bench_lie.random_states(n=n)
    closed = bench_lie.symbolic_terms()
    rows = {}
    for name, fn in (("ad", hj.lie_terms), ("closed form", closed)):
        rows[name] = bench_lie.measure(fn=fn, xs=xs, params=params, repeats=repeats, min_time=0.2)
    ratio = rows["ad"]["ns_per_case"] / rows["closed form"]["ns_per_case"]
    err = bench_lie.check_agreement(ad=hj.lie_terms, closed=closed, xs=xs[:64], params=params)
    for name, r in rows.items():
        print(f"  {name:12s} {r['ns_per_case']:8.1f} ns/state", flush=True)
    print(f"  AD / closed form = {ratio:.2f} (max relative difference {err:.1e})", flush=True)
    return dict(rows=rows, ratio=ratio, max_relative_difference=err, n=n)


def bench_tuning(n_cases, duration, repeats, modes=("reverse", "forward")):
    """Cost of the tuning gradients against one exact forward pass of the same batch: the
    surrogate's per-case first-order gradients (reverse mode over a batched design, the
    tuner's default; forward mode, one tangent per tuned gain), the exact loop's zeroth-order
    samples (2N cases), and the exact objective itself; compile time and XLA's memory
    estimate of each program. The cases are the default tuning study's
    (`sweeps/tuning.toml`, both readings), `duration` seconds at dt = 1e-3."""
    opts, study = hj.parse_tuning((HERE.parents[1] / "sweeps" / "tuning.toml").read_text())
    study = dataclasses.replace(study, cases=max(study.cases, -(-n_cases // study.n_points)))
    base, cases, config = hj.study_batch(study, hj.split_indices(study, n_cases))
    cases = hj.shard_cases(cases)  # over every device, as the tuner lays out its batches
    # the tuner's plant solver (`simulation.solver = "auto"`: `UnrolledRK4` with XLA's
    # multi-output fusion, diffrax's stage loop without it)
    config = dataclasses.replace(config, duration=duration)
    print(f"  plant solver {type(config.solver).__name__}, multi-output fusion "
          f"{'on' if hj.multi_output_fusion() else 'off'}", flush=True)
    weights = hj.ObjectiveWeights(settle=min(opts["settle"], duration / 2),
                                  chattering_limit=900.0, chattering_penalty=1.0)  # fmt: skip
    gains = hj.TunableGains.paper()
    params, frozen = eqx.partition(gains, hj.tune_mask())
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    w = jax.numpy.full(n_cases, 1.0 / n_cases)
    steps = n_cases * config.n_steps
    options = hj.backend_compiler_options()
    rows = {}

    def measure(name, fn, *args):
        compiled, med, compile_s = compile_and_time(fn, *args, repeats=repeats,
                                                    compiler_options=options)  # fmt: skip
        mem = compiled.memory_analysis()
        est = (mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes)
        rows[name] = dict(median_s=med, compile_s=compile_s, ns_per_case_step=1e9 * med / steps,
                          xla_memory_mib=est / 2**20)  # fmt: skip

    for mode in modes:
        tuner = hj.Tuner(base=base, config=config, weights=weights, mode=mode)
        if "exact objective" not in rows:
            measure("exact objective", lambda v, c, t=tuner: t.exact_loss(
                eqx.combine(unravel(v), frozen), c), flat, cases)  # fmt: skip
            zo = lambda v, c, k, t=tuner: hj.zeroth_order_samples(  # noqa: E731
                t, v, unravel, frozen, c, k, 0.05)["u"]  # fmt: skip
            measure("zeroth-order samples (2N)", zo, flat, cases, jax.random.PRNGKey(0))
        measure(f"first-order gradient, {mode}", lambda v, c, t=tuner: t.case_gradients(
            v, unravel, frozen, c, w), flat, cases)  # fmt: skip
    base_s = rows["exact objective"]["median_s"]
    for name, r in rows.items():
        r["multiple_of_exact"] = r["median_s"] / base_s
        print(f"  {name:32s} {r['ns_per_case_step']:8.0f} ns/case-step = "
              f"{r['multiple_of_exact']:5.2f} x exact; compile {r['compile_s']:5.1f} s; XLA "
              f"memory {r['xla_memory_mib']:7.1f} MiB", flush=True)  # fmt: skip
    return dict(n_cases=n_cases, duration=duration, tuned=int(flat.size), rows=rows,
                plant_solver=type(config.solver).__name__)


def bench_numpy(sizes, steps, repeats):
    import numpy_loop

    numpy_loop.keep_freed_memory()
    rows = numpy_loop.time_loop(
        sizes=sizes, n_steps=steps, repeats=repeats, solvers=("lapack", "structured")
    )
    return rows


def _loop_vs_bound(loop_rows, bound_rows) -> list[dict]:
    """The observer loop's throughput as a fraction of the plant-step bound at each N."""
    plant = {r["n_cases"]: r for r in bound_rows if r["bound"] == "plant step alone"}
    out = []
    for r in loop_rows:
        if r["loop"] == "observer" and r["n_cases"] in plant:
            frac = r["case_steps_per_s"] / plant[r["n_cases"]]["case_steps_per_s"]
            out.append(dict(n_cases=r["n_cases"], fraction_of_plant_bound=frac))
            print(f"  observer loop, N={r['n_cases']}: {frac:.2f} of the plant-step bound",
                  flush=True)  # fmt: skip
    return out


SECTIONS = ("loop", "montecarlo", "stages", "lie", "tuning", "numpy")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter,
                                allow_abbrev=False)  # "--no-fusion" is read before parsing
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096, 16384])
    p.add_argument("--duration", type=float, default=0.2, help="simulated seconds (dt = 1e-3)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=SECTIONS)
    p.add_argument(
        "--tuning-modes", nargs="+", default=["reverse", "forward"],
        choices=["forward", "reverse"], help="gradient modes of the tuning section",
    )  # fmt: skip
    p.add_argument("--quick", action="store_true", help="small sizes and horizons (smoke run)")
    p.add_argument("--out", default="experiments/benchmarks/results/suite.json")
    p.add_argument("--no-fusion", action="store_true",
                   help="leave XLA's multi-output fusion off (read before JAX starts)")
    a = p.parse_args(argv)
    if a.quick:
        a.sizes, a.duration, a.repeats = [1, 64], 0.05, 1
    meta = dict(
        jax=jax.__version__, backend=jax.default_backend(), cpu_count=os.cpu_count(),
        devices=[str(d) for d in jax.devices()], machine=platform.machine(),
        processor=platform.processor(), hosmjax=hj.__version__,
        xla_flags=os.environ.get("XLA_FLAGS", ""), xla_multi_output_fusion=hj.multi_output_fusion(),
        load_average=os.getloadavg() if hasattr(os, "getloadavg") else None,
        started=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    )  # fmt: skip
    results = dict(meta=meta)
    n_stage = 256 if a.quick else min(4096, max(a.sizes))
    if "loop" in a.sections:
        print("loop (full closed loop, float64):", flush=True)
        results["loop"] = bench_loop(a.sizes, a.duration, a.repeats)
        gpus = (
            [d for d in jax.devices() if d.platform == "gpu"]
            if jax.default_backend() != "cpu"
            else []
        )
        if gpus:
            results["loop_gpu"] = bench_loop(a.sizes, a.duration, a.repeats, gpus, label="gpu")
        print("bounds (what the loop cannot exceed, whatever the controller and observer cost):",
              flush=True)  # fmt: skip
        results["bounds"] = bench_bounds(a.sizes, a.duration, a.repeats)
        if gpus:
            results["bounds_gpu"] = bench_bounds(a.sizes, a.duration, a.repeats, gpus, "gpu")
        results["loop_vs_bound"] = _loop_vs_bound(results["loop"], results["bounds"])
    if "montecarlo" in a.sections:
        import bench_montecarlo

        n_mc = 256 if a.quick else 4096
        horizons = (0.1, 1.0) if a.quick else (1.0, 5.0)
        print(f"Monte Carlo engine, steady state ({horizons[1]:g} s minus {horizons[0]:g} s):",
              flush=True)  # fmt: skip
        rows = bench_montecarlo.measure(n_mc, list(hj.SOLVERS), horizons, a.repeats)
        results["montecarlo"] = rows
        results["roofline"] = bench_montecarlo.roofline(n_mc, bench_montecarlo.fastest(rows))
    if "stages" in a.sections:
        print(f"stages (N = {n_stage}, one device):", flush=True)
        results["stages"] = bench_stage_breakdown(n_stage, 10 if a.quick else 50, a.repeats)
    if "lie" in a.sections:
        print("Lie terms b, Delta:", flush=True)
        results["lie"] = bench_lie_terms(256 if a.quick else 4096, a.repeats)
    if "tuning" in a.sections:
        print("tuning objective:", flush=True)
        results["tuning"] = bench_tuning(
            4 if a.quick else 128, 0.04 if a.quick else 2.0, a.repeats, tuple(a.tuning_modes)
        )
    if "numpy" in a.sections:
        print("NumPy yardstick (same loop, batched over cases):", flush=True)
        results["numpy"] = bench_numpy([64] if a.quick else [1024, 4096],
                                       20 if a.quick else 200, a.repeats)  # fmt: skip
    if "loop" in a.sections and "numpy" in a.sections:
        # The observer loop against the faster NumPy variant at the same N (the yardstick's
        # largest), or at the loop's largest N when the loop did not run that size.
        numpy_n = max(x["n_cases"] for x in results["numpy"])
        big = [r for r in results["loop"] if r["loop"] == "observer"]
        same = [r for r in big if r["n_cases"] == numpy_n]
        best_jax = same[0] if same else max(big, key=lambda r: r["n_cases"])
        ref = [r for r in results["numpy"] if r["n_cases"] == numpy_n]
        best_np = max(ref, key=lambda r: r["case_steps_per_s"])
        ratio = best_jax["case_steps_per_s"] / best_np["case_steps_per_s"]
        results["speedup_vs_numpy"] = dict(
            jax_n=best_jax["n_cases"], numpy_n=best_np["n_cases"], ratio=ratio
        )
        print(f"observer loop, N={best_jax['n_cases']}: {ratio:.2f}x the NumPy yardstick "
              f"(N={best_np['n_cases']})", flush=True)  # fmt: skip
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2, default=str))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
