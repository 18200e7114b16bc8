"""The host's XLA settings, made before JAX starts (no JAX import): one device per core on a
CPU, and XLA's multi-output fusion."""

from __future__ import annotations

import os
import sys
from collections.abc import Mapping, MutableMapping

MULTI_OUTPUT_FUSION = "xla_cpu_use_multi_output_fusion"
"""The key of XLA's CPU backend option (in ``--xla_backend_extra_options``) that lets one fused
loop write several outputs; XLA turns it on when the key is present, whatever its value."""

_EXTRA_OPTIONS = "--xla_backend_extra_options="


def split_host_devices(env: MutableMapping[str, str] | None = None, n: int | None = None) -> bool:
    """Ask XLA for one host device per core (or `n`) through ``XLA_FLAGS`` in `env` (default
    this process's environment), unless its flags set the count already; JAX reads them when
    its backend starts, so for this process it has to come before JAX is imported. Returns
    whether the flag was added. A batch then shards over every core (`run_study`,
    `shard_cases`); see the README's performance section."""
    env = os.environ if env is None else env
    present = "xla_force_host_platform_device_count" in env.get("XLA_FLAGS", "")
    n = n or os.cpu_count() or 1
    return _add_flag(env, f"--xla_force_host_platform_device_count={n}", present)


def _add_flag(env: MutableMapping[str, str], flag: str, present: bool) -> bool:
    """Append `flag` to the ``XLA_FLAGS`` of `env` unless its setting is `present` there
    already or, for this process's environment, JAX has started; whether it was added."""
    if present:
        return False
    if env is os.environ and "jax" in sys.modules:
        return False  # too late for this process: JAX has read its flags
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flag).strip()
    return True


def _extra_options(flags: str) -> set[str]:
    """The keys of XLA's backend options in `flags`: those of every
    ``--xla_backend_extra_options=KEY[=VALUE],...`` (XLA joins them)."""
    values = [f[len(_EXTRA_OPTIONS):] for f in flags.split() if f.startswith(_EXTRA_OPTIONS)]
    return {kv.partition("=")[0].strip() for v in values for kv in v.split(",") if kv.strip()}


def multi_output_fusion(env: Mapping[str, str] | None = None) -> bool:
    """Whether the ``XLA_FLAGS`` of `env` (default this process's environment) turn on XLA's
    multi-output fusion on the CPU (`MULTI_OUTPUT_FUSION`).

    With it, XLA evaluates a value that several fused loops consume (the attitude's sines
    and cosines in the plant's solver stages above all) once instead of in each of them; the
    results differ from those without it by rounding only. It is a process-wide setting
    that JAX reads when its backend starts: for this process the answer holds if the flags
    were set before JAX was imported (`use_multi_output_fusion`)."""
    env = os.environ if env is None else env
    return MULTI_OUTPUT_FUSION in _extra_options(env.get("XLA_FLAGS", ""))


def use_multi_output_fusion(env: MutableMapping[str, str] | None = None) -> bool:
    """Turn on XLA's multi-output fusion through ``XLA_FLAGS`` in `env` (default this
    process's environment), beside the flags there, unless they turn it on already or, for
    this process, JAX has started. Returns whether the flag was added. The command line's
    ``montecarlo``, ``compare``, ``tune`` and ``bench`` call it (``--no-fusion`` skips it:
    XLA's flags can add the option but not take it back)."""
    env = os.environ if env is None else env
    return _add_flag(env, _EXTRA_OPTIONS + MULTI_OUTPUT_FUSION, multi_output_fusion(env))
