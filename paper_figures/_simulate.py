"""The simulations behind the figures and the claims: six vmapped batches.

1. ``main``: the HOSM loop over the paper's horizon, logged every ``log_every`` steps:
   scenarios (a), (b), (c) in the literal reading, (b), (c) in the delayed reading, and
   (a), (b), (c) (literal) with measurement noise. Every figure is drawn from it.
2. ``hosm_fullrate``: the HOSM loop logged at every sampling step over a short window, noise
   free and noisy (scenario (a)): the chattering measure needs the full sampling rate.
3. ``hosm_nocomp_fullrate``: the same, without the disturbance compensation ``zf`` in (14)
   (separates the chattering of the estimates from that of the injections).
4. ``fd_fullrate``: the same cases with backward finite differences of the measurements as
   the derivative source and no disturbance compensation: the plain baseline the
   chattering claim is judged against (the library's finite-difference loop would otherwise
   still subtract the HOSM observer's filtered injections).
5. ``disturbance_fullrate``: the HOSM loop on (a) and on (b), (c) in both readings over the
   whole horizon, logged at every sampling step and kept only for the disturbance estimate
   and its ground truth, the tracking error and the rotor forces: the claim that the
   estimate follows the disturbance is an RMS over time, which the main batch's samples
   every 10 steps get wrong where the estimate's chattering (about 250 Hz) locks its phase
   to the logging (the yaw channel of (c): 0.26 from the logged samples against 0.21 from
   every step, across the claim's 0.25), and the sensitivity claim's peak rotor-force
   excursion falls between those samples (2-10 % low from them).
6. ``estimation_fullrate``: the HOSM loop on (a), noise-free and noisy, up to the first
   switch (10 s), logged at every sampling step and kept only for the estimates and their
   ground truth: the settling times of the estimation-error claim. From the samples every
   10 steps they come out early where an excursion above the tolerance falls between two
   samples (up to 0.4 s with noise, in the first 4 s).

With ``gains`` (a gains file written by ``hosmjax tune``, a `hosmjax.TunableGains` or its
dict) every loop runs with those observer and controller gains instead of the paper's (the
baseline keeps its finite differences but takes the tuned controller gains); each batch
records them in its attributes ``gains`` (JSON) and ``gains_source``.
"""

from __future__ import annotations

import dataclasses
import json
import time

import equinox as eqx
import jax
import numpy as np

import hosmjax as hj

from ._claims import SWITCH_TIMES  # the estimation claim's horizon: up to the first switch

NOISE_STD = (1e-4, 1e-4, 1e-4, 1e-4)
"""Measurement-noise standard deviation on (x0, y0, z0, psi) [m, m, m, rad]: 0.1 mm and
0.1 mrad, the order of a motion-capture system, the best a real quadrotor gets."""


@dataclasses.dataclass(frozen=True)
class Settings:
    """Horizon and sampling of the batches (full run or ``--quick``)."""

    duration: float = hj.PAPER_DEFAULTS["duration"]
    dt: float = hj.PAPER_DEFAULTS["dt"]
    log_every: int = hj.PAPER_DEFAULTS["log_every"]
    fullrate_duration: float = 4.0
    quick: bool = False


FULL = Settings()
QUICK = Settings(duration=3.0, log_every=1, fullrate_duration=3.0, quick=True)
"""The quick settings: 3 s for every batch and every step logged, so that all the HOSM loop's
batches (the main one, the full-rate, disturbance and estimation batches: the same cases up
to the first switch or the horizon) are one simulation of the main batch's cases
(`_run_batches`); the main batch is then sampled at every step, not every `log_every`
steps as in the full run."""

MAIN_CASES = (
    # (dataset name, scenario, reading, noisy)
    ("a-literal", "a", "literal", False),
    ("b-literal", "b", "literal", False),
    ("c-literal", "c", "literal", False),
    ("b-delayed", "b", "delayed", False),
    ("c-delayed", "c", "delayed", False),
    ("a-literal-noisy", "a", "literal", True),
    ("b-literal-noisy", "b", "literal", True),
    ("c-literal-noisy", "c", "literal", True),
)
BATCHES = (
    "main", "hosm_fullrate", "hosm_nocomp_fullrate", "fd_fullrate", "disturbance_fullrate",
    "estimation_fullrate",
)  # fmt: skip
FULLRATE_CASES = (
    ("a-literal", "a", "literal", False),
    ("a-literal-noisy", "a", "literal", True),
)
DISTURBANCE_CASES = tuple(c for c in MAIN_CASES if not c[3])
DISTURBANCE_VARIABLES = ("disturbance_estimate", "lumped_disturbance", "tracking_error",
                         "rotor_forces", "final_status", "fail_time")
ESTIMATION_VARIABLES = ("estimate", "true_derivative", "final_status", "fail_time")
BATCH_VARIABLES = {"disturbance_fullrate": DISTURBANCE_VARIABLES,
                   "estimation_fullrate": ESTIMATION_VARIABLES}
"""The variables kept by the batches that keep only some (the others keep every one)."""


