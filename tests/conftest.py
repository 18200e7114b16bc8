"""Test configuration: float64 and strict dtype promotion for every test, and one persistent
compilation cache for the whole run.

Compilation is most of the suite's time, and some tests compile a program that another
process of the same run has already compiled: the Dask workers of the cluster tests compile
the reference study's chunk program, a resumed command the interrupted one's. One JAX
compilation cache, in a temporary directory made by the first process of the run (the
pytest-xdist controller, or pytest itself without workers) and removed when it exits, lets
every later process load such a program instead of compiling it again. The environment
carries the directory to the worker processes and to the commands the tests start. A loaded
program is the one that was compiled, so no result changes; JAX still logs each load as a
compilation, so the tests that count compilations count the same.

XLA's multi-output fusion is on for the run, as in the command line's processes
(`use_multi_output_fusion`), so that the in-process results and those of the commands the
tests start come from the same programs; `tests/test_montecarlo.py` runs a study without it."""

import atexit
import os
import shutil
import tempfile

import hosmjax as hj  # loads no JAX

hj.use_multi_output_fusion()  # in the environment, read when JAX's backend starts
assert hj.multi_output_fusion(), "XLA_FLAGS: the test run needs XLA's multi-output fusion"

import jax  # noqa: E402

_CACHE = "HOSMJAX_TEST_COMPILATION_CACHE"
if _CACHE not in os.environ:
    os.environ[_CACHE] = tempfile.mkdtemp(prefix="hosmjax-tests-jax-cache-")
    atexit.register(shutil.rmtree, os.environ[_CACHE], ignore_errors=True)
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_CACHE]  # for the commands tests start
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")
jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
