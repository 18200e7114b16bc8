r"""Monte Carlo study configuration: a TOML file, validated before anything is simulated.

A study is a set of *quantities* (plant parameters, gains, disturbances, noise, initial
errors, sampling), each either

- **fixed**: a number, a string or a list (vectors broadcast from a scalar),
  e.g. ``m = 2.0``, ``noise.std = [1e-3, 1e-3, 1e-3, 1e-3]``;
- **random** (not for static quantities): ``{dist = "normal", mean = 2.0, std = 0.1}``,
  ``{dist = "uniform", low = 1.8, high = 2.2}`` or
  ``{dist = "lognormal", median = 2.0, sigma = 0.05}`` ($X = \text{median}\; e^{\sigma Z}$);
  parameters broadcast over a vector quantity, whose components are drawn independently;
- **a grid**: ``{grid = [v1, v2, ...]}``.

The study runs ``study.cases`` random cases at every point of the cartesian product of all
grids. Grids over *static* quantities (``simulation.*``, the loop's options, the metric
settings, the sinusoid reading) recompile the loop and run as separate compiled groups; the
static grids are the outer loops of the product.

Case numbering and randomness. With $P$ grid points (static outer, then the other grids in
the registry's order, last fastest) and $N$ cases per point, case $i = p N + j$ is case $j$
of point $p$. Its key is $k_i = \mathrm{fold\_in}(\mathrm{key}(\text{seed}), i)$, quantity
$q$ (its fixed index in `QUANTITIES`) is drawn with $\mathrm{fold\_in}(k_i, q)$ and the
simulation's own noise and turbulence stream is $\mathrm{fold\_in}(k_i, 10^4)$: case $i$ is
the same whatever the chunking, the number of devices or hosts, or a restart.

Tables and keys (see `QUANTITIES` for shapes, defaults and ranges)::

    [study]        name, description, cases, seed, scenario ("a"|"b"|"c"), log_cases
    [simulation]   dt, duration, substeps, solver ("auto"|"rk4"|"unrolled_rk4";
                   "auto": unrolled in a Monte Carlo study, and where a tuning study
                   takes gradients with XLA's multi-output fusion on; diffrax's stage
                   loop there without it)                                     (static)
    [loop]         discretization, derivative_source ("observer"|"true"|
                   "finite_difference"|"high_gain"|"extended_state"), inner_state,
                   compensate_disturbance                                     (static)
                   filter_time_constant, lipschitz, tilt_limit, divergence_bound,
                   high_gain_epsilon (2), eso_bandwidth (2): the linear observers'
                   epsilon and bandwidth for (x, y, z) and psi
    [controller]   position_pole, yaw_pole: gains of (s + p)^4 and (s + q)^2, the speeds
                   p, q > 0 of the poles at -p, -q (a gains file lists the poles, negative)
    [plant]        m, Ix, Iy, Iz, d, C           the true plant (paper values by default)
    [nominal]      m, Ix, Iy, Iz, d, C           the controller's model (paper values)
    [disturbance.sinusoid]    amplitude, frequency, phase, switch_time (6 each), reading
    [disturbance.constant]    value (6)
    [disturbance.step]        value, time (6 each)
    [disturbance.drag]        rho, coefficients (3), mean_wind (3)
    [disturbance.turbulence]  intensity ("light"|"moderate"|"severe" or W20 [m/s]),
                              airspeed, altitude   (requires [disturbance.drag])
    [noise]        std (4): measurement noise on (x0, y0, z0, psi)
    [initial]      x0, y0, z0, psi, observer_offset (3 x 4), yaw_offset (2), estimate_scale
    [metrics]      settle_time, settling_band, every                          (static)

The sinusoid's defaults are those of the base scenario (zero amplitude for "a"). A table
under ``[disturbance]`` other than ``sinusoid`` switches that term on.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._disturbances import PAPER_SWITCH_TIMES
from ._scenarios import DERIVATIVE_SOURCES, INNER_STATES, PAPER_DEFAULTS, SCENARIOS
from ._solvers import SOLVERS
from ._turbulence import FT as _FT
from ._turbulence import MAX_ALTITUDE_FT, w20_speed
from ._validation import inside, interval_text

DISTRIBUTIONS = {
    "normal": ("mean", "std"),
    "uniform": ("low", "high"),
    "lognormal": ("median", "sigma"),
}
SIM_STREAM = 10_000
"""`fold_in` index of a case's simulation stream (noise, turbulence)."""

