r"""Levant's arbitrary-order robust exact differentiator (recursive form).

Given samples of a signal $f$ whose $n$-th derivative is Lipschitz with constant $L$
(i.e. $|f^{(n+1)}| \le L$), the differentiator of order $n \ge 1$ of

    A. Levant, "Higher-order sliding modes, differentiation and output-feedback control",
    Int. J. Control 76(9/10):924-941, 2003,

estimates $f, \dot f, \dots, f^{(n)}$ with the states $z_0, \dots, z_n$ of

$$
\begin{aligned}
\dot z_0 &= v_0, & v_0 &= -\lambda_0 L^{1/(n+1)} |z_0 - f|^{n/(n+1)}
    \operatorname{sign}(z_0 - f) + z_1, \\
\dot z_i &= v_i, & v_i &= -\lambda_i L^{1/(n-i+1)} |z_i - v_{i-1}|^{(n-i)/(n-i+1)}
    \operatorname{sign}(z_i - v_{i-1}) + z_{i+1}, \quad 0 < i < n, \\
\dot z_n &= v_n, & v_n &= -\lambda_n L \operatorname{sign}(z_n - v_{n-1}) + u,
\end{aligned}
$$

where $u$ is an optional *known* part of $f^{(n+1)}$ (default $0$); $L$ then only has to bound
the unknown part, $|f^{(n+1)} - u| \le L$.

Injection form
--------------
Since $z_i - v_{i-1} = -w_{i-1}$ with the *injections*

$$
w_0 = \lambda_0 L^{1/(n+1)} \lfloor f - z_0 \rceil^{n/(n+1)}, \qquad
w_i = \lambda_i L^{1/(n-i+1)} \lfloor w_{i-1} \rceil^{(n-i)/(n-i+1)}, \quad i = 1, \dots, n,
$$

($\lfloor x \rceil^p := |x|^p \operatorname{sign}(x)$, so $w_n = \lambda_n L
\operatorname{sign}(w_{n-1})$), the differentiator is the chain of integrators

$$\dot z_i = z_{i+1} + w_i \ (i < n), \qquad \dot z_n = u + w_n.$$

After a finite transient $z_i \equiv f^{(i)}$ (noise-free, continuous time), and the *averaged*
(low-pass filtered) value of $w_n$ equals $f^{(n+1)} - u$, which is how disturbances are
estimated from the last injection.

Gains
-----
Levant's standard gains, valid for $n \le 5$ (with $L$ a true bound), are
$(\lambda_n, \lambda_{n-1}, \dots) = (1.1, 1.5, 2, 3, 5, 8)$ read from the last state backwards;
e.g. for $n = 3$, $(\lambda_0, \dots, \lambda_3) = (3, 2, 1.5, 1.1)$. For $n > 5$ gains must be
given explicitly.

Discretizations (sampling step $\tau$, injections $w(k)$ computed from $z(k)$ and $f(t_k)$)
------------------------------------------------------------------------------------------
* ``"euler"``: $z_i(k+1) = z_i(k) + \tau v_i(k)$. In the noise-free steady state $z_0$ is
  still $O(\tau^{n+1})$-accurate but $z_i$, $i \ge 1$, only $O(\tau)$: the Euler step of
  $z_{i-1}$ misses $\tfrac{\tau^2}{2} z_{i+1}$, so $z_1(k)$ settles on the difference
  quotient $(f(t_{k+1}) - f(t_k))/\tau$ and, recursively,
  $z_i(k) \approx f^{(i)}(t_k) + \tfrac{i\tau}{2} f^{(i+1)}(t_k) \approx
  f^{(i)}(t_k + i\tau/2)$ for $1 \le i < n$ (a time shift of $i\tau/2$); $z_n$ has an
  $O(\tau)$ error dominated by the chattering.
* ``"taylor"`` (the homogeneous discretization of
  S. Livne and A. Levant, "Proper discretization of homogeneous differentiators",
  Automatica 50(8):2007-2014, 2014):

  $$z_i(k+1) = z_i(k) + \tau v_i(k) + \sum_{l=2}^{n-i} \frac{\tau^l}{l!} z_{i+l}(k)
      + \frac{\tau^{n-i+1}}{(n-i+1)!} u(k), \quad i < n, \qquad
    z_n(k+1) = z_n(k) + \tau v_n(k),$$

  which restores Levant's accuracy $|z_i - f^{(i)}| = O(L\tau^{n-i+1})$. The $u$ term is
  what one gets by treating the known input as a virtual state $z_{n+1} := u$, i.e. it is
  the exact zero-order-hold flow of the known chain of integrators $\dot z_i = z_{i+1}$,
  $\dot z_n = u$ over one step (for $i = n$ it is the $\tau u$ already contained in
  $\tau v_n$). It is consistent: if $f^{(n+1)} \equiv u$ is known exactly and $u$ is
  constant, the exact samples of $f$ are a fixed point of the error dynamics.

With bounded measurement noise of magnitude $\varepsilon$ (and $\tau$ small enough), the
asymptotic accuracy is $|z_i - f^{(i)}| = O(L^{i/(n+1)}\varepsilon^{(n-i+1)/(n+1)})$.

Numerics
--------
$\lfloor x \rceil^p$ is evaluated as $\operatorname{sign}(x)\,|x|^p$ with one power
(``sqrt`` for $p = 1/2$, a vectorizable ``cbrt`` for $p = 2/3$, two ``sqrt`` for
$p = 3/4$, ``pow`` otherwise). Its derivative $p|x|^{p-1}$ is infinite at $x = 0$ for $p < 1$; a
safe-``where`` (the power is taken of $1$ where $x = 0$) makes the derivative used by JAX at
exactly $x = 0$ equal to $0$ (and the value $0$), so that values and gradients (e.g. w.r.t.
the gains) never become NaN. Everything is otherwise plain JAX:
jit-, vmap- and grad-compatible.

Smoothing (for gradient-based tuning)
-------------------------------------
The pathwise derivative of the discrete differentiator is useless for tuning: the slope
$p|x|^{p-1}$ of the fractional powers is unbounded where their arguments chatter near zero,
and the tangent of the loop grows without bound. A smooth surrogate of width
$\varepsilon$, $\lfloor x\rceil^p \approx x (x^2 + \varepsilon^2)^{(p-1)/2}$, bounds it.
Two ways of choosing the widths (`SMOOTHING_MODES`, `smoothing` $= c \ge 0$):

* ``"relative"``: the fractional powers of level $i$ (exponent $(n-i)/(n-i+1)$) at width
  $\varepsilon_i = c\, L\, \tau^{\,n-i+1}$, the natural scale of their arguments in the
  sampled steady state ($|f - z_0| \sim L\tau^{n+1}$, $|w_{i-1}| \sim L\tau^{n-i+1}$); the
  last injection $\lambda_n L \operatorname{sign}(w_{n-1})$ stays exact, so the surrogate
  chatters like the exact differentiator (its pathwise derivative in the state is zero, in
  the gain $\lambda_n$ it is $\operatorname{sign}(w_{n-1})$). With $c$ of order $10$ to
  $10^3$ the surrogate's closed-loop values agree with the exact ones to a fraction of a
  percent.
* ``"absolute"``: every level, the sign included, at the one width $c$ (in the units of
  each argument). This removes the chattering of the last injection altogether, and with
  it what a chattering term of the objective measures; kept to reproduce that comparison.
"""

