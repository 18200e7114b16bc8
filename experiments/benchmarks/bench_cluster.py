"""The Dask executor against the single-process engine, and its compilation cache.

1. Throughput: a 2,000-case study (scenario (b), 5 s at dt = 1e-3, the paper's disturbance
   switched on at 2 s, mass uncertain, metrics on), run by `hj.run_study` in this process on
   every local device, and by `hj.run_study_dask` on a `LocalCluster` of `--workers` worker
   processes with one device each; wall time of each, from the call to the merged dataset,
   compilation included (each run compiles its chunk program once per process).
2. Compile once per worker: a study of the same shape (another seed) on a new one-worker
   cluster, first with an empty persistent compilation cache, then with the cache the first
   run wrote; the first chunk's task time of each (a cold worker compiles, a warm cache
   loads the compiled program).

Run from the repository root (the host is split into one XLA device per core for the
single-process run; the workers are started with one device each):

    .venv/bin/python experiments/benchmarks/bench_cluster.py --out cluster.json
"""

from __future__ import annotations

import os

import hosmjax as hj  # noqa: E402  (loads no JAX)

hj.split_host_devices()  # one XLA device per core, before JAX starts

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64

STUDY = """
[study]
name = "cluster_throughput"
cases = {cases}
seed = {seed}
scenario = "b"
log_cases = 0

[simulation]
dt = 1e-3
duration = {duration}

[metrics]
settle_time = 1.0

[plant]
m = {{dist = "normal", mean = 2.0, std = 0.1}}

[disturbance.sinusoid]
switch_time = 2.0
"""


def _study(cases, duration, seed=1):
    return hj.parse_study(STUDY.format(cases=cases, duration=duration, seed=seed))


def throughput(cases: int, duration: float, workers: int, chunk_size: int, tmp: Path) -> dict:
    study = _study(cases, duration)
    steps = cases * round(duration / 1e-3)
    t0 = time.perf_counter()
    ref = hj.run_study(study, tmp / "single", chunk_size=chunk_size)
    single = time.perf_counter() - t0
    flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=1"  # the workers' own
    try:
        with hj.cluster_client(local_workers=workers) as client:
            t0 = time.perf_counter()
            ds = hj.run_study_dask(study, tmp / "dask", client, chunk_size=chunk_size)
            dask = time.perf_counter() - t0
    finally:
        os.environ["XLA_FLAGS"] = flags
    rel = float(np.nanmax(np.abs(ds["tracking_rms_position"] - ref["tracking_rms_position"])
                          / np.abs(ref["tracking_rms_position"])))  # fmt: skip
    row = dict(cases=cases, duration=duration, case_steps=steps, workers=workers,
               chunk_size=chunk_size, single_process_s=single, dask_s=dask,
               single_case_steps_per_s=steps / single, dask_case_steps_per_s=steps / dask,
               max_relative_difference=rel, single_devices=jax.local_device_count())  # fmt: skip
    print(f"  {cases} cases x {duration:g} s: one process ({jax.local_device_count()} devices) "
          f"{single:.1f} s ({steps / single / 1e6:.2f} M case-steps/s); {workers} Dask workers "
          f"{dask:.1f} s ({steps / dask / 1e6:.2f} M); metrics agree to {rel:.1e}", flush=True)
    return row


def compile_cache(cases: int, duration: float, chunk_size: int, tmp: Path) -> dict:
    cache = tmp / "cache"
    firsts = []
    for label, seed in (("cold", 2), ("warm cache", 3)):
        rows = []
        with hj.cluster_client(local_workers=1) as client:
            hj.run_study_dask(_study(cases, duration, seed), tmp / f"cache_{seed}", client,
                              chunk_size=chunk_size, compile_cache=cache,
                              on_chunk=rows.append)  # fmt: skip
        rows.sort(key=lambda r: r["start"])
        firsts.append(rows[0]["seconds"])
        later = [r["seconds"] for r in rows[1:]]
        print(f"  {label:10s}: first chunk {rows[0]['seconds']:.2f} s, the others "
              f"{np.median(later):.2f} s (median)", flush=True)
    return dict(cold_first_chunk_s=firsts[0], warm_first_chunk_s=firsts[1],
                cache_entries=len(list(cache.iterdir())) if cache.exists() else 0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--cases", type=int, default=2000)
    p.add_argument("--duration", type=float, default=5.0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--chunk-size", type=int, default=256)
    p.add_argument("--out", default="experiments/benchmarks/results/cluster.json")
    p.add_argument("--skip-throughput", action="store_true", help="the cache part only")
    a = p.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="hosmjax_cluster_"))
    row = None
    try:
        if not a.skip_throughput:
            print("throughput:")
            row = throughput(a.cases, a.duration, a.workers, a.chunk_size, tmp)
        print("compilation cache (one worker, 4 chunks of a study of the same shape):")
        cache = compile_cache(4 * a.chunk_size, 2.0, a.chunk_size, tmp)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(jax=jax.__version__, throughput=row, cache=cache), indent=2))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