STUDY_KEYS = {
    "name": str,
    "description": str,
    "cases": int,
    "seed": int,
    "scenario": str,
    "log_cases": int,
}
DISTURBANCE_TERMS = ("sinusoid", "constant", "step", "drag", "turbulence")


@dataclass(frozen=True)
class Quantity:
    """One configurable quantity: `name` is ``table.key``; `kind` is ``"float"``, ``"int"``,
    ``"bool"`` or ``"choice"``; `static` ones recompile (fixed or grid only); `dims` name the
    axes of a vector quantity in the dataset."""

    name: str
    default: object
    shape: tuple[int, ...] = ()
    kind: str = "float"
    static: bool = False
    low: float | None = None
    high: float | None = None
    low_inclusive: bool = False
    high_inclusive: bool = False
    choices: tuple = ()
    dims: tuple[str, ...] = ()
    units: str = ""

    @property
    def table(self) -> str:
        return self.name.rsplit(".", 1)[0]

    @property
    def key(self) -> str:
        return self.name.rsplit(".", 1)[1]

    def _interval(self) -> dict:
        return dict(low=self.low, high=self.high, low_inclusive=self.low_inclusive,
                    high_inclusive=self.high_inclusive)  # fmt: skip

    def range_text(self) -> str:
        return interval_text(**self._interval())

    def in_range(self, arr: np.ndarray) -> bool:
        return bool(np.all(inside(arr, **self._interval())))


_POS = dict(low=0.0)
_NONNEG = dict(low=0.0, low_inclusive=True)
_D6 = dict(shape=(6,), dims=("disturbance_axis",))
_D3 = dict(shape=(3,), dims=("xyz",))
_PARAMS = (("m", 2.0, "kg"), ("Ix", 1.2416, "kg m^2"), ("Iy", 1.2416, "kg m^2"),
           ("Iz", 1.2416, "kg m^2"), ("d", 0.1, "m"), ("C", 0.05, "m"))  # fmt: skip

