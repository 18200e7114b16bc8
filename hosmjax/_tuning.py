r"""Differentiable gain tuning through the simulated closed loop.

The tuned design is a `TunableGains` pytree in unconstrained coordinates, so that every
candidate is admissible by construction:

$$\gamma_i = e^{g_i},\quad \alpha_j = e^{a_j},\quad T_f = e^{\tau},\quad
p_k = -e^{\rho_k}\ \text{(closed-loop poles)},$$

and the controller gains $\lambda$ are the coefficients of $\prod_k (s - p_k)$ (Hurwitz
for every candidate). Which gains are tuned and which are frozen is a boolean pytree of the
same structure (`eqx.partition`).

The objective of a case over the horizon $[0, T]$, after a settling window $t_s$, is

$$J = w_e \frac{1}{T - t_s}\int_{t_s}^{T} \|e_{xyz}\|^2 dt
 + w_o \frac{1}{T}\int_0^T \|\hat x_{1,2} - x_{1,2}\|^2 dt
 + w_u \frac{1}{T}\int_0^T \|\bar u\|^2 dt + w_c\, \mathrm{TV}(F)/T + w_f\, \phi,$$

($\mathrm{TV}(F) = \sum_k \|F_{k+1} - F_k\|_1$ the rotor forces' total variation, $\phi$ the
fraction of the horizon lost to a failure), aggregated over the batch by the mean, the
CVaR at level $\beta$ (mean of the worst $1 - \beta$ fraction) or a smooth maximum
$\kappa \log \frac1N \sum e^{J_i/\kappa}$.

The exact loop has `sign` and $|\cdot|^p$ terms whose pathwise derivative ignores the
switching; gradients are therefore taken through the observer's smooth surrogate of width
`smoothing` (`HOSMObserver.smoothing`), and every candidate is *evaluated* on the exact loop.
Memory on long horizons is bounded by rematerialisation: the horizon is cut into segments,
each wrapped in `jax.checkpoint`, so the backward pass stores one carry per segment and
recomputes one segment at a time.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, ArrayLike, Float

from ._compile import backend_compiler_options
from ._controller import ControllerGains, poly_from_poles
from ._observer import HOSMObserver
from ._simulation import (
    STATUS_OK,
    Case,
    ClosedLoop,
    SimulationConfig,
    control_step,
    initial_state,
    wind_process,
)
from ._validation import check_choice, check_range

AGGREGATES = ("mean", "cvar", "smoothmax")
GRADIENT_MODES = ("reverse", "forward")


def _log(x) -> Array:
    return jnp.log(jnp.asarray(x, jnp.float64))


class TunableGains(eqx.Module):
    r"""Observer and controller gains in unconstrained (log) coordinates.

    Build with `TunableGains.from_values(...)` or `TunableGains.paper()`; read back with the
    properties `gamma`, `alpha`, `filter_time_constant`, `position_poles`, `yaw_poles`.
    Only real closed-loop poles are represented.
    """

    log_gamma: Float[Array, "4"]
    log_alpha: Float[Array, "2"]
    log_filter_time_constant: Float[Array, ""]
    log_position_rates: Float[Array, "4"]
    log_yaw_rates: Float[Array, "2"]

    @classmethod
    def from_values(
        cls,
        gamma: ArrayLike = (3.0, 2.5, 1.5, 1.5),
        alpha: ArrayLike = (1.1, 1.1),
        filter_time_constant: float = 0.05,
        position_poles: ArrayLike = (-5.0,) * 4,
        yaw_poles: ArrayLike = (-5.0,) * 2,
    ) -> TunableGains:
        """From positive gains and negative real poles (ValueError otherwise)."""
        check_range("gamma", gamma, low=0.0)
        check_range("alpha", alpha, low=0.0)
        check_range("filter_time_constant", filter_time_constant, low=0.0)
        check_range("position_poles", position_poles, high=0.0)
        check_range("yaw_poles", yaw_poles, high=0.0)
        return cls(
            log_gamma=_log(gamma),
            log_alpha=_log(alpha),
            log_filter_time_constant=_log(filter_time_constant),
            log_position_rates=_log(-np.asarray(position_poles, np.float64)),
            log_yaw_rates=_log(-np.asarray(yaw_poles, np.float64)),
        )

    @classmethod
    def paper(cls) -> TunableGains:
        """The paper's gains: $\\gamma = (3, 2.5, 1.5, 1.5)$, $\\alpha = 1.1$, poles at -5."""
        return cls.from_values()

    @property
    def gamma(self):
        return jnp.exp(self.log_gamma)

    @property
    def alpha(self):
        return jnp.exp(self.log_alpha)

    @property
    def filter_time_constant(self):
        return jnp.exp(self.log_filter_time_constant)

    @property
    def position_poles(self):
        return -jnp.exp(self.log_position_rates)

    @property
    def yaw_poles(self):
        return -jnp.exp(self.log_yaw_rates)

    def apply(self, loop: ClosedLoop, smoothing: float = 0.0) -> ClosedLoop:
        """`loop` with these gains (and the observer's `smoothing` width)."""
        controller = ControllerGains(
            position=poly_from_poles(self.position_poles), yaw=poly_from_poles(self.yaw_poles)
        )
        observer = HOSMObserver(
            gamma=self.gamma,
            alpha=self.alpha,
            lipschitz=loop.observer.lipschitz,
            filter_time_constant=self.filter_time_constant,
            discretization=loop.observer.discretization,
            smoothing=smoothing,
        )
        return eqx.tree_at(lambda lp: (lp.controller, lp.observer), loop, (controller, observer))

    def to_dict(self) -> dict:
        """Plain values (JSON): gains, filter constant, poles and the resulting lambdas."""
        lam_p = poly_from_poles(self.position_poles)
        lam_y = poly_from_poles(self.yaw_poles)
        return {
            "gamma": np.asarray(self.gamma).tolist(),
            "alpha": np.asarray(self.alpha).tolist(),
            "filter_time_constant": float(self.filter_time_constant),
            "position_poles": np.asarray(self.position_poles).tolist(),
            "yaw_poles": np.asarray(self.yaw_poles).tolist(),
            "lambda_position": np.asarray(lam_p).tolist(),
            "lambda_yaw": np.asarray(lam_y).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> TunableGains:
        """Inverse of `to_dict` (the lambdas are recomputed from the poles)."""
        return cls.from_values(
            gamma=d["gamma"],
            alpha=d["alpha"],
            filter_time_constant=d["filter_time_constant"],
            position_poles=d["position_poles"],
            yaw_poles=d["yaw_poles"],
        )


def save_gains(gains: TunableGains, path: str | Path) -> Path:
    """Write `gains` as JSON (loadable by `load_gains`, and by the CLI's `--gains`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(gains.to_dict(), indent=2))
    return path


GAINS_KEYS = ("gamma", "alpha", "filter_time_constant", "position_poles", "yaw_poles")
"""The keys a gains file must hold (`TunableGains.to_dict` also writes the lambdas)."""
LOOP_GAINS_KEYS = ("gamma", "alpha", "filter_time_constant", "lambda_position", "lambda_yaw")
"""The values a closed loop takes from a gains record (`build_case(..., gains=...)`)."""


def load_gains(path: str | Path) -> TunableGains:
    """Read gains written by `save_gains` (ValueError naming the file if it cannot be read,
    is not JSON or lacks a key)."""
    try:
        d = json.loads(Path(path).read_text())
    except OSError as exc:
        raise ValueError(f"cannot read the gains file {path}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"gains file {path} is not valid JSON: {exc}") from None
    if not isinstance(d, dict):
        raise ValueError(f"gains file {path} must hold a JSON object")
    missing = set(GAINS_KEYS) - set(d)
    if missing:
        raise ValueError(f"gains file {path} lacks the keys {sorted(missing)}")
    return TunableGains.from_dict(d)


def resolve_gains(gains) -> tuple[TunableGains | None, str | None]:
    """Gains given as None, a `TunableGains`, a dict (`TunableGains.to_dict`) or the path of
    a gains file (`save_gains`, `hosmjax tune`); returns them and where they came from (the
    path as given, or a description)."""
    if gains is None:
        return None, None
    if isinstance(gains, TunableGains):
        return gains, "TunableGains object"
    if isinstance(gains, dict):
        missing = set(GAINS_KEYS) - set(gains)
        if missing:
            raise ValueError(f"gains dict lacks the keys {sorted(missing)}")
        return TunableGains.from_dict(gains), "dict"
    return load_gains(gains), str(gains)


def gains_record(gains, source: str | None = None) -> dict | None:
    """The plain record of `gains` (anything `resolve_gains` takes): `to_dict()` plus
    ``"source"``. It is a valid gains file itself (`load_gains` ignores ``source``)."""
    g, src = resolve_gains(gains)
    if g is None:
        return None
    return {**g.to_dict(), "source": src if source is None else source}


def same_gains(a: dict, b: dict, rtol: float = 1e-12) -> bool:
    """Whether two gains records hold the same gains (to `rtol`: a record read back and
    re-exported may differ in the last bit through the log coordinates)."""
    for k in GAINS_KEYS:
        x, y = np.asarray(a[k], np.float64), np.asarray(b[k], np.float64)
        if x.shape != y.shape or not np.allclose(x, y, rtol=rtol, atol=0.0):
            return False
    return True


def describe_gains(d: dict) -> str:
    """One line naming the gains of a record: gamma, alpha, filter constant, poles."""

    def vec(v):
        return "(" + ", ".join(f"{x:.6g}" for x in np.ravel(np.asarray(v, np.float64))) + ")"

    return (
        f"gamma = {vec(d['gamma'])}, alpha = {vec(d['alpha'])}, filter time constant "
        f"{float(d['filter_time_constant']):.6g} s, position poles {vec(d['position_poles'])}, "
        f"yaw poles {vec(d['yaw_poles'])}"
    )


def tune_mask(
    gamma: bool = True,
    alpha: bool = True,
    filter_time_constant: bool = False,
    position_poles: bool = True,
    yaw_poles: bool = True,
) -> TunableGains:
    """A boolean pytree saying which gains are tuned (True) and which are frozen."""
    return TunableGains(
        log_gamma=gamma, log_alpha=alpha, log_filter_time_constant=filter_time_constant,
        log_position_rates=position_poles, log_yaw_rates=yaw_poles,
    )  # fmt: skip


class ObjectiveWeights(eqx.Module):
    """Weights of the objective's terms (see the module docstring); all $\\ge 0$.

    `chattering_limit` [N/s] with `chattering_penalty` $w_p$ adds
    $w_p \\max(0, \\mathrm{TV}/T / \\text{limit} - 1)^2$: a soft constraint on the rotor
    forces' total variation per second (0: off)."""

    tracking: float = 1.0
    estimation: float = 0.0
    effort: float = 0.0
    chattering: float = 0.0
    failure: float = 10.0
    settle: float = 2.0
    chattering_limit: float = 0.0
    chattering_penalty: float = 0.0

    def __check_init__(self):
        for name in ("tracking", "estimation", "effort", "chattering", "failure", "settle",
                     "chattering_limit", "chattering_penalty"):
            check_range(f"ObjectiveWeights.{name}", getattr(self, name), low=0.0,
                        low_inclusive=True)  # fmt: skip


class CaseMetrics(eqx.Module):
    """Per-case metrics of a run (every field has the batch's shape)."""

    mse_tracking: Array  # mean squared position error after the settling window [m^2]
    peak_tracking: Array  # peak position error after the settling window [m]
    mse_estimation: Array  # mean squared position+velocity estimation error
    mean_effort: Array  # mean ||ubar||^2
    chattering: Array  # rotor-force total variation per second [N/s]
    failed: Array  # status != ok
    lost_fraction: Array  # fraction of the horizon after a failure


def run_metrics(
    loop: ClosedLoop,
    case: Case,
    config: SimulationConfig,
    settle: float = 2.0,
    segment: int = 200,
    checkpoint: bool = True,
) -> CaseMetrics:
    r"""Simulate one case and accumulate the tuning metrics on the fly (no trajectory kept).

    On a smoothed loop (`loop.observer.smoothing` $> 0$) the rotor forces' total variation
    uses the same width in a smooth $|\cdot|$. The horizon is scanned in segments of
    `segment` steps; with `checkpoint` each segment is
    rematerialised in the backward pass (`jax.checkpoint`), so reverse-mode memory is one
    carry per segment plus one segment's intermediates.
    """
    n = config.n_steps
    segment = math.gcd(n, segment)
    dt = config.dt
    process = wind_process(case, config)
    k_settle = int(round(settle / dt))
    eps = loop.observer.smoothing  # the smoothed loop also smooths |dF| in the total variation

    def step(c, k):
        carry, acc = c
        carry, out = control_step(loop, case, config, carry, k, False, process)
        e2 = jnp.sum(out.tracking_error[:3] ** 2)
        after = k >= k_settle
        ok = out.status == STATUS_OK
        acc = {
            "se": acc["se"] + jnp.where(after & ok, e2, 0.0),
            "peak": jnp.maximum(acc["peak"], jnp.where(after & ok, jnp.sqrt(e2), 0.0)),
            "est": acc["est"] + jnp.where(ok, jnp.sum(out.estimation_error**2), 0.0),
            "effort": acc["effort"] + jnp.where(ok, jnp.sum(out.inputs**2), 0.0),
            "tv": acc["tv"]
            + jnp.where((k > 0) & ok, jnp.sum(_abs(out.rotor_forces - acc["prev"], eps)), 0.0),
            "prev": out.rotor_forces,
        }
        return (carry, acc), None

    def seg(c, i):
        ks = i * segment + jnp.arange(segment)
        return jax.lax.scan(step, c, ks)[0], None

    if checkpoint:
        seg = jax.checkpoint(seg)
    zero = jnp.zeros((), jnp.float64)
    acc0 = {"se": zero, "peak": zero, "est": zero, "effort": zero, "tv": zero,
            "prev": jnp.zeros(4, jnp.float64)}  # fmt: skip
    (final, acc), _ = jax.lax.scan(seg, (initial_state(loop, case, process), acc0),
                                   jnp.arange(n // segment))  # fmt: skip
    duration = n * dt
    failed = final.status != STATUS_OK
    lost = jnp.where(failed, 1.0 - jnp.minimum(final.fail_time, duration) / duration, 0.0)
    return CaseMetrics(
        mse_tracking=acc["se"] / max(n - k_settle, 1),
        peak_tracking=acc["peak"],
        mse_estimation=acc["est"] / n,
        mean_effort=acc["effort"] / n,
        chattering=acc["tv"] / duration,
        failed=failed,
        lost_fraction=lost,
    )


def _abs(x, eps: float):
    """$|x|$, or its smooth surrogate $\\sqrt{x^2 + \varepsilon^2} - \varepsilon$ when
    $\varepsilon > 0$."""
    if eps > 0.0:
        return jnp.sqrt(x * x + eps * eps) - eps
    return jnp.abs(x)


def case_objective(m: CaseMetrics, w: ObjectiveWeights) -> Array:
    """The per-case objective $J$ from its metrics."""
    return (
        w.tracking * m.mse_tracking
        + w.estimation * m.mse_estimation
        + w.effort * m.mean_effort
        + w.chattering * m.chattering
        + w.failure * m.lost_fraction
        + (
            w.chattering_penalty * jnp.maximum(m.chattering / w.chattering_limit - 1.0, 0.0) ** 2
            if w.chattering_limit > 0
            else 0.0
        )
    )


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


def batch_metrics(loop, cases, config, settle=2.0, segment=200, checkpoint=True) -> CaseMetrics:
    """`run_metrics` vmapped over a batch of cases (same design)."""
    return jax.vmap(lambda c: run_metrics(loop, c, config, settle, segment, checkpoint))(cases)


class Tuner(eqx.Module):
    """The tuning problem: base design, training batch, config, weights and aggregate."""

    base: ClosedLoop
    config: SimulationConfig = eqx.field(static=True)
    weights: ObjectiveWeights = eqx.field(static=True)
    how: str = eqx.field(static=True, default="mean")
    level: float = eqx.field(static=True, default=0.9)
    smoothing: float = eqx.field(static=True, default=1e-2)
    segment: int = eqx.field(static=True, default=200)
    mode: str = eqx.field(static=True, default="reverse")

    def __check_init__(self):
        check_choice("Tuner.how", self.how, AGGREGATES)
        check_choice("Tuner.mode", self.mode, GRADIENT_MODES)
        check_range("Tuner.smoothing", self.smoothing, low=0.0)

    def loss(self, gains: TunableGains, cases: Case, smooth: bool = True) -> Array:
        """The aggregated objective; the smoothed loop when `smooth`, else the exact one."""
        loop = gains.apply(self.base, self.smoothing if smooth else 0.0)
        checkpoint = smooth and self.mode == "reverse"
        m = batch_metrics(loop, cases, self.config, self.weights.settle, self.segment, checkpoint)
        return aggregate(case_objective(m, self.weights), self.how, self.level)

    def exact_loss(self, gains: TunableGains, cases: Case) -> Array:
        """The objective on the exact loop, `inf` where it is not finite (a candidate's
        score for validation and for the derivative-free search)."""
        return _finite_loss(self.loss(gains, cases, smooth=False))

    def value_and_grad(self, params: TunableGains, frozen: TunableGains, cases: Case):
        """The smoothed objective and its gradient with respect to the tuned leaves `params`
        (`eqx.partition` of the gains): reverse mode through the checkpointed scan, or
        forward mode (`jax.jacfwd` over the flattened tuned leaves: no tape at all, cheaper
        to compile, one tangent per tuned gain)."""

        def f(p):
            return self.loss(eqx.combine(p, frozen), cases, smooth=True)

        if self.mode == "reverse":
            return eqx.filter_value_and_grad(f)(params)
        flat, unravel = jax.flatten_util.ravel_pytree(params)

        def g(v):
            val = f(unravel(v))
            return val, val

        jac, val = jax.jacfwd(g, has_aux=True)(flat)
        return val, unravel(jac)


def _finite_loss(loss):
    return jnp.where(jnp.isfinite(loss), loss, jnp.inf)


def tune_gradient(
    tuner: Tuner,
    gains: TunableGains,
    train: Case,
    valid: Case,
    *,
    steps: int = 20,
    learning_rate: float = 0.05,
    mask: TunableGains | None = None,
    eval_every: int = 2,
    clip: float = 1.0,
    callback: Callable[[dict], None] | None = None,
) -> tuple[TunableGains, list[dict]]:
    """Optax (clip, Adam, cosine schedule) on the smoothed objective; every `eval_every` steps
    the exact objective on the training and validation batches is logged and the best
    validated gains are kept. Returns `(best_gains, history)`."""
    mask = tune_mask() if mask is None else mask
    schedule = optax.cosine_decay_schedule(learning_rate, max(steps, 1), alpha=0.1)
    opt = optax.chain(optax.clip_by_global_norm(clip), optax.adam(schedule))
    params, frozen = eqx.partition(gains, mask)
    state = opt.init(params)

    @eqx.filter_jit(compiler_options=backend_compiler_options())
    def grad_step(params, state):
        loss, g = tuner.value_and_grad(params, frozen, train)
        g = jax.tree_util.tree_map(lambda a: jnp.where(jnp.isfinite(a), a, 0.0), g)
        # optax mixes its int32 step count with floats: allow standard promotion there even
        # when the user runs with jax_numpy_dtype_promotion="strict"
        with jax.numpy_dtype_promotion("standard"):
            updates, state = opt.update(g, state, params)
        return eqx.apply_updates(params, updates), state, loss

    exact = eqx.filter_jit(tuner.exact_loss, compiler_options=backend_compiler_options())

    history: list[dict] = []
    t0 = time.perf_counter()
    sims = 0
    best = (float(exact(gains, valid)), gains)
    sims += 1
    history.append(dict(step=0, wall=time.perf_counter() - t0, sims=sims,
                        train=float(exact(gains, train)), valid=best[0]))  # fmt: skip
    sims += 1
    for k in range(1, steps + 1):
        params, state, loss = grad_step(params, state)
        sims += 1
        row = dict(step=k, wall=time.perf_counter() - t0, sims=sims, smooth_train=float(loss))
        if k % eval_every == 0 or k == steps:
            cand = eqx.combine(params, frozen)
            row["train"] = float(exact(cand, train))
            row["valid"] = float(exact(cand, valid))
            sims += 2
            row["sims"] = sims
            if row["valid"] < best[0]:
                best = (row["valid"], cand)
        history.append(row)
        if callback is not None:
            callback(row)
    return best[1], history


def tune_cma(
    tuner: Tuner,
    gains: TunableGains,
    train: Case,
    valid: Case,
    *,
    budget: int = 40,
    sigma0: float = 0.3,
    popsize: int = 6,
    mask: TunableGains | None = None,
    seed: int = 0,
    callback: Callable[[dict], None] | None = None,
) -> tuple[TunableGains, list[dict]]:
    """Derivative-free baseline: CMA-ES (the `cma` package) on the exact objective of the
    training batch over the same unconstrained coordinates, with `budget` closed-loop batch
    simulations in all (validation evaluations included); keeps the best validated gains."""
    import cma

    mask = tune_mask() if mask is None else mask
    params, frozen = eqx.partition(gains, mask)
    flat, unravel = jax.flatten_util.ravel_pytree(params)

    exact = eqx.filter_jit(tuner.exact_loss, compiler_options=backend_compiler_options())

    def to_gains(v):
        return eqx.combine(unravel(jnp.asarray(v)), frozen)

    es = cma.CMAEvolutionStrategy(
        np.asarray(flat), sigma0, {"popsize": popsize, "seed": seed + 1, "verbose": -9}
    )
    t0 = time.perf_counter()
    sims = 1
    best = (float(exact(gains, valid)), gains)
    history = [dict(step=0, wall=time.perf_counter() - t0, sims=sims, valid=best[0])]
    gen = 0
    while sims + popsize + 1 <= budget:
        xs = es.ask()
        fs = [float(exact(to_gains(x), train)) for x in xs]
        sims += len(xs)
        es.tell(xs, [f if np.isfinite(f) else 1e30 for f in fs])
        gen += 1
        cand = to_gains(es.result.xbest)
        v = float(exact(cand, valid))
        sims += 1
        if v < best[0]:
            best = (v, cand)
        row = dict(step=gen, wall=time.perf_counter() - t0, sims=sims, train=min(fs), valid=v)
        history.append(row)
        if callback is not None:
            callback(row)
    return best[1], history


# --------------------------------------------------------------------------------------
# Studies: training, validation and held-out batches from a Monte Carlo study file
# --------------------------------------------------------------------------------------
TUNABLE = ("gamma", "alpha", "filter_time_constant", "position_poles", "yaw_poles")
# key: (type, allowed choices or (low, low_inclusive), high)
TUNING_KEYS = {
    "train_cases": (int, (1, True), None),
    "valid_cases": (int, (1, True), None),
    "test_cases": (int, (1, True), None),
    "test_seed_offset": (int, (1, True), None),
    "steps": (int, (1, True), None),
    "learning_rate": (float, (0.0, False), None),
    "eval_every": (int, (1, True), None),
    "smoothing": (float, (0.0, False), None),
    "segment": (int, (1, True), None),
    "aggregate": (str, AGGREGATES, None),
    "level": (float, (0.0, True), 1.0),
    "mode": (str, GRADIENT_MODES, None),
    "cma_popsize": (int, (2, True), None),
    "cma_sigma": (float, (0.0, False), None),
    "w_tracking": (float, (0.0, True), None),
    "w_estimation": (float, (0.0, True), None),
    "w_effort": (float, (0.0, True), None),
    "w_chattering": (float, (0.0, True), None),
    "w_failure": (float, (0.0, True), None),
    "settle": (float, (0.0, True), None),
    "chattering_ratio": (float, (0.0, True), None),
    "chattering_penalty": (float, (0.0, True), None),
    "tune": (list, TUNABLE, None),
}
TUNING_DEFAULTS = dict(
    train_cases=16, valid_cases=16, test_cases=64, test_seed_offset=1000, steps=20,
    learning_rate=0.1, eval_every=2, smoothing=1e-2, segment=200, aggregate="mean",
    level=0.9, mode="forward", cma_popsize=6, cma_sigma=0.3, w_tracking=1.0,
    w_estimation=0.0, w_effort=0.0, w_chattering=0.0, w_failure=10.0, settle=2.0,
    chattering_ratio=1.2, chattering_penalty=1.0,
    tune=["gamma", "alpha", "position_poles", "yaw_poles"],
)  # fmt: skip


def parse_tuning(text: str):
    """Split a tuning file into its `[tuning]` table (validated, defaults filled in) and the
    Monte Carlo study (the rest, parsed and validated by `parse_study`)."""
    import tomllib

    from ._study import parse_study

    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"tuning file is not valid TOML: {exc}") from exc
    table = doc.pop("tuning", {})
    if not isinstance(table, dict):
        raise ValueError("[tuning] must be a table")
    opts = dict(TUNING_DEFAULTS)
    for key, value in table.items():
        if key not in TUNING_KEYS:
            raise ValueError(f"tuning.{key}: unknown key; allowed: {sorted(TUNING_KEYS)}")
        typ, lo, hi = TUNING_KEYS[key]
        if typ is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, typ) or isinstance(value, bool):
            raise ValueError(f"tuning.{key}: must be {typ.__name__}; got {value!r}")
        if typ in (str, list):
            items = value if typ is list else [value]
            if not items or any(v not in lo for v in items):
                raise ValueError(f"tuning.{key}: must be among {list(lo)}; got {value!r}")
        else:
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


def study_batch(study, indices) -> tuple[ClosedLoop, Case, SimulationConfig]:
    """The design, the stacked cases and the config of the cases `indices` of a Monte Carlo
    `study` (its first compiled group). The design must be the same for every case."""
    from ._montecarlo import build_case, group_config, sample_inputs

    if len(study.groups()) != 1:
        raise ValueError("tuning needs a study with one compiled group (no grid over static keys)")
    statics = study.groups()[0]
    inputs = sample_inputs(study, indices)
    feed = {k: jnp.asarray(v) for k, v in inputs.items() if k != "grid_point"}
    loops, cases = jax.vmap(lambda s_: build_case(study.terms, statics, s_))(feed)
    arrays, static = eqx.partition(loops, eqx.is_array)
    for leaf in jax.tree_util.tree_leaves(arrays):
        if not np.allclose(np.asarray(leaf), np.asarray(leaf)[:1]):
            raise ValueError("tuning: the study varies the design (nominal, gains or loop "
                             "options) between cases; keep them fixed")  # fmt: skip
    loop = eqx.combine(jax.tree_util.tree_map(lambda a: a[0], arrays), static)
    cfg = group_config(statics)
    config = SimulationConfig(dt=cfg.dt, duration=cfg.duration, log_every=1,
                              substeps=cfg.substeps)  # fmt: skip
    return loop, cases, config


def _with_seed(study, seed):
    import dataclasses as dc

    return dc.replace(study, seed=seed)


def held_out_table(rows: dict[str, CaseMetrics]) -> tuple[list[dict], str]:
    """p50/p95 of RMS tracking error, peak error, RMS estimation error, chattering, and the
    failure rate, per design; as rows and as a Markdown table."""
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
            failure_rate=float(np.mean(fail)), n=int(fail.size),
        ))  # fmt: skip
    head = ("| design | RMS err p50 [m] | RMS err p95 [m] | peak p50 [m] | peak p95 [m] | "
            "est. err p50 | est. err p95 | TV(F) p50 [N/s] | TV(F) p95 [N/s] | failures |")
    md = [head, "|" + "---|" * 10]
    for r in out:
        md.append(
            f"| {r['design']} | {r['rms_p50']:.3e} | {r['rms_p95']:.3e} | {r['peak_p50']:.3e} | "
            f"{r['peak_p95']:.3e} | {r['est_p50']:.3e} | {r['est_p95']:.3e} | "
            f"{r['tv_p50']:.1f} | {r['tv_p95']:.1f} | {r['failure_rate']:.3f} (n={r['n']}) |"
        )
    return out, "\n".join(md)


