r"""Linear observers of the output derivatives: the standard competitors of the HOSM observer.

Each output channel is a chain of integrators with the known input $v$ (`docs/model.md`,
"Derivative sources"): $y^{(n)} = v + \xi$ with $n = 4$ for $x, y, z$ and $n = 2$ for $\psi$, $\xi$
the lumped disturbance. A linear observer of that chain with output injection $L$, for the
estimation error $e = y - \hat z_1$:

$$\hat z_i' = \hat z_{i+1} + l_i e \quad (i < n), \qquad
  \hat z_n' = v + \hat\sigma + l_n e, \qquad \hat\sigma' = l_{n+1} e,$$

where the last state $\hat\sigma$ (the estimate of $\xi$) exists only in the extended form;
without it $\hat\sigma = 0$. Two parameterisations of $L$:

- `HighGainObserver` (Khalil's high-gain observer; extended, Freidovich and Khalil 2008):
  $l_i = a_i / \varepsilon^i$ with $s^m + a_1 s^{m-1} + \dots + a_m$ Hurwitz ($m = n$, or
  $n + 1$ extended) and $\varepsilon > 0$ small: the estimation error's poles are those of
  the polynomial divided by $\varepsilon$. Default: the plain (not extended) observer with
  the coefficients of $(s + 1)^m$, $\varepsilon = 1/40$ s. Without the extended state the
  disturbance leaves an estimation bias of order $\varepsilon^{n-i+1}$ in $\hat z_i$ and
  there is no $\hat\xi$ (zeros).
- `ExtendedStateObserver` (Han's ADRC observer, linear, with Gao's bandwidth
  parameterisation): always extended, every pole at $-\omega_o$,
  $l_i = \binom{n+1}{i}\,\omega_o^i$. Default $\omega_o = 40$ rad/s.

High-gain observers peak: an initial estimation error $e_1(0)$ drives $\hat z_i$ to the order
of $e_1(0)/\varepsilon^{i-1}$ within the first steps. In the paper's loop, whose inner loop
takes its attitude from the estimated acceleration and jerk (`reconstruct_state`), the
paper's initial estimate offsets make the reconstructed attitude singular within the first
steps, while the HOSM observer's bounded injections do not peak
(`tests/test_linear_observers.py`); with the estimates started at the true outputs the loop
closes with either observer.

Both are discretized like the paper's observer, by explicit Euler at the sampling period
(stable while $|1 - \lambda\,dt| < 1$ for every pole $\lambda$ of the error dynamics, e.g.
$\omega_o\,dt < 2$), and start from the first measurement with zero derivatives plus the
case's initial estimate offsets ($\hat\sigma(0) = 0$). The raw injections of a step are
$l_n e$ of each channel (the term whose equivalent value is $\xi$, as $z_4$, $z_6$ are for
the HOSM observer).
"""

from __future__ import annotations

import abc
import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._sources import AbstractDerivativeSource
from ._validation import check_range

_ORDERS = (4, 2)  # relative degrees of the position channels and of yaw


class LinearObserverState(eqx.Module):
    r"""`position[k]` $= (\hat z_1, \dots, \hat z_4[, \hat\sigma])$ of axis $k$, `yaw`
    $= (\hat z_1, \hat z_2[, \hat\sigma])$."""

    position: Float[Array, "3 _"]
    yaw: Float[Array, " _"]


def _binomial_gains(bandwidth, n_states: int) -> Float[Array, " m"]:
    w = jnp.asarray(bandwidth, jnp.float64)
    return jnp.stack([math.comb(n_states, i) * w**i for i in range(1, n_states + 1)])


def _chain_step(z, y, v, gains, dt: float, extended: bool):
    """One explicit Euler step of one channel's observer; returns the new state and the
    injection $l_n e$."""
    n = z.shape[0] - (1 if extended else 0)
    e = y - z[0]
    sigma = z[n] if extended else 0.0
    new = [z[i] + dt * (z[i + 1] + gains[i] * e) for i in range(n - 1)]
    injection = gains[n - 1] * e
    new.append(z[n - 1] + dt * (v + sigma + injection))
    if extended:
        new.append(z[n] + dt * gains[n] * e)
    return jnp.stack(new), injection


class _AbstractLinearObserver(AbstractDerivativeSource):
    """The shared state and step of the linear observers (module docstring); a subclass
    gives the injection gains $l_i$ of the position channels (3, m) and of yaw (m',), and
    whether it is extended."""

    @abc.abstractmethod
    def _gains(self) -> tuple[Float[Array, "3 _"], Float[Array, " _"]]: ...

    @abc.abstractmethod
    def _extended(self) -> bool: ...

    def init(self, measurement, position_offset=0.0, yaw_offset=0.0) -> LinearObserverState:
        ext = 1 if self._extended() else 0
        pos = jnp.zeros((3, 4 + ext)).at[:, 0].set(measurement[:3])
        offset = jnp.broadcast_to(jnp.asarray(position_offset, jnp.float64), (3, 4))
        pos = pos.at[:, :4].add(offset)
        yaw = jnp.zeros(2 + ext).at[0].set(measurement[3])
        yaw = yaw.at[:2].add(jnp.broadcast_to(jnp.asarray(yaw_offset, jnp.float64), (2,)))
        return LinearObserverState(position=pos, yaw=yaw)

    def estimates(self, state, measurement, dt, x, nominal) -> Float[Array, "4 5"]:
        del measurement, dt, x, nominal
        pos = jnp.concatenate([state.position[:, :4], jnp.zeros((3, 1))], axis=1)
        yaw = jnp.concatenate([state.yaw[:2], jnp.zeros(3)])
        return jnp.concatenate([pos, yaw[None]], axis=0)

    def disturbance_estimate(self, state) -> Float[Array, "4"]:
        if not self._extended():
            return jnp.zeros(4, jnp.float64)
        return jnp.concatenate([state.position[:, 4], state.yaw[2:3]])

    def step(self, state, measurement, v, dt) -> tuple[LinearObserverState, Float[Array, "4"]]:
        pos_gains, yaw_gains = self._gains()
        ext = self._extended()
        # one channel at a time, unrolled (as the HOSM observer: no axis as the innermost
        # dimension of the fused loops under the case batch)
        steps = [_chain_step(state.position[i], measurement[i], v[i], pos_gains[i], dt, ext)
                 for i in range(3)]  # fmt: skip
        yaw, w_yaw = _chain_step(state.yaw, measurement[3], v[3], yaw_gains, dt, ext)
        pos = jnp.stack([z for z, _ in steps])
        raw = jnp.stack([w for _, w in steps] + [w_yaw])
        return LinearObserverState(position=pos, yaw=yaw), raw


