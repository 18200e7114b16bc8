"""The host's XLA settings (`_host.py`): the flags are written as XLA reads them, and XLA's
compiler takes the multi-output fusion setting."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

import hosmjax as hj

ROOT = Path(__file__).resolve().parents[1]
FLAG = f"--xla_backend_extra_options={hj.MULTI_OUTPUT_FUSION}"


def test_use_multi_output_fusion_adds_the_flag_once_beside_the_others():
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert not hj.multi_output_fusion(env)
    assert hj.use_multi_output_fusion(env)
    assert env["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=2 {FLAG}"
    assert hj.multi_output_fusion(env)
    assert not hj.use_multi_output_fusion(env)  # there already: nothing added
    assert env["XLA_FLAGS"].count("xla_backend_extra_options") == 1
    empty = {}
    assert hj.use_multi_output_fusion(empty) and empty == {"XLA_FLAGS": FLAG}


E = "--xla_backend_extra_options="


@pytest.mark.parametrize(
    "flags, on",
    [
        (f"{E}xla_a=1,xla_cpu_use_multi_output_fusion=false", True),  # whatever its value
        (f"{E}xla_cpu_use_multi_output_fusion {E}xla_a", True),  # the options are joined
        (f"{E}xla_a {E}xla_cpu_use_multi_output_fusion", True),
        ("--xla_cpu_use_multi_output_fusion", False),  # not an XLA flag of its own
        (f"{E}xla_cpu_use_multi_output_fusion_x", False),
    ],
)
def test_multi_output_fusion_reads_the_keys_of_every_extra_options_flag(flags, on):
    """XLA turns the fusion on when the key is present among the backend options of any
    ``--xla_backend_extra_options`` (`test_xla_compiles_...` checks these readings)."""
    assert hj.multi_output_fusion({"XLA_FLAGS": flags}) is on


def test_a_users_own_extra_options_are_kept():
    env = {"XLA_FLAGS": f"{E}xla_a"}
    assert hj.use_multi_output_fusion(env)
    assert env == {"XLA_FLAGS": f"{E}xla_a {FLAG}"}


def test_too_late_for_this_process_once_jax_has_started(monkeypatch):
    import jax  # noqa: F401  (loaded by the test run already)

    monkeypatch.setenv("XLA_FLAGS", "")
    assert not hj.use_multi_output_fusion()
    assert not hj.split_host_devices()
    assert os.environ["XLA_FLAGS"] == ""


# a program in which one value (the sine) feeds three consumers: with multi-output fusion
# XLA computes two of them in one loop with two outputs, whose result is a tuple
PROBE = """
import re
import jax, jax.numpy as jnp
import hosmjax as hj
def f(x):
    s = jnp.sin(x)
    return (s[:, None] * x[None, :]).sum(1), s * 3.0, jnp.cos(s)
text = jax.jit(f).lower(jnp.ones(1000)).compile().as_text()
tupled = bool(re.search(r"= \\([^=]*\\) fusion\\(", text))
print(int(hj.multi_output_fusion()), int(tupled))
"""


@pytest.mark.parametrize(
    "flags, expected",
    [
        (FLAG, "1 1"),
        ("", "0 0"),
        (f"{E}xla_a {E}xla_cpu_use_multi_output_fusion=0", "1 1"),  # whatever its value
        (f"{FLAG} {E}xla_a", "1 1"),  # joined, not the last flag's alone
    ],
)
def test_xla_compiles_multi_output_fusions_only_with_the_flag(flags, expected):
    env = dict(os.environ, XLA_FLAGS=flags)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    p = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True,
                       timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.split()[-2:] == expected.split()
