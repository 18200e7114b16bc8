r"""Metrics accumulated inside the closed-loop scan: one interface for Monte Carlo and tuning.

A metric is a small `eqx.Module` with a state pytree of its own, in optax's style of
`init` / `update` pairs:

- `init()`: the state before the first step;
- `update(state, summary, t, alive)`: the state after folding in one sampling step: its
  `StepSummary` (tracking error, rotor forces, inputs, cheap estimation error, tilt) at
  $t_k = k\,dt$, where `alive` says whether the step counts (the runner's choice: the Monte
  Carlo engine counts a step while the case was running before it, the tuning objective
  while it is still running after it, so that the failing step's values never enter a
  gradient);
- `update_logged(state, signals, t, alive)`: the state after folding in a logged step's
  full `Signals`, with the ground truth $y^{(k)}$ and $\xi_d$ (the Monte Carlo engine logs
  one step per block; default: the state unchanged);
- `finalize(state, status, fail_time, config)`: the per-case values, a dict of arrays, from
  the final state, the loop's final status and failure time and the `SimulationConfig`.

`dims` and `units` (class variables) name each value's dimensions beyond the case axis and
its units, for datasets. `MetricChain` runs several metrics as one (like `optax.chain`),
its state the tuple of theirs. The Monte Carlo engine's per-case metrics
(`monte_carlo_metrics`, `docs/model.md` has their definitions) and the tuning objective's
(`run_metrics`) are chains of the classes below: each quantity has one implementation.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PyTree

__all__ = [
    "AbstractMetric",
    "ControlEffort",
    "GroundTruthErrors",
    "MetricChain",
    "PeakPositionError",
    "PeakTilt",
    "RotorForceRange",
    "RotorForceVariation",
    "Settling",
    "StateEstimationError",
    "TrackingError",
    "monte_carlo_metrics",
]


def _zeros(*shape) -> Array:
    return jnp.zeros(shape, jnp.float64)


class AbstractMetric(eqx.Module):
    """The interface of an on-the-fly metric (module docstring): a subclass implements
    `init`, `update` and `finalize`, and `update_logged` if it reads the logged steps."""

    dims: ClassVar[dict[str, tuple[str, ...]]] = {}
    units: ClassVar[dict[str, str]] = {}

    @abc.abstractmethod
    def init(self) -> PyTree:
        """The state before the first step."""

    @abc.abstractmethod
    def update(self, state: PyTree, summary, t: Float[Array, ""],
               alive: Bool[Array, ""]) -> PyTree:  # fmt: skip
        """The state after one step's `StepSummary` at time `t`."""

    def update_logged(self, state: PyTree, signals, t: Float[Array, ""],
                      alive: Bool[Array, ""]) -> PyTree:  # fmt: skip
        """The state after a logged step's `Signals` (default: unchanged)."""
        del signals, t, alive
        return state

    @abc.abstractmethod
    def finalize(self, state: PyTree, status, fail_time, config) -> dict[str, Array]:
        """The per-case values."""


class MetricChain(AbstractMetric):
    """Several metrics run as one: the state is the tuple of their states, the values the
    union of theirs (names must not repeat), in their order."""

    metrics: tuple[AbstractMetric, ...]

    def __check_init__(self):
        for m in self.metrics:
            if not isinstance(m, AbstractMetric):
                raise ValueError(f"MetricChain.metrics: {type(m).__name__} is not an "
                                 "AbstractMetric")  # fmt: skip
        names = [n for m in self.metrics for n in m.dims]
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise ValueError(f"MetricChain.metrics: the values {repeated} come from two metrics")

    @property
    def value_dims(self) -> dict[str, tuple[str, ...]]:
        """The dims of every value of the chain, in order."""
        return {n: d for m in self.metrics for n, d in m.dims.items()}

    @property
    def value_units(self) -> dict[str, str]:
        """The units of every value of the chain, in order."""
        return {n: u for m in self.metrics for n, u in m.units.items()}

    def init(self):
        return tuple(m.init() for m in self.metrics)

    def update(self, state, summary, t, alive):
        return tuple(m.update(s, summary, t, alive) for m, s in zip(self.metrics, state,
                                                                     strict=True))  # fmt: skip

    def update_logged(self, state, signals, t, alive):
        return tuple(m.update_logged(s, signals, t, alive)
                     for m, s in zip(self.metrics, state, strict=True))  # fmt: skip

    def finalize(self, state, status, fail_time, config):
        out = {}
        for m, s in zip(self.metrics, state, strict=True):
            out.update(m.finalize(s, status, fail_time, config))
        return out