# The order is part of the random stream (index = fold_in key): append, never reorder.
QUANTITIES: tuple[Quantity, ...] = (
    Quantity("simulation.dt", PAPER_DEFAULTS["dt"], static=True, units="s", **_POS),
    Quantity("simulation.duration", PAPER_DEFAULTS["duration"], static=True, units="s", **_POS),
    Quantity("simulation.substeps", 1, kind="int", static=True, low=1, low_inclusive=True),
    Quantity("loop.discretization", "euler", kind="choice", static=True,
             choices=("euler", "taylor")),
    Quantity("loop.derivative_source", "observer", kind="choice", static=True,
             choices=DERIVATIVE_SOURCES),
    Quantity("loop.inner_state", "reconstructed", kind="choice", static=True,
             choices=INNER_STATES),
    Quantity("loop.compensate_disturbance", True, kind="bool", static=True),
    Quantity("loop.filter_time_constant", PAPER_DEFAULTS["filter_time_constant"], units="s",
             **_POS),
    Quantity("loop.lipschitz", 1.0, shape=(2,), dims=("lipschitz_axis",), **_POS),
    Quantity("loop.tilt_limit", 1.4, units="rad", low=0.0, high=math.pi / 2,
             high_inclusive=True),
    Quantity("loop.divergence_bound", 100.0, units="m", **_POS),
    Quantity("controller.position_pole", 5.0, units="1/s", **_POS),
    Quantity("controller.yaw_pole", 5.0, units="1/s", **_POS),
    *(Quantity(f"plant.{n}", v, units=u, **_POS) for n, v, u in _PARAMS),
    *(Quantity(f"nominal.{n}", v, units=u, **_POS) for n, v, u in _PARAMS),
    Quantity("disturbance.sinusoid.amplitude", 0.0, units="N, N m", **_D6),
    Quantity("disturbance.sinusoid.frequency", 0.1, units="rad/s", **_NONNEG, **_D6),
    Quantity("disturbance.sinusoid.phase", 0.0, units="rad", **_D6),
    Quantity("disturbance.sinusoid.switch_time", 1e9, units="s", **_NONNEG, **_D6),
    Quantity("disturbance.sinusoid.reading", "literal", kind="choice", static=True,
             choices=("literal", "delayed")),
    Quantity("disturbance.constant.value", 0.0, units="N, N m", **_D6),
    Quantity("disturbance.step.value", 0.0, units="N, N m", **_D6),
    Quantity("disturbance.step.time", 0.0, units="s", **_NONNEG, **_D6),
    Quantity("disturbance.drag.rho", 1.225, units="kg/m^3", **_NONNEG),
    Quantity("disturbance.drag.coefficients", (0.05, 0.05, 0.08), units="m^2", **_NONNEG,
             **_D3),
    Quantity("disturbance.drag.mean_wind", 0.0, units="m/s", **_D3),
    Quantity("disturbance.turbulence.intensity", "light", units="m/s (W20)", **_NONNEG),
    Quantity("disturbance.turbulence.airspeed", 5.0, units="m/s", **_POS),
    Quantity("disturbance.turbulence.altitude", 10.0, units="m", low=0.0,
             high=MAX_ALTITUDE_FT * _FT),
    Quantity("noise.std", 0.0, shape=(4,), dims=("output",), units="m, rad", **_NONNEG),
    Quantity("initial.x0", PAPER_DEFAULTS["initial_position"][0], units="m"),
    Quantity("initial.y0", PAPER_DEFAULTS["initial_position"][1], units="m"),
    Quantity("initial.z0", PAPER_DEFAULTS["initial_position"][2], units="m"),
    Quantity("initial.psi", PAPER_DEFAULTS["initial_yaw"], units="rad"),
    Quantity("initial.observer_offset", PAPER_DEFAULTS["observer_offset"], shape=(3, 4),
             dims=("xyz", "order"), units="m/s^k"),
    Quantity("initial.yaw_offset", PAPER_DEFAULTS["yaw_offset"], shape=(2,),
             dims=("yaw_order",), units="rad/s^k"),
    Quantity("initial.estimate_scale", 1.0),
    Quantity("metrics.settle_time", 10.0, static=True, units="s", **_NONNEG),
    Quantity("metrics.settling_band", 0.05, static=True, units="m", **_POS),
    Quantity("metrics.every", 10, kind="int", static=True, low=1, low_inclusive=True),
    Quantity("loop.high_gain_epsilon", 1.0 / 40.0, shape=(2,), dims=("lipschitz_axis",),
             units="s", **_POS),
    Quantity("loop.eso_bandwidth", 40.0, shape=(2,), dims=("lipschitz_axis",),
             units="rad/s", **_POS),
    Quantity("simulation.solver", "auto", kind="choice", static=True,
             choices=("auto", *SOLVERS)),
)  # fmt: skip
QUANTITY_INDEX = {q.name: i for i, q in enumerate(QUANTITIES)}
BY_NAME = {q.name: q for q in QUANTITIES}


# --------------------------------------------------------------------------------------
# Specifications
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Fixed:
    value: object  # np.ndarray (numeric) or str / bool


@dataclass(frozen=True)
class Dist:
    dist: str
    params: dict  # name -> np.ndarray broadcast to the quantity's shape


@dataclass(frozen=True)
class Grid:
    values: tuple  # of np.ndarray or str / bool


def _w20(value, name):
    return w20_speed(value, name) if isinstance(value, str) else value


_POLE_HINT = (" (the speed p > 0 of the poles at -p; a gains file lists the poles themselves, "
              "negative)")  # fmt: skip
_HINTS = {"controller.position_pole": _POLE_HINT, "controller.yaw_pole": _POLE_HINT}


def _fixed_value(q: Quantity, value, where: str):
    """A fixed value of `q`, converted and checked; `where` names the key in messages."""
    if q.name == "disturbance.turbulence.intensity":
        value = _w20(value, where)
    if q.kind == "choice":
        if not isinstance(value, str):
            raise ValueError(f"{where} must be a string, one of {list(q.choices)}; got {value!r}")
        if value not in q.choices:
            raise ValueError(f"{where} must be one of {list(q.choices)}; got {value!r}")
        return value
    if q.kind == "bool":
        if not isinstance(value, bool):
            raise ValueError(f"{where} must be true or false; got {value!r}")
        return value
    if q.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where} must be an integer; got {value!r}")
    arr = _numeric(value, where)
    try:
        arr = np.broadcast_to(arr, q.shape).astype(np.float64)
    except ValueError:
        raise ValueError(
            f"{where} must be a number or have shape {q.shape}; got shape {arr.shape}"
        ) from None
    if not q.in_range(arr):
        raise ValueError(f"{where} must lie in {q.range_text()}; got {arr.tolist()}"
                         + _HINTS.get(q.name, ""))  # fmt: skip
    return int(value) if q.kind == "int" else arr