import typing

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._fastmath import cbrt
from ._validation import check_choice, check_range

__all__ = ["LevantDifferentiator", "differentiate", "standard_gains"]

_STANDARD_GAINS: tuple[float, ...] = (1.1, 1.5, 2.0, 3.0, 5.0, 8.0)
_DISCRETIZATIONS: tuple[str, ...] = ("euler", "taylor")
SMOOTHING_MODES: tuple[str, ...] = ("relative", "absolute")
"""How a smoothing width is applied (see the module docstring)."""

# Annotation aliases (also keep typeguard>=4's source instrumentation, which would try to parse
# the dimension strings as forward references, working under `jaxtyping.jaxtyped`).
ScalarLike = float | int | Float[ArrayLike, ""]
State = Float[Array, " n1"]  # (z_0, ..., z_n) or (w_0, ..., w_n), n1 = order + 1
StateLike = Float[ArrayLike, " n1"]
SignalLike = Float[ArrayLike, " T"]
Trajectory = Float[Array, "T n1"]


def _concrete(x) -> np.ndarray | None:
    """The value of `x` as a NumPy array, or ``None`` when it is a JAX tracer."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x)
    except Exception:  # e.g. a tracer wrapped in something array-like
        return None


def _check_dt(dt) -> None:
    """ValueError unless a concrete `dt` is a finite real scalar > 0 (tracers pass)."""
    d = _concrete(dt)
    if d is None:
        return
    if d.shape != () or not np.issubdtype(d.dtype, np.number) or np.iscomplexobj(d):
        raise ValueError(f"dt must be a real scalar in (0.0, inf); got {dt!r}")
    check_range("dt", d, low=0.0)


def standard_gains(order: int) -> tuple[float, ...]:
    r"""Levant's standard gains $(\lambda_0, \dots, \lambda_n)$ for $1 \le n \le 5$.

    $(\lambda_n, \lambda_{n-1}, \dots, \lambda_0)$ are the first $n+1$ entries of
    $(1.1, 1.5, 2, 3, 5, 8)$ (Levant 2003).
    """
    order = _check_order(order)
    if order > len(_STANDARD_GAINS) - 1:
        raise ValueError(
            f"gains: Levant's standard gains exist only for 1 <= order <= "
            f"{len(_STANDARD_GAINS) - 1}; got order={order}, pass explicit `gains` "
            f"(order + 1 positive values)."
        )
    return tuple(reversed(_STANDARD_GAINS[: order + 1]))


def _check_order(order) -> int:
    if isinstance(order, bool) or not isinstance(order, int | np.integer):
        raise ValueError(f"order must be a Python int >= 1 (static); got {order!r}")
    order = int(order)
    if order < 1:
        raise ValueError(f"order must be an integer >= 1; got {order}")
    return order


def _spow(x: Array, num: int, den: int, smoothing=None) -> Array:
    r"""$\lfloor x \rceil^{p} = \operatorname{sign}(x)|x|^p$ with $p = $ `num`/`den`.

    NaN-free value and gradient at $x = 0$ (gradient $0$ there), see the module docstring.
    With a width `smoothing` $= \varepsilon > 0$ (None: exact) the smooth surrogate
    $x\,(x^2 + \varepsilon^2)^{(p-1)/2}$ is used instead (equal to $\lfloor x\rceil^p$ up to
    $O(\varepsilon^2/x^2)$ for $|x| \gg \varepsilon$, slope $\varepsilon^{p-1}$ at 0): for
    gradient-based tuning only (see `SMOOTHING_MODES`).
    """
    if smoothing is not None:
        return x * (x * x + smoothing**2) ** ((num / den - 1.0) / 2.0)
    if num == 0:
        return jnp.sign(x)
    ax = jnp.abs(x)
    # Safe-where: at x == 0 take the power of 1 (finite derivative), the sign zeroes the value,
    # and `where` zeroes the cotangent flowing into `ax`.
    safe = jnp.where(ax > 0, ax, 1.0)
    if num == 1 and den == 2:
        r = jnp.sqrt(safe)
    elif num == 2 and den == 3:
        c = cbrt(safe)
        r = c * c
    elif num == 3 and den == 4:
        q = jnp.sqrt(jnp.sqrt(safe))
        r = q * q * q
    else:
        r = safe ** (num / den)
    return jnp.sign(x) * r


def _flow_coefficients(order: int, dt, discretization: str, dtype) -> tuple[Array, ...]:
    r"""$(c_1, \dots, c_m)$ with $z_i(k+1) = z_i(k) + \tau w_i(k) + \sum_l c_l \hat z_{i+l}(k)$,
    where $\hat z = (z_0, \dots, z_n, u)$ and $\hat z_j := 0$ for $j > n+1$.

    Euler: $m = 1$, $c_1 = \tau$. Taylor: $m = n+1$, $c_l = \tau^l / l!$.
    """
    dt = jnp.asarray(dt, dtype=dtype)
    if discretization == "euler":
        return (dt,)
    coefs = [dt]
    for lag in range(2, order + 2):
        coefs.append(coefs[-1] * dt / lag)
    return tuple(coefs)


@typing.final
class LevantDifferentiator(eqx.Module):
    r"""Levant's recursive arbitrary-order robust exact differentiator (Levant 2003).

    State $z = (z_0, \dots, z_n)$ estimates $(f, \dot f, \dots, f^{(n)})$. See the module
    docstring for the equations; with injections $w_i$,
    $\dot z_i = z_{i+1} + w_i$, $\dot z_n = u + w_n$.

    Attributes:
        gains: $(\lambda_0, \dots, \lambda_n)$, positive; an array (trainable, e.g. by optax).
        lipschitz: $L > 0$, bound of $|f^{(n+1)} - u|$; an array.
        order: $n \ge 1$ (static).
        discretization: ``"euler"`` or ``"taylor"`` (Livne & Levant 2014) (static).
        smoothing: $c \ge 0$ (static). $0$ (default) is the exact differentiator; $c > 0$
            replaces the fractional powers by smooth surrogates (see `smoothing_mode`), for a
            gradient path through the sampled differentiator.
        smoothing_mode: ``"relative"`` (default) or ``"absolute"`` (static): the widths of the
            surrogate (module docstring).

    Validation only inspects concrete values: when `lipschitz`/`gains` are JAX tracers
    (under jit/vmap/grad) only their shapes are checked.
    """

    gains: Float[Array, " n1"]
    lipschitz: Float[Array, ""]
    order: int = eqx.field(static=True)
    discretization: str = eqx.field(static=True)
    smoothing: float = eqx.field(static=True)
    smoothing_mode: str = eqx.field(static=True)

    def __init__(
        self,
        order: int,
        lipschitz: ScalarLike = 1.0,
        gains: StateLike | None = None,
        discretization: str = "euler",
        smoothing: float = 0.0,
        smoothing_mode: str = "relative",
    ):
        if isinstance(smoothing, bool) or not isinstance(smoothing, int | float):
            raise ValueError(f"smoothing must be a Python float in [0.0, inf); got {smoothing!r}")
        check_range("smoothing", smoothing, low=0.0, low_inclusive=True)
        check_choice("smoothing_mode", smoothing_mode, SMOOTHING_MODES)
        self.smoothing = float(smoothing)
        self.smoothing_mode = smoothing_mode
        order = _check_order(order)
        check_choice("discretization", discretization, _DISCRETIZATIONS)
        if gains is None:
            gains = standard_gains(order)
        gains = jnp.asarray(gains)
        if not jnp.issubdtype(gains.dtype, jnp.floating):
            gains = gains.astype(float)
        if gains.shape != (order + 1,):
            raise ValueError(
                f"gains must have shape (order + 1,) = ({order + 1},) "
                f"(lambda_0..lambda_n); got shape {gains.shape}"
            )
        check_range("gains", gains, low=0.0)
        lipschitz = jnp.asarray(lipschitz)
        if not jnp.issubdtype(lipschitz.dtype, jnp.floating):
            lipschitz = lipschitz.astype(float)
        if lipschitz.shape != ():
            raise ValueError(f"lipschitz must be a scalar > 0; got shape {lipschitz.shape}")
        check_range("lipschitz", lipschitz, low=0.0)
        self.gains = gains
        self.lipschitz = lipschitz.astype(gains.dtype)
        self.order = order
        self.discretization = discretization

    # ------------------------------------------------------------------ internals
    def _coefficients(self) -> State:
        r"""$k_i = \lambda_i L^{1/(n-i+1)}$."""
        n = self.order
        exps = jnp.asarray([1.0 / (n + 1 - i) for i in range(n + 1)], dtype=self.gains.dtype)
        return self.gains * self.lipschitz**exps

    def _widths(self, dt) -> list:
        r"""The smoothing width of each level's power (None: exact), see `SMOOTHING_MODES`."""
        n, c = self.order, self.smoothing
        if c == 0.0:
            return [None] * (n + 1)
        if self.smoothing_mode == "absolute":
            return [c] * (n + 1)
        if dt is None:
            raise ValueError("smoothing_mode='relative' needs dt: its widths are c L dt**(n-i+1)")
        # level i's power has exponent (n - i)/(n - i + 1); the last (the sign) stays exact
        return [c * self.lipschitz * jnp.asarray(dt) ** (n - i + 1) for i in range(n)] + [None]

    def _injection_list(self, coeffs: Array, z: Array, sample: Array, dt=None) -> list[Array]:
        n = self.order
        widths = self._widths(dt)
        w = coeffs[0] * _spow(sample - z[0], n, n + 1, widths[0])
        ws = [w]
        for i in range(1, n + 1):
            w = coeffs[i] * _spow(w, n - i, n - i + 1, widths[i])
            ws.append(w)
        return ws

    def _injections(self, coeffs: Array, z: Array, sample: Array, dt=None) -> Array:
        return jnp.stack(self._injection_list(coeffs, z, sample, dt))

    def _advance(self, coeffs, flow, z, sample, dt, u) -> tuple[Array, Array]:
        # Componentwise, stacked once at the end: under `vmap` a stack of the injection chain
        # w_0 -> w_1 -> ... that becomes the root of a fused loop is evaluated element by
        # element, each element recomputing the chain (and its powers) up to itself.
        n1 = self.order + 1
        ws = self._injection_list(coeffs, z, sample, dt)
        u = jnp.asarray(u, dtype=z.dtype)
        # zp = (z_0..z_n, u): the shifted entries zp[i + l] are z_{i+l}, zero past u.
        zp = [z[i] for i in range(n1)] + [u]
        z_next = []
        for i in range(n1):
            zi = zp[i] + dt * ws[i]
            for lag, c in enumerate(flow, start=1):
                if i + lag < len(zp):
                    zi = zi + c * zp[i + lag]
            z_next.append(zi)
        ws, z_next = jax.lax.optimization_barrier((ws, z_next))
        return jnp.stack(z_next), jnp.stack(ws)

    def _check_state(self, z, sample) -> tuple[Array, Array]:
        z = jnp.asarray(z)
        if z.shape != (self.order + 1,):
            raise ValueError(
                f"z must have shape (order + 1,) = ({self.order + 1},); got shape {z.shape}"
            )
        if not jnp.issubdtype(z.dtype, jnp.floating):
            z = z.astype(self.gains.dtype)
        sample = jnp.asarray(sample, dtype=z.dtype)
        if sample.shape != ():
            raise ValueError(f"sample must be a scalar; got shape {sample.shape}")
        return z, sample

    # ------------------------------------------------------------------ public API
    def injections(self, z: State, sample: ScalarLike, dt: ScalarLike | None = None) -> State:
        r"""Injections $w_0, \dots, w_n$ for state `z` and measurement `sample` $= f(t_k)$.

        $w_0 = \lambda_0 L^{1/(n+1)}\lfloor f - z_0\rceil^{n/(n+1)}$,
        $w_i = \lambda_i L^{1/(n-i+1)}\lfloor w_{i-1}\rceil^{(n-i)/(n-i+1)}$.
        `dt` is needed only by relative smoothing (its widths scale with the step).
        """
        z, sample = self._check_state(z, sample)
        return self._injections(self._coefficients().astype(z.dtype), z, sample, dt)

    def step(
        self,
        z: State,
        sample: ScalarLike,
        dt: ScalarLike,
        known_input: ScalarLike = 0.0,
    ) -> tuple[State, State]:
        r"""One sampled update $z(k) \mapsto z(k+1)$ using $f(t_k)$ = `sample`, step `dt`.

        Returns ``(z_next, w)`` with the injections $w(k)$ used in the update. Pure; usable in
        ``lax.scan``. `known_input` is $u(k)$ (held constant over the step).
        """
        z, sample = self._check_state(z, sample)
        _check_dt(dt)
        coeffs = self._coefficients().astype(z.dtype)
        flow = _flow_coefficients(self.order, dt, self.discretization, z.dtype)
        return self._advance(coeffs, flow, z, sample, dt, known_input)


