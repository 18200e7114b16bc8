r"""Gain tuning through the simulated closed loop: gradients, CMA-ES and random search.

**Objective.** A case's objective over the horizon $[0, T]$, after a settling window $t_s$, is

$$J_i = w_e \frac{1}{T - t_s}\int_{t_s}^{T} \|e_{xyz}\|^2 dt
 + w_o \frac{1}{T}\int_0^T \|\hat x_{1,2} - x_{1,2}\|^2 dt
 + w_u \frac{1}{T}\int_0^T \|\bar u\|^2 dt + w_c\, \frac{\mathrm{TV}_i(F)}{T} + w_f\, \phi_i,$$

with $\mathrm{TV}(F) = \sum_k \|F_{k+1} - F_k\|_1$ the rotor forces' total variation over every
sampling step and $\phi$ the fraction of the horizon lost to a failure. A batch's objective is
the aggregate of its cases' (mean, CVaR at level $\beta$ or a smooth maximum) plus a soft
constraint on its mean chattering, $w_p \max(0, \overline{\mathrm{TV}/T}/\text{limit} - 1)^2$
(`batch_objective`).

**Why the loop is not differentiated as it is.** The sampled observer's fractional powers
$|x|^p$, $p < 1$, have unbounded slopes where their arguments chatter about zero, and the
pathwise derivative of the exact loop grows without bound. Gradients are therefore taken
through a surrogate (`Tuner.smoothing`): with the default relative smoothing
(`LevantDifferentiator`) only the fractional powers are smoothed, at widths $c L \tau^{k}$
scaled to their arguments' sampled steady state, while the last injection keeps its exact
sign, so the surrogate chatters like the exact loop: its values agree with the exact loop's to
a fraction of a percent and its chattering gradient with the exact one's central differences
(the README's tuning section has the measurement, and the former surrogate, which smoothed the
sign too and lost the chattering). Its tracking gradient is still biased: the sign's
derivative is zero, so it does not see how the sliding mode's equivalent injection moves with
the design.

**Gradient estimates** (`estimate_gradient`). The surrogate's first-order (FO) gradient, per
case (one reverse pass over a batched design); a zeroth-order (ZO) estimate on the exact loop,
each case's design perturbed on its own (antithetic Gaussian smoothing over the batch, one
batched exact simulation of $2N$ cases): with $u_i = (J_i(\theta + \sigma\delta_i) -
J_i(\theta - \sigma\delta_i))/(2\sigma)$, $\delta_i \sim N(0, I)$, the samples $u_i \delta_i$
are unbiased for the gradient of the $\sigma$-smoothed exact objective; and their blend, the
$\alpha$-order estimator of

    H.J.T. Suh, M. Simchowitz, K. Zhang, R. Tedrake, "Do differentiable simulators give
    better policy gradients?", ICML 2022,

$\hat g_\alpha = \alpha \hat g_1 + (1 - \alpha) \hat g_0$. There the FO gradients $x_i$ serve as
a control variate of the ZO samples, $y_i = x_i + (u_i - \delta_i^\top x_i)\,\delta_i$ (unbiased
like $u_i\delta_i$, spread only by the FO's error along $\delta_i$), and with $\hat g_1 = \bar
x$, $\hat g_0 = \bar y$, $D = \hat g_1 - \hat g_0$ the weight minimises the estimated mean
squared error of the blend (`blend`):

$$\alpha = \operatorname{clip}\Big(\frac{-\operatorname{tr}\operatorname{Cov}(\hat g_0, D)}
{\|b\|^2 + \operatorname{tr}\operatorname{Var}(D)}, 0, 1\Big),\qquad
\|b\|^2 = \max\big(0, \|D\|^2 - \operatorname{tr}\operatorname{Var}(D)\big)$$

(Suh et al. select $\alpha$ by a bias tolerance and a confidence interval on $\hat g_0$; this is
the same trade-off in mean-squared-error form). The chattering constraint's gradient is the
surrogate's (FO) one in every estimator but the pure ZO one.

**Steps and exact-loop acceptance** (`tune_gradient`). Near the chattering limit, a step
that lowers the other terms would raise the chattering into a penalty far steeper than they
are; the step direction is then the objective's gradient with its component along the
chattering gradient removed (gradient projection onto the constraint's tangent; optionally
tilted back from the limit, `restore`), plus the penalty's own gradient beyond the limit. An
optax transformation (default: the direction normalised) turns it into a step, and
`optax.scale_by_backtracking_linesearch` sets its length with the *exact* loop's training
objective as the line search's value (computed on the host by the one compiled program of
the exact loop that all of the run's evaluations use, `_linesearch_value`); a step is kept
only if that objective falls, so the exact training objective is monotone over accepted
steps by construction. The projection makes the step tangent to the limit as the surrogate
sees it; near the limit the tracking term's gradient lies mostly along the limit's normal,
so a small error of the surrogate there sends a tangent step across the limit, where the
penalty is far steeper than the tracking term. Each trial design of the line search whose
exact chattering is above a share `correction` of the limit is therefore first moved back to
that level along the chattering gradient (one Newton step on the constraint, the
second-order correction of SQP methods), and the step goes to the moved design. The pathwise
derivative of a case through a long chattering horizon can blow up (its sensitivities grow
exponentially where the sliding mode is lost); each case's gradient is clipped at a multiple
of the median norm (`clip_rows`), and where the batch's gradient has exploded all the same,
or two line searches along one gradient failed, the iteration takes the exact loop's ZO
estimate instead. Either is evidence that the pathwise derivative does not describe the
exact loop where the design is (a surrogate's bias is what is left of its gradient at a
constrained optimum), so the FO gradient is then skipped for a number of iterations that
doubles while it keeps failing. The best gains on a validation batch (exact loop) are
returned.

**Gradients, then CMA-ES** (`tune_hybrid`). The first such back-off is also where the
surrogate's gradient has stopped paying for itself; the hybrid ends its gradient phase there
and gives the rest of the budget to CMA-ES, started at the gradient's design with a small
step size: the population samples the exact loop at a scale where its objective is no
longer rough, and needs none of the generations that bring CMA-ES there from the paper's
gains.

**Memory.** Each step is rematerialised in the reverse pass (`jax.checkpoint`): one carry per
step is kept, and one step's intermediates at a time; `segment` also rematerialises segments
(one carry per segment, at the price of a second forward replay).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import json
import math
import os
import pickle
import shutil
import time
import tomllib
from collections.abc import Callable
from pathlib import Path

import cma
import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec
from jaxtyping import Array, Float

from ._accumulators import (
    ControlEffort,
    MetricChain,
    PeakPositionError,
    RotorForceVariation,
    StateEstimationError,
    TrackingError,
)
from ._compile import COMPILE_CACHE, backend_compiler_options
from ._differentiator import SMOOTHING_MODES
from ._gains import TUNABLE, TunableGains, save_gains, tune_mask
from ._host import multi_output_fusion
from ._montecarlo import (
    build_case,
    group_config,
    sample_inputs,
    study_differences,
    value_differences,
)
from ._observer import HOSMObserver
from ._plots import new_figure, save_figure
from ._simulation import (
    Case,
    ClosedLoop,
    SimulationConfig,
    _batched_like,
    _differentiated_like,
    control_step,
    initial_state,
    wind_process,
)
from ._status import Status
from ._study import parse_study
from ._validation import check_choice, check_output_dir, check_range

AGGREGATES = ("mean", "cvar", "smoothmax")
GRADIENT_MODES = ("reverse", "forward")
ESTIMATORS = ("first", "blend", "zeroth")
"""`estimate_gradient`: the surrogate's FO gradient, the $\\alpha$-blend, the exact loop's ZO."""
METHODS = ("gradient", "cma", "random", "hybrid")


class ObjectiveWeights(eqx.Module):
    """Weights of the objective's terms (see the module docstring); all $\\ge 0$.

    `chattering_limit` [N/s] with `chattering_penalty` $w_p$ adds
    $w_p \\max(0, \\overline{\\mathrm{TV}/T} / \\text{limit} - 1)^2$ to a batch's objective: a
    soft constraint on the rotor forces' total variation per second, averaged over the batch's
    cases (0: off)."""

    tracking: float = 1.0
    estimation: float = 0.0
    effort: float = 0.0
    chattering: float = 0.0
    failure: float = 10.0
    settle: float = 2.0
    chattering_limit: float = 0.0
    chattering_penalty: float = 0.0

    def __check_init__(self):
        for f in dataclasses.fields(self):
            check_range(f"ObjectiveWeights.{f.name}", getattr(self, f.name), low=0.0,
                        low_inclusive=True)  # fmt: skip


class CaseMetrics(eqx.Module):
    """Per-case metrics of a run (every field has the batch's shape)."""

    mse_tracking: Array  # mean squared position error after the settling window [m^2]
    peak_tracking: Array  # peak position error after the settling window [m]
    mse_estimation: Array  # mean squared position+velocity estimation error
    mean_effort: Array  # mean ||ubar||^2
    chattering: Array  # rotor-force total variation per second [N/s], over every step
    failed: Array  # status != ok
    lost_fraction: Array  # fraction of the horizon after a failure


def run_metrics(
    loop: ClosedLoop,
    case: Case,
    config: SimulationConfig,
    settle: float = 2.0,
    segment: int | None = None,
    checkpoint: bool = True,
) -> CaseMetrics:
    r"""Simulate one case and accumulate the tuning metrics on the fly (no trajectory kept),
    by the metric classes the Monte Carlo engine uses too (`tuning_metrics`).

    The rotor forces' total variation is summed over every sampling step with the exact
    $|\cdot|$ (its derivative is the bounded $\operatorname{sign}$); only the observer's
    absolute smoothing (`smoothing_mode="absolute"`, the former surrogate) smooths it too, at
    the observer's width. With `checkpoint` each step is rematerialised in the backward pass
    (`jax.checkpoint`): reverse mode keeps one carry per step and one step's intermediates at
    a time. With `segment` (a number of steps) the horizon is scanned in segments that are
    rematerialised too: one carry per segment is kept, at the price of a second forward replay
    of each segment in the backward pass.
    """
    n = config.n_steps
    segment = n if segment is None else math.gcd(n, segment)
    process = wind_process(case, config)
    k_settle = int(round(settle / config.dt))
    obs = loop.observer
    absolute = isinstance(obs, HOSMObserver) and obs.smoothing_mode == "absolute"
    metric = tuning_metrics(settle, obs.smoothing if absolute else 0.0)

    def step(c, k):
        carry, acc = c
        carry, out = control_step(loop, case, config, carry, k, False, process)
        t = jnp.asarray(k, jnp.float64) * config.dt
        # a step counts while the case still runs after it: the failing step's values
        # (a singular inner loop's forces) never enter the objective or its gradient
        return (carry, metric.update(acc, out, t, out.status == Status.OK)), None

    if checkpoint:
        step = jax.checkpoint(step)

    def seg(c, i):
        ks = i * segment + jnp.arange(segment)
        return jax.lax.scan(step, c, ks)[0], None

    if checkpoint and segment < n:
        seg = jax.checkpoint(seg)
    state = initial_state(loop, case, process)
    x, obs, acc = _differentiated_like((state.x, state.observer, metric.init()), loop)
    c0 = (eqx.tree_at(lambda s: (s.x, s.observer), state, (x, obs)),
          _batched_like(acc, (loop, case)))  # fmt: skip
    (final, acc), _ = jax.lax.scan(seg, c0, jnp.arange(n // segment))
    values = metric.finalize(acc, final.status, final.fail_time, config)
    duration = n * config.dt
    failed = final.status != Status.OK
    lost = jnp.where(failed, 1.0 - jnp.minimum(final.fail_time, duration) / duration, 0.0)
    tracking = acc[0]  # `TrackingError`'s sums: the mean over the whole window, failed or not
    return CaseMetrics(
        mse_tracking=jnp.sum(tracking["sum_e2"][:3]) / max(n - k_settle, 1),
        peak_tracking=values["tracking_peak_norm"],
        mse_estimation=values["estimation_mse"],
        mean_effort=values["mean_effort"],
        chattering=jnp.sum(values["rotor_force_tv"]) / duration,
        failed=failed,
        lost_fraction=lost,
    )


def tuning_metrics(settle_time: float, smoothing: float = 0.0) -> MetricChain:
    """The metrics of the tuning objective (`run_metrics`): the tracking error after
    `settle_time` (its sums first), its peak norm, the state-estimation error and the control
    effort of every step, and the rotor forces' total variation over every step (`smoothing`:
    `RotorForceVariation`)."""
    return MetricChain((TrackingError(settle_time), PeakPositionError(settle_time),
                        StateEstimationError(), ControlEffort(),
                        RotorForceVariation(smoothing)))  # fmt: skip


def case_objective(m: CaseMetrics, w: ObjectiveWeights) -> Array:
    """The per-case objective $J_i$ from its metrics (the chattering constraint, which acts on
    the batch's mean, is `constraint_penalty`)."""
    return (
        w.tracking * m.mse_tracking
        + w.estimation * m.mse_estimation
        + w.effort * m.mean_effort
        + w.chattering * m.chattering
        + w.failure * m.lost_fraction
    )


def constraint_penalty(mean_chattering: Array, w: ObjectiveWeights) -> Array:
    r"""$w_p \max(0, \overline{\mathrm{TV}/T} / \text{limit} - 1)^2$ of a batch's mean
    chattering (0 without a limit)."""
    if w.chattering_limit <= 0:
        return jnp.zeros_like(mean_chattering)
    return w.chattering_penalty * jnp.maximum(mean_chattering / w.chattering_limit - 1, 0) ** 2


def aggregate(values: Array, how: str = "mean", level: float = 0.9, temperature=None) -> Array:
    r"""Aggregate per-case objectives: `"mean"`, `"cvar"` (mean of the worst $1-\beta$ share,
    $\beta$ = `level`) or `"smoothmax"` ($\kappa \log \mathrm{mean}\, e^{J/\kappa}$, $\kappa$ =
    `temperature`, default the mean)."""
    check_choice("aggregate", how, AGGREGATES)
    if how == "mean":
        return jnp.mean(values)
    if how == "cvar":
        check_range("cvar level", level, low=0.0, high=1.0, low_inclusive=True)
        k = max(1, int(math.ceil((1.0 - level) * values.shape[0])))
        return jnp.mean(jax.lax.top_k(values, k)[0])
    kappa = jnp.mean(values) if temperature is None else temperature
    kappa = jax.lax.stop_gradient(jnp.maximum(kappa, 1e-12))
    return kappa * (jax.nn.logsumexp(values / kappa) - jnp.log(values.shape[0]))


def batch_objective(values: Array, chattering: Array, w: ObjectiveWeights, how: str = "mean",
                    level: float = 0.9) -> Array:  # fmt: skip
    """A batch's objective: the aggregate of its per-case objectives plus the chattering
    constraint on its mean chattering."""
    return aggregate(values, how, level) + constraint_penalty(jnp.mean(chattering), w)


def aggregate_weights(values: Array, how: str, level: float) -> Array:
    """$\\partial\\, \\mathrm{aggregate} / \\partial J_i$ at per-case values `values` (the
    weights of the cases' gradients)."""
    finite = jnp.isfinite(values)
    v = jnp.where(finite, values, jnp.max(jnp.where(finite, values, -jnp.inf)))
    return jax.grad(lambda x: aggregate(x, how, level))(v)


def batch_metrics(loop, cases, config, settle=2.0, segment=None, checkpoint=True,
                  batch_loop=False) -> CaseMetrics:  # fmt: skip
    """`run_metrics` vmapped over a batch of cases (with `batch_loop`, over a batch of designs
    too: one per case)."""
    fn = lambda lp, c: run_metrics(lp, c, config, settle, segment, checkpoint)  # noqa: E731
    return jax.vmap(fn, in_axes=(0 if batch_loop else None, 0))(loop, cases)


def _finite(values):
    return jnp.where(jnp.isfinite(values), values, jnp.inf)


def _n(cases: Case) -> int:
    return jax.tree_util.tree_leaves(cases)[0].shape[0]


def _tile(cases: Case, k: int) -> Case:
    return jax.tree_util.tree_map(lambda a: jnp.concatenate([a] * k, axis=0), cases)


def shard_cases(cases: Case, devices=None) -> Case:
    """A batch of cases laid out over `devices` (default: every local device) along its case
    axis (`jax.sharding.NamedSharding` over a 1-D mesh named ``"case"``), so that every
    jitted tuning program taking it runs its cases in parallel, one share per device
    (XLA's partitioner splits the vmapped loop; the batch's sums become reductions across
    devices). A batch whose size the number of devices does not divide, or a single device,
    leaves it as it is. The values are those of the unsharded batch up to the order of the
    batch sums (`tests/test_tuning.py`)."""
    devices = jax.local_devices() if devices is None else list(devices)
    n = _n(cases)
    if len(devices) < 2 or n % len(devices):
        return cases
    sharding = NamedSharding(Mesh(np.array(devices), ("case",)), PartitionSpec("case"))
    return jax.tree_util.tree_map(
        lambda a: jax.device_put(a, sharding) if eqx.is_array(a) and a.ndim >= 1
        and a.shape[0] == n else a, cases,
    )  # fmt: skip


class Tuner(eqx.Module):
    """The tuning problem: base design, config, objective weights and aggregate, and the
    gradient path: the surrogate's `smoothing` width $c$ and `smoothing_mode`
    (`LevantDifferentiator`), the mode (`"reverse"` or `"forward"`) and the rematerialised
    `segment` length (None: every step rematerialised, one carry per step kept; see
    `run_metrics`)."""

    base: ClosedLoop
    config: SimulationConfig = eqx.field(static=True)
    weights: ObjectiveWeights = eqx.field(static=True)
    how: str = eqx.field(static=True, default="mean")
    level: float = eqx.field(static=True, default=0.9)
    smoothing: float = eqx.field(static=True, default=100.0)
    smoothing_mode: str = eqx.field(static=True, default="relative")
    segment: int | None = eqx.field(static=True, default=None)
    mode: str = eqx.field(static=True, default="reverse")

    def __check_init__(self):
        check_choice("Tuner.how", self.how, AGGREGATES)
        check_choice("Tuner.mode", self.mode, GRADIENT_MODES)
        check_choice("Tuner.smoothing_mode", self.smoothing_mode, SMOOTHING_MODES)
        check_range("Tuner.smoothing", self.smoothing, low=0.0)

    def design(self, gains: TunableGains, smooth: bool) -> ClosedLoop:
        """The closed loop of `gains`: the surrogate when `smooth`, else the exact loop."""
        if smooth:
            return gains.apply(self.base, self.smoothing, self.smoothing_mode)
        return gains.apply(self.base)

    def objectives(self, gains: TunableGains, cases: Case, smooth: bool = False,
                   batched: bool = False) -> tuple[Array, CaseMetrics]:  # fmt: skip
        """Per-case objectives $J_i$ and metrics; `batched`: one design per case (`gains`
        with a leading batch axis)."""
        reverse = smooth and self.mode == "reverse"
        if batched:
            loops = jax.vmap(lambda g: self.design(g, smooth))(gains)
        else:
            loops = self.design(gains, smooth)
        m = batch_metrics(loops, cases, self.config, self.weights.settle, self.segment, reverse,
                          batch_loop=batched)  # fmt: skip
        return case_objective(m, self.weights), m

    def batch(self, values: Array, chattering: Array) -> Array:
        """A batch's objective from its per-case objectives and chattering."""
        return batch_objective(values, chattering, self.weights, self.how, self.level)

    def loss(self, gains: TunableGains, cases: Case, smooth: bool = True) -> Array:
        """The batch's objective; the surrogate loop when `smooth`, else the exact one."""
        j, m = self.objectives(gains, cases, smooth)
        return self.batch(j, m.chattering)

    def exact_loss(self, gains: TunableGains, cases: Case) -> Array:
        """The objective on the exact loop, `inf` where it is not finite."""
        return _finite(self.loss(gains, cases, smooth=False))

    def exact_objectives(self, gains: TunableGains, cases: Case,
                         batched: bool = True) -> tuple[Array, Array]:  # fmt: skip
        """Per-case exact objectives (`inf` where not finite) and chattering; `batched`: one
        design per case."""
        j, m = self.objectives(gains, cases, smooth=False, batched=batched)
        return _finite(j), m.chattering

    def value_and_grad(self, params: TunableGains, frozen: TunableGains, cases: Case):
        """The surrogate's batch objective and its gradient with respect to the tuned leaves
        `params` (`eqx.partition` of the gains): reverse mode through the checkpointed scan,
        or forward mode (`jax.jacfwd` over the flattened tuned leaves)."""

        def f(p):
            return self.loss(eqx.combine(p, frozen), cases, smooth=True)

        if self.mode == "reverse":
            return eqx.filter_value_and_grad(f)(params)
        flat, unravel = jax.flatten_util.ravel_pytree(params)
        jac, val = jax.jacfwd(lambda v: (f(unravel(v)),) * 2, has_aux=True)(flat)
        return val, unravel(jac)

    def case_gradients(self, flat: Float[Array, " d"], unravel, frozen, cases: Case,
                       weights: Float[Array, " N"]) -> dict:  # fmt: skip
        r"""The surrogate's per-case objectives and chattering and their gradients in the flat
        tuned coordinates: `values` $J_i$, `rows` the contributions $N w_i \nabla J_i$ to the
        gradient of $\sum_i w_i J_i$, `chattering` $\mathrm{TV}_i/T$ and `chattering_rows`
        their gradients (the rows' means are the batch gradients). Reverse mode over a
        batched design (one forward pass, two cotangents), or forward mode ($d$ tangents)."""
        n = weights.shape[0]

        def outputs(v_rows):
            designs = jax.vmap(lambda v: eqx.combine(unravel(v), frozen))(v_rows)
            j, m = self.objectives(designs, cases, smooth=True, batched=True)
            return jnp.stack([jnp.sum(weights * j), jnp.mean(m.chattering)]), (j, m.chattering)

        if self.mode == "reverse":
            rows = jnp.broadcast_to(flat, (n, flat.shape[0]))
            jac, (j, tv) = jax.jacrev(outputs, has_aux=True)(rows)  # (2, N, d)
            return dict(values=j, rows=n * jac[0], chattering=tv, chattering_rows=n * jac[1])

        def per_case(v):
            j, m = self.objectives(eqx.combine(unravel(v), frozen), cases, smooth=True)
            return (j, m.chattering), (j, m.chattering)

        (jac_j, jac_c), (j, tv) = jax.jacfwd(per_case, has_aux=True)(flat)
        return dict(values=j, rows=n * weights[:, None] * jac_j, chattering=tv,
                    chattering_rows=jac_c)  # fmt: skip


def blend(fo: Float[Array, "N d"], zo: Float[Array, "N d"]) -> tuple[Array, dict]:
    r"""The $\alpha$-order blend of paired per-case FO and ZO contributions (module
    docstring): returns $\hat g_\alpha$ and diagnostics (`alpha`, the norms of both estimates,
    their cosine, the estimated squared FO bias and the variance of the difference)."""
    n = fo.shape[0]
    g1, g0 = jnp.mean(fo, 0), jnp.mean(zo, 0)
    d = fo - zo
    dbar = g1 - g0
    var_d = jnp.sum(jnp.var(d, axis=0, ddof=1)) / n
    cov = jnp.sum(jnp.mean((zo - g0) * (d - dbar), axis=0) * n / (n - 1)) / n
    bias2 = jnp.maximum(jnp.sum(dbar**2) - var_d, 0.0)
    alpha = jnp.clip(-cov / jnp.maximum(bias2 + var_d, 1e-300), 0.0, 1.0)
    g = g0 + alpha * dbar
    cos = jnp.sum(g1 * g0) / jnp.maximum(jnp.linalg.norm(g1) * jnp.linalg.norm(g0), 1e-300)
    info = dict(alpha=alpha, norm_first=jnp.linalg.norm(g1), norm_zeroth=jnp.linalg.norm(g0),
                cos_first_zeroth=cos, bias2=bias2, var_difference=var_d)  # fmt: skip
    return g, info


def zeroth_order_samples(tuner: Tuner, flat, unravel, frozen, cases: Case, key, sigma: float):
    r"""Antithetic per-case perturbations of the design on the exact loop, one batched call of
    $2N$ cases. Returns a dict: `u` $= (J_i^+ - J_i^-)/(2\sigma)$, `u_chattering` the same for
    $\mathrm{TV}_i/T$, the directions `delta` $\delta_i$, `centre` $(J_i^+ + J_i^-)/2$ (the
    per-case objective to $O(\sigma^2)$) and the mask `ok` of the cases whose differences
    are finite (the others get $u_i = 0$)."""
    n = _n(cases)
    delta = jax.random.normal(key, (n, flat.shape[0]), flat.dtype)
    rows = jnp.concatenate([flat + sigma * delta, flat - sigma * delta])
    designs = jax.vmap(lambda v: eqx.combine(unravel(v), frozen))(rows)
    j, tv = tuner.exact_objectives(designs, _tile(cases, 2))
    ok = jnp.isfinite(j[:n]) & jnp.isfinite(j[n:]) & jnp.isfinite(tv[:n]) & jnp.isfinite(tv[n:])
    u = jnp.where(ok, (j[:n] - j[n:]) / (2 * sigma), 0.0)
    uc = jnp.where(ok, (tv[:n] - tv[n:]) / (2 * sigma), 0.0)
    return dict(u=u, u_chattering=uc, delta=delta, ok=ok,
                centre=jnp.where(ok, 0.5 * (j[:n] + j[n:]), jnp.inf))  # fmt: skip


def estimate_gradient(tuner: Tuner, flat, unravel, frozen, cases: Case, key, *,
                      estimator: str = "first", sigma: float = 0.05,
                      weights: Array | None = None, clip: float = 1e3,
                      case_gradients: dict | None = None) -> dict:  # fmt: skip
    r"""The gradients, in the flat tuned coordinates, of the aggregate of the per-case
    objectives (`grad`, by `estimator`, `ESTIMATORS`) and of the batch's mean chattering
    (`chattering_grad`, the surrogate's, or ZO for the pure ZO estimator), with the mean
    chattering (`chattering`) and diagnostics. `weights` are the cases' aggregate weights
    (default: those of the mean). The surrogate's per-case gradients are clipped to `clip`
    times their median norm (`clip_rows`; `clipped` counts the clipped cases).
    `case_gradients`: `Tuner.case_gradients` at `flat` with these weights, if computed
    already (the tuner computes it in a program of its own)."""
    check_choice("estimator", estimator, ESTIMATORS)
    n = _n(cases)
    w = jnp.full(n, 1.0 / n) if weights is None else weights
    out = {}
    if estimator in ("blend", "first"):
        fo = case_gradients
        if fo is None:
            fo = tuner.case_gradients(flat, unravel, frozen, cases, w)
        rows, clipped = clip_rows(fo["rows"], clip)
        c_rows, _ = clip_rows(fo["chattering_rows"], clip)
        out.update(chattering=jnp.mean(fo["chattering"]), chattering_grad=jnp.mean(c_rows, 0),
                   smooth_value=tuner.batch(fo["values"], fo["chattering"]),
                   clipped=clipped)  # fmt: skip
    if estimator in ("blend", "zeroth"):
        z = zeroth_order_samples(tuner, flat, unravel, frozen, cases, key, sigma)
        out["zeroth_failed"] = jnp.sum(~z["ok"])
        zo = (n * w * z["u"])[:, None] * z["delta"]
    if estimator == "first":
        out.update(grad=jnp.mean(rows, 0), alpha=jnp.asarray(1.0))
        out["norm_first"] = jnp.linalg.norm(out["grad"])
    elif estimator == "zeroth":
        out.update(grad=jnp.mean(zo, 0), alpha=jnp.asarray(0.0),
                   chattering_grad=jnp.mean(z["u_chattering"][:, None] * z["delta"], 0),
                   chattering=jnp.nan)  # fmt: skip
        out["norm_zeroth"] = jnp.linalg.norm(out["grad"])
    else:
        # the ZO samples with the FO gradients as control variate (module docstring)
        cv = rows + (n * w * z["u"] - jnp.sum(z["delta"] * rows, axis=1))[:, None] * z["delta"]
        g, info = blend(rows, cv)
        out.update(grad=g, **info)
    return out


def clip_rows(rows: Float[Array, "N d"], clip: float) -> tuple[Array, Array]:
    r"""Per-case gradients with outliers tamed: non-finite rows are zeroed and rows longer
    than `clip` times the median norm of the finite ones are scaled to that length. Returns
    the rows and the number of rows clipped or zeroed.

    The pathwise derivative of a case through a long, chattering horizon can grow
    exponentially with it (a case whose sliding mode is lost, or whose sensitivities are
    chaotic); one such case, $10^{70}$ times longer than the others, would set the direction
    of the batch's mean alone. Clipping bounds any single case's share of the mean to
    `clip`$/N$ of the typical case's, and leaves the batch gradient unchanged when no case is
    an outlier. `clip = inf` turns it off."""
    finite = jnp.all(jnp.isfinite(rows), axis=1)
    rows = jnp.where(finite[:, None], rows, 0.0)
    norms = jnp.linalg.norm(rows, axis=1)
    med = jnp.nanmedian(jnp.where(finite, norms, jnp.nan))
    limit = clip * jnp.where(jnp.isfinite(med), med, 0.0)
    over = norms > limit
    scale = jnp.where(over, limit / jnp.maximum(norms, 1e-300), 1.0)
    return rows * scale[:, None], jnp.sum(over | ~finite)


def projected_direction(grad, chattering_grad, chattering, w: ObjectiveWeights,
                        margin: float = 0.02, restore: float = 0.0):  # fmt: skip
    r"""The descent direction's gradient under the chattering constraint (module docstring):
    within `margin` of the limit (or beyond it), the component of `grad` along the chattering
    gradient $n$ is removed when descending `grad` would raise the chattering
    ($\langle g, n\rangle < 0$), and the penalty's gradient is added beyond the limit. Without
    a limit, or far below it, `grad` itself; a NaN `chattering` (unknown) counts as near.

    `restore` $\beta \ge 0$ adds a restoration component to a projected direction (Rosen's
    gradient projection with a correction step): $g_t + \beta\, s\, \|g_t\|\, \hat n$ with
    $g_t$ the projected gradient and $s = \operatorname{clip}((r - 1 + m)/m, 0, 1)$ the depth
    of the chattering ratio $r$ into the margin $m$, so that a step tilts back from the limit
    (it lowers the chattering to first order) the closer it is, instead of sliding along a
    curved limit and out of it."""
    if w.chattering_limit <= 0:
        return grad, jnp.asarray(False)
    ratio = chattering / w.chattering_limit
    near = ~(ratio < 1.0 - margin)
    nrm = jnp.linalg.norm(chattering_grad)
    n = chattering_grad / jnp.maximum(nrm, 1e-300)
    along = jnp.dot(grad, n)
    project = near & (along < 0) & (nrm > 0)
    tangent = grad - along * n
    depth = jnp.clip((ratio - 1.0 + margin) / margin, 0.0, 1.0)
    depth = jnp.where(jnp.isfinite(depth), depth, 1.0)
    tangent = tangent + restore * depth * jnp.linalg.norm(tangent) * n
    g = jnp.where(project, tangent, grad)
    penalty = 2 * w.chattering_penalty * jnp.maximum(ratio - 1, 0) / w.chattering_limit
    return g + jnp.where(jnp.isfinite(penalty), penalty, 0.0) * chattering_grad, project


# --------------------------------------------------------------------------------------
# Optimisers
# --------------------------------------------------------------------------------------
# The programs of the optimisers, at module level so that a second tuning run of the same
# shapes reuses their compilation: the gains are the flat vector `v` of the tuned leaves,
# laid out as in `template` (the tuned part of `eqx.partition`), combined with `frozen`.
def _combine(template, frozen, v) -> TunableGains:
    return eqx.combine(jax.flatten_util.ravel_pytree(template)[1](v), frozen)


def _case_values_program(tuner, template, frozen, v, cases):
    """The exact loop's per-case objectives (`inf` where not finite), the batch objective
    (`inf` where not finite) and the mean chattering of design `v`: the one exact evaluation
    of every method (start, line-search bookkeeping, validation), compiled once per batch
    shape."""
    j, tv = tuner.exact_objectives(_combine(template, frozen, v), cases, batched=False)
    return j, _finite(tuner.batch(j, tv)), jnp.mean(tv)


def _population_program(tuner, template, frozen, rows, cases):
    p, n = rows.shape[0], _n(cases)
    designs = jax.vmap(lambda r: _combine(template, frozen, r))(jnp.repeat(rows, n, axis=0))
    j, tv = tuner.exact_objectives(designs, _tile(cases, p))
    return _finite(jax.vmap(tuner.batch)(j.reshape(p, n), tv.reshape(p, n)))


def _case_gradients_program(tuner, template, frozen, v, cases, w):
    """`Tuner.case_gradients` at `v`: the surrogate's per-case gradients, the expensive part
    of an FO estimate, compiled on its own (the tests check this program against central
    differences)."""
    unravel = jax.flatten_util.ravel_pytree(template)[1]
    return tuner.case_gradients(v, unravel, frozen, cases, w)


def _estimate_program(tuner, template, frozen, v, key, w, cases, which, sigma, clip, margin,
                      restore, fo):  # fmt: skip
    unravel = jax.flatten_util.ravel_pytree(template)[1]
    est = estimate_gradient(tuner, v, unravel, frozen, cases, key, estimator=which,
                            sigma=sigma, weights=w, clip=clip, case_gradients=fo)  # fmt: skip
    g, projected = projected_direction(est["grad"], est["chattering_grad"], est["chattering"],
                                       tuner.weights, margin, restore)  # fmt: skip
    return g, projected, est


def _chattering_move(u, chattering, normal, target):
    """The Newton step of the chattering correction (`_corrected_value`): `u` moved
    back to the chattering level `target` along `normal` where its exact mean `chattering` is
    above it (`target = 0`: never), and whether it moved."""
    nn = jnp.dot(normal, normal)
    over = chattering - target
    move = (target > 0) & (over > 0) & (nn > 0) & jnp.isfinite(over)
    return u - jnp.where(move, over / jnp.where(nn > 0, nn, 1.0), 0.0) * normal, move


def _corrected_design(v, chattering, normal, target):
    """The correction's design: the moved design, or `v` itself where it does not move."""
    moved, move = _chattering_move(v, chattering, normal, target)
    return moved if bool(move) else v


def _corrected_value(values, v, normal, target):
    r"""The exact batch objective of a trial design `v` after the chattering correction: where
    its exact mean chattering is above `target` [N/s], `v` is first moved back to that level
    along `normal` (the batch's chattering gradient at the step's start),
    $v - \max(0, \overline{\mathrm{TV}}(v) - \text{target})\, n / \|n\|^2$ (the second-order
    correction of SQP methods: one Newton step on the constraint); `target = 0` moves nothing.
    `values(u)` is the exact loop's batch objective and mean chattering of a design (one
    simulation). Returns the objective and the mean chattering of the design evaluated last:
    one simulation, or two where the design moves."""
    value, chattering = values(v)
    moved, move = _chattering_move(v, chattering, normal, target)
    if bool(move):
        value, chattering = values(moved)
    return value, chattering


# The evaluators whose line search is running, by token: the line search's value is
# computed on the host (`_host_linesearch_value`) by the evaluator's exact-loop program.
_LINE_SEARCHES: dict[int, _Evaluator] = {}
_TOKENS = itertools.count()


def _host_linesearch_value(token, v):
    """The callback of `_linesearch_value`. An exception raised here (an interrupt, Ctrl-C
    while the line search simulates) would reach the caller as XLA's runtime error of the
    callback; it is kept instead, the line search's remaining trials are NaN (refused)
    without a simulation, and `tune_gradient` raises it as it was once the program returns."""
    ev = _LINE_SEARCHES[int(token)]
    if ev.raised is None:
        try:
            return np.asarray(ev.linesearch_value(v), np.float64)
        except BaseException as error:  # an interrupt above all
            ev.raised = error
    return np.asarray(np.nan, np.float64)


def _linesearch_value(v, token):
    """The line search's value at a trial design: the exact training objective, over its
    starting value, of the trial design after the chattering correction (`_corrected_value`,
    run by `_Evaluator.linesearch_value`). It is computed on the host (`jax.pure_callback`)
    by the one compiled program of the exact loop that all of a run's evaluations use
    (`_case_values_program`), so that the line search's program holds no closed loop of its
    own to compile, and its values are those of the evaluations the run records."""
    shape = jax.ShapeDtypeStruct((), v.dtype)
    return jax.pure_callback(_host_linesearch_value, shape, token, v)


def _update_program(tuner, template, frozen, opt, v, state, g, value, inv, token):
    # The optimiser sees the objective over its starting value (`inv` = 1 / J_0): its steps
    # are then free of the objective's units, as the log-gain coordinates are. optax mixes
    # its int32 counters with floats: standard promotion there even when the caller runs
    # with jax_numpy_dtype_promotion="strict".
    del tuner, template, frozen  # the loop runs in the line search's host evaluations
    with jax.numpy_dtype_promotion("standard"):
        step, state = opt.update(g * inv, state, v, value=value * inv, grad=g * inv,
                                 value_fn=_linesearch_value, token=token)  # fmt: skip
    ls = state[-1]
    return v + step, state, ls.value / inv, ls.info.num_linesearch_steps, ls.learning_rate


@functools.cache
def _compiled(program):
    return eqx.filter_jit(program, compiler_options=backend_compiler_options())


@functools.cache
def _step_rule(step_size, max_backtracking, max_step_scale, direction=None):
    """The optax chain of `tune_gradient` (one object per setting: its programs compile once)."""
    direction = optax.normalize_by_update_norm(-step_size) if direction is None else direction
    return optax.chain(
        direction,
        optax.scale_by_backtracking_linesearch(
            max_backtracking_steps=max_backtracking, decrease_factor=0.5, increase_factor=2.0,
            max_learning_rate=max_step_scale,
        ),
    )  # fmt: skip


def _on_host(tree):
    """The arrays of `tree` in one canonical placement: uncommitted on the default device,
    strongly typed. A program's outputs over a batch sharded across devices come back
    replicated across them, and a weakly typed input is another signature: fed back into
    the programs as they are, either would compile every program a second time."""
    return jax.tree_util.tree_map(
        lambda a: jnp.asarray(np.asarray(a)) if isinstance(a, jax.Array) else a, tree
    )


class _Evaluator:
    """Exact-loop evaluations of candidate designs (compiled once per batch shape) and the
    bookkeeping shared by the three methods: the training and validation batches, the best
    validated candidate, the wall clock and the history."""

    def __init__(self, tuner, gains, mask, train, valid, callback, checkpoint=None,
                 method=""):  # fmt: skip
        self.t0 = time.perf_counter()
        self.checkpoint = None if checkpoint is None else Path(checkpoint)
        self.method = method
        self.finished = False  # a restored run that had already finished
        self.tuner = tuner
        self.template, self.frozen = eqx.partition(gains, mask)
        flat0, self.unravel = jax.flatten_util.ravel_pytree(self.template)
        self.flat0 = _on_host(flat0)
        self.train, self.valid = train, valid
        self.n_train = _n(train)
        self.callback = callback
        self.history: list[dict] = []
        self.sims = 0.0
        self.best = None
        self.line_search = None  # the running line search's (normal, target, inv, device)
        self.trials = {}  # the training batch's evaluations since it started (`train_values`)
        self.raised = None  # what its callback raised (`_host_linesearch_value`)

    def start(self) -> float:
        """The starting design's exact training objective, validated and recorded (step 0)."""
        value = self.exact(self.flat0)
        self.validate(self.flat0, value)
        self.record(step=0, train=value, valid=self.best[0])
        return value

    def gains(self, v) -> TunableGains:
        return eqx.combine(self.unravel(jnp.asarray(v)), self.frozen)

    def run(self, program, *args):
        """`program(tuner, template, frozen, *args)`, compiled once per shape; its arrays
        come back in one placement (`_on_host`), so that feeding them back compiles nothing
        new."""
        return _on_host(_compiled(program)(self.tuner, self.template, self.frozen, *args))

    def train_values(self, v):
        """`_case_values_program` of design `v` on the training batch (per-case objectives,
        batch objective, mean chattering) and whether it was simulated for it: the values are
        kept in `trials` until the next line search starts, so that a design the last line
        search evaluated (a trial, or its corrected design) is not simulated again."""
        key = np.asarray(v).tobytes()
        kept = self.trials.get(key)
        if kept is not None:
            return kept, False
        out = self.run(_case_values_program, jnp.asarray(np.asarray(v)), self.train)
        self.trials[key] = out
        return out, True

    def linesearch_value(self, v):
        """The value of the running line search (`_linesearch_value`) at trial design `v`: the
        exact training objective after the chattering correction along the step's `normal`
        to its `target`, over the starting objective (`inv` = 1 / J_0)."""
        normal, target, inv, device = self.line_search
        # JAX runs a callback under its own default device (the callback's CPU): the
        # caller's, restored, keeps the exact loop's compiled program the one of the run
        with jax.default_device(device):
            values = lambda u: self.train_values(u)[0][1:]
            return _corrected_value(values, v, normal, target)[0] * inv

    def exact(self, v, valid=False) -> float:
        cases = self.valid if valid else self.train
        self.sims += _n(cases) / self.n_train
        return float(self.run(_case_values_program, jnp.asarray(v), cases)[1])

    def population(self, rows) -> np.ndarray:
        rows = np.asarray(rows, np.float64)
        self.sims += rows.shape[0]
        return np.asarray(self.run(_population_program, jnp.asarray(rows), self.train))

    def wall(self) -> float:
        return time.perf_counter() - self.t0

    def validate(self, v, train_value: float | None = None) -> float:
        value = self.exact(v, valid=True)
        if self.best is None or value < self.best[0]:
            self.best = (value, np.asarray(v, np.float64).copy(), train_value)
        return value

    def record(self, **row) -> dict:
        row = {"wall": self.wall(), "sims": self.sims, **row}
        row = {k: (float(v) if isinstance(v, (jax.Array, np.generic)) else v)
               for k, v in row.items()}  # fmt: skip
        self.history.append(row)
        if self.callback is not None:
            self.callback(row)
        return row

    def result(self) -> TunableGains:
        return self.gains(self.best[1])

    def save(self, state: dict) -> None:
        """Write the method's loop `state` (host values) with the evaluator's own (history,
        simulations, best validated candidate, wall time) to the checkpoint file, atomically
        (a temporary file renamed over it): an interruption leaves the last one whole."""
        if self.checkpoint is None:
            return
        data = dict(method=self.method, tuned=int(self.flat0.size), n_train=self.n_train,
                    history=self.history, sims=self.sims, best=self.best, wall=self.wall(),
                    finished=self.finished, state=state)  # fmt: skip
        self.checkpoint.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.checkpoint.with_name(self.checkpoint.name + ".partial")
        with open(tmp, "wb") as f:
            pickle.dump(data, f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, self.checkpoint)

    def restore(self) -> dict | None:
        """The loop state of an existing checkpoint file (None if there is none), with the
        evaluator's state restored and the wall clock continued from the saved time."""
        if self.checkpoint is None or not self.checkpoint.exists():
            return None
        with open(self.checkpoint, "rb") as f:
            data = pickle.load(f)
        theirs = (data.get("method"), data.get("tuned"), data.get("n_train"))
        ours = (self.method, int(self.flat0.size), self.n_train)
        if theirs != ours:
            raise ValueError(
                f"the checkpoint {self.checkpoint} is of another run (method, tuned gains, "
                f"training cases {theirs}; this run: {ours}); remove it to start over"
            )
        self.history, self.sims, self.best = data["history"], data["sims"], data["best"]
        self.finished = data["finished"]
        self.t0 = time.perf_counter() - data["wall"]
        return data["state"]


def _budget_left(ev: _Evaluator, budget_s, iterations, max_iterations) -> bool:
    if ev.finished:
        return False
    if max_iterations is not None and iterations >= max_iterations:
        return False
    return iterations == 0 or budget_s is None or ev.wall() < budget_s


def _check_budget(budget_s, steps=None, name="steps"):
    if steps is not None and steps < 1:
        raise ValueError(f"{name} must be >= 1; got {steps}")
    if budget_s is not None and not budget_s > 0:
        raise ValueError(f"budget_s must be > 0 (seconds); got {budget_s}")


def tune_gradient(
    tuner: Tuner,
    gains: TunableGains,
    train: Case,
    valid: Case,
    *,
    budget_s: float | None = None,
    steps: int | None = 20,
    step_size: float = 0.5,
    optimizer: optax.GradientTransformation | None = None,
    estimator: str = "first",
    sigma: float = 0.05,
    clip: float = 1e3,
    explode: float = 0.25,
    max_backtracking: int = 3,
    max_step_scale: float = 4.0,
    min_step_scale: float = 1e-3,
    margin: float = 0.02,
    restore: float = 0.0,
    correction: float = 0.998,
    mask: TunableGains | None = None,
    eval_every: int = 1,
    seed: int = 0,
    callback: Callable[[dict], None] | None = None,
    checkpoint: str | Path | None = None,
    until_stall: bool = False,
) -> tuple[TunableGains, list[dict]]:
    """Gradient tuning with exact-loop acceptance (module docstring). Each iteration: the
    gradient by `estimator`, projected under the chattering constraint (`projected_direction`);
    a step from `optimizer` (default: the direction normalised to `step_size`, in the log-gain
    coordinates; any optax transformation, e.g. `optax.adam`); its length by optax's
    backtracking line search on the exact training objective (up to `max_step_scale` times the
    optimizer's step, halved up to `max_backtracking` times, doubled after each step); the step
    kept only if that objective falls (after a rejected step, a deterministic estimator's
    gradient at the same design is reused, also after ZO iterations in between, and the line
    search goes on from its shortened step). Within `margin` of
    the chattering limit the direction can tilt back from it by `restore`
    (`projected_direction`; 0, no tilt, by default). A line search whose step has shrunk below
    `min_step_scale` times the optimizer's is started afresh (its state re-initialised) at the
    next iteration. Each trial design of the line search whose exact chattering is above
    `correction` times the limit (for a design already beyond the limit: above its own
    chattering) is first moved back to that level along the chattering gradient
    (`_corrected_value`: a second-order correction, which follows a curved limit and
    removes the part of the step along the limit's normal that a biased direction has); the
    step goes to the corrected design, and `sims` counts a trial once, its correction not
    (0: no correction); the accepted design's values are the line search's, not simulated
    again. Per-case gradients are clipped at `clip`
    times their median norm (`clip_rows`). Where the pathwise derivative explodes (more than a
    fraction `explode` of the cases clipped, or the gradient a thousand times longer than the
    first one) or two line searches along one FO gradient have failed, that iteration's
    direction is the exact loop's zeroth-order estimate instead (`estimator` "zeroth"; the
    row's `estimator` records it, and `exploded` the iterations where the FO gradient was
    computed and discarded). After either, the FO gradient is not tried again for one
    iteration, then two, four, ... while it keeps exploding or failing (the back-off is reset
    by an accepted FO step), so a regime where the pathwise derivative is useless (near a
    constrained optimum, where what is left of the surrogate's gradient is its bias) costs the
    ZO estimate alone. Runs until `steps` iterations or `budget_s` seconds of wall time (compilation
    included; at least one iteration), validating every `eval_every` accepted steps. Returns the
    best validated gains and the history (one row per iteration, `train` the exact objective
    after it).

    `checkpoint`: a file the whole state (iterate, optimiser and line-search state, random
    key, history, best gains) is written to after every iteration; if it exists, the run
    continues from it, with the same numbers as an uninterrupted run (the wall-time budget
    counts the time before the interruption).

    `until_stall`: end the run at the first iteration where the FO gradient is backed off
    (its pathwise derivative exploded or was not finite, or two line searches along it
    failed), the row of that iteration marked `stalled` (`tune_hybrid` goes on from there
    without gradients)."""
    _check_budget(budget_s, steps)
    check_choice("estimator", estimator, ESTIMATORS)
    check_range("correction", correction, low=0.0, high=1.0, low_inclusive=True)
    mask = tune_mask() if mask is None else mask
    ev = _Evaluator(tuner, gains, mask, train, valid, callback, checkpoint, "gradient")
    opt = _step_rule(step_size, max_backtracking, max_step_scale, optimizer)

    def estimate(v, key, w, cases, which):
        fo = None if which == "zeroth" else ev.run(_case_gradients_program, v, cases, w)
        return ev.run(_estimate_program, v, key, w, cases, which, sigma, clip, margin, restore,
                      fo)  # fmt: skip

    limit = tuner.weights.chattering_limit
    target = jnp.asarray(correction * limit if limit > 0 else 0.0, ev.flat0.dtype)  # N/s

    def step_target(chattering):
        """The correction's level: a design already beyond the limit is not forced back onto
        it in one Newton step (far from the limit the linearisation does not hold); there the
        correction only undoes a step's increase of its chattering, and the penalty's
        gradient in the direction brings it back."""
        if limit > 0 and float(target) > 0 and chattering > limit:
            return jnp.asarray(chattering, ev.flat0.dtype)
        return target

    def update(v, state, g, value, inv, normal, target):
        value = jnp.asarray(value, v.dtype)  # strongly typed, like `inv`
        token = next(_TOKENS)
        ev.line_search = (normal, target, inv, jax.config.jax_default_device)
        ev.trials, ev.raised = {}, None
        _LINE_SEARCHES[token] = ev
        try:
            out = ev.run(_update_program, opt, v, state, g, value, inv, jnp.asarray(token))
        finally:
            del _LINE_SEARCHES[token]
        if ev.raised is not None:
            raise ev.raised
        return out

    names = ("v", "state", "value", "inv", "key", "accepted", "k", "last", "rejected", "norm0",
             "skip_first", "backoff", "w", "chattering")  # the loop's state, checkpointed
    saved = ev.restore()
    if saved is None:
        v = ev.flat0
        with jax.numpy_dtype_promotion("standard"):
            state = _on_host(opt.init(v))
        (j_cases, value, chattering), _ = ev.train_values(v)
        chattering = float(chattering)  # the design's exact mean chattering
        ev.sims += 1
        value = float(value)
        inv = jnp.asarray(1.0 / value if np.isfinite(value) and value > 0 else 1.0, v.dtype)
        ev.validate(v, value)
        ev.record(step=0, train=value, valid=ev.best[0], accepted=True)
        key = jax.random.PRNGKey(seed)
        accepted = 0
        k = 0
        last = None  # the FO gradient at the current design, when it can be reused
        rejected = 0  # rejected steps along it
        norm0 = None  # the first gradient's norm
        skip_first = 0  # iterations left before the FO gradient is tried again
        backoff = 1  # the next back-off after an explosion
        w = aggregate_weights(j_cases, tuner.how, tuner.level)  # the cases' weights
    else:
        saved = _on_host(jax.tree_util.tree_map(jnp.asarray, saved))
        (v, state, value, inv, key, accepted, k, last, rejected, norm0, skip_first, backoff, w,
         chattering) = (saved[n] for n in names)  # fmt: skip
        chattering = float(chattering)
        value, accepted, k, rejected = float(value), int(accepted), int(k), int(rejected)
        skip_first, backoff = int(skip_first), int(backoff)
        norm0 = None if norm0 is None else float(norm0)

    def save():
        if ev.checkpoint is None:
            return
        loc = dict(v=v, state=state, value=value, inv=inv, key=key, accepted=accepted, k=k,
                   last=last, rejected=rejected, norm0=norm0, skip_first=skip_first,
                   backoff=backoff, w=w, chattering=chattering)  # fmt: skip
        ev.save(jax.device_get(loc))

    def stopped():  # at a stall, with `until_stall` (also when resumed there)
        return until_stall and bool(ev.history) and ev.history[-1].get("stalled", False)

    if saved is None:
        save()
    while _budget_left(ev, budget_s, k, steps) and not stopped():
        k += 1
        key, sub = jax.random.split(key)
        which = estimator
        exploded = stalled = False
        if skip_first > 0 and estimator != "zeroth":
            skip_first -= 1
            which = "zeroth"  # backing off from an exploded or failed pathwise derivative
        elif last is None:
            g, projected, est = estimate(v, sub, w, train, which)
            # a batch simulation of the surrogate (FO) and two of the exact loop (ZO, 2N)
            ev.sims += (estimator != "zeroth") + 2.0 * (estimator != "first")
            if estimator != "zeroth":
                norm = float(est["norm_first"])
                norm0 = norm if norm0 is None else norm0
                exploded = int(est["clipped"]) > explode * ev.n_train or not norm < 1e3 * norm0
                if exploded:  # the pathwise derivative exploded: the exact loop's ZO
                    which = "zeroth"
                    skip_first, backoff, stalled = backoff, 2 * backoff, True
        else:
            g, projected, est = last
        if which == "zeroth" and estimator != "zeroth":
            g, projected, est = estimate(v, sub, w, train, "zeroth")
            ev.sims += 2.0
        if not bool(jnp.all(jnp.isfinite(g))):
            rejected, last = rejected + 1, None
            stalled = which == "first"
            if stalled:  # the same at this design: back off from it
                skip_first, backoff = backoff, 2 * backoff
            ev.record(step=k, train=value, accepted=False, note="non-finite gradient",
                      **({"stalled": True} if stalled and until_stall else {}))  # fmt: skip
            save()
            continue
        normal = jnp.where(jnp.isfinite(est["chattering_grad"]), est["chattering_grad"], 0.0)
        level = step_target(chattering)
        v_new, state, new_value, n_ls, lr = update(v, state, g, jnp.asarray(value), inv, normal,
                                                   level)  # fmt: skip
        ev.sims += int(n_ls)
        new_value = float(new_value)
        ok = bool(jnp.all(jnp.isfinite(v_new))) and np.isfinite(new_value) and new_value < value
        if ok and float(target) > 0:  # the line search's value is the corrected design's
            (_, _, tv_new), simulated = ev.train_values(v_new)  # a trial: not simulated again
            tv_new = float(tv_new)
            moved = _corrected_design(v_new, tv_new, normal, level)
            # a moved design's chattering is its level, to second order (a Newton step)
            chattering = float(level) if moved is not v_new else tv_new
            v_new = _on_host(moved)
            ev.sims += simulated
        row = dict(step=k, estimator=which, alpha=est["alpha"], projected=bool(projected),
                   linesearch_steps=int(n_ls), step_scale=lr, accepted=ok,
                   exploded=exploded)  # fmt: skip
        for name in ("smooth_value", "chattering", "norm_first", "norm_zeroth",
                     "cos_first_zeroth"):  # fmt: skip
            if name in est:
                row[name] = est[name]
        for name in ("clipped", "zeroth_failed"):
            if name in est:
                row[name] = int(est[name])
        if ok:
            rejected, last = 0, None
            backoff = 1 if which == "first" else backoff
            v, value = v_new, new_value
            accepted += 1
            if tuner.how != "mean":  # the per-case values that weight the cases' gradients
                (j_cases, _, _), simulated = ev.train_values(v)
                w = aggregate_weights(j_cases, tuner.how, tuner.level)
                ev.sims += simulated
            if accepted % eval_every == 0:
                row["valid"] = ev.validate(v, value)
        elif which == "first":  # the FO gradient is kept while the design stays
            rejected += 1
            last = (g, projected, est)
            if rejected >= 2:  # not a descent direction of the exact loop: back off from it
                skip_first, backoff, stalled = backoff, 2 * backoff, True
        if float(lr) < min_step_scale:  # the line search's step has shrunk to nothing
            with jax.numpy_dtype_promotion("standard"):
                state = _on_host(opt.init(v))
            row["restarted"] = True
        row["train"] = value
        if stalled and until_stall:
            row["stalled"] = True
        ev.record(**row)
        save()
    if not ev.finished:
        if accepted % eval_every != 0:
            ev.validate(v, value)
        ev.finished = True
        save()
    return ev.result(), ev.history


def tune_cma(
    tuner: Tuner,
    gains: TunableGains,
    train: Case,
    valid: Case,
    *,
    budget_s: float | None = None,
    generations: int | None = None,
    sigma0: float = 0.3,
    popsize: int | None = None,
    mask: TunableGains | None = None,
    seed: int = 0,
    callback: Callable[[dict], None] | None = None,
    checkpoint: str | Path | None = None,
) -> tuple[TunableGains, list[dict]]:
    """Derivative-free baseline: CMA-ES (the `cma` package) on the exact objective of the
    training batch in the same unconstrained coordinates; each generation is one batched
    simulation of every candidate on every training case. Runs for `budget_s` seconds of wall
    time (at least one generation) or `generations`; the best training candidate is validated
    whenever it improves, and the best validated gains are returned. `checkpoint`: as in
    `tune_gradient` (the strategy is saved after every generation, with NumPy's global random
    state, which `cma` draws from)."""
    _check_budget(budget_s, generations, "generations")
    mask = tune_mask() if mask is None else mask
    ev = _Evaluator(tuner, gains, mask, train, valid, callback, checkpoint, "cma")
    d = ev.flat0.shape[0]
    popsize = popsize or 4 + int(3 * math.log(d))
    options = {"popsize": popsize, "seed": seed + 1, "verbose": -9}
    saved = ev.restore()
    if saved is None:
        es = cma.CMAEvolutionStrategy(np.asarray(ev.flat0), sigma0, options)
        best_train = ev.start()
        gen = 0
    else:
        es, best_train, gen = saved["es"], saved["best_train"], saved["gen"]
        np.random.set_state(saved["numpy_random"])

    def save(gen, best_train):
        ev.save(dict(es=es, best_train=best_train, gen=gen, numpy_random=np.random.get_state()))

    def tell(xs, fs):
        es.tell(xs, [float(f) if np.isfinite(f) else 1e30 for f in fs])

    if saved is None:
        save(gen, best_train)
    return _population_loop(ev, budget_s, generations, gen, best_train, es.ask, tell, save)


def tune_hybrid(
    tuner: Tuner,
    gains: TunableGains,
    train: Case,
    valid: Case,
    *,
    budget_s: float | None = None,
    steps: int | None = None,
    generations: int | None = None,
    sigma0: float = 0.1,
    popsize: int | None = None,
    mask: TunableGains | None = None,
    seed: int = 0,
    callback: Callable[[dict], None] | None = None,
    checkpoint: str | Path | None = None,
    **gradient_options,
) -> tuple[TunableGains, list[dict]]:
    """Gradients while they descend, CMA-ES from where they stall: `tune_gradient` with
    `until_stall` (the first back-off of its FO gradient ends it), then `tune_cma` started at
    its best validated design with step size `sigma0` in the same coordinates, for what is
    left of `budget_s` (or `generations`), on the same batches. The gradient phase takes
    `steps` and every other option of `tune_gradient` by keyword (`gradient_options`).

    Where the surrogate's gradient stops being a descent direction of the exact loop (the
    README's tuning section: late in a run the exact objective is rough at the scale of the
    line search's steps, and its tracking gradient is biased), a population method that
    samples at a larger scale still descends; started from the gradient's design it needs
    none of the generations that bring CMA-ES there from the paper's gains. The CMA-ES phase
    validates its starting design first, so the result is never worse on the validation
    batch than the gradient phase's. The history is the two phases' rows (`phase`), the
    second's wall time and simulations counted on from the first's. `checkpoint`: as in
    `tune_gradient`, one file per phase (``NAME.gradient.pkl``, ``NAME.cma.pkl``)."""
    _check_budget(budget_s, steps)
    _check_budget(None, generations, "generations")
    if budget_s is None and steps is None:
        raise ValueError("tune_hybrid needs budget_s or steps (the gradient phase's end)")
    check_range("sigma0", sigma0, low=0.0)
    files = {}
    if checkpoint is not None:
        checkpoint = Path(checkpoint)
        files = {p: checkpoint.with_name(f"{checkpoint.stem}.{p}{checkpoint.suffix}")
                 for p in ("gradient", "cma")}  # fmt: skip

    def phase(name, wall=0.0, sims=0.0):  # a row of the run: its phase, its time and sims
        return lambda row: dict(row, wall=row["wall"] + wall, sims=row["sims"] + sims,
                                phase=name)  # fmt: skip

    def report(mark):
        return None if callback is None else lambda row: callback(mark(row))

    g, first = tune_gradient(tuner, gains, train, valid, budget_s=budget_s, steps=steps,
                             mask=mask, seed=seed, callback=report(phase("gradient")),
                             checkpoint=files.get("gradient"), until_stall=True,
                             **gradient_options)  # fmt: skip
    first = [phase("gradient")(r) for r in first]
    wall, sims = first[-1]["wall"], first[-1]["sims"]
    left = None if budget_s is None else budget_s - wall
    if not first[-1].get("stalled", False) or (left is not None and left <= 0) or (
            left is None and generations is None):  # fmt: skip
        return g, first

    shifted = phase("cma", wall, sims)
    g, second = tune_cma(tuner, g, train, valid, budget_s=left, generations=generations,
                         sigma0=sigma0, popsize=popsize, mask=mask, seed=seed,
                         callback=report(shifted), checkpoint=files.get("cma"))  # fmt: skip
    return g, first + [shifted(r) for r in second]


def _population_loop(ev, budget_s, limit, count, best_train, ask, tell, save):
    """The loop of the population methods (CMA-ES, random search): each iteration simulates
    the candidates `ask()` on the training batch, passes their values to `tell(xs, fs)`,
    validates the best candidate when it improves on the best so far and calls
    `save(count, best_train)`; it runs until `_budget_left` says stop (`limit` iterations or
    `budget_s` seconds)."""
    while _budget_left(ev, budget_s, count, limit):
        count += 1
        xs = ask()
        fs = ev.population(np.stack(xs))
        tell(xs, fs)
        i = int(np.argmin(fs))
        row = dict(step=count, train=float(fs[i]),
                   failed_candidates=int(np.sum(~np.isfinite(fs))))  # fmt: skip
        if fs[i] < best_train:
            best_train = float(fs[i])
            row["valid"] = ev.validate(xs[i], best_train)
        ev.record(**row)
        save(count, best_train)
    ev.finished = True
    save(count, best_train)
    return ev.result(), ev.history


def tune_random(
    tuner: Tuner,
    gains: TunableGains,
    train: Case,
    valid: Case,
    *,
    budget_s: float | None = None,
    batches: int | None = None,
    sigma: float = 0.3,
    batch_size: int = 8,
    mask: TunableGains | None = None,
    seed: int = 0,
    callback: Callable[[dict], None] | None = None,
    checkpoint: str | Path | None = None,
) -> tuple[TunableGains, list[dict]]:
    """Random search: candidates drawn around the starting gains, $\\theta_0 + \\sigma Z$ in the
    unconstrained coordinates, simulated `batch_size` at a time on the training batch; the
    best is validated whenever it improves. Runs for `budget_s` seconds (at least one batch)
    or `batches`. `checkpoint`: as in `tune_gradient`."""
    _check_budget(budget_s, batches, "batches")
    mask = tune_mask() if mask is None else mask
    ev = _Evaluator(tuner, gains, mask, train, valid, callback, checkpoint, "random")
    saved = ev.restore()
    if saved is None:
        rng = np.random.default_rng(seed + 2)
        best_train = ev.start()
        b = 0
    else:
        rng, best_train, b = saved["rng"], saved["best_train"], saved["b"]

    def save(b, best_train):
        ev.save(dict(rng=rng, best_train=best_train, b=b))

    def ask():
        return np.asarray(ev.flat0)[None] + sigma * rng.standard_normal((batch_size, ev.flat0.size))

    if saved is None:
        save(b, best_train)
    return _population_loop(ev, budget_s, batches, b, best_train, ask, lambda xs, fs: None, save)


# --------------------------------------------------------------------------------------
# Studies: training, validation and held-out batches from a Monte Carlo study file
# --------------------------------------------------------------------------------------
# key: (type, allowed choices or (low, low_inclusive), high)
TUNING_KEYS = {
    "train_cases": (int, (1, True), None),
    "valid_cases": (int, (1, True), None),
    "test_cases": (int, (1, True), None),
    "test_seed_offset": (int, (1, True), None),
    "method_seed": (int, (0, True), None),
    "budget_s": (float, (0.0, False), None),
    "steps": (int, (1, True), None),
    "step_size": (float, (0.0, False), None),
    "estimator": (str, ESTIMATORS, None),
    "zeroth_order_sigma": (float, (0.0, False), None),
    "gradient_clip": (float, (1.0, True), None),
    "chattering_correction": (float, (0.0, True), 1.0),
    "eval_every": (int, (1, True), None),
    "smoothing": (float, (0.0, False), None),
    "smoothing_mode": (str, SMOOTHING_MODES, None),
    "segment": (int, (1, True), None),
    "aggregate": (str, AGGREGATES, None),
    "level": (float, (0.0, True), 1.0),
    "mode": (str, GRADIENT_MODES, None),
    "per_axis": (bool, None, None),
    "methods": (list, METHODS, None),
    "cma_popsize": (int, (2, True), None),
    "cma_sigma": (float, (0.0, False), None),
    "hybrid_sigma": (float, (0.0, False), None),
    "random_sigma": (float, (0.0, False), None),
    "random_batch": (int, (1, True), None),
    "w_tracking": (float, (0.0, True), None),
    "w_estimation": (float, (0.0, True), None),
    "w_effort": (float, (0.0, True), None),
    "w_chattering": (float, (0.0, True), None),
    "w_failure": (float, (0.0, True), None),
    "settle": (float, (0.0, True), None),
    "chattering_ratio": (float, (0.0, True), None),
    "chattering_penalty": (float, (0.0, True), None),
    "front_ratios": (list, None, None),
    "tune": (list, TUNABLE, None),
}
TUNING_DEFAULTS = dict(
    train_cases=128, valid_cases=64, test_cases=256, test_seed_offset=1000, method_seed=None,
    budget_s=300.0,
    steps=None, step_size=0.5, estimator="first", zeroth_order_sigma=0.05, gradient_clip=1e3,
    chattering_correction=0.998, eval_every=1, smoothing=100.0, smoothing_mode="relative",
    segment=None, aggregate="mean", level=0.9, mode="reverse", per_axis=False,
    methods=["gradient", "cma", "random"], cma_popsize=None, cma_sigma=0.3, hybrid_sigma=0.1,
    random_sigma=0.3, random_batch=8, w_tracking=1.0, w_estimation=0.0, w_effort=0.0,
    w_chattering=0.0, w_failure=10.0, settle=2.0, chattering_ratio=1.2, chattering_penalty=1.0,
    front_ratios=[1.0, 1.2, 1.5, 2.0], tune=["gamma", "alpha", "position_poles", "yaw_poles"],
)  # fmt: skip


def parse_tuning(text: str):
    """Split a tuning file into its `[tuning]` table (validated, defaults filled in) and the
    Monte Carlo study (the rest, parsed and validated by `parse_study`)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"tuning file is not valid TOML: {exc}") from exc
    table = doc.pop("tuning", None)
    if table is None:
        raise ValueError("the tuning file has no [tuning] table (see sweeps/tuning.toml)")
    if not isinstance(table, dict):
        raise ValueError("[tuning] must be a table")
    opts = dict(TUNING_DEFAULTS)
    for key, value in table.items():
        if key not in TUNING_KEYS:
            raise ValueError(f"tuning.{key}: unknown key; allowed: {sorted(TUNING_KEYS)}")
        typ, lo, hi = TUNING_KEYS[key]
        if typ is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, typ) or (typ is not bool and isinstance(value, bool)):
            raise ValueError(f"tuning.{key}: must be {typ.__name__}; got {value!r}")
        if key == "front_ratios":
            if not value or not all(isinstance(r, (int, float)) and r > 0 for r in value):
                raise ValueError(
                    f"tuning.front_ratios: must be a list of numbers > 0; got {value!r}"
                )
        elif typ in (str, list):
            items = value if typ is list else [value]
            if not items or any(v not in lo for v in items):
                raise ValueError(f"tuning.{key}: must be among {list(lo)}; got {value!r}")
        elif typ is not bool:
            check_range(f"tuning.{key}", value, low=lo[0], low_inclusive=lo[1], high=hi)
        opts[key] = value
    return opts, parse_study(_dump_toml(doc))


def _dump_toml(doc: dict) -> str:
    """Minimal TOML writer for the study tables (numbers, strings, lists, inline tables)."""

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + "}"
        raise ValueError(f"cannot write {v!r} as TOML")

    lines: list[str] = []

    def table(prefix, d):
        scalars = {k: v for k, v in d.items() if not (isinstance(v, dict) and _is_table(v))}
        subs = {k: v for k, v in d.items() if isinstance(v, dict) and _is_table(v)}
        if prefix and scalars:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {val(v)}")
        for k, v in subs.items():
            table(f"{prefix}.{k}" if prefix else k, v)

    table("", doc)
    return "\n".join(lines) + "\n"


def _is_table(d: dict) -> bool:
    """A nested TOML table (as opposed to an inline distribution like {dist = ...})."""
    return "dist" not in d and "grid" not in d and "value" not in d


def split_indices(study, n: int, offset: int = 0) -> np.ndarray:
    """`n` case indices spread evenly over the study's grid points (both readings of a
    reading grid, say): cases `offset .. offset + n/P - 1` of each of the `P` points."""
    p = study.n_points
    if n % p:
        raise ValueError(f"{n} cases cannot be split evenly over the study's {p} grid points")
    per = n // p
    if offset + per > study.cases:
        raise ValueError(f"study.cases must be >= {offset + per} (cases per grid point needed)")
    return np.concatenate([q * study.cases + offset + np.arange(per) for q in range(p)])


def study_batch(study, indices, plant=None) -> tuple[ClosedLoop, Case, SimulationConfig]:
    """The design, the stacked cases and the config of the cases `indices` of a Monte Carlo
    `study`. Cases of several compiled groups are joined when the groups differ only in what
    a case holds as data (the sinusoid reading); the design and the simulation settings must
    be the same for every case. `plant`: None, or a function `plant(quadrotor, inputs) ->
    AbstractPlant` that replaces each case's true plant, as in `run_study`."""
    idx = np.asarray(indices, dtype=np.int64)
    groups = idx // study.cases_per_group
    loops, cases, config = [], [], None
    for g in np.unique(groups):
        statics = study.groups()[int(g)]
        inputs = sample_inputs(study, idx[groups == g])
        feed = {k: jnp.asarray(v) for k, v in inputs.items() if k != "grid_point"}
        lp, cs = jax.vmap(lambda s_, st=statics: build_case(study.terms, st, s_, plant=plant))(
            feed
        )  # fmt: skip
        cfg = dataclasses.replace(group_config(statics, gradients=True), log_every=1)
        if config is not None and cfg != config:
            raise ValueError("tuning: the study's groups differ in their simulation settings")
        config = cfg
        loops.append(lp)
        cases.append(cs)
    static = eqx.partition(loops[0], eqx.is_array)[1]
    for lp in loops[1:]:
        if eqx.partition(lp, eqx.is_array)[1] != static:
            raise ValueError("tuning: the study's groups differ in the loop's options; tune "
                             "one design (fix loop.* and metrics.*)")  # fmt: skip
    arrays = [eqx.partition(lp, eqx.is_array)[0] for lp in loops]
    joined = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *arrays)
    for leaf in jax.tree_util.tree_leaves(joined):
        if not np.allclose(np.asarray(leaf), np.asarray(leaf)[:1]):
            raise ValueError("tuning: the study varies the design (nominal, gains or loop "
                             "options) between cases; keep them fixed")  # fmt: skip
    loop = eqx.combine(jax.tree_util.tree_map(lambda a: a[0], joined), static)
    case = jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *cases)
    return loop, case, config


