"""The host's XLA devices: one per core on a CPU, set before JAX starts (no JAX import)."""

from __future__ import annotations

import os
import sys
from collections.abc import MutableMapping


def split_host_devices(env: MutableMapping[str, str] | None = None, n: int | None = None) -> bool:
    """Ask XLA for one host device per core (or `n`) through ``XLA_FLAGS`` in `env` (default
    this process's environment), unless its flags set the count already; JAX reads them when
    its backend starts, so for this process it has to come before JAX is imported. Returns
    whether the flag was added. A batch then shards over every core (`run_study`,
    `shard_cases`); see the README's performance section."""
    env = os.environ if env is None else env
    if "xla_force_host_platform_device_count" in env.get("XLA_FLAGS", ""):
        return False
    if env is os.environ and "jax" in sys.modules:
        return False  # too late for this process: JAX has read its flags
    n = n or os.cpu_count() or 1
    env["XLA_FLAGS"] = (
        env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={n}"
    ).strip()
    return True