def differentiate(
    samples: SignalLike,
    dt: ScalarLike,
    order: int,
    lipschitz: ScalarLike = 1.0,
    gains: StateLike | None = None,
    discretization: str = "euler",
    initial: StateLike | None = None,
    known_input: SignalLike | None = None,
) -> Trajectory:
    r"""Run Levant's differentiator over uniformly sampled data $f(t_k)$, $t_k = t_0 + k\tau$.

    Args:
        samples: $f(t_0), \dots, f(t_{T-1})$, shape ``(T,)``, $T \ge 1$.
        dt: sampling step $\tau > 0$.
        order: differentiator order $n \ge 1$ (static: use ``eqx.filter_jit`` or
            ``jax.jit(..., static_argnames=("order", "discretization"))``).
        lipschitz: $L > 0$ with $|f^{(n+1)} - u| \le L$.
        gains: $(\lambda_0, \dots, \lambda_n)$; ``None`` for Levant's standard gains ($n \le 5$).
        discretization: ``"euler"`` or ``"taylor"`` (Livne & Levant 2014).
        initial: $z(0)$, shape ``(n+1,)``; default $(f(t_0), 0, \dots, 0)$.
        known_input: $u(t_k)$, shape ``(T,)``, the known part of $f^{(n+1)}$; ``None`` for $0$.

    Returns:
        Array of shape ``(T, n+1)``. **Convention:** row $k$ is the state $z(k+1)$ obtained
        by the update that consumed ``samples[0..k]`` (causal: it uses no later sample).
        Because the update is a one-step-ahead prediction, row $k$ estimates
        $(f, \dot f, \dots, f^{(n)})$ **at time** $t_{k+1} = t_0 + (k+1)\tau$; compare it
        with $f^{(i)}(t_{k+1})$. (The estimate of the derivatives at $t_k$ is row $k-1$,
        or `initial` for $k = 0$.)

    Implemented with ``lax.scan`` over `LevantDifferentiator.step`; jit-, vmap- (batch of
    signals) and grad- (e.g. w.r.t. `gains`) compatible.
    """
    diff = LevantDifferentiator(order, lipschitz, gains, discretization)
    order = diff.order
    samples = jnp.asarray(samples)
    if samples.ndim != 1 or samples.shape[0] < 1:
        raise ValueError(f"samples must be 1-D with length >= 1; got shape {samples.shape}")
    if not jnp.issubdtype(samples.dtype, jnp.floating):
        samples = samples.astype(diff.gains.dtype)
    dtype = samples.dtype
    _check_dt(dt)
    dt = jnp.asarray(dt, dtype=dtype)
    if dt.shape != ():
        raise ValueError(f"dt must be a scalar > 0; got shape {dt.shape}")
    if initial is None:
        z0 = jnp.zeros((order + 1,), dtype=dtype).at[0].set(samples[0])
    else:
        z0 = jnp.asarray(initial, dtype=dtype)
        if z0.shape != (order + 1,):
            raise ValueError(
                f"initial must have shape (order + 1,) = ({order + 1},); got shape {z0.shape}"
            )
    coeffs = diff._coefficients().astype(dtype)
    flow = _flow_coefficients(order, dt, discretization, dtype)

    if known_input is None:

        def body(z, s):
            z_next, _ = diff._advance(coeffs, flow, z, s, dt, 0.0)
            return z_next, z_next

        xs = samples
    else:
        u = jnp.asarray(known_input, dtype=dtype)
        if u.shape != samples.shape:
            raise ValueError(
                f"known_input must have the shape of samples {samples.shape}; got shape {u.shape}"
            )

        def body(z, su):
            s, uk = su
            z_next, _ = diff._advance(coeffs, flow, z, s, dt, uk)
            return z_next, z_next

        xs = (samples, u)

    _, zs = jax.lax.scan(body, z0, xs)
    return zs
