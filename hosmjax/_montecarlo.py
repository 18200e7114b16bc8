r"""Vectorized, resumable Monte Carlo robustness studies of the closed loop.

Pipeline: a validated `Study` (`_study.py`) → per-case inputs sampled from the seed
(`sample_inputs`, case $i$ depends only on $(\text{seed}, i)$) → the closed loop `vmap`-ed
over a chunk of cases and sharded over the local devices (`jax.shard_map` over a 1-D
`Mesh` named ``"case"``), its metrics accumulated inside the scan (`_metrics.py`; no
trajectory is kept except the tracking error of the first ``study.log_cases`` cases at the
metric decimation) → one netCDF file per chunk (``OUT/chunks/cases_START_STOP.nc``,
written atomically) → the merged ``OUT/results.nc`` (and ``OUT/traces.nc``).

Memory is bounded by the chunk size whatever the number of cases. Cases are numbered in
grid order; a chunk never straddles two compiled groups (static grid values), and a short
chunk is padded with copies of its last case so that every chunk of a group reuses one
compiled function. A case that fails is frozen by the loop and its metrics are computed
from its own carry only, so it never changes another case's numbers.

Resuming. The output directory holds ``study.toml`` (the configuration text). A rerun with
``resume=True`` skips every case already in a chunk file (whatever chunk size wrote it) and
computes only the missing ones; a finished study (``results.nc`` present) is returned as is.
Without ``resume`` or ``force`` an existing study is never overwritten; ``force`` deletes it.

Tuned gains. ``run_study(..., gains=FILE)`` (``hosmjax montecarlo --gains FILE``) runs every
case with the observer and controller gains of a gains file written by ``hosmjax tune``
(`save_gains`) in place of the study's ``loop.filter_time_constant`` and
``controller.*_pole`` and the paper's $\gamma$, $\alpha$. The record is kept as
``OUT/gains.json`` (itself a gains file) and in the datasets' attributes ``gains`` (the
values, JSON) and ``gains_source``; a study resumes only with the gains it started with.

Several machines (a cluster). `run_study_dask` (``hosmjax montecarlo --scheduler ADDRESS``
or ``--cluster local:N``) runs the same plan with every chunk a task of a Dask cluster, the
output directory shared; its chunk files are these, so a study resumes either way.

Reproducibility: inputs, status codes and failure times do not depend on the chunking, the
devices or the machines; the metrics are bitwise identical for the same per-device batch
program and agree to about 1e-15 (relative) between differently sharded programs, which XLA
compiles with different fusions. XLA's multi-output fusion (`multi_output_fusion`, on in the
command line's runs) changes the metrics by rounding only; every chunk file records in its
attribute ``xla_multi_output_fusion`` (0 or 1) whether its process had it on, and a study
merged from chunks that differ there (a chunk of an older version records nothing) records
``"mixed"`` and warns.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import re
import shutil
import time
import tomllib
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr
from jax.sharding import Mesh, PartitionSpec
from jaxtyping import Array, Float

from ._accumulators import monte_carlo_metrics
from ._compile import backend_compiler_options
from ._controller import ControllerGains, FeedbackLinearization
from ._dataset import write_dataset
from ._disturbances import (
    AerodynamicDrag,
    ConstantDisturbance,
    StepDisturbance,
    SumDisturbance,
    SwitchedSinusoid,
)
from ._gains import (
    LOOP_GAINS_KEYS,
    LOOP_GAINS_SHAPES,
    describe_gains,
    gains_record,
    loop_from_gains,
    loop_gains,
    same_gains,
)
from ._host import multi_output_fusion
from ._metrics import (
    METRIC_DIMS,
    METRIC_UNITS,
    decimated_steps,
    plot_distributions,
    plot_error_bands,
    plot_failure_map,
    summary_table,
)
from ._model import DISTURBANCE_NAMES, OUTPUT_NAMES, QuadrotorParams, hover_state
from ._observer import HOSMObserver
from ._plant import Quadrotor
from ._plots import save_figure
from ._references import SmoothReference
from ._scenarios import derivative_source, inner_state
from ._simulation import (
    Case,
    ClosedLoop,
    SimulationConfig,
    _batched_like,
    _logged_block,
    _signals,
    _step,
    initial_state,
    wind_process,
)
from ._solvers import named_solver
from ._status import STATUS_NAMES, Status
from ._study import (
    BY_NAME,
    QUANTITY_INDEX,
    SIM_STREAM,
    Dist,
    Fixed,
    Grid,
    Study,
    load_study,
    parse_study,
    static_value,
)
from ._turbulence import DrydenTurbulence
from ._validation import check_output_dir
from ._version import __version__

CHUNK_RE = re.compile(r"cases_(\d{8})_(\d{8})\.nc$")
GAINS_FILE = "gains.json"
GAIN_QUANTITIES = ("loop.filter_time_constant", "controller.position_pole", "controller.yaw_pole")
"""The study quantities that a gains file (``run_study(..., gains=...)``) replaces."""
PARAM_NAMES = ("m", "Ix", "Iy", "Iz", "d", "C")
COORDS = {
    "output": list(OUTPUT_NAMES),
    "order": [0, 1, 2, 3],
    "rotor": ["F1", "F2", "F3", "F4"],
    "disturbance_axis": list(DISTURBANCE_NAMES),
    "xyz": ["x", "y", "z"],
    "lipschitz_axis": ["xyz", "psi"],
    "yaw_order": [0, 1],
}


# --------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------
def sample_inputs(study: Study, indices) -> dict[str, np.ndarray]:
    r"""The per-case values of every non-static quantity for the global case `indices`,
    plus ``grid_point`` and ``sim_key`` (the case's simulation PRNG key).

    Case $i$ uses $k_i = \mathrm{fold\_in}(\mathrm{PRNGKey}(\text{seed}), i)$; quantity $q$
    is drawn from $\mathrm{fold\_in}(k_i, q)$: normal $\mu + \sigma Z$, uniform
    $a + (b - a) U$, lognormal $\text{median}\, e^{\sigma Z}$, componentwise."""
    idx = np.asarray(indices, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= study.n_cases):
        raise ValueError(f"case indices must lie in [0, {study.n_cases})")
    n = idx.size
    point = idx // study.cases
    dyn_point = point % study.n_dynamic_points
    tables = study.grid_tables()
    base = jax.random.PRNGKey(study.seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(idx, jnp.uint32))
    out: dict[str, np.ndarray] = {}
    for name in study.dynamic_names:
        spec, q = study.specs[name], BY_NAME[name]
        if isinstance(spec, Fixed):
            out[name] = np.broadcast_to(spec.value, (n, *q.shape)).copy()
        elif isinstance(spec, Grid):
            out[name] = tables[name][dyn_point].astype(np.float64)
        else:
            out[name] = _draw(spec, keys, QUANTITY_INDEX[name], q.shape)
    out["grid_point"] = point
    sim = jax.vmap(lambda k: jax.random.fold_in(k, SIM_STREAM))(keys)
    out["sim_key"] = np.asarray(sim)
    return out


def _draw(spec: Dist, keys, qid: int, shape) -> np.ndarray:
    def one(k):
        k = jax.random.fold_in(k, qid)
        if spec.dist == "uniform":
            return jax.random.uniform(k, shape, jnp.float64)
        return jax.random.normal(k, shape, jnp.float64)

    z = np.asarray(jax.vmap(one)(keys))
    p = spec.params
    if spec.dist == "uniform":
        return p["low"] + (p["high"] - p["low"]) * z
    if spec.dist == "normal":
        return p["mean"] + p["std"] * z
    return p["median"] * np.exp(p["sigma"] * z)


# --------------------------------------------------------------------------------------
# One case
# --------------------------------------------------------------------------------------
def build_case(
    terms: tuple[str, ...], statics: dict, s: dict, gains: dict | None = None, plant=None
) -> tuple[ClosedLoop, Case]:
    r"""The design and the case of one set of sampled inputs `s` (arrays, traced or not).

    The gains are those of $(s + p)^4 = s^4 + 4p s^3 + 6p^2 s^2 + 4p^3 s + p^4$ and
    $(s + q)^2$ with $p$, $q$ = ``controller.position_pole``, ``controller.yaw_pole``, and
    the observer's are the paper's with ``loop.filter_time_constant``; with `gains` (a
    mapping with the keys `LOOP_GAINS_KEYS`, as `loop_gains` gives them) the observer's
    gains, filter time constants and the controller's $\lambda$ are these instead (as
    `TunableGains.apply` sets them). The plant starts at rest in hover (thrust
    $m g$ of the true mass) at the initial position; the observer's initial errors are
    ``estimate_scale`` times the offsets. `plant`: None, or a function
    `plant(quadrotor, s) -> AbstractPlant` of the case's `Quadrotor` (its sampled true
    parameters and tilt limit) and `s`, which returns the true plant the case holds instead
    (`run_cases`)."""
    params = QuadrotorParams(**{n: s[f"plant.{n}"] for n in PARAM_NAMES})
    nominal = QuadrotorParams(**{n: s[f"nominal.{n}"] for n in PARAM_NAMES})
    position, yaw = _pole_gains(s["controller.position_pole"], s["controller.yaw_pole"])
    controller = ControllerGains(position=position, yaw=yaw)
    observer = HOSMObserver(
        lipschitz=s["loop.lipschitz"],
        filter_time_constant=s["loop.filter_time_constant"],
        discretization=statics["loop.discretization"],
    )
    loop = ClosedLoop(
        nominal=nominal,
        controller=FeedbackLinearization(
            gains=controller, state=inner_state(statics["loop.inner_state"]),
            compensate_disturbance=bool(statics["loop.compensate_disturbance"]),
        ),  # fmt: skip
        observer=derivative_source(
            statics["loop.derivative_source"], observer,
            high_gain_epsilon=s["loop.high_gain_epsilon"], eso_bandwidth=s["loop.eso_bandwidth"],
        ),  # fmt: skip
        reference=SmoothReference(),
        divergence_bound=s["loop.divergence_bound"],
    )
    if gains is not None:
        loop = loop_from_gains(loop, gains)
    parts = []
    sp = "disturbance.sinusoid."
    parts.append(
        SwitchedSinusoid(
            amplitude=s[sp + "amplitude"], frequency=s[sp + "frequency"], phase=s[sp + "phase"],
            switch_time=s[sp + "switch_time"], reading=statics[sp + "reading"],
        )
    )  # fmt: skip
    if "constant" in terms:
        parts.append(ConstantDisturbance(value=s["disturbance.constant.value"]))
    if "step" in terms:
        parts.append(
            StepDisturbance(value=s["disturbance.step.value"], time=s["disturbance.step.time"])
        )
    if "drag" in terms:
        parts.append(
            AerodynamicDrag(
                rho=s["disturbance.drag.rho"],
                coefficients=s["disturbance.drag.coefficients"],
                mean_wind=s["disturbance.drag.mean_wind"],
            )
        )
    turbulence = None
    if "turbulence" in terms:
        tp = "disturbance.turbulence."
        turbulence = DrydenTurbulence.from_intensity(
            s[tp + "intensity"], s[tp + "airspeed"], s[tp + "altitude"]
        )
    pos = jnp.stack([s["initial.x0"], s["initial.y0"], s["initial.z0"]])
    scale = s["initial.estimate_scale"]
    case = Case(
        plant=Quadrotor(params=params, tilt_limit=s["loop.tilt_limit"]),
        x0=hover_state(params, position=pos, psi=s["initial.psi"]),
        disturbance=SumDisturbance(tuple(parts)),
        observer_offset=scale * s["initial.observer_offset"],
        yaw_offset=scale * s["initial.yaw_offset"],
        noise_std=s["noise.std"] if "noise" in terms else None,
        key=s["sim_key"],
        turbulence=turbulence,
    )
    if plant is not None:
        case = dataclasses.replace(case, plant=plant(case.plant, s))
    return loop, case


def group_config(statics: dict, gradients: bool = False) -> SimulationConfig:
    """The `SimulationConfig` of a compiled group (logging at the metric decimation). The
    plant's solver is ``simulation.solver``; ``"auto"`` is `UnrolledRK4` for a forward study,
    and where gradients are taken (`gradients=True`) too if this process has XLA's
    multi-output fusion on (`multi_output_fusion`), else diffrax's stage loop (`RK4`): the
    faster one of each (the README's performance section)."""
    name = str(statics["simulation.solver"])
    if name == "auto":
        name = "rk4" if gradients and not multi_output_fusion() else "unrolled_rk4"
    return SimulationConfig(
        dt=float(statics["simulation.dt"]),
        duration=float(statics["simulation.duration"]),
        log_every=int(statics["metrics.every"]),
        substeps=int(statics["simulation.substeps"]),
        solver=named_solver(name),
    )


def case_metrics(
    loop: ClosedLoop, case: Case, statics: dict
) -> tuple[dict[str, Array], Float[Array, "n_logs 4"]]:
    r"""Simulate one case with the metrics accumulated in the scan carry.

    Outer scan over blocks of ``every`` steps: every step's `StepSummary` (tracking error,
    rotor forces, tilt) feeds the per-step metrics; one step of each block, drawn by
    `decimated_steps`, is also logged (its `Signals`, with the ground truth $y^{(k)}$ by
    nested `jvp` and $\xi_d$, built after the block from the step's record) for the
    estimation and disturbance-estimate errors. Returns the metrics and the tracking error
    at every block start."""
    config = group_config(statics)
    every = config.log_every
    settle = float(statics["metrics.settle_time"])
    band = float(statics["metrics.settling_band"])
    process = wind_process(case, config)

    metric = monte_carlo_metrics(settle, band)

    def step(c, k, k0):
        carry, acc, e_start = c
        alive = carry.status == Status.OK
        t = jnp.asarray(k, jnp.float64) * config.dt
        carry, summary, record = _step(loop, case, config, carry, k, process)
        acc = metric.update(acc, summary, t, alive)
        e_start = jnp.where(k == k0, summary.tracking_error, e_start)  # the trace: block starts
        return (carry, acc, e_start), (record, alive)

    def block(c, xs):
        i, k_gt = xs
        k0 = i * every
        (carry, acc, e_start), (record, alive), _ = _logged_block(
            lambda c_, k: step(c_, k, k0), (*c, jnp.zeros(4)), k0, every, hold=k_gt
        )
        # The ground-truth metrics of the block's drawn step (`decimated_steps`).
        signals = _signals(loop, case, config, k_gt, record)
        acc = metric.update_logged(acc, signals, signals.t, alive)
        return (carry, acc), e_start

    c0 = (initial_state(loop, case, process), _batched_like(metric.init(), (loop, case)))
    steps = jnp.asarray(decimated_steps(config.n_logs, every))
    (final, acc), trace = jax.lax.scan(block, c0, (jnp.arange(config.n_logs), steps))
    values = metric.finalize(acc, final.status, final.fail_time, config)
    return {"status": final.status, "fail_time": final.fail_time, **values}, trace


def _pole_gains(p, q):
    """The controller gains of the poles $-p$ (4-fold) and $-q$ (2-fold), batched or not."""
    p, q = jnp.asarray(p, jnp.float64), jnp.asarray(q, jnp.float64)
    return (jnp.stack([p**4, 4 * p**3, 6 * p**2, 4 * p], axis=-1),
            jnp.stack([q**2, 2 * q], axis=-1))  # fmt: skip


def case_gains(inputs: dict, gains=None) -> dict[str, np.ndarray]:
    """The loop gains (`LOOP_GAINS_KEYS`, one row per case) of sampled `inputs`: the study's
    own (the paper's observer with ``loop.filter_time_constant``, the controller of the
    ``controller.*_pole`` poles), or with `gains` (a `TunableGains`, a gains file's path or
    record) these for every case (a record's own values are used as they are)."""
    n = np.asarray(inputs["controller.position_pole"]).shape[0]
    if gains is None:
        paper = HOSMObserver()
        position, yaw = _pole_gains(
            inputs["controller.position_pole"], inputs["controller.yaw_pole"]
        )
        tf = np.asarray(inputs["loop.filter_time_constant"], np.float64)
        values = dict(position_gains=paper.position_gains, yaw_gains=paper.yaw_gains,
                      filter_time_constant=np.broadcast_to(tf[:, None], (n, 4)),
                      lambda_position=np.asarray(position)[:, None, :], lambda_yaw=yaw)  # fmt: skip
    else:
        values = loop_gains(gains if isinstance(gains, dict) else gains_record(gains))
    return {k: np.broadcast_to(np.asarray(v, np.float64), (n, *LOOP_GAINS_SHAPES[k])).copy()
            for k, v in values.items()}  # fmt: skip


@functools.lru_cache(maxsize=32)
def _runner(terms: tuple, statics_items: tuple, n_devices: int, design=None, plant=None):
    """The jitted batch program of a compiled group; the loop gains are per-case inputs
    (``gains.*``, `case_gains`), so tuned gains reuse the compiled program. `design`,
    `plant`: see `run_cases`."""
    statics = dict(statics_items)

    def one(s):
        gains = {k: s["gains." + k] for k in LOOP_GAINS_KEYS}
        loop, case = build_case(terms, statics, s, gains, plant)
        if design is not None:
            loop = design(loop, s)
        return case_metrics(loop, case, statics)

    fn = jax.vmap(one)
    if n_devices > 1:
        mesh = Mesh(np.array(jax.local_devices()[:n_devices]), ("case",))
        spec = PartitionSpec("case")
        fn = jax.shard_map(fn, mesh=mesh, in_specs=(spec,), out_specs=spec, check_vma=False)
    return jax.jit(fn, compiler_options=backend_compiler_options())


def run_cases(
    study: Study,
    indices,
    chunk_size: int | None = None,
    n_devices: int = 1,
    *,
    gains=None,
    design=None,
    plant=None,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
    """Sample and simulate the cases `indices` (one compiled group, at most `chunk_size`,
    padded to it): returns the sampled inputs, the metrics and the tracking-error traces.

    `gains` (a `TunableGains`, a gains file's path or record, or None for the study's own)
    replaces the observer's and the controller's gains of every case (`build_case`).

    `design`: None, or a function `design(loop, inputs) -> ClosedLoop` of one case's
    `ClosedLoop` as the study builds it (`build_case`) and its sampled inputs (a dict of
    arrays, traced: ``inputs["noise.std"]`` etc.), which returns the loop to simulate: the
    study's cases run through a design of one's own (another derivative source, other
    gains), everything else unchanged. It must be a pure function of its arguments, and the
    same function object between calls (it is part of the compiled program's key).

    `plant`: likewise None, or a function `plant(quadrotor, inputs) -> AbstractPlant` of the
    case's `Quadrotor` (its sampled true parameters and tilt limit) and its sampled inputs,
    which returns the true plant to simulate (a plant of one's own with the quadrotor's
    state, started from the study's initial state)."""
    idx = np.asarray(indices, dtype=np.int64)
    groups = idx // study.cases_per_group
    if np.unique(groups).size != 1:
        raise ValueError("run_cases: the cases must belong to one compiled group")
    statics = study.groups()[int(groups[0])]
    chunk_size = idx.size if chunk_size is None else chunk_size
    size = -(-max(chunk_size, idx.size) // n_devices) * n_devices
    inputs = sample_inputs(study, idx)
    pad = size - idx.size
    loop_gains = {"gains." + k: v for k, v in case_gains(inputs, gains).items()}
    feed = {
        k: np.concatenate([v, np.repeat(v[-1:], pad, axis=0)]) if pad else v
        for k, v in {**inputs, **loop_gains}.items()
        if k != "grid_point"
    }
    items = tuple(sorted((k, static_value(v)) for k, v in statics.items()))
    metrics, trace = _runner(study.terms, items, n_devices, design, plant)(
        {k: jnp.asarray(v) for k, v in feed.items()}
    )
    metrics = {k: np.asarray(v)[: idx.size] for k, v in metrics.items()}
    return inputs, metrics, np.asarray(trace)[: idx.size]


# --------------------------------------------------------------------------------------
# Datasets
# --------------------------------------------------------------------------------------
def chunk_dataset(study: Study, indices, inputs, metrics, *, gains: dict | None = None
                  ) -> xr.Dataset:  # fmt: skip
    """The labelled dataset of one chunk: sampled inputs, static values, metrics per case.

    With a gains record `gains` (`gains_record`) the attributes ``gains`` (its values as
    JSON), ``gains_source`` and ``gains_overrides`` say which gains the loop ran with, and
    the study quantities they replace (`GAIN_QUANTITIES`) are left out of the inputs."""
    idx = np.asarray(indices, dtype=np.int64)
    statics = study.groups()[int(idx[0] // study.cases_per_group)]
    skip = GAIN_QUANTITIES if gains is not None else ()
    data = {}
    for name in study.dynamic_names:
        if name in skip:
            continue
        q = BY_NAME[name]
        data[name] = xr.Variable(
            ("case", *q.dims), inputs[name], attrs={"units": q.units, "role": "input"}
        )
    for name, v in statics.items():
        v = static_value(v)
        arr = np.full(idx.size, int(v) if isinstance(v, bool) else v)
        data[name] = xr.Variable(("case",), arr, attrs={"role": "static input"})
    data["grid_point"] = xr.Variable(("case",), inputs["grid_point"])
    for name, dims in METRIC_DIMS.items():
        data[name] = xr.Variable(
            ("case", *dims), metrics[name], attrs={"units": METRIC_UNITS[name], "role": "metric"}
        )
    data["status"] = data["status"].astype(np.int32)
    coords = {"case": idx, **{d: COORDS[d] for d in COORDS}}
    attrs = {
        "title": "hosmjax Monte Carlo study",
        "study_name": study.name,
        "study_toml": study.text,
        "hosmjax_version": __version__,
        "n_cases": study.n_cases,
        "status_codes": json.dumps(dict(enumerate(STATUS_NAMES))),
        "grid_quantities": ",".join(study.static_grids + study.dynamic_grids),
        "varying_inputs": ",".join(n for n in study.varying() if n not in skip),
        # how the chunk's process compiled it (results differ by rounding only)
        "xla_multi_output_fusion": int(multi_output_fusion()),
    }
    attrs.update(_gains_attrs(gains))
    ds = xr.Dataset(data, coords=coords, attrs=attrs)
    used = {d for v in ds.data_vars.values() for d in v.dims}
    return ds.drop_vars([c for c in COORDS if c not in used])


def _gains_attrs(gains: dict | None) -> dict:
    if gains is None:
        return {}
    return {
        "gains": json.dumps({k: v for k, v in gains.items() if k != "source"}),
        "gains_source": str(gains.get("source") or ""),
        "gains_overrides": ",".join(GAIN_QUANTITIES),
    }


def trace_dataset(study: Study, indices, trace, *, gains: dict | None = None) -> xr.Dataset:
    """Tracking-error traces (at the metric decimation) of logged cases (`gains`: the gains
    record of the run, named in the attributes as by `chunk_dataset`)."""
    statics = study.groups()[int(np.asarray(indices)[0] // study.cases_per_group)]
    cfg = group_config(statics)
    t = np.arange(cfg.n_logs) * cfg.dt * cfg.log_every
    return xr.Dataset(
        {"tracking_error": (("case", "trace_time", "output"), trace, {"units": "m, rad"})},
        coords={"case": np.asarray(indices, np.int64), "trace_time": t, "output": COORDS["output"]},
        attrs={"study_name": study.name, **_gains_attrs(gains)},
    )


def _done_ranges(chunk_dir: Path) -> list[tuple[int, int]]:
    out = []
    if chunk_dir.is_dir():
        for p in chunk_dir.iterdir():
            m = CHUNK_RE.match(p.name)
            if m:
                out.append((int(m.group(1)), int(m.group(2))))
    return sorted(out)


def plan_chunks(study: Study, chunk_size: int) -> list[tuple[int, int]]:
    """The full plan: consecutive `[start, stop)` ranges of at most `chunk_size` cases, never
    across a compiled group."""
    out = []
    per = study.cases_per_group
    for g in range(study.n_static_points):
        for s in range(g * per, (g + 1) * per, chunk_size):
            out.append((s, min(s + chunk_size, (g + 1) * per)))
    return out


def study_size(study: Study, chunk_size: int = 256) -> dict:
    """The size of `study` from its counts alone (nothing is planned or run): `cases`,
    `chunks` (of `chunk_size`), `case_steps` (control periods summed over the cases),
    `results_bytes` (the merged ``results.nc`` in memory: one float64 per input and metric
    value of each case) and `traces_bytes` (the logged tracking errors of `study.log_cases`
    cases)."""
    per = study.cases_per_group
    configs = [group_config(g) for g in study.groups()]
    dims = lambda ds: int(np.prod([len(COORDS[d]) for d in ds]))  # noqa: E731
    values = (
        sum(dims(d) for d in METRIC_DIMS.values())
        + sum(dims(BY_NAME[n].dims) for n in study.dynamic_names)
        + len(study.static_names) + 2  # the static inputs, the case index and grid point
    )  # fmt: skip
    log_cases = min(study.log_cases, study.n_cases)
    return dict(
        cases=study.n_cases,
        chunks=study.n_static_points * -(-per // chunk_size),
        case_steps=per * sum(c.n_steps for c in configs),
        results_bytes=8 * values * study.n_cases,
        traces_bytes=8 * 4 * log_cases * max(c.n_logs for c in configs),
    )


def _missing(start: int, stop: int, done: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Sub-ranges of `[start, stop)` not covered by `done`."""
    covered = np.zeros(stop - start, bool)
    for a, b in done:
        lo, hi = max(a, start), min(b, stop)
        if lo < hi:
            covered[lo - start : hi - start] = True
    out, i = [], 0
    while i < covered.size:
        if covered[i]:
            i += 1
            continue
        j = i
        while j < covered.size and not covered[j]:
            j += 1
        out.append((start + i, start + j))
        i = j
    return out


def read_gains_record(out: str | os.PathLike) -> dict | None:
    """The gains record a study directory was started with (``OUT/gains.json``, a valid
    gains file), or None for a study run with its own gains."""
    path = Path(out) / GAINS_FILE
    if not path.exists():
        return None
    return json.loads(path.read_text())


def check_gains(out: Path, recorded: dict | None, gains: dict | None) -> None:
    """ValueError unless the gains record `gains` is the one the study in `out` started
    with (`recorded`; None on both sides: the study's own gains)."""
    if recorded is None and gains is None:
        return
    if recorded is not None and gains is not None and same_gains(recorded, gains):
        return

    def name(d):
        if d is None:
            return "the study's own gains (no --gains)"
        return f"the gains of {d.get('source') or '?'} ({describe_gains(d)})"

    raise ValueError(
        f"{out} holds a study run with different gains: it was started with {name(recorded)}, "
        f"not {name(gains)}; resume with the same gains, or use another --out or --force"
    )


def value_differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """The keys whose values differ between two flat dicts, each as
    `PREFIXkey (old -> new)` (`(unset)` for a missing one)."""
    missing = object()
    return [f"{prefix}{k} ({a.get(k, '(unset)')!r} -> {b.get(k, '(unset)')!r})"
            for k in sorted(set(a) | set(b)) if a.get(k, missing) != b.get(k, missing)]  # fmt: skip


def study_differences(old: str, new: str) -> list[str]:
    """The dotted keys whose values differ between two study files (comments, layout and
    key order do not count), each as `key (old -> new)`."""

    def flat(d, prefix=""):
        out = {}
        for k, v in d.items():
            if isinstance(v, dict) and not ({"dist", "grid"} & set(v)):
                out.update(flat(v, f"{prefix}{k}."))
            else:
                out[prefix + k] = v
        return out

    return value_differences(flat(tomllib.loads(old)), flat(tomllib.loads(new)))


def prepare_output(
    out: Path, study: Study, resume: bool, force: bool, gains: dict | None = None
) -> bool:
    """Check (and with `force`, clear) the output directory; True if already finished.

    `gains` is the gains record of the run (None: the study's own); an existing study must
    have been started with the same gains (``OUT/gains.json``), else ValueError."""
    out = check_output_dir(out, "out")
    cfg = out / "study.toml"
    results = out / "results.nc"
    if force:
        for name in ("results.nc", "traces.nc", "study.toml", GAINS_FILE):
            (out / name).unlink(missing_ok=True)
        shutil.rmtree(out / "chunks", ignore_errors=True)
    elif cfg.exists():
        changed = study_differences(parse_study(cfg.read_text()).text, study.text)
        if changed:
            raise ValueError(
                f"{out} holds a different study: {', '.join(changed[:5])}"
                f"{' and more' if len(changed) > 5 else ''} differ from its study.toml; use "
                "another --out or --force to discard it"
            )
        check_gains(out, read_gains_record(out), gains)
        if results.exists():
            if resume:
                return True
            raise ValueError(f"{out} holds a finished study; use --force to recompute it")
        if not resume and _done_ranges(out / "chunks"):
            raise ValueError(
                f"{out} holds a partial study; use --resume to continue or --force to restart"
            )
    elif results.exists() or _done_ranges(out / "chunks"):
        raise ValueError(f"{out} holds results without study.toml; use --force to overwrite")
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    if not cfg.exists():
        # the gains record first: a process that sees study.toml also sees its gains
        gpath = out / GAINS_FILE
        if gains is None:
            gpath.unlink(missing_ok=True)
        else:
            tmp = gpath.with_name(GAINS_FILE + ".partial")
            tmp.write_text(json.dumps(gains, indent=2))
            os.replace(tmp, gpath)
        tmp = cfg.with_name("study.toml.partial")
        tmp.write_text(study.text)
        os.replace(tmp, cfg)
    return False


def local_device_count() -> int:
    """The number of devices JAX sees in this process (`run_study`'s `n_devices` range)."""
    return jax.local_device_count()


def study_and_gains(study, gains, chunk_size: int) -> tuple[Study, dict | None]:
    """The arguments a study run checks first: the `Study` (loaded from a path), the gains
    record of `gains` (ValueError if the study varies what the gains file sets) and the
    chunk size (>= 1)."""
    if not isinstance(study, Study):
        study = load_study(study)
    record = gains_record(gains)
    if record is not None:
        varying = [n for n in GAIN_QUANTITIES if n in study.varying()]
        if varying:
            raise ValueError(
                f"the gains file sets the observer and controller gains of every case; the "
                f"study varies {', '.join(varying)}: fix them or drop the gains file"
            )
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1; got {chunk_size}")
    return study, record


def run_study(
    study: Study | str | os.PathLike,
    out: str | os.PathLike,
    *,
    chunk_size: int = 256,
    resume: bool = False,
    force: bool = False,
    n_devices: int | None = None,
    progress: bool = False,
    gains=None,
    time_limit_s: float | None = None,
    design=None,
    plant=None,
) -> xr.Dataset:
    """Run (or resume) a study into the directory `out`; returns the merged dataset.

    `time_limit_s`: a guard on long studies. The time per case-step is calibrated on the
    second chunk this call runs (the first one compiles); if the chunks left would take
    longer than `time_limit_s`, ValueError says how long, after that chunk's file is
    written (nothing finished is lost: resume without the limit to go on).

    Chunks of `chunk_size` cases are sharded over `n_devices` local devices (default all);
    `run_study_dask` runs them on a cluster.

    `gains` (a gains file written by `hosmjax tune` / `save_gains`, a `TunableGains` or its
    dict; None: the study's own) sets the observer's $\\gamma$, $\\alpha$ and filter time
    constant and the controller's gains of every case, in place of the study's
    `GAIN_QUANTITIES` (which must then not vary). The record is kept as ``OUT/gains.json``
    and in the dataset's attributes (``gains``, ``gains_source``); resuming a study with
    other gains than it started with raises ValueError.

    `design` and `plant` (see `run_cases`) run every case through a design or a true plant
    of one's own. The chunk files do not record them: resume a study with the design and
    plant it started with."""
    study, record = study_and_gains(study, gains, chunk_size)
    out = Path(out)
    n_devices = jax.local_device_count() if n_devices is None else int(n_devices)
    if not 1 <= n_devices <= jax.local_device_count():
        raise ValueError(
            f"n_devices must lie in [1, {jax.local_device_count()}] (the devices JAX sees here); "
            f"got {n_devices}. On a CPU, more host devices come from starting Python with "
            "XLA_FLAGS=--xla_force_host_platform_device_count=K"
        )
    if prepare_output(out, study, resume, force, record):
        return read_results(out)
    # the recorded values (the same as `record` up to the last bit): every chunk of a study,
    # resumed or not, runs with the same numbers
    record = read_gains_record(out)
    todo, bar = pending_chunks(study, out, chunk_size, progress)
    steps = [group_config(g).n_steps for g in study.groups()]  # per case of each group
    case_steps = lambda a, b: (b - a) * steps[a // study.cases_per_group]  # noqa: E731
    for c, (a, b) in enumerate(todo):
        t_chunk = time.perf_counter()
        if bar is not None and (c == 0 or a % study.cases_per_group == 0):
            bar.set_postfix_str("compiling the chunk program")  # a new compiled group
        run_chunk(study, out, a, b, chunk_size, n_devices, gains=record, design=design,
                  plant=plant)  # fmt: skip
        if bar is not None:
            bar.set_postfix_str("")
            bar.update(b - a)
        if time_limit_s is not None and c == 1 and len(todo) > 2:
            rate = case_steps(a, b) / (time.perf_counter() - t_chunk)
            left = sum(case_steps(a_, b_) for a_, b_ in todo[2:]) / rate
            if left > time_limit_s:
                if bar is not None:
                    bar.close()
                raise ValueError(
                    f"the study would take about {_duration(left)} more at the "
                    f"{rate:.3g} case-steps/s of its chunks so far, over the limit of "
                    f"{_duration(time_limit_s)}; the finished chunks are kept in {out}: "
                    "continue with --resume --yes, or make the study smaller"
                )
    if bar is not None:
        bar.close()
    return merge_chunks(out)


def pending_chunks(study: Study, out: Path, chunk_size: int, progress: bool):
    """The case ranges of the plan (`plan_chunks`) that no chunk file in ``OUT/chunks``
    covers yet, and a progress bar over the whole study started at the cases done (None
    without `progress`)."""
    done = _done_ranges(out / "chunks")
    plan = plan_chunks(study, chunk_size)
    todo = [m for a, b in plan for m in _missing(a, b, done)]
    total = sum(b - a for a, b in plan)
    return todo, _progress(progress, total, total - sum(b - a for a, b in todo))


def run_chunk(
    study: Study,
    out: str | os.PathLike,
    start: int,
    stop: int,
    chunk_size: int,
    n_devices: int = 1,
    *,
    gains: dict | None = None,
    design=None,
    plant=None,
) -> bool:
    """Simulate the cases `[start, stop)` of `study` (one chunk of `plan_chunks`) and write
    their chunk files into ``OUT/chunks`` (the traces of the logged cases first, then the
    cases' file, which marks the chunk done), each atomically. A chunk whose cases' file is
    already there is not computed again, and a traces file that is there is kept: returns
    False for such a chunk, True for one computed here. `gains`: the study directory's gains
    record (`read_gains_record`)."""
    chunk_dir = Path(out) / "chunks"
    name = f"{start:08d}_{stop:08d}.nc"
    if (chunk_dir / f"cases_{name}").exists():
        return False
    idx = np.arange(start, stop)
    inputs, metrics, trace = run_cases(study, idx, chunk_size, n_devices, gains=gains,
                                       design=design, plant=plant)  # fmt: skip
    if start < study.log_cases and not (chunk_dir / f"traces_{name}").exists():
        k = min(stop, study.log_cases) - start
        write_dataset(trace_dataset(study, idx[:k], trace[:k], gains=gains),
                      chunk_dir / f"traces_{name}")  # fmt: skip
    write_dataset(chunk_dataset(study, idx, inputs, metrics, gains=gains),
                  chunk_dir / f"cases_{name}")  # fmt: skip
    return True


def _duration(seconds: float) -> str:
    """`seconds` in the largest unit that keeps a number above one (s, min, h, days)."""
    for unit, size in (("days", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if seconds >= size:
            return f"{seconds / size:.3g} {unit}"
    return f"{seconds:.3g} s"


def _progress(enabled: bool, total: int, initial: int):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="case", dynamic_ncols=True, smoothing=0.1)


def _open_all(paths) -> list[xr.Dataset]:
    """The chunk files, loaded, without their on-disk encodings: a merged variable is written
    as its merged values need (a static string input of one group, e.g. ``"observer"``, must
    not fix the width of another's, ``"finite_difference"``)."""
    out = []
    for p in paths:
        with xr.open_dataset(p, engine="h5netcdf") as ds:
            ds = ds.load()
        for v in ds.variables.values():
            v.encoding = {}
        out.append(ds)
    return out


def merge_chunks(out: str | os.PathLike, partial: bool = False) -> xr.Dataset:
    """Merge the chunk files of `out` into ``results.nc`` (and ``traces.nc``), sorted by
    case, and remove the partial files that writers killed mid-write left in ``OUT/chunks``.
    With `partial`, merge what there is without writing (for reports of a running or
    interrupted study)."""
    out = Path(out)
    chunk_dir = out / "chunks"
    ranges = _done_ranges(chunk_dir)
    if not ranges:
        if not out.is_dir():
            raise ValueError(f"{out} is not a directory (a study's output directory)")
        raise ValueError(f"{out} holds no chunk files")
    study = parse_study((out / "study.toml").read_text())
    parts = _open_all(chunk_dir / f"cases_{a:08d}_{b:08d}.nc" for a, b in ranges)
    ds = xr.concat(parts, dim="case", data_vars="minimal", coords="minimal",
                   compat="override", join="outer", combine_attrs="override")  # fmt: skip
    _, first = np.unique(ds.case.values, return_index=True)
    ds = ds.isel(case=np.sort(first)).sortby("case")
    fusion = {p.attrs.get("xla_multi_output_fusion") for p in parts}  # None: not recorded
    if len(fusion) > 1:
        ds.attrs["xla_multi_output_fusion"] = "mixed"
        warnings.warn(f"{out}: the chunks differ in XLA's multi-output fusion (on, off or not "
                      "recorded; the same numbers to rounding)", stacklevel=2)  # fmt: skip
    if partial:
        ds.attrs["partial"] = 1
        return ds
    if not np.array_equal(ds.case.values, np.arange(study.n_cases)):
        raise ValueError(f"{out}: chunk files do not cover all {study.n_cases} cases")
    traces = sorted(chunk_dir.glob("traces_*.nc"))
    if traces:
        tr = xr.concat(_open_all(traces), dim="case", join="outer").sortby("case")
        write_dataset(tr, out / "traces.nc")
    write_dataset(ds, out / "results.nc")
    # every case is covered: a partial file left is a writer's that died before renaming it
    for stale in chunk_dir.glob("*.partial"):
        stale.unlink(missing_ok=True)
    return ds


def read_results(out: str | os.PathLike) -> xr.Dataset:
    """The merged results of `out`; for an unfinished study, the cases computed so far."""
    out = Path(out)
    if (out / "results.nc").exists():
        with xr.open_dataset(out / "results.nc", engine="h5netcdf") as ds:
            return ds.load()
    return merge_chunks(out, partial=True)


def read_traces(out: str | os.PathLike) -> xr.Dataset | None:
    """The tracking-error traces of the logged cases (None if there are none)."""
    out = Path(out)
    if (out / "traces.nc").exists():
        with xr.open_dataset(out / "traces.nc", engine="h5netcdf") as ds:
            return ds.load()
    paths = sorted((out / "chunks").glob("traces_*.nc"))
    return xr.concat(_open_all(paths), dim="case").sortby("case") if paths else None


def map_input(ds: xr.Dataset, spec: str) -> tuple[str, int]:
    """An input of a failure map, `NAME` or `NAME[i]` (component `i` of a vector input),
    checked against the dataset: returns the name and the component."""
    m = re.fullmatch(r"(.+?)\[(\d+)\]", spec)
    name, i = (m.group(1), int(m.group(2))) if m else (spec, 0)
    inputs = [str(v) for v in ds.data_vars if ds[v].attrs.get("role") in ("input", "static input")]
    if name not in inputs:
        raise ValueError(f"failure map input {name!r} is not an input of the study; its inputs: "
                         f"{', '.join(inputs)}")  # fmt: skip
    n = int(np.prod(ds[name].shape[1:]))
    if not 0 <= i < n or (m and n == 1):
        raise ValueError(f"failure map input {spec!r}: {name} has "
                         + (f"components [0] to [{n - 1}]" if n > 1 else "no components"))
    return name, i


def report(
    out: str | os.PathLike, *, plots: bool = True, failure_map: tuple[str, str] | None = None
) -> tuple[str, list[str]]:
    """The summary table of a study directory and, with `plots`, its figures under
    ``OUT/report/``: metric histograms and CDFs, tracking-error percentile bands of the
    logged cases, and a failure map over two inputs (default: the first two varying ones;
    `NAME[i]` selects component `i` of a vector input, `map_input`), written as
    ``failure_map_X_Y`` so that maps over other inputs do not replace it. A study directory
    that cannot be written still gives its table, with a note instead of the plots."""
    ds = read_results(out)
    table = summary_table(ds)
    if ds.attrs.get("partial"):
        table = f"(partial: {ds.case.size} of {ds.attrs.get('n_cases', '?')} cases)\n" + table
    paths: list[str] = []
    varying = [v for v in ds.attrs.get("varying_inputs", "").split(",") if v and v in ds]
    if failure_map is None and len(varying) >= 2:
        failure_map = (varying[0], varying[1])
    axes = None if failure_map is None else [map_input(ds, spec) for spec in failure_map]
    if not plots:
        return table, paths
    rdir = Path(out) / "report"
    target = rdir if rdir.exists() else Path(out)
    if not os.access(target, os.W_OK):
        return table + f"\n(no plots: {target} is not writable; --no-plots skips them)", paths
    rdir.mkdir(exist_ok=True)
    fig = plot_distributions(ds)
    paths += save_figure(fig, str(rdir / "distributions"))
    tr = read_traces(out)
    if tr is not None and tr.case.size:
        fig = plot_error_bands(tr)
        paths += save_figure(fig, str(rdir / "error_bands"))
    if axes is not None:
        (x, xi), (y, yi) = axes
        fig = plot_failure_map(ds, x, y, xi, yi)
        stem = "failure_map_" + "_".join(
            re.sub(r"[^A-Za-z0-9]+", "-", s).strip("-") for s in failure_map
        )
        paths += save_figure(fig, str(rdir / stem))
    return table, paths


__all__ = [
    "GAIN_QUANTITIES",
    "build_case",
    "case_gains",
    "case_metrics",
    "check_gains",
    "chunk_dataset",
    "merge_chunks",
    "plan_chunks",
    "read_gains_record",
    "read_results",
    "read_traces",
    "report",
    "run_cases",
    "run_study",
    "sample_inputs",
]

