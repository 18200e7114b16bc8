r"""The sampled-data closed loop: plant, controller and observer stepped with `lax.scan`.

At each sampling instant $t_k = k\,dt$:

1. the outputs are measured, $y_k = h(x(t_k)) + n_k$ (Gaussian noise, seeded per case);
2. the controller's output derivatives come from the observer ($\hat y^{(i)}$) or from the
   true state ($L_f^i h(x)$, the paper's idealised setting);
3. the outer loop (14) gives $v_k$, the inner loop (12) gives $\bar u_k = \Delta(\hat x)^{-1}
   (v_k - b(\hat x))$ with $\hat x$ the reconstructed state (24)-(27) or the true one;
4. the observer is updated with $y_k$ and the known input $v_k$;
5. the plant is advanced over $[t_k, t_k + dt]$ with $\bar u_k$ held (zero-order hold) by a
   diffrax solver, the disturbance $A(t, x, w)$ evaluated inside its stages.

Signals are logged every `log_every` steps. A case whose inner loop becomes singular, whose
state leaves its bounds or becomes non-finite is flagged with a status code and frozen from
that step on, so it can never corrupt the other cases of a `vmap`-ed batch.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int, PyTree

from ._compile import backend_compiler_options
from ._controller import AbstractController, FeedbackLinearization, top_derivative
from ._disturbances import AbstractDisturbance, NoDisturbance
from ._model import QuadrotorParams
from ._observer import HOSMObserver
from ._plant import AbstractPlant, PlantArgs, Quadrotor, plant_step
from ._references import AbstractReference, SmoothReference
from ._solvers import SOLVERS
from ._sources import AbstractDerivativeSource
from ._status import Status
from ._turbulence import DiscreteDryden, DrydenTurbulence
from ._validation import check_range, require_x64


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------
class ClosedLoop(eqx.Module):
    r"""The controller-observer design and the loop's options (what a study holds fixed or
    tunes).

    **Fields**

    - `nominal`: the controller's model parameters (the Lie terms and reconstruction use
      them; the true plant is the case's, `Case.plant`).
    - `controller`: the controller (`AbstractController`): the paper's feedback
      linearization (`FeedbackLinearization`, the default: the outer loop's gains $\lambda$,
      the state its inner loop linearizes on, `ReconstructedState()` by (24)-(27) or
      `TrueState()`, whether it subtracts the disturbance estimate, its singularity
      thresholds), or a design of one's own.
    - `observer`: the derivative source (`AbstractDerivativeSource`): the paper's
      observer (`HOSMObserver`, the default), `TrueDerivatives()` ($L_f^k h$ at the true
      state, idealised), `FiniteDifferences()` (backward differences of the last four
      measurements: the plain baseline against which the observer's chattering is judged),
      or a design of one's own.
    - `divergence_bound` [m] $> 0$: tracking error beyond it fails the case (default 100).
    """

    nominal: QuadrotorParams = eqx.field(default_factory=QuadrotorParams)
    controller: AbstractController = eqx.field(default_factory=FeedbackLinearization)
    observer: AbstractDerivativeSource = eqx.field(default_factory=HOSMObserver)
    reference: AbstractReference = eqx.field(default_factory=SmoothReference)
    divergence_bound: Float[Array, ""] = eqx.field(default=100.0, converter=jnp.asarray)

    def __check_init__(self):
        if not isinstance(self.observer, AbstractDerivativeSource):
            raise TypeError(
                "ClosedLoop.observer must be an AbstractDerivativeSource (HOSMObserver, "
                f"TrueDerivatives, FiniteDifferences or one's own); got {type(self.observer)}"
            )
        if not isinstance(self.controller, AbstractController):
            raise TypeError(
                "ClosedLoop.controller must be an AbstractController (FeedbackLinearization "
                f"or one's own); got {type(self.controller)}"
            )
        check_range("ClosedLoop.divergence_bound", self.divergence_bound, low=0.0)


class Case(eqx.Module):
    r"""One simulated case: what varies between the cases of a batch.

    - `plant`: the true plant (`AbstractPlant`; default `Quadrotor()`, the paper's
      parameters): its dynamics, outputs and failure checks.
    - `x0`: initial state (the quadrotor's extended state, (14,)); default the plant's
      `default_state()`.
    - `disturbance`: aerodynamic disturbance $A(t, x, w)$.
    - `observer_offset`: initial estimation error of the position observers (3, 4), rows
      $x, y, z$, columns position..jerk; `yaw_offset` (2,) likewise for $(\psi, \psi')$.
    - `noise_std`: standard deviation of the measurement noise on $(x_0, y_0, z_0, \psi)$
      [m, m, m, rad], $\ge 0$; `None` (the default) for noise-free measurements with no
      random stream drawn at all (a draw per step is a large part of a step's cost).
      Cases stacked into one batch must agree on `None` or not.
    - `turbulence`: optional Dryden turbulence (`DrydenTurbulence`); its gust velocity
      $(u_g, v_g, w_g)$ is taken along the inertial $(x, y, z)$ axes, held over each control
      period and passed to the disturbance as `wind` (so it acts through `AerodynamicDrag`).
    - `key`: PRNG key (`jax.random.PRNGKey`) for the noise and the turbulence.
    """

    plant: AbstractPlant = eqx.field(default_factory=Quadrotor)
    x0: Float[Array, " n"] = eqx.field(default=None)
    disturbance: AbstractDisturbance = eqx.field(default_factory=NoDisturbance)
    observer_offset: Float[Array, "3 4"] = eqx.field(
        default=0.0, converter=lambda v: jnp.broadcast_to(jnp.asarray(v, jnp.float64), (3, 4))
    )
    yaw_offset: Float[Array, "2"] = eqx.field(
        default=0.0, converter=lambda v: jnp.broadcast_to(jnp.asarray(v, jnp.float64), (2,))
    )
    noise_std: Float[Array, "4"] | None = eqx.field(
        default=None,
        converter=lambda v: (
            None if v is None else jnp.broadcast_to(jnp.asarray(v, jnp.float64), (4,))
        ),
    )
    key: Array = eqx.field(default=None)
    turbulence: DrydenTurbulence | None = None

    def __post_init__(self):
        if not isinstance(self.plant, AbstractPlant):
            raise TypeError(
                f"Case.plant must be an AbstractPlant (Quadrotor or one's own); got "
                f"{type(self.plant)}"
            )
        if self.x0 is None:
            object.__setattr__(self, "x0", self.plant.default_state())
        else:
            object.__setattr__(self, "x0", jnp.asarray(self.x0, jnp.float64))
        if self.key is None:
            object.__setattr__(self, "key", jax.random.PRNGKey(0))

    def __check_init__(self):
        n = len(self.plant.state_names)
        if self.x0.shape[-1:] != (n,):
            raise ValueError(f"Case.x0 must have {n} entries; got shape {self.x0.shape}")
        if self.noise_std is not None:
            check_range("Case.noise_std", self.noise_std, low=0.0, low_inclusive=True)


class SimulationConfig(eqx.Module):
    r"""Sampling and logging (all static: changing them recompiles).

    - `dt` [s] $> 0$: control and observer sampling period (default 1e-3).
    - `duration` [s] $> 0$: a whole number of `dt * log_every` (default 60).
    - `log_every` $\ge 1$: log one sample every `log_every` steps (default 10).
    - `solver`: a diffrax solver for the plant over each period (default
      `RK4(scan_kind="bounded")`: its stage loop is differentiable in forward and reverse
      mode, and costs no more than the other kinds in the loop). `UnrolledRK4()` takes
      the same steps to rounding with its stages written out: faster forward (the Monte
      Carlo engine's default, a study's ``simulation.solver = "auto"``), and in reverse
      mode too with XLA's multi-output fusion on (`multi_output_fusion`), slower without
      it; `named_solver` gives either by its study name.
    - `substeps` $\ge 1$: plant steps per control period (default 1).
    """

    dt: float = eqx.field(default=1e-3, static=True)
    duration: float = eqx.field(default=60.0, static=True)
    log_every: int = eqx.field(default=10, static=True)
    solver: diffrax.AbstractSolver = eqx.field(default_factory=SOLVERS["rk4"], static=True)
    substeps: int = eqx.field(default=1, static=True)

    def __check_init__(self):
        check_range("SimulationConfig.dt", self.dt, low=0.0)
        check_range("SimulationConfig.duration", self.duration, low=0.0)
        check_range("SimulationConfig.log_every", self.log_every, low=1, low_inclusive=True)
        check_range("SimulationConfig.substeps", self.substeps, low=1, low_inclusive=True)
        block = self.dt * self.log_every
        n = self.duration / block
        if abs(n - round(n)) > 1e-6 * max(1.0, n):
            raise ValueError(
                "SimulationConfig.duration must be a whole number of dt * log_every = "
                f"{block:g} s; got duration={self.duration:g}"
            )

    @property
    def n_logs(self) -> int:
        """Number of logged samples."""
        return int(round(self.duration / (self.dt * self.log_every)))

    @property
    def n_steps(self) -> int:
        """Number of control periods."""
        return self.n_logs * self.log_every


# --------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------
class Signals(eqx.Module):
    r"""Signals at one sampling instant (logged with a leading time axis).

    - `t` [s]; `state` true $x$ (14); `reference` $y_d^{(k)}$ (5, 4);
    - `true_derivatives` $y^{(k)}$ of the true plant (5, 4); `estimates` $\hat y^{(k)}$ used by
      the controller (4, 5) (rows $x, y, z, \psi$);
    - `tracking_error` $e = y - y_d$ (4); `virtual_input` $v$ (4); `inputs` $\bar u$ (4);
      `controls` $(u_1 = \zeta, u_2, u_3, u_4)$; `rotor_forces` $F_{1..4}$ [N];
    - `injections` raw $(z_4^{x,y,z}, z_6)$; `disturbance_estimate` $\hat\xi$ (4);
      `lumped_disturbance` $\xi_d = y^{(r)} - v$ (4);
    - `inner_state` the state the inner loop used (14); `status` of the case;
    - `rotor_forces_min`, `rotor_forces_max`, `disturbance_estimate_min`,
      `disturbance_estimate_max`: the extremes of those two signals over every step of the
      logging block that starts at this sample ($t_k, \dots, t_{k + \text{log\_every} - 1}$).
      Both chatter at the sampling rate (about 250 Hz in the paper's loop), so a trace of the
      logged samples alone is a stroboscopic view of the chattering: its spread grows and
      shrinks with the phase of the chattering at the logging instants, while the chattering
      itself does not change. The block extremes bound every sample. (`control_step` with
      `log=True` sees one step only: there they are that step's own values.)
    """

    t: Float[Array, ""]
    state: Float[Array, "14"]
    reference: Float[Array, "5 4"]
    true_derivatives: Float[Array, "5 4"]
    estimates: Float[Array, "4 5"]
    tracking_error: Float[Array, "4"]
    virtual_input: Float[Array, "4"]
    inputs: Float[Array, "4"]
    controls: Float[Array, "4"]
    rotor_forces: Float[Array, "4"]
    injections: Float[Array, "4"]
    disturbance_estimate: Float[Array, "4"]
    lumped_disturbance: Float[Array, "4"]
    inner_state: Float[Array, "14"]
    status: Int[Array, ""]
    rotor_forces_min: Float[Array, "4"]
    rotor_forces_max: Float[Array, "4"]
    disturbance_estimate_min: Float[Array, "4"]
    disturbance_estimate_max: Float[Array, "4"]


class StepSummary(eqx.Module):
    r"""The cheap signals of every step (no ground-truth derivatives): what on-the-fly
    metrics and tuning objectives accumulate.

    - `tracking_error` $y - y_d$ (4); `rotor_forces` $F_{1..4}$ [N]; `inputs` $\bar u$ (4);
    - `estimation_error`: observer minus true position and velocity, (3, 2);
    - `tilt`: $\max(|\theta|, |\phi|)$ of the true state [rad]; `status` after the step.
    """

    tracking_error: Float[Array, "4"]
    rotor_forces: Float[Array, "4"]
    inputs: Float[Array, "4"]
    estimation_error: Float[Array, "3 2"]
    tilt: Float[Array, ""]
    status: Int[Array, ""]


class LoopState(eqx.Module):
    r"""The scan carry: true plant state, the derivative source's state (its own pytree),
    the turbulence state, status and failure time, and the measurement noise $n_k$ of the
    step the carry enters (None for a noise-free case).

    The loop is stepped at $k = 0, 1, 2, \dots$ from `initial_state`: $n_k$ is drawn by the
    step before it (by `initial_state` for $k = 0$) from the case's noise stream at index $k$,
    so it is the same number as a draw inside step $k$. Drawn there, XLA's CPU backend would
    fuse the draw (the stream's hash and the inverse error function) into every consumer of
    the measurement and evaluate it once per consumer; carried, it is computed once."""

    x: Float[Array, "14"]
    observer: PyTree
    wind_state: Float[Array, "5"]
    status: Int[Array, ""]
    fail_time: Float[Array, ""]
    noise: Float[Array, "4"] | None = None


class SimulationResult(eqx.Module):
    """A simulated case (or batch): the logged `trajectory` (a `Signals` with a time axis),
    the `final` loop state, the final `status` code and the `fail_time` (inf if none)."""

    trajectory: Signals
    final: LoopState
    status: Int[Array, ""]
    fail_time: Float[Array, ""]


# --------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------
def _stream_key(case: Case, stream: int, k):
    """Independent random streams per case: 0 measurement noise, 1 turbulence steps (and
    `fold_in(key, 2)` draws the initial turbulence state)."""
    return jax.random.fold_in(jax.random.fold_in(case.key, stream), k)


def _noise(case: Case, k):
    """The standard normal draw $n_k$ of the measurement noise (`LoopState.noise`)."""
    if case.noise_std is None:
        return None
    return jax.random.normal(_stream_key(case, 0, k), (4,))


def _measure(case: Case, x, noise):
    r"""$y_k = h(x(t_k)) + \sigma n_k$ from the carried draw $n_k$."""
    y = case.plant.output(x)
    if case.noise_std is None:
        return y
    return y + case.noise_std * noise


def control_step(
    loop: ClosedLoop,
    case: Case,
    config: SimulationConfig,
    carry: LoopState,
    k,
    log: bool,
    wind_process: DiscreteDryden | None = None,
):
    r"""One sampling period of the closed loop; returns the new carry and, when `log`, the
    full `Signals` at $t_k$, else the cheap `StepSummary`. `wind_process` is
    `case.turbulence` discretized at `config.dt` (see `wind_process`). Steps are taken at
    $k = 0, 1, 2, \dots$ from `initial_state`, each on the carry of the one before: the carry
    holds step $k$'s measurement noise (`LoopState`)."""
    next_carry, summary, record = _step(loop, case, config, carry, k, wind_process)
    if not log:
        return next_carry, summary
    return next_carry, _signals(loop, case, config, k, record)


class _StepRecord(eqx.Module):
    """What `Signals` needs of one step beyond its inputs: kept by the logging blocks of
    `simulate` and the Monte Carlo metrics, so that a logged step is the same compiled step
    as the others and the ground truth is computed once per block."""

    x: Float[Array, "14"]
    wind: Float[Array, "3"]
    estimates: Float[Array, "4 5"]
    virtual_input: Float[Array, "4"]
    inputs: Float[Array, "4"]
    injections: Float[Array, "4"]
    disturbance_estimate: Float[Array, "4"]
    status: Int[Array, ""]


def _step(loop, case, config, carry, k, wind_process):
    """`control_step`'s step: the new carry, its `StepSummary` and its `_StepRecord`."""
    dt = config.dt
    t = jnp.asarray(k, jnp.float64) * dt
    x, obs = carry.x, carry.observer
    yd = loop.reference.derivatives(t, 4)  # (5, 4)
    y_meas = _measure(case, x, carry.noise)
    source = loop.observer
    y_est = source.estimates(obs, y_meas, dt, x, loop.nominal)
    xi_hat = source.disturbance_estimate(obs)
    action = loop.controller(y_est, yd, xi_hat, x, loop.nominal)
    v, ubar, ok = action.virtual_input, action.inputs, action.ok

    obs_new, raw = source.step(obs, y_meas, v, dt)
    if wind_process is None:
        wind, wind_state = jnp.zeros(3, x.dtype), carry.wind_state
    else:
        wind = wind_process.output(carry.wind_state)
        wind_state = wind_process.step(carry.wind_state, _stream_key(case, 1, k))
    plant = case.plant
    args = PlantArgs(disturbance=case.disturbance, wind=wind)
    x_new = plant_step(config.solver, plant, x, ubar, t, dt, args, config.substeps)

    e_now = plant.output(x) - yd[0]
    plant_status = plant.failure(x_new)
    diverged = jnp.max(jnp.abs(e_now[:3])) > loop.divergence_bound
    new_status = jnp.select(
        [(plant_status == Status.NAN) | ~jnp.all(jnp.isfinite(ubar)), ~ok,
         plant_status != Status.OK, diverged],
        [Status.NAN, Status.SINGULAR, plant_status, Status.DIVERGED],
        Status.OK,
    ).astype(jnp.int32)  # fmt: skip
    running = carry.status == Status.OK
    advance = running & (new_status == Status.OK)
    next_carry = LoopState(
        x=jnp.where(advance, x_new, x),
        observer=jax.tree_util.tree_map(lambda a, b_: jnp.where(advance, a, b_), obs_new, obs),
        wind_state=jnp.where(advance, wind_state, carry.wind_state),
        status=jnp.where(running, new_status, carry.status),
        fail_time=jnp.where(running & (new_status != Status.OK), t, carry.fail_time),
        noise=_noise(case, k + 1),
    )
    _, forces = plant.actuators(x, ubar)
    est_err = y_est[:3, 0:2] - plant.position_velocity(x)
    summary = StepSummary(
        tracking_error=e_now,
        rotor_forces=forces,
        inputs=ubar,
        estimation_error=est_err,
        tilt=plant.tilt(x),
        status=next_carry.status,
    )
    record = _StepRecord(
        x=x,
        wind=wind,
        estimates=y_est,
        virtual_input=v,
        inputs=ubar,
        injections=raw,
        disturbance_estimate=xi_hat,
        status=next_carry.status,
    )
    return next_carry, summary, record


def _fast_signals(case: Case, rec: _StepRecord):
    """The signals of a step whose block extremes `Signals` carries: rotor forces and
    disturbance estimate."""
    return case.plant.actuators(rec.x, rec.inputs)[1], rec.disturbance_estimate


def _signals(
    loop: ClosedLoop, case: Case, config: SimulationConfig, k, rec: _StepRecord, extremes=None
):
    """The `Signals` at $t_k$ of the step recorded in `rec`; `extremes` = `(low, high)` of
    `_fast_signals` over the logging block (None: those of the step itself)."""
    t = jnp.asarray(k, jnp.float64) * config.dt
    x, ubar = rec.x, rec.inputs
    yd = loop.reference.derivatives(t, 4)
    args = PlantArgs(disturbance=case.disturbance, wind=rec.wind)
    true_der = case.plant.output_derivatives(t, x, ubar, args, 4)
    controls, forces = case.plant.actuators(x, ubar)
    if extremes is None:
        own = _fast_signals(case, rec)
        extremes = (own, own)
    (forces_lo, dist_lo), (forces_hi, dist_hi) = extremes
    return Signals(
        t=t,
        state=x,
        reference=yd,
        true_derivatives=true_der,
        estimates=rec.estimates,
        tracking_error=case.plant.output(x) - yd[0],
        virtual_input=rec.virtual_input,
        inputs=ubar,
        controls=controls,
        rotor_forces=forces,
        injections=rec.injections,
        disturbance_estimate=rec.disturbance_estimate,
        lumped_disturbance=top_derivative(true_der) - rec.virtual_input,
        # rebuilt from the record (the same function of the same inputs): keeping the (14,)
        # array in the record would make every step materialize it
        inner_state=loop.controller.inner_state(rec.estimates, x, loop.nominal),
        status=rec.status,
        rotor_forces_min=forces_lo,
        rotor_forces_max=forces_hi,
        disturbance_estimate_min=dist_lo,
        disturbance_estimate_max=dist_hi,
    )


def _first_elements(tree: PyTree, keep: Callable[[Any], bool]) -> list[Array]:
    """The first element of each non-empty array leaf of `tree` whose dtype `keep` accepts:
    a scalar that is batched (or has a tangent) exactly when its leaf is."""
    return [
        jnp.ravel(a)[0]
        for a in jax.tree_util.tree_leaves(tree)
        if eqx.is_array(a) and a.size and keep(a.dtype)
    ]


def _batched_like(tree: PyTree, ref: PyTree) -> PyTree:
    """`tree` with the same values, and under `jax.vmap` batched wherever any numeric leaf of
    `ref` is: each leaf is selected from itself by a predicate on `ref`'s leaves, which XLA
    folds away.

    For the initial carry of a `lax.scan` whose body is batched: a carry leaf that starts as
    a constant (a status, an accumulator's zero) but leaves the body batched makes JAX batch
    the body again, and the loop's nested scans multiply that. A carry that is batched from
    the start has each body batched once."""
    firsts = _first_elements(ref, lambda d: not jax.dtypes.issubdtype(d, jax.dtypes.prng_key))
    p = functools.reduce(jnp.logical_or, [x.astype(bool) for x in firsts], jnp.asarray(False))

    def follow(a):
        a = jnp.asarray(a)
        return a if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key) else jnp.where(p, a, a)

    return jax.tree_util.tree_map(follow, tree)


@jax.custom_jvp
def _differentiated_like(tree: PyTree, ref: PyTree) -> PyTree:
    """`tree` unchanged, with a tangent (zero) wherever `ref` has one: under `jax.jvp` and
    reverse mode, an initial carry that does not depend on what is differentiated (the plant
    state from the case, the observer started from it, an accumulator's zero) but leaves a
    `lax.scan`'s body with a tangent makes JAX differentiate the body again, as with
    batching (`_batched_like`)."""
    del ref
    return tree


@_differentiated_like.defjvp
def _differentiated_like_jvp(primals, tangents):
    # the zero tangent is made a function of `ref`'s, so that JAX sees it as one
    floats = [
        t.astype(jnp.float64)
        for t in _first_elements(tangents[1], lambda d: jnp.issubdtype(d, jnp.inexact))
    ]
    zero = 0.0 * functools.reduce(jnp.add, floats, jnp.zeros((), jnp.float64))

    def follow(t):
        return t + zero.astype(t.dtype) if jnp.issubdtype(t.dtype, jnp.inexact) else t

    return primals[0], jax.tree_util.tree_map(follow, tangents[0])


def _logged_block(step, carry, k0, every: int, fast=None, hold=None):
    r"""Steps $k_0, \dots, k_0 + $ `every` $- 1$ of `step(carry, k) -> (carry, record)` in one
    `lax.scan`, keeping the record of step `hold` (default $k_0$; selected with `where`). The
    logging step is the same code as the others, so the loop compiles one step.

    Returns `(carry, record, extremes)`: with `fast` (a function of a record returning a
    pytree of arrays), `extremes = (low, high)` are their elementwise minimum and maximum
    over the block's steps; without it, None."""

    def inner(c, k):
        c_, held, ext = c
        c_, rec = step(c_, k)
        held = jax.tree_util.tree_map(lambda a, b: jnp.where(k == k_hold, a, b), rec, held)
        if fast is not None:
            v = fast(rec)
            ext = (
                jax.tree_util.tree_map(jnp.minimum, ext[0], v),
                jax.tree_util.tree_map(jnp.maximum, ext[1], v),
            )
        return (c_, held, ext), None

    k_hold = k0 if hold is None else hold
    shapes = jax.eval_shape(lambda c: step(c, k0)[1], carry)
    held0 = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    ext0 = None
    if fast is not None:
        fast_shapes = jax.eval_shape(fast, shapes)
        ext0 = (
            jax.tree_util.tree_map(lambda a: jnp.full(a.shape, jnp.inf, a.dtype), fast_shapes),
            jax.tree_util.tree_map(lambda a: jnp.full(a.shape, -jnp.inf, a.dtype), fast_shapes),
        )
    init = _batched_like((carry, held0, ext0), carry)
    (carry, held, ext), _ = jax.lax.scan(inner, init, k0 + jnp.arange(every))
    return carry, held, ext


def wind_process(case: Case, config: SimulationConfig) -> DiscreteDryden | None:
    """The case's turbulence discretized at the control period (None without turbulence)."""
    return None if case.turbulence is None else case.turbulence.discretize(config.dt)


def initial_state(
    loop: ClosedLoop, case: Case, process: DiscreteDryden | None = None
) -> LoopState:
    """The carry at $t = 0$: the case's plant state, the observer started from the
    noise-free initial measurement plus the case's estimate offsets, and the turbulence
    state drawn from its stationary distribution, and the measurement noise of step 0.
    Every simulation starts here: without JAX's float64 mode it raises RuntimeError
    (`require_x64`)."""
    require_x64()
    obs = loop.observer.init(case.plant.output(case.x0), case.observer_offset, case.yaw_offset)
    wind0 = (
        jnp.zeros(5, jnp.float64)
        if process is None
        else process.init(jax.random.fold_in(case.key, 2))
    )
    state = LoopState(
        x=case.x0,
        observer=obs,
        wind_state=wind0,
        status=jnp.asarray(Status.OK, jnp.int32),
        fail_time=jnp.asarray(jnp.inf, jnp.float64),
        noise=_noise(case, 0),
    )
    return _batched_like(state, (loop, case))


def simulate(loop: ClosedLoop, case: Case, config: SimulationConfig) -> SimulationResult:
    """Simulate one case (pure; `jax.jit`/`jax.vmap` it, or use `simulate_batch`). Pass
    ``compiler_options=backend_compiler_options()`` to your `jax.jit` for the program
    `simulate_batch` compiles (the same results, faster on the CPU; see
    `COMPILER_OPTIONS`)."""
    every = config.log_every
    process = wind_process(case, config)

    def step(c, k):
        c, _, record = _step(loop, case, config, c, k, process)
        return c, record

    def block(carry, i):
        k0 = i * every
        carry, record, extremes = _logged_block(
            step, carry, k0, every, fast=lambda rec: _fast_signals(case, rec)
        )
        return carry, _signals(loop, case, config, k0, record, extremes)

    carry0 = initial_state(loop, case, process)
    final, traj = jax.lax.scan(block, carry0, jnp.arange(config.n_logs))
    return SimulationResult(
        trajectory=traj, final=final, status=final.status, fail_time=final.fail_time
    )


def trajectory_nbytes(loop: ClosedLoop, case: Case, config: SimulationConfig) -> int:
    """The bytes of the trajectory `simulate` logs for `case`, from its shapes alone (traced,
    not run)."""
    shapes = eqx.filter_eval_shape(simulate, loop, case, config).trajectory
    return sum(math.prod(a.shape) * a.dtype.itemsize for a in jax.tree_util.tree_leaves(shapes))


def _vmapped_simulate(loop, cases, config, loop_axis):
    return jax.vmap(simulate, in_axes=(loop_axis, 0, None))(loop, cases, config)


def simulate_batch(
    loop: ClosedLoop,
    cases: Case,
    config: SimulationConfig,
    batch_loop: bool = False,
) -> SimulationResult:
    """Simulate a batch of cases (every array leaf of `cases` has a leading batch axis) in
    one jitted, vmapped call. With `batch_loop=True` the design `loop` is batched too."""
    # equinox caches the jitted function per (function, options): no retrace between calls
    run = eqx.filter_jit(_vmapped_simulate, compiler_options=backend_compiler_options())
    return run(loop, cases, config, 0 if batch_loop else None)
