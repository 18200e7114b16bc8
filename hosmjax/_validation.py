"""Boundary validation helpers: clear `ValueError`s naming the field and its allowed range.

Checks run only on concrete values; under `jit`, `vmap` or `grad` the values are tracers and
the checks are skipped (per-case status codes take over inside the loop).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np


def require_x64() -> None:
    """Raise RuntimeError unless JAX's float64 mode is on (see the package docstring)."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            "hosmjax computes in float64: run jax.config.update(\"jax_enable_x64\", True) (or "
            "set JAX_ENABLE_X64=1) before creating arrays"
        )


def check_output_dir(path: str | os.PathLike, name: str = "--out") -> Path:
    """Refuse, before any work, an output directory that cannot be made or written: `path`
    exists and is not a directory, or its nearest existing ancestor (where a missing `path`
    would be created) is not a writable directory. Returns `path` as a `Path`; `name` names
    it in the message."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{name} {str(path)!r} exists and is not a directory")
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{name} {str(path)!r} cannot be made: {str(existing)!r} is not a "
                         "directory")  # fmt: skip
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{name} {str(path)!r}: the directory {str(existing)!r} is not "
                         "writable")  # fmt: skip
    return path


def is_concrete(value) -> bool:
    """True when `value` holds data (not a JAX tracer)."""
    return not isinstance(value, jax.core.Tracer)


def check_range(
    name: str,
    value,
    *,
    low: float | None = None,
    high: float | None = None,
    low_inclusive: bool = False,
    high_inclusive: bool = False,
    note: str = "",
) -> None:
    """Raise `ValueError` unless every element of `value` is finite and lies in the stated
    interval; tracers are not checked.

    The message names the field, the allowed range (with `note`, e.g. its units or why)
    and the offending values.
    """
    if not is_concrete(value):
        return
    arr = np.asarray(value, dtype=np.float64)
    bad = ~inside(arr, low=low, high=high, low_inclusive=low_inclusive,
                  high_inclusive=high_inclusive)  # fmt: skip
    if np.any(bad):
        offending = arr.item() if arr.ndim == 0 else arr[bad].ravel()[:3].tolist()
        rng = interval_text(low, high, low_inclusive, high_inclusive)
        raise ValueError(f"{name} must lie in {rng}{note}; got {offending}")


def interval_text(low=None, high=None, low_inclusive=False, high_inclusive=False) -> str:
    """The interval as a message writes it: `(0.0, inf)`, `[1, 10]`."""
    lo_b = "[" if low_inclusive else "("
    hi_b = "]" if high_inclusive else ")"
    return f"{lo_b}{'-inf' if low is None else low}, {'inf' if high is None else high}{hi_b}"


def inside(arr, *, low=None, high=None, low_inclusive=False, high_inclusive=False):
    """Elementwise: finite and inside the interval (the test of `check_range`)."""
    arr = np.asarray(arr, dtype=np.float64)
    ok = np.isfinite(arr)
    if low is not None:
        ok &= (arr >= low) if low_inclusive else (arr > low)
    if high is not None:
        ok &= (arr <= high) if high_inclusive else (arr < high)
    return ok


def check_choice(name: str, value, allowed) -> None:
    """Raise `ValueError` unless `value` is one of `allowed`."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {sorted(allowed)}; got {value!r}")


def check_shape(name: str, value, shape: tuple[int, ...]) -> None:
    """Raise `ValueError` unless the trailing dimensions of `value` equal `shape`."""
    got = tuple(np.shape(value))
    if got[len(got) - len(shape) :] != shape or len(got) < len(shape):
        raise ValueError(f"{name} must have trailing shape {shape}; got shape {got}")
