"""Cost of the reverse-mode tuning gradient on a long horizon: 256 cases of the default tuning
study (`sweeps/tuning.toml`, both readings) over 20 s at dt = 1e-3, against one exact forward
pass of the same batch.

Runs in this process, on `--devices` XLA host devices (default one; `hosmjax tune` lays its
batches over one per core): the exact objective, then the surrogate's per-case first-order
gradient (reverse mode, each step rematerialised; `--segment S` also rematerialises segments
of S steps, which bounds the memory of the stored carries at the price of a second forward
replay). Reports compile times, XLA's memory estimate of each compiled program, the run
times (median of `--repeats`) and their ratio, and the process's peak resident memory
(compilation included; run one configuration per process to read it for that
configuration alone). Prints a table and writes JSON.

    python experiments/tuning_memory.py --out results/tuning_memory.json
    python experiments/tuning_memory.py --out results/tuning_memory_seg.json --segment 1000
    python experiments/tuning_memory.py --out results/tuning_memory_2dev.json --devices 2
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import statistics
import time
from pathlib import Path

import hosmjax as hj

STUDY = Path(__file__).resolve().parents[1] / "sweeps" / "tuning.toml"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--cases", type=int, default=256)
    p.add_argument("--duration", type=float, default=20.0)
    p.add_argument("--segment", type=int, default=None,
                   help="rematerialised segment length (default: none, every step's carry "
                        "kept)")  # fmt: skip
    p.add_argument("--mode", choices=("reverse", "forward"), default="reverse")
    p.add_argument("--repeats", type=int, default=3,
                   help="runs of each compiled program; the median is reported")  # fmt: skip
    p.add_argument("--devices", type=int, default=1,
                   help="XLA host devices, the batch sharded over them (`shard_cases`) as "
                        "`hosmjax tune` lays it (one per core there); default 1")  # fmt: skip
    a = p.parse_args(argv)
    if a.devices < 1:
        p.error(f"--devices must be at least 1, got {a.devices}")
    if a.repeats < 1:
        p.error(f"--repeats must be at least 1, got {a.repeats}")
    if a.cases % a.devices:  # `shard_cases` leaves a batch it cannot split evenly unsharded
        p.error(f"--cases ({a.cases}) must be a multiple of --devices ({a.devices})")
    hj.split_host_devices(n=a.devices)  # unless XLA_FLAGS sets the count already
    # JAX starts here, after the device count is set
    import equinox as eqx
    import jax
    import jax.flatten_util
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64
    if a.devices > 1 and jax.local_device_count() != a.devices:
        p.error(f"--devices {a.devices}: JAX sees {jax.local_device_count()} device(s); "
                f"XLA_FLAGS sets the host device count")  # fmt: skip
    opts, study = hj.parse_tuning(STUDY.read_text())
    study = dataclasses.replace(study, cases=max(study.cases, a.cases // study.n_points))
    base, cases, config = hj.study_batch(study, hj.split_indices(study, a.cases))
    if a.devices > 1:
        cases = hj.shard_cases(cases)
    config = hj.SimulationConfig(dt=config.dt, duration=a.duration, log_every=1)
    weights = hj.ObjectiveWeights(settle=opts["settle"], chattering_limit=1000.0,
                                  chattering_penalty=1.0)  # fmt: skip
    segment = a.segment or config.n_steps
    tuner = hj.Tuner(base=base, config=config, weights=weights, mode=a.mode, segment=segment)
    params, frozen = eqx.partition(hj.TunableGains.paper(), hj.tune_mask())
    flat, unravel = jax.flatten_util.ravel_pytree(params)
    w = jnp.full(a.cases, 1.0 / a.cases)
    options = hj.backend_compiler_options()
    programs = {
        "exact objective": jax.jit(
            lambda v, c: tuner.exact_loss(eqx.combine(unravel(v), frozen), c),
            compiler_options=options),
        f"first-order gradient ({a.mode})": jax.jit(
            lambda v, c: tuner.case_gradients(v, unravel, frozen, c, w),
            compiler_options=options),
    }  # fmt: skip
    rows = []
    for name, fn in programs.items():
        t0 = time.perf_counter()
        compiled = fn.lower(flat, cases).compile()
        compile_s = time.perf_counter() - t0
        mem = compiled.memory_analysis()
        est = (mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes)
        runs = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(compiled(flat, cases))
            runs.append(time.perf_counter() - t0)
        run_s = statistics.median(runs)
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        rows.append(dict(program=name, compile_s=compile_s, run_s=run_s, runs_s=runs,
                         xla_memory_mib=est / 2**20, peak_rss_mib_so_far=rss))  # fmt: skip
        print(f"{name:30s} compile {compile_s:6.1f} s, run {run_s:7.1f} s (median of "
              f"{len(runs)}, min {min(runs):.1f}), XLA memory "
              f"{est / 2**20:8.1f} MiB, process peak RSS so far {rss:8.1f} MiB",
              flush=True)  # fmt: skip
    ratio = rows[1]["run_s"] / rows[0]["run_s"]
    print(f"gradient / exact forward pass = {ratio:.2f} ({a.cases} cases x {a.duration:g} s, "
          f"segment {'none' if a.segment is None else a.segment}, "
          f"{a.devices} device(s))", flush=True)  # fmt: skip
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(cases=a.cases, duration=a.duration, segment=a.segment,
                                   mode=a.mode, devices=a.devices, rows=rows,
                                   ratio=ratio), indent=2))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