def held_out_table(
    rows: dict[str, CaseMetrics], reference: str = "paper"
) -> tuple[list[dict], str]:
    """p50/p95 of RMS tracking error, peak error, RMS estimation error, chattering, and the
    failure rate, per design, with the ratios to the `reference` design (p95 RMS error: how
    many times better; chattering: mean total variation over the reference's); as rows and
    as a Markdown table."""
    out = []
    for name, m in rows.items():
        rms = np.sqrt(np.asarray(m.mse_tracking))
        peak = np.asarray(m.peak_tracking)
        est = np.sqrt(np.asarray(m.mse_estimation))
        tv = np.asarray(m.chattering)
        fail = np.asarray(m.failed)
        out.append(dict(
            design=name,
            rms_p50=float(np.percentile(rms, 50)), rms_p95=float(np.percentile(rms, 95)),
            peak_p50=float(np.percentile(peak, 50)), peak_p95=float(np.percentile(peak, 95)),
            est_p50=float(np.percentile(est, 50)), est_p95=float(np.percentile(est, 95)),
            tv_p50=float(np.percentile(tv, 50)), tv_p95=float(np.percentile(tv, 95)),
            tv_mean=float(np.mean(tv)), failure_rate=float(np.mean(fail)), n=int(fail.size),
        ))  # fmt: skip
    ref = next((r for r in out if r["design"] == reference), out[0])
    for r in out:
        r["rms_p95_gain"] = ref["rms_p95"] / r["rms_p95"]
        r["chattering_ratio"] = r["tv_mean"] / ref["tv_mean"]
    head = ("| design | RMS err p50 [m] | RMS err p95 [m] | p95 gain | peak p95 [m] | "
            "est. err p95 | TV(F) p50 [N/s] | TV(F) p95 [N/s] | TV / paper | failures |")
    md = [head, "|" + "---|" * 10]
    for r in out:
        md.append(
            f"| {r['design']} | {r['rms_p50']:.3e} | {r['rms_p95']:.3e} | "
            f"{r['rms_p95_gain']:.2f}x | {r['peak_p95']:.3e} | {r['est_p95']:.3e} | "
            f"{r['tv_p50']:.1f} | {r['tv_p95']:.1f} | {r['chattering_ratio']:.3f} | "
            f"{r['failure_rate']:.3f} (n={r['n']}) |"
        )
    return out, "\n".join(md)