def _numeric(value, where):
    def ok(v):
        if isinstance(v, (list, tuple)):
            return all(ok(u) for u in v)
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    if not ok(value):
        raise ValueError(f"{where} must be a number or a list of numbers; got {value!r}")
    try:
        return np.asarray(value, dtype=np.float64)
    except ValueError:
        raise ValueError(f"{where} must be a rectangular list of numbers; got {value!r}") from None


def _parse_spec(q: Quantity, value, where: str):
    if not isinstance(value, dict):
        return Fixed(_fixed_value(q, value, where))
    if "grid" in value:
        extra = set(value) - {"grid"}
        if extra:
            raise ValueError(f"{where}: unknown key(s) {sorted(extra)} next to 'grid'")
        grid = value["grid"]
        if not isinstance(grid, list) or not grid:
            raise ValueError(f"{where}.grid must be a non-empty list of values; got {grid!r}")
        return Grid(tuple(_fixed_value(q, v, f"{where}.grid[{i}]") for i, v in enumerate(grid)))
    if "dist" in value:
        if q.static or q.kind != "float":
            raise ValueError(
                f"{where} is a static or non-real quantity: give a fixed value or a grid, "
                "not a distribution"
            )
        dist = value["dist"]
        if dist not in DISTRIBUTIONS:
            raise ValueError(f"{where}.dist must be one of {sorted(DISTRIBUTIONS)}; got {dist!r}")
        names = DISTRIBUTIONS[dist]
        extra = set(value) - {"dist", *names}
        missing = set(names) - set(value)
        if extra:
            raise ValueError(
                f"{where}: unknown key(s) {sorted(extra)} for dist {dist!r} "
                f"(allowed: {list(names)})"
            )
        if missing:
            raise ValueError(f"{where}: dist {dist!r} needs {sorted(missing)}")
        params = {}
        for n in names:
            arr = _numeric(value[n], f"{where}.{n}")
            try:
                params[n] = np.broadcast_to(arr, q.shape).astype(np.float64)
            except ValueError:
                raise ValueError(
                    f"{where}.{n} must be a number or have shape {q.shape}; got {arr.shape}"
                ) from None
            if not np.all(np.isfinite(params[n])):
                raise ValueError(f"{where}.{n} must be finite")
        _check_support(q, dist, params, where)
        return Dist(dist, params)
    raise ValueError(
        f"{where} must be a value, {{dist = ...}} or {{grid = [...]}}; got keys {sorted(value)}"
    )


def _check_support(q: Quantity, dist: str, p: dict, where: str) -> None:
    """The distribution's (practical) support must lie in the quantity's range: uniform
    bounds, normal mean $\\pm 6\\sigma$, lognormal is positive."""
    if dist == "uniform":
        if np.any(p["low"] > p["high"]):
            raise ValueError(f"{where}: uniform needs low <= high")
        lo, hi = p["low"], p["high"]
    elif dist == "normal":
        if np.any(p["std"] < 0):
            raise ValueError(f"{where}.std must be >= 0")
        lo, hi = p["mean"] - 6 * p["std"], p["mean"] + 6 * p["std"]
    else:
        if np.any(p["median"] <= 0) or np.any(p["sigma"] < 0):
            raise ValueError(f"{where}: lognormal needs median > 0 and sigma >= 0")
        lo, hi = p["median"] * np.exp(-6 * p["sigma"]), p["median"] * np.exp(6 * p["sigma"])
    if not (q.in_range(lo) and q.in_range(hi)):
        extra = " (mean +- 6 std)" if dist == "normal" else ""
        raise ValueError(
            f"{where}: the {dist} distribution reaches [{np.min(lo):g}, {np.max(hi):g}]{extra}, "
            f"outside the allowed range {q.range_text()}"
        )


