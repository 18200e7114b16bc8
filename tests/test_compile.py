"""`COMPILER_OPTIONS`: accepted by XLA, effective (fewer copies in the compiled loop) and
without effect on what the loop computes (bitwise equal results); and the choice of the
persistent compilation cache's directory (`use_compilation_cache`)."""

import re

import equinox as eqx
import jax
import numpy as np
import pytest

import hosmjax as hj


@pytest.mark.slow  # the loop compiled twice, with and without the options (every default
# test runs the library's loops with them)
def test_compiler_options_remove_copies_and_keep_results_bitwise():
    loop = hj.paper_loop()
    cases = hj.stack_cases([hj.paper_case("b"), hj.paper_case("c")])
    config = hj.SimulationConfig(dt=1e-3, duration=0.02, log_every=10)
    dynamic, static = eqx.partition((loop, cases), eqx.is_array)

    def run(dynamic):
        loop_, cases_ = eqx.combine(dynamic, static)
        return jax.vmap(hj.simulate, in_axes=(None, 0, None))(loop_, cases_, config)

    assert hj.backend_compiler_options() == hj.COMPILER_OPTIONS  # the tests run on the CPU
    plain = jax.jit(run).lower(dynamic).compile()
    tuned = jax.jit(run, compiler_options=hj.COMPILER_OPTIONS).lower(dynamic).compile()

    def copies(compiled):
        return len(re.findall(r"= \S+ copy\(", compiled.as_text()))

    # region analysis drops copies of loop-carried buffers (about a quarter of them here)
    assert copies(tuned) < 0.9 * copies(plain)
    expected = jax.tree_util.tree_leaves(plain(dynamic))
    assert len(expected) > 10
    # the library's own entry point compiles with the options: the same results, bitwise
    for got in (tuned(dynamic), hj.simulate_batch(loop=loop, cases=cases, config=config)):
        got = jax.tree_util.tree_leaves(got)
        assert len(got) == len(expected)
        for a, b in zip(expected, got, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_compilation_cache_keeps_a_directory_already_set(tmp_path):
    """`use_compilation_cache` sets JAX's cache directory only where none is set: the test
    run's own (conftest.py) is kept, and an unset one becomes the given directory."""
    before = jax.config.jax_compilation_cache_dir
    assert before  # the test run's cache
    assert hj.use_compilation_cache(tmp_path / "mine") == before
    assert jax.config.jax_compilation_cache_dir == before
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        got = hj.use_compilation_cache(tmp_path / "mine")
        assert got == str((tmp_path / "mine").resolve())
        assert jax.config.jax_compilation_cache_dir == got
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
