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

Several hosts (a cluster). Start one process per host (or per device group) with the same
arguments and a shared output directory, e.g. under SLURM::

    srun -N 4 python -c "import jax; jax.distributed.initialize(); \
        from hosmjax._cli import main; main()" \
        montecarlo sweeps/turbulence.toml --out shared_dir/run

`jax.distributed.initialize()` auto-detects the coordinator, process count and id on
SLURM / Open MPI / Kubernetes (or takes them as arguments); it must run before
``import hosmjax``, whose module-level defaults start the XLA backend (so the CLI's
``--distributed`` / ``--coordinator`` flags only work where the package was not imported
first, and otherwise fail with this hint). The chunks of the full plan are dealt round-robin,
chunk $c$ to process $c \bmod N$; each process runs its chunks on its local devices and
writes their files; process 0 then waits for every chunk file and writes the merged
results. As chunk files are named by their case range, a study may be resumed with a
different number of hosts or devices. Clear a directory before a multi-host run instead of
passing ``--force`` (process 0 would delete files the others may already be reading).

Reproducibility: inputs, status codes and failure times do not depend on the chunking, the
devices or the hosts; the metrics are bitwise identical for the same per-device batch
program and agree to about 1e-15 (relative) between differently sharded programs, which XLA
compiles with different fusions.
"""

from __future__ import annotations

import functools
import json
import os
import re
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr
from jax.sharding import Mesh, PartitionSpec
from jaxtyping import Array, Float

from ._controller import ControllerGains
from ._dataset import write_dataset
from ._disturbances import (
    AerodynamicDrag,
    ConstantDisturbance,
    StepDisturbance,
    SumDisturbance,
    SwitchedSinusoid,
)
from ._metrics import METRIC_DIMS, METRIC_UNITS, MetricsAccumulator
from ._model import DISTURBANCE_NAMES, OUTPUT_NAMES, QuadrotorParams, hover_state
from ._observer import HOSMObserver
from ._references import SmoothReference
from ._simulation import (
    STATUS_NAMES,
    STATUS_OK,
    Case,
    ClosedLoop,
    SimulationConfig,
    control_step,
    initial_state,
    wind_process,
)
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

CHUNK_RE = re.compile(r"cases_(\d{8})_(\d{8})\.nc$")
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
def build_case(terms: tuple[str, ...], statics: dict, s: dict) -> tuple[ClosedLoop, Case]:
    r"""The design and the case of one set of sampled inputs `s` (arrays, traced or not).

    The gains are those of $(s + p)^4 = s^4 + 4p s^3 + 6p^2 s^2 + 4p^3 s + p^4$ and
    $(s + q)^2$ with $p$, $q$ = ``controller.position_pole``, ``controller.yaw_pole``; the
    plant starts at rest in hover (thrust $m g$ of the true mass) at the initial position;
    the observer's initial errors are ``estimate_scale`` times the offsets."""
    params = QuadrotorParams(**{n: s[f"plant.{n}"] for n in PARAM_NAMES})
    nominal = QuadrotorParams(**{n: s[f"nominal.{n}"] for n in PARAM_NAMES})
    p, q = s["controller.position_pole"], s["controller.yaw_pole"]
    gains = ControllerGains(
        position=jnp.stack([p**4, 4 * p**3, 6 * p**2, 4 * p]), yaw=jnp.stack([q**2, 2 * q])
    )
    loop = ClosedLoop(
        nominal=nominal,
        controller=gains,
        observer=HOSMObserver(
            lipschitz=s["loop.lipschitz"],
            filter_time_constant=s["loop.filter_time_constant"],
            discretization=statics["loop.discretization"],
        ),
        reference=SmoothReference(),
        derivative_source=statics["loop.derivative_source"],
        inner_state=statics["loop.inner_state"],
        compensate_disturbance=bool(statics["loop.compensate_disturbance"]),
        tilt_limit=s["loop.tilt_limit"],
        divergence_bound=s["loop.divergence_bound"],
    )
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
        params=params,
        x0=hover_state(params, position=pos, psi=s["initial.psi"]),
        disturbance=SumDisturbance(tuple(parts)),
        observer_offset=scale * s["initial.observer_offset"],
        yaw_offset=scale * s["initial.yaw_offset"],
        noise_std=s["noise.std"],
        key=s["sim_key"],
        turbulence=turbulence,
    )
    return loop, case