# --------------------------------------------------------------------------------------
# The study
# --------------------------------------------------------------------------------------
@dataclass
class Study:
    """A validated study. `specs` maps every active quantity to its `Fixed`, `Dist` or
    `Grid`; `terms` lists the disturbance terms switched on; `groups` are the static
    combinations (dicts name -> value), each covering `cases_per_group` consecutive cases."""

    text: str
    name: str
    description: str
    cases: int
    seed: int
    scenario: str
    log_cases: int
    specs: dict
    terms: tuple[str, ...]
    static_grids: list = field(default_factory=list)
    dynamic_grids: list = field(default_factory=list)

    @property
    def n_static_points(self) -> int:
        return math.prod(len(self.specs[n].values) for n in self.static_grids)

    @property
    def n_dynamic_points(self) -> int:
        return math.prod(len(self.specs[n].values) for n in self.dynamic_grids)

    @property
    def n_points(self) -> int:
        return self.n_static_points * self.n_dynamic_points

    @property
    def n_cases(self) -> int:
        """Total number of cases."""
        return self.n_points * self.cases

    @property
    def cases_per_group(self) -> int:
        return self.n_dynamic_points * self.cases

    @property
    def static_names(self) -> list[str]:
        return [n for n in self.specs if BY_NAME[n].static]

    @property
    def dynamic_names(self) -> list[str]:
        return [n for n in self.specs if not BY_NAME[n].static]

    def groups(self) -> list[dict]:
        """Static combinations in case order: group g covers cases
        ``[g * cases_per_group, (g + 1) * cases_per_group)``."""
        fixed = {n: self.specs[n].value for n in self.static_names if n not in self.static_grids}
        out = []
        for combo in itertools.product(*(self.specs[n].values for n in self.static_grids)):
            out.append({**fixed, **dict(zip(self.static_grids, combo, strict=True))})
        return out

    def grid_tables(self) -> dict[str, np.ndarray]:
        """For each dynamic grid quantity, its value at every dynamic grid point
        (shape `(n_dynamic_points, *shape)`)."""
        combos = list(
            itertools.product(*(range(len(self.specs[n].values)) for n in self.dynamic_grids))
        )
        return {
            n: np.stack([np.asarray(self.specs[n].values[c[j]]) for c in combos])
            for j, n in enumerate(self.dynamic_grids)
        }

    def varying(self) -> list[str]:
        """Quantities that differ between cases (random or grid)."""
        return [n for n, s in self.specs.items() if isinstance(s, (Dist, Grid))]


