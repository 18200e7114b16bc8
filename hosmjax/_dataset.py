"""Labelled datasets (xarray, netCDF via h5netcdf) of simulated trajectories."""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import equinox as eqx
import jax
import numpy as np
import xarray as xr

from ._model import INPUT_NAMES, INPUT_UNITS, OUTPUT_NAMES, STATE_NAMES, STATE_UNITS
from ._simulation import SimulationResult
from ._status import STATUS_NAMES
from ._version import __version__

ROTOR_NAMES = ("F1", "F2", "F3", "F4")
CONTROL_NAMES = ("u1", "u2", "u3", "u4")
CONTROL_UNITS = "N, N, N, N m"
ORDERS = (0, 1, 2, 3, 4)
TOP_UNITS = "m/s^4 (x0, y0, z0), rad/s^2 (psi)"


def describe(obj):
    """A JSON-serialisable description of a configuration object (modules, arrays, scalars)."""
    if isinstance(obj, eqx.Module):
        out = {"type": type(obj).__name__}
        for f in dataclasses.fields(obj):
            out[f.name] = describe(getattr(obj, f.name))
        return out
    if isinstance(obj, (list, tuple)):
        return [describe(o) for o in obj]
    if isinstance(obj, dict):
        return {str(k): describe(v) for k, v in obj.items()}
    if isinstance(obj, (jax.Array, np.ndarray)):
        arr = np.asarray(obj)
        if arr.dtype.kind in "ui" and arr.dtype.itemsize == 4 and arr.shape[-1:] == (2,):
            return arr.tolist()  # PRNG keys
        return arr.tolist()
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    return repr(obj)


def trajectory_dataset(
    result: SimulationResult,
    case_names: list[str] | None = None,
    attrs: dict | None = None,
) -> xr.Dataset:
    """The logged signals of a batched `SimulationResult` as an `xarray.Dataset`.

    Dimensions: `case`, `time` [s], `state` (14), `output` (x0, y0, z0, psi), `order`
    (derivative order 0..4), `input` (ubar), `control` (u1..u4), `rotor` (F1..F4). Every
    variable carries `units` and `long_name`; `attrs` (the configuration) is stored as JSON.
    """
    tr = jax.tree_util.tree_map(np.asarray, result.trajectory)
    if tr.t.ndim == 1:  # a single case: add the case axis
        tr = jax.tree_util.tree_map(lambda a: a[None], tr)
        status = np.asarray(result.status)[None]
        fail_time = np.asarray(result.fail_time)[None]
    else:
        status = np.asarray(result.status)
        fail_time = np.asarray(result.fail_time)
    n_case = tr.t.shape[0]
    names = list(case_names) if case_names is not None else [f"case{i}" for i in range(n_case)]
    if len(names) != n_case:
        raise ValueError(f"case_names must have {n_case} entries; got {len(names)}")
    ct = ("case", "time")

    def var(data, dims, units, long_name):
        return xr.Variable(dims, data, attrs={"units": units, "long_name": long_name})

    data_vars = {
        "true_state": var(tr.state, ct + ("state",), "see state_units", "true plant state"),
        "reference": var(
            tr.reference, ct + ("order", "output"), "m/s^k, rad/s^k", "reference derivatives"
        ),
        "true_derivative": var(
            tr.true_derivatives,
            ct + ("order", "output"),
            "m/s^k, rad/s^k",
            "output derivatives of the true, disturbed plant",
        ),
        "estimate": var(
            np.swapaxes(tr.estimates, -1, -2),
            ct + ("order", "output"),
            "m/s^k, rad/s^k",
            "output derivatives used by the controller (observer or true state)",
        ),
        "tracking_error": var(
            tr.tracking_error, ct + ("output",), "m, rad", "output minus reference"
        ),
        "virtual_input": var(tr.virtual_input, ct + ("output",), TOP_UNITS, "outer-loop v"),
        "inputs": var(tr.inputs, ct + ("input",), ", ".join(INPUT_UNITS), "applied ubar"),
        "controls": var(tr.controls, ct + ("control",), CONTROL_UNITS, "thrust and torques"),
        "rotor_forces": var(tr.rotor_forces, ct + ("rotor",), "N", "rotor forces"),
        "injection": var(tr.injections, ct + ("output",), TOP_UNITS, "raw injections z4, z6"),
        "disturbance_estimate": var(
            tr.disturbance_estimate, ct + ("output",), TOP_UNITS, "filtered injections"
        ),
        "lumped_disturbance": var(
            tr.lumped_disturbance,
            ct + ("output",),
            TOP_UNITS,
            "ground truth xi_d = y^(r) - v of the true plant",
        ),
        "inner_state": var(
            tr.inner_state, ct + ("state",), "see state_units", "state used by the inner loop"
        ),
        "status": var(tr.status.astype(np.int32), ct, "1", "case status code"),
        **{
            f"{name}_{end}": var(
                getattr(tr, f"{name}_{end}"), ct + (axis,), units,
                f"{end}imum of {name.replace('_', ' ')} over the logging block from this "
                "sample on (every sampling step)",
            )  # fmt: skip
            for name, axis, units in (
                ("rotor_forces", "rotor", "N"),
                ("disturbance_estimate", "output", TOP_UNITS),
            )
            for end in ("min", "max")
        },
        "final_status": var(status.astype(np.int32), ("case",), "1", "final status code"),
        "fail_time": var(fail_time, ("case",), "s", "time of failure (inf: none)"),
    }
    coords = {
        "case": names,
        "time": xr.Variable(("time",), tr.t[0], attrs={"units": "s"}),
        "state": list(STATE_NAMES),
        "output": list(OUTPUT_NAMES),
        "order": list(ORDERS),
        "input": list(INPUT_NAMES),
        "control": list(CONTROL_NAMES),
        "rotor": list(ROTOR_NAMES),
    }

    ds_attrs = {
        "title": "hosmjax closed-loop simulation",
        "hosmjax_version": __version__,
        "state_units": json.dumps(dict(zip(STATE_NAMES, STATE_UNITS, strict=True))),
        "status_codes": json.dumps(dict(enumerate(STATUS_NAMES))),
    }
    for k, v in (attrs or {}).items():
        ds_attrs[k] = v if isinstance(v, (str, int, float)) else json.dumps(describe(v))
    return xr.Dataset(data_vars, coords=coords, attrs=ds_attrs)


def write_dataset(ds: xr.Dataset, path: str | os.PathLike) -> Path:
    """Write `ds` as netCDF (h5netcdf engine) atomically: a partial file never replaces a
    finished one, and two processes writing the same file (a task run twice on a cluster)
    each write their own partial file, so the one that stays is whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.partial")
    ds.to_netcdf(tmp, engine="h5netcdf")
    os.replace(tmp, path)
    return path


def read_dataset(path: str | os.PathLike) -> xr.Dataset:
    """Read a dataset written by `write_dataset` (loaded into memory, file closed)."""
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        return ds.load()