def _simulate(loop, cases, config):
    """The stacked cases (the scenario, reading and noise of each row of `cases`) and their
    batch run."""
    stacked = hj.stack_cases(
        [
            hj.paper_case(s, reading=r, noise_std=NOISE_STD if noisy else 0.0, seed=1)
            for _, s, r, noisy in cases
        ]
    )
    return stacked, hj.simulate_batch(loop=loop, cases=stacked, config=config)


def _rows(tree, rows):
    """The cases `rows` of a batched pytree (arrays as NumPy)."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[rows] if eqx.is_array(a) else a, tree)


def _dataset(loop, cases, config, stacked, result, label, extra_attrs, variables=None):
    ds = hj.trajectory_dataset(
        result,
        case_names=[c[0] for c in cases],
        attrs={
            "loop": loop,
            "config": config,
            "cases": stacked,
            "defaults": hj.PAPER_DEFAULTS,
            "noise_std": list(NOISE_STD),
            "batch": label,
            **extra_attrs,
        },
    )
    if variables is not None:
        ds = ds[list(variables)]
    return ds.assign_coords(noisy=("case", [bool(c[3]) for c in cases]))


def _run_batches(specs, extra_attrs, log) -> dict:
    """The datasets of `specs` (``(label, loop, cases, config, variables)`` each). Batches of
    one loop and one configuration are one simulation of all their cases, each batch taking
    its own rows: with the quick settings every batch of the HOSM loop (3 s each, every step
    logged); with the full settings every batch has a configuration of its own."""
    groups: dict = {}
    for _, loop, cases, config, _ in specs:
        group = groups.setdefault((id(loop), config), [])
        group += [c for c in cases if c not in group]
    runs, out = {}, {}
    for label, loop, cases, config, variables in specs:
        key = (id(loop), config)
        done = groups[key]
        t0 = time.perf_counter()
        if key not in runs:
            runs[key] = _simulate(loop, done, config)
            how = f"{time.perf_counter() - t0:.1f} s incl. compile"
            if len(done) > len(cases):
                how += f", with the {len(done) - len(cases)} more cases of later batches"
        else:
            how = "simulated with an earlier batch"
        stacked, result = runs[key]
        if list(cases) != done:
            rows = np.asarray([done.index(c) for c in cases])
            stacked, result = _rows(stacked, rows), _rows(result, rows)
        out[label] = _dataset(loop, cases, config, stacked, result, label, extra_attrs,
                              variables)  # fmt: skip
        log(
            f"  {label}: {len(cases)} cases, {config.duration:g} s at dt={config.dt:g} s, "
            f"log every {config.log_every} ({how})"
        )
    return out


def gains_attrs(gains, source: str | None = None) -> dict:
    """The dataset attributes naming `gains` (anything `simulate_all` takes; {} for None)
    and where they came from (`source`, default: as `hosmjax.resolve_gains` says)."""
    from hosmjax import gains_record

    record = gains_record(gains, source)
    if record is None:
        return {}
    source = record.pop("source")
    return {"gains": json.dumps(record), "gains_source": source}


def batch_gains(ds) -> dict | None:
    """The gains record a batch was simulated with (with ``source``), None for the paper's."""
    if not ds.attrs.get("gains"):
        return None
    return {**json.loads(ds.attrs["gains"]), "source": ds.attrs.get("gains_source", "")}


def simulate_all(settings: Settings, log=print, *, gains=None) -> dict:
    """Run the batches; returns ``{name: ds}`` for every name of `BATCHES`.

    `gains`: None (the paper's) or tuned gains (a gains file's path, a `TunableGains` or its
    dict), applied to every loop."""
    from hosmjax import resolve_gains

    tuned, source = resolve_gains(gains)
    extra = gains_attrs(tuned, source)
    main_cfg = hj.paper_config(
        duration=settings.duration, dt=settings.dt, log_every=settings.log_every
    )
    full_cfg = hj.paper_config(duration=settings.fullrate_duration, dt=settings.dt, log_every=1)
    hosm = hj.paper_loop()
    nocomp = hj.paper_loop(compensate_disturbance=False)
    fd = hj.paper_loop(derivative_source="finite_difference", compensate_disturbance=False)
    if tuned is not None:
        hosm, nocomp, fd = (tuned.apply(lp) for lp in (hosm, nocomp, fd))
        log(f"  tuned gains from {extra['gains_source']}")
    dist_cfg = hj.paper_config(duration=settings.duration, dt=settings.dt, log_every=1)
    est_cfg = hj.paper_config(
        duration=min(SWITCH_TIMES[0], settings.duration), dt=settings.dt, log_every=1
    )
    specs = [
        ("main", hosm, MAIN_CASES, main_cfg, None),
        ("hosm_fullrate", hosm, FULLRATE_CASES, full_cfg, None),
        ("hosm_nocomp_fullrate", nocomp, FULLRATE_CASES, full_cfg, None),
        ("fd_fullrate", fd, FULLRATE_CASES, full_cfg, None),
        ("disturbance_fullrate", hosm, DISTURBANCE_CASES, dist_cfg,
         BATCH_VARIABLES["disturbance_fullrate"]),
        ("estimation_fullrate", hosm, FULLRATE_CASES, est_cfg,
         BATCH_VARIABLES["estimation_fullrate"]),
    ]
    return _run_batches(specs, extra, log)