def load_study(path: str | Path) -> Study:
    """Read and validate a study file (see the module docstring); errors name the file."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"the study file {path} is not UTF-8 text") from None
    try:
        return parse_study(text)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def parse_study(text: str) -> Study:
    """Validate a study given as TOML text; raises `ValueError` naming the offending key."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"invalid TOML: {exc}") from None
    tables = {"study", "simulation", "loop", "controller", "plant", "nominal", "disturbance",
              "noise", "initial", "metrics"}  # fmt: skip
    unknown = set(raw) - tables
    if unknown:
        raise ValueError(f"unknown table(s) {sorted(unknown)} (allowed: {sorted(tables)})")
    for t in tables - {"study"}:
        if t in raw and not isinstance(raw[t], dict):
            raise ValueError(f"'{t}' must be a table")

    if "study" not in raw:  # an empty file would otherwise run a default study unannounced
        raise ValueError(
            "the study file has no [study] table (name, cases, seed, ...); every study "
            "states at least its number of cases, e.g. sweeps/turbulence.toml"
        )
    st = raw["study"]
    if not isinstance(st, dict):
        raise ValueError("'study' must be a table")
    for k, v in st.items():
        if k not in STUDY_KEYS:
            raise ValueError(f"unknown key 'study.{k}' (allowed: {sorted(STUDY_KEYS)})")
        typ = STUDY_KEYS[k]
        if isinstance(v, bool) or not isinstance(v, typ):
            raise ValueError(f"study.{k} must be of type {typ.__name__}; got {v!r}")
    cases = st.get("cases", 1)
    seed = st.get("seed", 0)
    log_cases = st.get("log_cases", 0)
    scenario = st.get("scenario", "a")
    if cases < 1:
        raise ValueError(f"study.cases must be >= 1; got {cases}")
    if seed < 0 or seed >= 2**32:
        raise ValueError(f"study.seed must lie in [0, 2**32); got {seed}")
    if log_cases < 0:
        raise ValueError(f"study.log_cases must be >= 0; got {log_cases}")
    if scenario not in SCENARIOS:
        raise ValueError(f"study.scenario must be one of {list(SCENARIOS)}; got {scenario!r}")

    dist_raw = raw.get("disturbance", {})
    for k, v in dist_raw.items():
        if k not in DISTURBANCE_TERMS:
            raise ValueError(
                f"unknown table 'disturbance.{k}' (allowed: {list(DISTURBANCE_TERMS)})"
            )
        if not isinstance(v, dict):
            raise ValueError(f"'disturbance.{k}' must be a table")
    terms = tuple(t for t in DISTURBANCE_TERMS if t == "sinusoid" or t in dist_raw)
    if "turbulence" in terms and "drag" not in terms:
        raise ValueError(
            "disturbance.turbulence needs [disturbance.drag]: the gust acts through the drag"
        )

    given: dict[str, object] = {}
    for table, body in raw.items():
        if table == "study":
            continue
        items = (
            [(f"disturbance.{t}", b) for t, b in body.items()]
            if table == "disturbance"
            else [(table, body)]
        )
        for tname, tbody in items:
            allowed = [q.key for q in QUANTITIES if q.table == tname]
            for k, v in tbody.items():
                if k not in allowed:
                    raise ValueError(f"unknown key '{tname}.{k}' (allowed: {allowed})")
                given[f"{tname}.{k}"] = v

    defaults = _scenario_defaults(scenario)
    specs: dict[str, object] = {}
    for q in QUANTITIES:
        if q.table.startswith("disturbance.") and q.table.split(".")[1] not in terms:
            continue
        if q.name in given:
            specs[q.name] = _parse_spec(q, given[q.name], q.name)
        else:
            specs[q.name] = Fixed(_fixed_value(q, defaults.get(q.name, q.default), q.name))

    noise = specs["noise.std"]
    if not (isinstance(noise, Fixed) and np.all(np.asarray(noise.value) == 0.0)):
        terms = terms + ("noise",)  # a noise stream only where some case is noisy

    study = Study(
        text=text,
        name=st.get("name", "study"),
        description=st.get("description", ""),
        cases=cases,
        seed=seed,
        scenario=scenario,
        log_cases=log_cases,
        specs=specs,
        terms=terms,
        static_grids=[n for n, s in specs.items() if isinstance(s, Grid) and BY_NAME[n].static],
        dynamic_grids=[
            n for n, s in specs.items() if isinstance(s, Grid) and not BY_NAME[n].static
        ],
    )
    _check_groups(study)
    return study


def _scenario_defaults(scenario: str) -> dict:
    if scenario == "a":
        return {}
    amp = [0.0] * 6
    switch = [1e9] * 6
    off = 0 if scenario == "b" else 3
    amp[off : off + 3] = (2.0, 2.0, 2.0) if scenario == "b" else (0.09, 0.01, 0.2)
    switch[off : off + 3] = PAPER_SWITCH_TIMES
    return {"disturbance.sinusoid.amplitude": amp, "disturbance.sinusoid.switch_time": switch}


def _check_groups(study: Study) -> None:
    """Cross-checks of the static settings of every compiled group."""
    for g in study.groups():
        dt, duration, every = g["simulation.dt"], g["simulation.duration"], g["metrics.every"]
        dt, duration = float(dt), float(duration)
        n = duration / (dt * every)
        if abs(n - round(n)) > 1e-6 * max(1.0, n) or round(n) < 1:
            raise ValueError(
                f"simulation.duration ({duration:g} s) must be a whole number (>= 1) of "
                f"simulation.dt * metrics.every = {dt * every:g} s"
            )
        if float(g["metrics.settle_time"]) >= duration:
            raise ValueError(
                f"metrics.settle_time ({float(g['metrics.settle_time']):g} s) must be below "
                f"simulation.duration ({duration:g} s)"
            )


def static_value(v):
    """A static value as a plain Python scalar (for compiled-group keys)."""
    if isinstance(v, np.ndarray):
        return float(v)
    return v