def group_config(statics: dict) -> SimulationConfig:
    """The `SimulationConfig` of a compiled group (logging at the metric decimation)."""
    return SimulationConfig(
        dt=float(statics["simulation.dt"]),
        duration=float(statics["simulation.duration"]),
        log_every=int(statics["metrics.every"]),
        substeps=int(statics["simulation.substeps"]),
    )


def case_metrics(
    loop: ClosedLoop, case: Case, statics: dict
) -> tuple[dict[str, Array], Float[Array, "n_logs 4"]]:
    r"""Simulate one case with the metrics accumulated in the scan carry.

    Outer scan over blocks of ``every`` steps: the block's first step is a logging step
    (`control_step(..., log=True)`: the ground truth $y^{(k)}$ by nested `jvp` and $\xi_d$)
    for the estimation and disturbance-estimate errors; the others are cheap steps whose
    `StepSummary` (tracking error, rotor forces, tilt) feeds the other metrics.
    Returns the metrics and the tracking error at every block start."""
    config = group_config(statics)
    every = config.log_every
    settle = float(statics["metrics.settle_time"])
    band = float(statics["metrics.settling_band"])
    process = wind_process(case, config)

    def step(c, k, full):
        carry, acc = c
        alive = carry.status == STATUS_OK
        t = jnp.asarray(k, jnp.float64) * config.dt
        carry, sig = control_step(loop, case, config, carry, k, full, process)
        return (carry, acc.update(sig, t, alive, settle, band, full)), sig.tracking_error

    def block(c, i):
        k0 = i * every
        c, e = step(c, k0, True)
        if every > 1:
            c, _ = jax.lax.scan(
                lambda c_, k: (step(c_, k, False)[0], None), c, k0 + jnp.arange(1, every)
            )
        return c, e

    c0 = (initial_state(loop, case, process), MetricsAccumulator.zeros())
    (final, acc), trace = jax.lax.scan(block, c0, jnp.arange(config.n_logs))
    return acc.finalize(final.status, final.fail_time, config.dt), trace


@functools.lru_cache(maxsize=32)
def _runner(terms: tuple, statics_items: tuple, n_devices: int):
    statics = dict(statics_items)

    def one(s):
        loop, case = build_case(terms, statics, s)
        return case_metrics(loop, case, statics)

    fn = jax.vmap(one)
    if n_devices > 1:
        mesh = Mesh(np.array(jax.local_devices()[:n_devices]), ("case",))
        spec = PartitionSpec("case")
        fn = jax.shard_map(fn, mesh=mesh, in_specs=(spec,), out_specs=spec, check_vma=False)
    return jax.jit(fn)