@dataclasses.dataclass
class TuningProblem:
    """A tuning file made concrete: options, the base design, the training, validation and
    held-out batches, the config, the objective weights and the starting gains."""

    opts: dict
    study: object
    base: ClosedLoop
    train: Case
    valid: Case
    test: Case
    config: SimulationConfig
    weights: ObjectiveWeights
    start: TunableGains
    mask: TunableGains
    paper_chattering: float

    def tuner(self, weights: ObjectiveWeights | None = None) -> Tuner:
        o = self.opts
        return Tuner(base=self.base, config=self.config, weights=weights or self.weights,
                     how=o["aggregate"], level=o["level"], smoothing=o["smoothing"],
                     smoothing_mode=o["smoothing_mode"], segment=o["segment"],
                     mode=o["mode"])  # fmt: skip

    def with_ratio(self, ratio: float) -> ObjectiveWeights:
        """The weights with the chattering limit at `ratio` times the paper's."""
        return dataclasses.replace(self.weights, chattering_limit=ratio * self.paper_chattering)


def _read_tuning_file(path) -> str:
    try:
        return Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ValueError(f"cannot read the tuning file {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ValueError(f"the tuning file {path} is not UTF-8 text") from None


def tuning_problem(path: str | Path, *, devices=None, plant=None,
                   **overrides) -> TuningProblem:  # fmt: skip
    """Read a tuning file (options overridden by keyword, None leaving one as it is) and build
    its batches: training and validation cases from the study's seed, held-out cases from
    another seed, spread evenly over the study's grid points, each laid out over `devices`
    (default: every local device; `shard_cases`). `plant`: None, or a function
    `plant(quadrotor, inputs) -> AbstractPlant` of each case's sampled `Quadrotor` and
    inputs, as in `run_study`: the designs are tuned on that true plant instead."""
    text = _read_tuning_file(path)
    opts, study = parse_tuning(text)
    for k, v in overrides.items():
        if v is not None:
            opts[k] = v
    n_tr, n_va, n_te = opts["train_cases"], opts["valid_cases"], opts["test_cases"]
    base, train, config = study_batch(study, split_indices(study, n_tr), plant)
    _, valid, _ = study_batch(study, split_indices(study, n_va, offset=n_tr // study.n_points),
                              plant)  # fmt: skip
    per_point = -(-n_te // study.n_points)
    test_study = dataclasses.replace(study, seed=study.seed + opts["test_seed_offset"],
                                     cases=max(study.cases, per_point))  # fmt: skip
    _, test, _ = study_batch(test_study, split_indices(test_study, n_te), plant)
    if opts["settle"] >= config.duration:
        raise ValueError(f"tuning.settle ({opts['settle']:g} s) must be below the duration "
                         f"({config.duration:g} s)")  # fmt: skip
    start = TunableGains.paper()
    if opts["per_axis"]:
        start = start.per_axis()
    mask = tune_mask(**{k: (k in opts["tune"]) for k in TUNABLE})
    weights = ObjectiveWeights(
        tracking=opts["w_tracking"], estimation=opts["w_estimation"], effort=opts["w_effort"],
        chattering=opts["w_chattering"], failure=opts["w_failure"], settle=opts["settle"],
        chattering_penalty=opts["chattering_penalty"],
    )  # fmt: skip
    metrics = eqx.filter_jit(batch_metrics, compiler_options=backend_compiler_options())
    ref = metrics(TunableGains.paper().apply(base), train, config, opts["settle"], None, False)
    if bool(np.any(np.asarray(ref.failed))):
        raise ValueError(
            "the paper's gains fail on some training cases: the study is outside the design's "
            "reach (reduce the disturbances or initial errors)"
        )
    paper_tv = float(np.mean(np.asarray(ref.chattering)))
    limit = opts["chattering_ratio"] * paper_tv if opts["chattering_ratio"] > 0 else 0.0
    weights = dataclasses.replace(weights, chattering_limit=limit)
    train, valid, test = (shard_cases(c, devices) for c in (train, valid, test))
    return TuningProblem(opts=opts, study=study, base=base, train=train, valid=valid, test=test,
                         config=config, weights=weights, start=start, mask=mask,
                         paper_chattering=paper_tv)  # fmt: skip


def run_methods(problem: TuningProblem, *, weights: ObjectiveWeights | None = None,
                progress: bool = True, out: Path | None = None) -> dict:  # fmt: skip
    """Tune by every method of the problem's options, each for the same wall-time budget,
    and compare them with the paper's gains on the held-out cases (exact loop). With `out`,
    each method's gains (`gains_METHOD.json`) and history (`history_METHOD.json`) are
    written as soon as it finishes (the paper's gains, `gains_paper.json`, at the end), and
    its state after every iteration to
    `checkpoint_METHOD.pkl` (the `checkpoint` of `tune_gradient`); a method whose checkpoint
    exists continues from it (a finished one returns its result at once), so a rerun into
    the same `out` loses nothing of an interrupted one. The methods' own random streams
    (CMA-ES's sampling, random search, the ZO directions) are seeded by `method_seed`, by
    default the study's seed: another `method_seed` repeats a comparison on the same cases."""
    o = problem.opts
    tuner = problem.tuner(weights)
    seed = problem.study.seed if o["method_seed"] is None else o["method_seed"]
    common = dict(mask=problem.mask, seed=int(seed), budget_s=o["budget_s"])
    runs = {}

    def say(tag):
        def cb(row):
            if progress:
                print(f"  [{tag}] " + ", ".join(
                    f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()
                ), flush=True)  # fmt: skip

        return cb

    gradient = dict(steps=o["steps"], step_size=o["step_size"], estimator=o["estimator"],
                    sigma=o["zeroth_order_sigma"], clip=o["gradient_clip"],
                    correction=o["chattering_correction"], eval_every=o["eval_every"])  # fmt: skip
    for method in o["methods"]:
        common["checkpoint"] = None if out is None else out / f"checkpoint_{method}.pkl"
        if method == "gradient":
            g, hist = tune_gradient(tuner, problem.start, problem.train, problem.valid,
                                    callback=say(method), **gradient, **common)  # fmt: skip
        elif method == "hybrid":
            g, hist = tune_hybrid(tuner, problem.start, problem.train, problem.valid,
                                  sigma0=o["hybrid_sigma"], popsize=o["cma_popsize"],
                                  callback=say(method), **gradient, **common)  # fmt: skip
        elif method == "cma":
            g, hist = tune_cma(
                tuner, problem.start, problem.train, problem.valid, sigma0=o["cma_sigma"],
                popsize=o["cma_popsize"], callback=say(method), **common,
            )  # fmt: skip
        else:
            g, hist = tune_random(
                tuner, problem.start, problem.train, problem.valid, sigma=o["random_sigma"],
                batch_size=o["random_batch"], callback=say(method), **common,
            )  # fmt: skip
        # the method's own wall time (a resumed method's includes the time before the pause)
        runs[method] = dict(gains=g, history=hist, wall_s=hist[-1]["wall"])
        if out is not None:
            save_gains(g, out / f"gains_{method}.json")
            (out / f"history_{method}.json").write_text(json.dumps(hist, indent=1))

    @eqx.filter_jit(compiler_options=backend_compiler_options())
    def evaluate(g, base, cases):
        return batch_metrics(g.apply(base), cases, problem.config, o["settle"], None, False)

    designs = {"paper": TunableGains.paper(), **{m: r["gains"] for m, r in runs.items()}}
    if out is not None:  # the methods' were written as each finished
        save_gains(designs["paper"], out / "gains_paper.json")
    metrics = {name: evaluate(g, problem.base, problem.test) for name, g in designs.items()}
    rows, md = held_out_table(metrics)
    w = weights or problem.weights
    limit_ratio = w.chattering_limit / problem.paper_chattering if w.chattering_limit else None
    for r in rows:
        r["meets_chattering_limit"] = bool(
            limit_ratio is None or r["chattering_ratio"] <= limit_ratio * (1 + 1e-9)
        )
    return dict(runs=runs, held_out=rows, table=md, designs=designs,
                chattering_limit_ratio=limit_ratio)  # fmt: skip


RUN_FILE = "run.json"
"""The record of a tuning run in its output directory: the tuning file, the overrides and the
process's XLA settings (`_xla_settings`)."""


def _xla_settings() -> dict:
    """The XLA settings of this process that a tuning run depends on: multi-output fusion
    (`multi_output_fusion`), which also picks the plant solver of ``simulation.solver =
    "auto"`` (`group_config`), so a run resumes only with the setting it started with."""
    return {"multi_output_fusion": multi_output_fusion()}


def _tuning_outputs(out: Path) -> list[Path]:
    if not out.is_dir():
        return []
    names = (RUN_FILE, "tuning.json", "comparison.md", "front.json")
    return sorted(p for p in out.iterdir() if p.name in names or p.name.startswith(
        ("gains_", "history_", "checkpoint_", "convergence.", "front.", "ratio_")))  # fmt: skip


def _run_differences(out: Path, record: dict) -> list[str]:
    """What differs between the run recorded in ``OUT/run.json`` and `record` (the tuning
    file's keys, and the overrides as ``--NAME``)."""
    old = json.loads((out / RUN_FILE).read_text())
    changed = study_differences(old["tuning_file"], record["tuning_file"])
    changed += value_differences(old["overrides"], record["overrides"], prefix="--")
    # the process's XLA settings (a run recorded before they were kept ran without the fusion)
    before = {"multi_output_fusion": False}
    return changed + value_differences(old.get("xla", before), record["xla"], "XLA ")


def _same_run(out: Path, record: dict) -> bool:
    try:
        return not _run_differences(out, record)
    except (ValueError, KeyError, TypeError):  # a run.json that cannot be read
        return False


def prepare_tuning_output(path: str | Path, out: str | Path, resume: bool = False,
                          force: bool = False, **overrides) -> None:  # fmt: skip
    """Check the tuning file and the output directory of a tuning run before any work: a
    directory that holds a run is refused unless `resume` (which requires the same tuning
    file, compared by value, and the same overrides, naming the keys that differ) or `force`
    (which removes it). A run that ended before its first result (only its ``run.json``) holds
    nothing to keep: it is resumed with `resume` and the same file, and otherwise replaced.

    `force` also removes the command's compilation cache (``OUT/jax_cache``, kept by the
    command line): its programs serve the resumption of an interrupted run, and a new run
    whose programs were loaded instead of compiled would give its methods more of their
    wall-time budgets than the first run had, the gradient (the largest program) most."""
    out = check_output_dir(out, "--out")
    text = _read_tuning_file(path)
    parse_tuning(text)  # a file with a bad key or value is refused before anything is written
    record = dict(tuning_file=text, overrides={k: v for k, v in overrides.items() if v is not None},
                  xla=_xla_settings())  # fmt: skip
    existing = _tuning_outputs(out)
    if [p.name for p in existing] == [RUN_FILE] and not (resume and _same_run(out, record)):
        # a run that ended before its first result (an error while its batches were built, an
        # interrupt while compiling) has nothing to keep: a new run replaces it as `force`
        # does, its compiled programs included
        force = True
    if force:
        shutil.rmtree(out / COMPILE_CACHE, ignore_errors=True)
    if existing and force:
        for p in existing:
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    elif existing and not resume:
        raise ValueError(f"{out} holds a tuning run; use --resume to continue it or --force to "
                         "start over")  # fmt: skip
    elif existing:
        if not (out / RUN_FILE).exists():
            raise ValueError(f"{out} holds no {RUN_FILE} to resume from; use --force to start "
                             "over")  # fmt: skip
        changed = _run_differences(out, record)
        if changed:
            raise ValueError(
                f"{out} holds a different tuning run: {', '.join(changed[:5])}"
                f"{' and more' if len(changed) > 5 else ''} differ; use another --out or --force"
            )
    out.mkdir(parents=True, exist_ok=True)
    if not (out / RUN_FILE).exists():
        (out / RUN_FILE).write_text(json.dumps(record, indent=1))


def run_tuning(path: str | Path, out: str | Path, *, progress: bool = True, resume: bool = False,
               force: bool = False, plant=None, **overrides) -> dict:  # fmt: skip
    """The whole tuning study of a file: every method of `tuning.methods` (gradient, CMA-ES,
    random search, the hybrid of gradients and CMA-ES) from the paper's gains for the same
    wall-time budget, then a held-out exact-loop comparison with the paper's gains on cases
    drawn with another seed. Writes the gains files, `tuning.json` (options, histories,
    held-out rows), `comparison.md` and the convergence plots (against wall time and
    simulations) to `out`, and every method's checkpoint as it goes (`run_methods`): `resume`
    continues an interrupted run (`prepare_tuning_output`). `plant`: a true plant of one's own
    (`tuning_problem`); a resumed run must be given the same one."""
    out = Path(out)
    prepare_tuning_output(path, out, resume, force, **overrides)
    t0 = time.perf_counter()
    problem = tuning_problem(path, plant=plant, **overrides)
    setup_s = time.perf_counter() - t0
    result = run_methods(problem, progress=progress, out=out)
    summary = _summary(problem, result, setup_s, time.perf_counter() - t0)
    (out / "tuning.json").write_text(json.dumps(summary, indent=1))
    (out / "comparison.md").write_text(result["table"] + "\n")
    plot_convergence({m: r["history"] for m, r in result["runs"].items()}, out / "convergence")
    if progress:
        print(result["table"])
    return summary


def _summary(problem, result, setup_s, total_s) -> dict:
    n_tuned = jax.flatten_util.ravel_pytree(eqx.partition(problem.start, problem.mask)[0])[0]
    return dict(
        options=dict(problem.opts), n_tuned=int(n_tuned.size),
        paper_chattering=problem.paper_chattering,
        chattering_limit_ratio=result["chattering_limit_ratio"], setup_s=setup_s,
        total_s=total_s, wall_s={m: r["wall_s"] for m, r in result["runs"].items()},
        xla=_xla_settings(), plant_solver=type(problem.config.solver).__name__,
        histories={m: r["history"] for m, r in result["runs"].items()},
        held_out=result["held_out"],
        gains={name: g.to_dict() for name, g in result["designs"].items()},
    )  # fmt: skip


def run_front(path: str | Path, out: str | Path, *, ratios=None, progress: bool = True,
              resume: bool = False, force: bool = False, plant=None,
              **overrides) -> dict:  # fmt: skip
    """The trade-off front: the tuning study at several chattering budgets (`ratios` times
    the paper's, default `tuning.front_ratios`), each in `out/ratio_R/`; plots held-out p95
    RMS tracking error against the chattering for the paper's gains and every method.
    `resume`, `force` and `plant` as in `run_tuning`."""
    out = Path(out)
    prepare_tuning_output(path, out, resume, force, ratios=ratios, **overrides)
    problem = tuning_problem(path, plant=plant, **overrides)
    ratios = list(ratios or problem.opts["front_ratios"])
    points = []
    for r in ratios:
        sub = out / f"ratio_{r:g}"
        sub.mkdir(parents=True, exist_ok=True)
        if progress:
            print(f"chattering budget {r:g}x the paper's", flush=True)
        t0 = time.perf_counter()
        result = run_methods(problem, weights=problem.with_ratio(r), progress=progress, out=sub)
        (sub / "comparison.md").write_text(result["table"] + "\n")
        summary = _summary(problem, result, 0.0, time.perf_counter() - t0)
        (sub / "tuning.json").write_text(json.dumps(summary, indent=1))
        plot_convergence({m: x["history"] for m, x in result["runs"].items()}, sub / "convergence")
        points.append(dict(ratio=r, held_out=result["held_out"]))
    (out / "front.json").write_text(json.dumps(points, indent=1))
    plot_front(points, out / "front")
    return dict(points=points)


def plot_convergence(histories: dict[str, list[dict]], stem) -> list[str]:
    """Exact training objective (best so far) and validation objective of each method,
    against wall time and against closed-loop batch simulations."""
    fig, axes = new_figure(1, 3, figsize=(13, 3.8))
    for name, hist in histories.items():
        train = np.minimum.accumulate([r["train"] for r in hist])
        for ax, xkey in ((axes[0], "wall"), (axes[1], "sims")):
            ax.plot([r[xkey] for r in hist], train, marker=".", label=name)
        rows = [r for r in hist if "valid" in r]
        axes[2].plot([r["wall"] for r in rows], np.minimum.accumulate([r["valid"] for r in rows]),
                     marker="o", label=name)  # fmt: skip
    axes[0].set_xlabel("wall time [s]")
    axes[1].set_xlabel("closed-loop batch simulations (training batch equivalents)")
    axes[2].set_xlabel("wall time [s]")
    axes[0].set_ylabel("exact training objective (best so far)")
    axes[2].set_ylabel("exact validation objective (best so far)")
    for ax in axes:
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
    axes[0].legend()
    fig.suptitle("gain tuning: convergence at equal wall time")
    return save_figure(fig, str(stem))


def plot_front(points: list[dict], stem) -> list[str]:
    """Held-out p95 RMS tracking error against the mean chattering (over the paper's), per
    method, one point per chattering budget (`front_figure`), saved as `stem`.png/.pdf."""
    return save_figure(front_figure(points), str(stem))


def front_figure(points: list[dict]):
    """The figure of `plot_front`: each point labelled with its budget; budgets at which a
    method ends on the same design share one label."""
    fig, ax = new_figure(figsize=(6, 4.2))
    names = [r["design"] for r in points[0]["held_out"]]
    for j, name in enumerate(names):
        rows = [next(r for r in p["held_out"] if r["design"] == name) for p in points]
        xs = [r["chattering_ratio"] for r in rows]
        ys = [r["rms_p95"] for r in rows]
        if name == "paper":
            ax.plot(xs[:1], ys[:1], "k*", markersize=12, label="paper")
            continue
        line = ax.plot(xs, ys, marker="o", label=name)[0]
        # one label per distinct design: budgets that end on the same design share it (two
        # labels drawn over each other read as another number); the methods' labels sit on
        # alternate sides of their points, since their fronts can meet
        below = j % 2 == 1
        labels: dict[tuple[float, float], list[str]] = {}
        for p, x, y in zip(points, xs, ys, strict=True):
            labels.setdefault((x, y), []).append(f"{p['ratio']:g}")
        for (x, y), budgets in labels.items():
            ax.annotate(", ".join(budgets), (x, y), textcoords="offset points",
                        xytext=(4, -10 if below else 4), fontsize=7,
                        color=line.get_color())  # fmt: skip
    ax.set_xlabel("held-out mean rotor-force total variation / paper's")
    ax.set_ylabel("held-out p95 RMS tracking error [m]")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend()
    ax.set_title("trade-off front (labels: chattering budget)")
    return fig