# --------------------------------------------------------------------------------------
# The metrics
# --------------------------------------------------------------------------------------
class TrackingError(AbstractMetric):
    r"""Tracking error after the settling window $W = \{k : t_k \ge T_s\}$, $T_s$ =
    `settle_time`: `tracking_rms[o]` $= \sqrt{\sum_{k\in W} e_{k,o}^2 / |W|}$ and
    `tracking_peak[o]` $= \max_{k\in W} |e_{k,o}|$ per output $o \in (x_0, y_0, z_0,
    \psi)$, `tracking_rms_position` over $\|e_{xyz}\|$ (NaN over an empty window). State:
    the count of counted window steps, the sums of $e_o^2$ and the peaks."""

    settle_time: float = eqx.field(static=True)
    dims: ClassVar = {"tracking_rms": ("output",), "tracking_peak": ("output",),
                      "tracking_rms_position": ()}  # fmt: skip
    units: ClassVar = {"tracking_rms": "m, rad", "tracking_peak": "m, rad",
                       "tracking_rms_position": "m"}  # fmt: skip

    def init(self):
        return dict(n_window=_zeros(), sum_e2=_zeros(4), peak_e=_zeros(4))

    def update(self, state, summary, t, alive):
        e = summary.tracking_error
        win = alive & (t >= self.settle_time)
        w = jnp.where(win, 1.0, 0.0)
        return dict(
            n_window=state["n_window"] + w,
            sum_e2=state["sum_e2"] + w * e**2,
            peak_e=jnp.where(win, jnp.maximum(state["peak_e"], jnp.abs(e)), state["peak_e"]),
        )

    def finalize(self, state, status, fail_time, config):
        nw = jnp.where(state["n_window"] > 0, state["n_window"], jnp.nan)
        return {
            "tracking_rms": jnp.sqrt(state["sum_e2"] / nw),
            "tracking_peak": jnp.where(state["n_window"] > 0, state["peak_e"], jnp.nan),
            "tracking_rms_position": jnp.sqrt(jnp.sum(state["sum_e2"][:3]) / nw),
        }


class Settling(AbstractMetric):
    r"""`settling_time` $= t_{k^*} + dt$, $k^*$ the last counted step with $\max_{xyz}|e_k| >$
    `band` (0 if none; inf if still outside at the last step, or for a failed case)."""

    band: float = eqx.field(static=True)
    dims: ClassVar = {"settling_time": ()}
    units: ClassVar = {"settling_time": "s"}

    def init(self):
        return jnp.asarray(-jnp.inf)

    def update(self, state, summary, t, alive):
        exceed = alive & (jnp.max(jnp.abs(summary.tracking_error[:3])) > self.band)
        return jnp.where(exceed, t, state)

    def finalize(self, state, status, fail_time, config):
        dt, duration = config.dt, config.duration
        settle = jnp.where(jnp.isfinite(state), state + dt, 0.0)
        settle = jnp.where(settle > duration - 0.5 * dt, jnp.inf, settle)  # never settled
        return {"settling_time": jnp.where(status != 0, jnp.inf, settle)}


class GroundTruthErrors(AbstractMetric):
    r"""On the logged steps in the window: `estimation_rms[o, j]` $= \mathrm{RMS}(\hat
    y^{(j)}_o - y^{(j)}_o)$, $j = 0..3$ (yaw: $j \le 1$, NaN above), and
    `disturbance_rms[o]` $= \mathrm{RMS}(\hat\xi_o - \xi_{d,o})$, against the ground truth
    of the logged `Signals`."""

    settle_time: float = eqx.field(static=True)
    dims: ClassVar = {"estimation_rms": ("output", "order"), "disturbance_rms": ("output",)}
    units: ClassVar = {"estimation_rms": "m/s^k, rad/s^k", "disturbance_rms": "m/s^4, rad/s^2"}

    def init(self):
        return dict(n_full=_zeros(), sum_est2=_zeros(4, 4), sum_dist2=_zeros(4))

    def update(self, state, summary, t, alive):
        return state

    def update_logged(self, state, signals, t, alive):
        w = jnp.where(alive & (t >= self.settle_time), 1.0, 0.0)
        est = signals.estimates[:, :4]  # (output, order)
        true = signals.true_derivatives[:4].T  # (output, order)
        d_est = (est - true) ** 2
        d_est = d_est.at[3, 2:].set(0.0)
        d_dist = (signals.disturbance_estimate - signals.lumped_disturbance) ** 2
        return dict(n_full=state["n_full"] + w, sum_est2=state["sum_est2"] + w * d_est,
                    sum_dist2=state["sum_dist2"] + w * d_dist)  # fmt: skip

    def finalize(self, state, status, fail_time, config):
        nf = jnp.where(state["n_full"] > 0, state["n_full"], jnp.nan)
        est = jnp.sqrt(state["sum_est2"] / nf)
        return {"estimation_rms": est.at[3, 2:].set(jnp.nan),
                "disturbance_rms": jnp.sqrt(state["sum_dist2"] / nf)}  # fmt: skip


class PeakTilt(AbstractMetric):
    r"""`peak_tilt` $= \max_k \max(|\theta_k|, |\phi_k|)$ over the counted steps."""

    dims: ClassVar = {"peak_tilt": ()}
    units: ClassVar = {"peak_tilt": "rad"}

    def init(self):
        return _zeros()

    def update(self, state, summary, t, alive):
        return jnp.where(alive, jnp.maximum(state, summary.tilt), state)

    def finalize(self, state, status, fail_time, config):
        return {"peak_tilt": state}