def _coefficients(value, n_states: int, name: str) -> Float[Array, " m"]:
    if value is None:
        return jnp.asarray([math.comb(n_states, i) for i in range(1, n_states + 1)], jnp.float64)
    a = jnp.asarray(value, jnp.float64)
    if a.shape != (n_states,):
        raise ValueError(f"{name} must have {n_states} entries; got shape {a.shape}")
    return a


def _check_hurwitz(name: str, coefficients) -> None:
    """Raise ValueError unless $s^m + a_1 s^{m-1} + \\dots + a_m$ is Hurwitz (concrete
    values only: under a transformation the check is skipped)."""
    try:
        a = np.asarray(coefficients, np.float64)
    except Exception:  # traced
        return
    roots = np.roots(np.concatenate([[1.0], a]))
    if not np.all(roots.real < 0):
        raise ValueError(
            f"{name} must be the coefficients a_1..a_m of a Hurwitz polynomial s^m + a_1 s^(m-1)"
            f" + ... + a_m; got {a.tolist()} with roots {np.round(roots, 4).tolist()}"
        )


class HighGainObserver(_AbstractLinearObserver):
    r"""Khalil's high-gain observer per channel, with the known input (module docstring).

    - `epsilon` [s] (2,) $> 0$: $(\varepsilon_{xyz}, \varepsilon_\psi)$, default 1/40 each;
      a scalar is shared.
    - `position_coefficients` ($m$,) and `yaw_coefficients` ($m'$,): $a_1..a_m$ of a
      Hurwitz polynomial, $m = 4$ ($m' = 2$), or 5 (3) when `extended`; default those of
      $(s + 1)^m$.
    - `extended` (static): add the disturbance state $\hat\sigma$ (Freidovich and Khalil's
      extended high-gain observer); default False.
    """

    epsilon: Float[Array, "2"]
    position_coefficients: Float[Array, " m"]
    yaw_coefficients: Float[Array, " m"]
    extended: bool = eqx.field(static=True)

    def __init__(
        self,
        epsilon: ArrayLike = 1.0 / 40.0,
        position_coefficients: ArrayLike | None = None,
        yaw_coefficients: ArrayLike | None = None,
        extended: bool = False,
    ):
        ext = 1 if extended else 0
        self.epsilon = jnp.broadcast_to(jnp.asarray(epsilon, jnp.float64), (2,))
        self.position_coefficients = _coefficients(
            position_coefficients, 4 + ext, "HighGainObserver.position_coefficients"
        )
        self.yaw_coefficients = _coefficients(
            yaw_coefficients, 2 + ext, "HighGainObserver.yaw_coefficients"
        )
        self.extended = bool(extended)

    def __check_init__(self):
        check_range("HighGainObserver.epsilon", self.epsilon, low=0.0)
        _check_hurwitz("HighGainObserver.position_coefficients", self.position_coefficients)
        _check_hurwitz("HighGainObserver.yaw_coefficients", self.yaw_coefficients)

    def _extended(self) -> bool:
        return self.extended

    def _gains(self):
        def scaled(a, eps):
            return jnp.stack([a[i] / eps ** (i + 1) for i in range(a.shape[0])])

        pos = scaled(self.position_coefficients, self.epsilon[0])
        return jnp.broadcast_to(pos, (3, pos.shape[0])), scaled(
            self.yaw_coefficients, self.epsilon[1]
        )


class ExtendedStateObserver(_AbstractLinearObserver):
    r"""Han's linear extended-state observer per channel, with Gao's bandwidth
    parameterisation (module docstring): every pole of the error dynamics at $-\omega_o$.

    - `bandwidth` [rad/s] (2,) $> 0$: $(\omega_{xyz}, \omega_\psi)$, default 40 each; a
      scalar is shared.
    """

    bandwidth: Float[Array, "2"]

    def __init__(
        self,
        bandwidth: ArrayLike = 40.0,
    ):
        self.bandwidth = jnp.broadcast_to(jnp.asarray(bandwidth, jnp.float64), (2,))

    def __check_init__(self):
        check_range("ExtendedStateObserver.bandwidth", self.bandwidth, low=0.0)

    def _extended(self) -> bool:
        return True

    def _gains(self):
        pos = _binomial_gains(self.bandwidth[0], _ORDERS[0] + 1)
        return jnp.broadcast_to(pos, (3, pos.shape[0])), _binomial_gains(
            self.bandwidth[1], _ORDERS[1] + 1
        )
