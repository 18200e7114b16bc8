r"""XLA compiler options of the library's jitted programs.

`COMPILER_OPTIONS` is passed as ``compiler_options`` to every `jax.jit` / `eqx.filter_jit`
the library runs the closed loop under (`simulate_batch`, the Monte Carlo batch program,
the tuning objectives) on the CPU, and by the benchmarks. Pass it to your own ``jax.jit``
of `simulate` (or of anything that steps the loop) to get the same compiled program:

    jax.jit(jax.vmap(hj.simulate, in_axes=(None, 0, None)),
            compiler_options=hj.backend_compiler_options())

The options change how XLA compiles, never what it computes: a test checks that the loop's
results are bitwise equal with and without them.

- ``xla_cpu_copy_insertion_use_region_analysis``: XLA's copy insertion analyses the live
  ranges of buffers inside the regions of while loops and conditionals, instead of copying
  every loop-carried buffer an in-place update touches. XLA's GPU backend does this by
  default; the CPU backend does not. The plant's RK4 step (diffrax's stage loop, a
  conditional inside a `while` carrying the 14 stage buffers) then needs far fewer copies
  (the measurements are in the README's performance section).

These are options of XLA's CPU backend: the library passes them only when JAX's default
backend is the CPU (`backend_compiler_options`), and compiles with XLA's defaults
elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

COMPILER_OPTIONS: dict[str, bool] = {"xla_cpu_copy_insertion_use_region_analysis": True}
"""XLA compiler options (CPU backend) for ``jax.jit(..., compiler_options=...)`` (see the
module docstring; copy it before adding options of your own: the library's jitted programs
share it)."""


def backend_compiler_options() -> dict[str, bool]:
    """`COMPILER_OPTIONS` where JAX's default backend is the CPU, else no options (read at
    call time: JAX's backend is not started at import)."""
    return COMPILER_OPTIONS if jax.default_backend() == "cpu" else {}


COMPILE_CACHE = "jax_cache"
"""The name of a command's compilation cache directory inside its output directory
(`use_compilation_cache`; a Dask cluster's workers share it, `run_study_dask`)."""


def use_compilation_cache(directory: str | os.PathLike) -> str:
    """Keep the programs this process compiles in `directory`: JAX's persistent compilation
    cache, so that a resumed or repeated run of the same shapes loads its programs instead of
    compiling them again (XLA's compilation is most of a short study's time). A cache
    directory already set (``JAX_COMPILATION_CACHE_DIR`` or `jax.config`) is kept. Returns
    the directory in use.

    This sets JAX's configuration for the whole process; call it before the first
    compilation. The command line (`hosmjax montecarlo`, `compare` and `tune`) and the
    figure script do, with ``OUT/jax_cache`` (`COMPILE_CACHE`); the library itself never
    does."""
    current = jax.config.jax_compilation_cache_dir
    if current:
        return str(current)
    path = str(Path(directory).resolve())
    jax.config.update("jax_compilation_cache_dir", path)
    return path