def run_tuning(path: str | Path, out: str | Path, *, steps: int | None = None,
               progress: bool = True) -> dict:  # fmt: skip
    """The whole tuning study of a file: gradient tuning and the CMA-ES baseline at the same
    simulation budget from the paper's gains, then a held-out exact-loop comparison of the
    paper, gradient-tuned and derivative-free gains on cases drawn with another seed.
    Writes gains JSON, the histories, convergence plots and the comparison table to `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    text = Path(path).read_text()
    opts, study = parse_tuning(text)
    if steps is not None:
        opts["steps"] = steps
    n_tr, n_va, n_te = opts["train_cases"], opts["valid_cases"], opts["test_cases"]
    if n_tr + n_va > study.n_cases:
        raise ValueError(f"study.cases must be >= train_cases + valid_cases = {n_tr + n_va}")
    base, train, config = study_batch(study, np.arange(n_tr))
    _, valid, _ = study_batch(study, np.arange(n_tr, n_tr + n_va))
    test_study = _with_seed(study, study.seed + opts["test_seed_offset"])
    _, test, _ = study_batch(test_study, np.arange(min(n_te, test_study.n_cases)))
    paper = TunableGains.paper()
    limit = 0.0
    if opts["chattering_ratio"] > 0:
        # the soft constraint: at most `chattering_ratio` times the paper gains' chattering
        metrics = eqx.filter_jit(batch_metrics, compiler_options=backend_compiler_options())
        ref = metrics(paper.apply(base), train, config, opts["settle"], opts["segment"], False)
        limit = opts["chattering_ratio"] * float(np.mean(np.asarray(ref.chattering)))
    weights = ObjectiveWeights(
        tracking=opts["w_tracking"], estimation=opts["w_estimation"], effort=opts["w_effort"],
        chattering=opts["w_chattering"], failure=opts["w_failure"], settle=opts["settle"],
        chattering_limit=limit, chattering_penalty=opts["chattering_penalty"],
    )  # fmt: skip
    tuner = Tuner(base=base, config=config, weights=weights, how=opts["aggregate"],
                  level=opts["level"], smoothing=opts["smoothing"], segment=opts["segment"],
                  mode=opts["mode"])  # fmt: skip
    mask = tune_mask(**{k: (k in opts["tune"]) for k in TUNABLE})

    def say(tag):
        def cb(row):
            if progress:
                print(f"  [{tag}] " + ", ".join(
                    f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()
                ), flush=True)  # fmt: skip

        return cb

    t0 = time.perf_counter()
    grad_gains, grad_hist = tune_gradient(
        tuner, paper, train, valid, steps=opts["steps"], learning_rate=opts["learning_rate"],
        mask=mask, eval_every=opts["eval_every"], callback=say("gradient"),
    )  # fmt: skip
    t_grad = time.perf_counter() - t0
    budget = grad_hist[-1]["sims"]
    t0 = time.perf_counter()
    cma_gains, cma_hist = tune_cma(
        tuner, paper, train, valid, budget=budget, sigma0=opts["cma_sigma"],
        popsize=opts["cma_popsize"], mask=mask, seed=study.seed, callback=say("cma"),
    )  # fmt: skip
    t_cma = time.perf_counter() - t0
    save_gains(paper, out / "gains_paper.json")
    save_gains(grad_gains, out / "gains_gradient.json")
    save_gains(cma_gains, out / "gains_cma.json")

    @eqx.filter_jit(compiler_options=backend_compiler_options())
    def evaluate(g):
        return batch_metrics(g.apply(base), test, config, weights.settle, opts["segment"], False)

    rows = {"paper": evaluate(paper), "gradient": evaluate(grad_gains), "cma": evaluate(cma_gains)}
    table_rows, md = held_out_table(rows)
    summary = dict(
        options=opts, chattering_limit=limit, budget_sims=budget, wall_gradient_s=t_grad,
        wall_cma_s=t_cma,
        history_gradient=grad_hist, history_cma=cma_hist, held_out=table_rows,
        gains={"paper": paper.to_dict(), "gradient": grad_gains.to_dict(),
               "cma": cma_gains.to_dict()},
    )  # fmt: skip
    (out / "tuning.json").write_text(json.dumps(summary, indent=1))
    (out / "comparison.md").write_text(md + "\n")
    _plot_convergence(grad_hist, cma_hist, out / "convergence")
    if progress:
        print(md)
    return summary


def _plot_convergence(grad_hist, cma_hist, stem):
    from ._plots import plt, save_figure

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5), constrained_layout=True)
    for hist, name in ((grad_hist, "gradient (Adam)"), (cma_hist, "CMA-ES")):
        rows = [r for r in hist if "valid" in r]
        for ax, xkey, xlabel in ((axes[0], "sims", "closed-loop batch simulations"),
                                 (axes[1], "wall", "wall time [s]")):  # fmt: skip
            ax.plot([r[xkey] for r in rows], [r["valid"] for r in rows], marker="o", label=name)
            ax.set_xlabel(xlabel)
            ax.set_yscale("log")
    axes[0].set_ylabel("validation objective (exact loop)")
    axes[0].legend()
    fig.suptitle("gain tuning: convergence")
    save_figure(fig, str(stem))