def run_cases(
    study: Study, indices, chunk_size: int | None = None, n_devices: int = 1
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
    """Sample and simulate the cases `indices` (one compiled group, at most `chunk_size`,
    padded to it): returns the sampled inputs, the metrics and the tracking-error traces."""
    idx = np.asarray(indices, dtype=np.int64)
    groups = idx // study.cases_per_group
    if np.unique(groups).size != 1:
        raise ValueError("run_cases: the cases must belong to one compiled group")
    statics = study.groups()[int(groups[0])]
    chunk_size = idx.size if chunk_size is None else chunk_size
    size = -(-max(chunk_size, idx.size) // n_devices) * n_devices
    inputs = sample_inputs(study, idx)
    pad = size - idx.size
    feed = {
        k: np.concatenate([v, np.repeat(v[-1:], pad, axis=0)]) if pad else v
        for k, v in inputs.items()
        if k != "grid_point"
    }
    items = tuple(sorted((k, static_value(v)) for k, v in statics.items()))
    metrics, trace = _runner(study.terms, items, n_devices)(
        {k: jnp.asarray(v) for k, v in feed.items()}
    )
    metrics = {k: np.asarray(v)[: idx.size] for k, v in metrics.items()}
    return inputs, metrics, np.asarray(trace)[: idx.size]


# --------------------------------------------------------------------------------------
# Datasets
# --------------------------------------------------------------------------------------
def chunk_dataset(study: Study, indices, inputs, metrics) -> xr.Dataset:
    """The labelled dataset of one chunk: sampled inputs, static values, metrics per case."""
    from . import __version__

    idx = np.asarray(indices, dtype=np.int64)
    statics = study.groups()[int(idx[0] // study.cases_per_group)]
    data = {}
    for name in study.dynamic_names:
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
        "varying_inputs": ",".join(study.varying()),
    }
    ds = xr.Dataset(data, coords=coords, attrs=attrs)
    used = {d for v in ds.data_vars.values() for d in v.dims}
    return ds.drop_vars([c for c in COORDS if c not in used])


def trace_dataset(study: Study, indices, trace) -> xr.Dataset:
    """Tracking-error traces (at the metric decimation) of logged cases."""
    statics = study.groups()[int(np.asarray(indices)[0] // study.cases_per_group)]
    cfg = group_config(statics)
    t = np.arange(cfg.n_logs) * cfg.dt * cfg.log_every
    return xr.Dataset(
        {"tracking_error": (("case", "trace_time", "output"), trace, {"units": "m, rad"})},
        coords={"case": np.asarray(indices, np.int64), "trace_time": t, "output": COORDS["output"]},
        attrs={"study_name": study.name},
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


def prepare_output(out: Path, study: Study, resume: bool, force: bool) -> bool:
    """Check (and with `force`, clear) the output directory; True if already finished."""
    cfg = out / "study.toml"
    results = out / "results.nc"
    if force:
        for name in ("results.nc", "traces.nc", "study.toml"):
            (out / name).unlink(missing_ok=True)
        shutil.rmtree(out / "chunks", ignore_errors=True)
    elif cfg.exists():
        if parse_study(cfg.read_text()).text != study.text:
            raise ValueError(
                f"{out} holds a different study (study.toml differs); use another --out or "
                "--force to discard it"
            )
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
        tmp = cfg.with_name("study.toml.partial")
        tmp.write_text(study.text)
        os.replace(tmp, cfg)
    return False


def run_study(
    study: Study | str | os.PathLike,
    out: str | os.PathLike,
    *,
    chunk_size: int = 256,
    resume: bool = False,
    force: bool = False,
    n_devices: int | None = None,
    progress: bool = False,
    wait_timeout: float = 24 * 3600.0,
) -> xr.Dataset | None:
    """Run (or resume) a study into the directory `out`; returns the merged dataset (on
    process 0; None on the other processes of a multi-host run).

    Chunks of `chunk_size` cases are sharded over `n_devices` local devices (default all);
    under `jax.distributed`, chunk $c$ of the plan goes to process $c \\bmod N$."""
    if not isinstance(study, Study):
        study = load_study(study)
    if chunk_size < 1:
        raise ValueError(f"chunk_size must be >= 1; got {chunk_size}")
    out = Path(out)
    n_devices = jax.local_device_count() if n_devices is None else int(n_devices)
    if not 1 <= n_devices <= jax.local_device_count():
        raise ValueError(f"n_devices must lie in [1, {jax.local_device_count()}]")
    pid, nproc = jax.process_index(), jax.process_count()
    if pid == 0:
        finished = prepare_output(out, study, resume, force)
    else:
        _wait_for(lambda: (out / "study.toml").exists(), wait_timeout)
        finished = (out / "results.nc").exists()
    if finished:
        return read_results(out) if pid == 0 else None
    chunk_dir = out / "chunks"
    done = _done_ranges(chunk_dir)
    plan = plan_chunks(study, chunk_size)
    mine = [r for c, r in enumerate(plan) if c % nproc == pid]
    todo = [m for a, b in mine for m in _missing(a, b, done)]
    n_done_mine = sum(b - a for a, b in mine) - sum(b - a for a, b in todo)
    bar = _progress(progress and pid == 0, sum(b - a for a, b in mine), n_done_mine)
    for a, b in todo:
        idx = np.arange(a, b)
        inputs, metrics, trace = run_cases(study, idx, chunk_size, n_devices)
        if a < study.log_cases:
            k = min(b, study.log_cases) - a
            tds = trace_dataset(study, idx[:k], trace[:k])
            write_dataset(tds, chunk_dir / f"traces_{a:08d}_{b:08d}.nc")
        cds = chunk_dataset(study, idx, inputs, metrics)
        write_dataset(cds, chunk_dir / f"cases_{a:08d}_{b:08d}.nc")
        if bar is not None:
            bar.update(b - a)
    if bar is not None:
        bar.close()
    if pid != 0:
        return None
    _wait_for(lambda: not _uncovered(study, _done_ranges(chunk_dir)), wait_timeout)
    return merge_chunks(out)


def _progress(enabled: bool, total: int, initial: int):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="case", dynamic_ncols=True, smoothing=0.1)


def _wait_for(cond, timeout: float, poll: float = 0.5) -> None:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout:
            raise TimeoutError("timed out waiting for the other processes' chunk files")
        time.sleep(poll)


def _uncovered(study: Study, done) -> list[tuple[int, int]]:
    return _missing(0, study.n_cases, done)


def _open_all(paths) -> list[xr.Dataset]:
    out = []
    for p in paths:
        with xr.open_dataset(p, engine="h5netcdf") as ds:
            out.append(ds.load())
    return out


def merge_chunks(out: str | os.PathLike, partial: bool = False) -> xr.Dataset:
    """Merge the chunk files of `out` into ``results.nc`` (and ``traces.nc``), sorted by
    case. With `partial`, merge what there is without writing (for reports of a running or
    interrupted study)."""
    out = Path(out)
    chunk_dir = out / "chunks"
    ranges = _done_ranges(chunk_dir)
    if not ranges:
        raise ValueError(f"{out} holds no chunk files")
    study = parse_study((out / "study.toml").read_text())
    parts = _open_all(chunk_dir / f"cases_{a:08d}_{b:08d}.nc" for a, b in ranges)
    ds = xr.concat(parts, dim="case", data_vars="minimal", coords="minimal",
                   compat="override", join="outer", combine_attrs="override")  # fmt: skip
    _, first = np.unique(ds.case.values, return_index=True)
    ds = ds.isel(case=np.sort(first)).sortby("case")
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


def report(
    out: str | os.PathLike, *, plots: bool = True, failure_map: tuple[str, str] | None = None
) -> tuple[str, list[str]]:
    """The summary table of a study directory and, with `plots`, its figures under
    ``OUT/report/``: metric histograms and CDFs, tracking-error percentile bands of the
    logged cases, and a failure map over two inputs (default: the first two varying ones)."""
    from ._metrics import plot_distributions, plot_error_bands, plot_failure_map, summary_table
    from ._plots import plt, save_figure

    ds = read_results(out)
    table = summary_table(ds)
    if ds.attrs.get("partial"):
        table = f"(partial: {ds.case.size} of {ds.attrs.get('n_cases', '?')} cases)\n" + table
    paths: list[str] = []
    if not plots:
        return table, paths
    rdir = Path(out) / "report"
    rdir.mkdir(exist_ok=True)
    fig = plot_distributions(ds)
    paths += save_figure(fig, str(rdir / "distributions"))
    plt.close(fig)
    tr = read_traces(out)
    if tr is not None and tr.case.size:
        fig = plot_error_bands(tr)
        paths += save_figure(fig, str(rdir / "error_bands"))
        plt.close(fig)
    varying = [v for v in ds.attrs.get("varying_inputs", "").split(",") if v and v in ds]
    if failure_map is None and len(varying) >= 2:
        failure_map = (varying[0], varying[1])
    if failure_map is not None:
        for name in failure_map:
            if name not in ds:
                raise ValueError(f"failure map input {name!r} is not a variable of the dataset")
        fig = plot_failure_map(ds, *failure_map)
        paths += save_figure(fig, str(rdir / "failure_map"))
        plt.close(fig)
    return table, paths


__all__ = [
    "build_case",
    "case_metrics",
    "chunk_dataset",
    "merge_chunks",
    "plan_chunks",
    "read_results",
    "read_traces",
    "report",
    "run_cases",
    "run_study",
    "sample_inputs",
]