class RotorForceRange(AbstractMetric):
    """`rotor_force_max[i]`, `rotor_force_min[i]`: the extremes of each rotor's force."""

    dims: ClassVar = {"rotor_force_max": ("rotor",), "rotor_force_min": ("rotor",)}
    units: ClassVar = {"rotor_force_max": "N", "rotor_force_min": "N"}

    def init(self):
        return dict(max=jnp.full(4, -jnp.inf), min=jnp.full(4, jnp.inf))

    def update(self, state, summary, t, alive):
        f = summary.rotor_forces
        return dict(max=jnp.where(alive, jnp.maximum(state["max"], f), state["max"]),
                    min=jnp.where(alive, jnp.minimum(state["min"], f), state["min"]))  # fmt: skip

    def finalize(self, state, status, fail_time, config):
        return {"rotor_force_max": state["max"], "rotor_force_min": state["min"]}


class RotorForceVariation(AbstractMetric):
    r"""`rotor_force_tv[i]` $= \sum_{k \ge 1} |F_{i,k} - F_{i,k-1}|$ over the counted steps,
    every sampling step (never decimated samples): the chattering the tuning constrains.
    `smoothing` $\varepsilon > 0$ replaces $|\cdot|$ by $\sqrt{x^2 + \varepsilon^2} -
    \varepsilon$ (the former absolute surrogate of the tuning objective); 0, the default, is
    the exact $|\cdot|$, whose derivative is the bounded sign."""

    smoothing: float = eqx.field(default=0.0, static=True)
    dims: ClassVar = {"rotor_force_tv": ("rotor",)}
    units: ClassVar = {"rotor_force_tv": "N"}

    def init(self):
        return dict(prev=_zeros(4), has_prev=jnp.asarray(False), tv=_zeros(4))

    def update(self, state, summary, t, alive):
        f = summary.rotor_forces
        d = f - state["prev"]
        eps = self.smoothing
        jump = jnp.sqrt(d * d + eps * eps) - eps if eps > 0.0 else jnp.abs(d)
        return dict(prev=jnp.where(alive, f, state["prev"]),
                    has_prev=state["has_prev"] | alive,
                    tv=state["tv"] + jnp.where(alive & state["has_prev"], jump, 0.0))  # fmt: skip

    def finalize(self, state, status, fail_time, config):
        return {"rotor_force_tv": state["tv"]}


class PeakPositionError(AbstractMetric):
    r"""`tracking_peak_norm` $= \max_{k \in W} \|e_{k,xyz}\|$ after the settling window."""

    settle_time: float = eqx.field(static=True)
    dims: ClassVar = {"tracking_peak_norm": ()}
    units: ClassVar = {"tracking_peak_norm": "m"}

    def init(self):
        return _zeros()

    def update(self, state, summary, t, alive):
        win = alive & (t >= self.settle_time)
        norm = jnp.sqrt(jnp.sum(summary.tracking_error[:3] ** 2))
        return jnp.maximum(state, jnp.where(win, norm, 0.0))

    def finalize(self, state, status, fail_time, config):
        return {"tracking_peak_norm": state}


class _AbstractHorizonMean(AbstractMetric):
    r"""$\frac1n \sum_k \|s_k\|^2$ over the counted steps of the $n$ of the horizon, $s_k$ a
    signal of the step's `StepSummary` (`_signal`); its one value is named by `dims`."""

    @abc.abstractmethod
    def _signal(self, summary) -> Array: ...

    def init(self):
        return _zeros()

    def update(self, state, summary, t, alive):
        return state + jnp.where(alive, jnp.sum(self._signal(summary) ** 2), 0.0)

    def finalize(self, state, status, fail_time, config):
        (name,) = self.dims
        return {name: state / config.n_steps}


class StateEstimationError(_AbstractHorizonMean):
    r"""`estimation_mse` $= \frac1n \sum_k \|\hat p_k - p_k\|^2 + \|\hat{\dot p}_k - \dot
    p_k\|^2$ over the counted steps of the $n$ of the horizon: the derivative source's
    position and velocity against the true state at every step (no ground-truth
    derivatives needed)."""

    dims: ClassVar = {"estimation_mse": ()}
    units: ClassVar = {"estimation_mse": "m^2 + (m/s)^2"}

    def _signal(self, summary):
        return summary.estimation_error


class ControlEffort(_AbstractHorizonMean):
    r"""`mean_effort` $= \frac1n \sum_k \|\bar u_k\|^2$ over the counted steps of the $n$ of
    the horizon."""

    dims: ClassVar = {"mean_effort": ()}
    units: ClassVar = {"mean_effort": "(input units)^2"}

    def _signal(self, summary):
        return summary.inputs


def monte_carlo_metrics(settle_time: float, band: float) -> MetricChain:
    """The Monte Carlo engine's per-case metrics (the dataset's metric variables, after
    `status` and `fail_time`): tracking error, settling time, the ground-truth estimation and
    disturbance-estimate errors, peak tilt, rotor-force range and total variation."""
    return MetricChain((TrackingError(settle_time), Settling(band), GroundTruthErrors(settle_time),
                        PeakTilt(), RotorForceRange(), RotorForceVariation()))  # fmt: skip
