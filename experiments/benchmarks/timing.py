"""Timing of one compiled program, shared by the benchmark suite and the experiments."""

from __future__ import annotations

import statistics
import time

import jax


def median_time(compiled, *args, repeats: int) -> float:
    """Runs `compiled(*args)` once to warm up, then `repeats` times; the median run time [s]."""
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def compile_and_time(fn, *args, repeats: int, compiler_options=None):
    """Compiles `jax.jit(fn)` for `args` and times it (`median_time`). Returns the compiled
    program, the median run time [s] and the compile time [s] (tracing, lowering and
    compiling)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn, compiler_options=compiler_options).lower(*args).compile()
    compile_s = time.perf_counter() - t0
    return compiled, median_time(compiled, *args, repeats=repeats), compile_s
