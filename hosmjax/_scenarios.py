r"""The paper's scenarios (a), (b), (c) of section V, and every choice the paper leaves open.

This module is the one place where those choices are made:

| choice | value | why |
|---|---|---|
| parameters | $m = 2$, $I_x = I_y = I_z = 1.2416$, $d = 0.1$, $g = 9.81$ (paper); $C = 0.05$ m | $C$ is not given |
| reference | `SmoothReference()`: circle of radius 1 m at 0.5 rad/s from the origin, climb to 2 m (time constant 2 s), yaw $0.5 \sin 0.2t$ | not given (Fig. 3 only) |
| initial plant state | hover at $(0.2, -0.2, 0.1)$ m, $\psi = 0.1$ rad | a displaced start shows the transient |
| initial estimate | measured outputs, plus $0.05$ m position and $0.1$ m/s velocity error per axis, $0.02$ rad yaw | shows the finite-time convergence of Fig. 4 |
| horizon, step | 60 s, $dt = 10^{-3}$ s, logged every 10 steps | switches at 10, 20, 40 s; 20 s after the last |
| observer | paper gains, $L = 1$, explicit Euler | the paper's implied discretization |
| disturbance filter | first order, time constant 0.05 s | not given |
| switch-on reading | `"literal"` ($A = a \sin 0.1 t$ for $t \ge t_k$) | `docs/model.md`'s default ("Switch-on readings") |
| plant solver | classical RK4, one step per period | RK4-class |
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike

from ._controller import FeedbackLinearization
from ._dataset import trajectory_dataset
from ._disturbances import (
    READINGS,
    SwitchedSinusoid,
    paper_force_disturbance,
    paper_moment_disturbance,
)
from ._linear_observers import ExtendedStateObserver, HighGainObserver
from ._model import QuadrotorParams, hover_state
from ._observer import HOSMObserver
from ._plant import Quadrotor
from ._reconstruction import AbstractInnerState, ReconstructedState, TrueState
from ._references import SmoothReference
from ._simulation import Case, ClosedLoop, SimulationConfig, simulate_batch
from ._sources import AbstractDerivativeSource, FiniteDifferences, TrueDerivatives
from ._validation import check_choice

SCENARIOS = ("a", "b", "c")
SCENARIO_TITLES = {
    "a": "(a) no disturbance",
    "b": "(b) force disturbances A_x, A_y, A_z",
    "c": "(c) moment disturbances A_p, A_q, A_r",
}

PAPER_DEFAULTS = dict(
    initial_position=(0.2, -0.2, 0.1),
    initial_yaw=0.1,
    observer_offset=((0.05, 0.1, 0.0, 0.0),) * 3,
    yaw_offset=(0.02, 0.0),
    duration=60.0,
    dt=1e-3,
    log_every=10,
    filter_time_constant=0.05,
    reading="literal",
)
"""The open choices, in one dictionary (see the module's table)."""


def scenario_disturbance(name: str, reading: str = "literal") -> SwitchedSinusoid:
    """The disturbance of scenario `name` in `"a"`, `"b"`, `"c"` (a zero-amplitude switched
    sinusoid for (a), so that the three scenarios stack into one batch)."""
    check_choice("scenario", name, SCENARIOS)
    check_choice("reading", reading, READINGS)
    if name == "b":
        return paper_force_disturbance(reading)
    if name == "c":
        return paper_moment_disturbance(reading)
    return SwitchedSinusoid(amplitude=0.0, frequency=0.1, switch_time=1e9, reading=reading)


DERIVATIVE_SOURCES = ("observer", "true", "finite_difference", "high_gain", "extended_state")
"""The names of the derivative sources in a study file and on the command line."""


def derivative_source(
    name: str,
    observer: HOSMObserver,
    *,
    high_gain_epsilon: ArrayLike = 1.0 / 40.0,
    eso_bandwidth: ArrayLike = 40.0,
) -> AbstractDerivativeSource:
    """The derivative source a study file or the command line names (`DERIVATIVE_SOURCES`):
    `"observer"` is the paper's observer `observer`, `"true"` `TrueDerivatives()`,
    `"finite_difference"` `FiniteDifferences()`, `"high_gain"`
    `HighGainObserver(epsilon=high_gain_epsilon)` and `"extended_state"`
    `ExtendedStateObserver(bandwidth=eso_bandwidth)`."""
    check_choice("derivative_source", name, DERIVATIVE_SOURCES)
    if name == "observer":
        return observer
    if name == "true":
        return TrueDerivatives()
    if name == "finite_difference":
        return FiniteDifferences()
    if name == "high_gain":
        return HighGainObserver(epsilon=high_gain_epsilon)
    return ExtendedStateObserver(bandwidth=eso_bandwidth)


_named_source = derivative_source  # `paper_loop`'s keyword of the same name hides it

INNER_STATES = ("reconstructed", "true")
"""The names of the inner-loop states in a study file and on the command line."""


def inner_state(name: str) -> AbstractInnerState:
    """The inner-loop state a study file or the command line names (`INNER_STATES`):
    `ReconstructedState()` or `TrueState()`."""
    check_choice("inner_state", name, INNER_STATES)
    return ReconstructedState() if name == "reconstructed" else TrueState()


_named_inner_state = inner_state  # likewise


def paper_loop(
    *,
    discretization: str = "euler",
    filter_time_constant: float = PAPER_DEFAULTS["filter_time_constant"],
    derivative_source: str = "observer",
    inner_state: str = "reconstructed",
    compensate_disturbance: bool = True,
) -> ClosedLoop:
    """The paper's design: nominal parameters, $(s+5)^4$, $(s+5)^2$ gains, the paper's observer,
    the default reference; the loop options as given."""
    return ClosedLoop(
        nominal=QuadrotorParams(),
        observer=_named_source(
            derivative_source,
            HOSMObserver(filter_time_constant=filter_time_constant, discretization=discretization),
        ),
        reference=SmoothReference(),
        controller=FeedbackLinearization(state=_named_inner_state(inner_state),
                                         compensate_disturbance=compensate_disturbance),
    )  # fmt: skip


def paper_case(
    name: str,
    *,
    reading: str = PAPER_DEFAULTS["reading"],
    params: QuadrotorParams | None = None,
    noise_std=None,
    seed: int = 0,
) -> Case:
    """The plant side of scenario `name`: true parameters (paper's by default), the displaced
    hover start, the initial estimate offsets, the scenario's disturbance."""
    params = QuadrotorParams() if params is None else params
    x0 = hover_state(
        params, position=PAPER_DEFAULTS["initial_position"], psi=PAPER_DEFAULTS["initial_yaw"]
    )
    return Case(
        plant=Quadrotor(params=params),
        x0=x0,
        disturbance=scenario_disturbance(name, reading),
        observer_offset=jnp.asarray(PAPER_DEFAULTS["observer_offset"]),
        yaw_offset=jnp.asarray(PAPER_DEFAULTS["yaw_offset"]),
        noise_std=noise_std,
        key=jax.random.PRNGKey(seed),
    )


def paper_config(
    *,
    duration: float = PAPER_DEFAULTS["duration"],
    dt: float = PAPER_DEFAULTS["dt"],
    log_every: int = PAPER_DEFAULTS["log_every"],
    substeps: int = 1,
) -> SimulationConfig:
    """Sampling and logging of the paper runs."""
    return SimulationConfig(dt=dt, duration=duration, log_every=log_every, substeps=substeps)


def stack_cases(cases: list[Case]) -> Case:
    """Stack cases of the same structure into one batched `Case` (leading axis).

    Concrete leaves are stacked on the host (NumPy: an exact copy; `jnp.stack` compiles one
    program per leaf shape and batch size, seconds each for a thousand cases); traced and
    weakly typed leaves with `jnp.stack`, which keeps their weak type."""
    arrays = [eqx.filter(c, eqx.is_array) for c in cases]
    static = eqx.filter(cases[0], eqx.is_array, inverse=True)

    def stack(*xs):
        if any(isinstance(x, jax.core.Tracer) or getattr(x, "weak_type", False) for x in xs):
            return jnp.stack(xs)
        return jnp.asarray(np.stack([np.asarray(x) for x in xs]))

    stacked = jax.tree_util.tree_map(stack, *arrays)
    return eqx.combine(stacked, static)


def run_scenarios(
    scenarios: list[tuple[str, str]] | tuple[tuple[str, str], ...] = (
        ("a", "literal"),
        ("b", "literal"),
        ("c", "literal"),
    ),
    *,
    loop: ClosedLoop | None = None,
    config: SimulationConfig | None = None,
    noise_std=None,
    seed: int = 0,
):
    """Simulate several paper scenarios, given as `(name, reading)` pairs, as one vmapped batch.

    Returns `(result, dataset)`: the batched `SimulationResult` and its labelled
    `xarray.Dataset` (cases named `"b-literal"` etc., configuration in the attributes).
    """
    loop = paper_loop() if loop is None else loop
    config = paper_config() if config is None else config
    for name, reading in scenarios:
        check_choice("scenario", name, SCENARIOS)
        check_choice("reading", reading, READINGS)
    cases = stack_cases(
        [paper_case(n, reading=r, noise_std=noise_std, seed=seed) for n, r in scenarios]
    )
    result = simulate_batch(loop, cases, config)
    names = [f"{n}-{r}" for n, r in scenarios]
    ds = trajectory_dataset(
        result,
        case_names=names,
        attrs={"loop": loop, "config": config, "cases": cases, "defaults": PAPER_DEFAULTS},
    )
    return result, ds
