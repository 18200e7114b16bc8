r"""Derivative sources: where the outer loop's output derivatives come from.

The controller (14) needs the outputs' derivatives $y^{(k)}$, $k = 0..3$ for $x, y, z$ and
$k = 0, 1$ for $\psi$ (`docs/model.md`, "Derivative sources"). A derivative source is a
small `eqx.Module` with its own state pytree, stepped once per sampling period:

- `init(measurement, position_offset, yaw_offset)`: the state at $t = 0$ from the first
  (noise-free) measurement and the case's initial estimate offsets (a source without an
  initial estimate ignores them);
- `estimates(state, measurement, dt, x, nominal)`: $\hat y^{(k)}$ at $t_k$ as a (4, 5) array,
  rows $x, y, z, \psi$, columns $k = 0..4$, zero where the source has no estimate; an
  observer uses its state (and, if it likes, the measurement $y_k$); `x` (the true state)
  and `nominal` (the controller's model) are there for idealised sources only;
- `disturbance_estimate(state)`: $\hat\xi$ (4,), which the outer loop subtracts when the
  loop compensates (zeros for a source that estimates none);
- `step(state, measurement, v, dt)`: the state after the update with $y_k$ and the known
  input $v_k$, and the raw injections (4,) of the step (zeros if the source has none).

The paper's observer (`HOSMObserver`), the true state's Lie derivatives (`TrueDerivatives`)
and backward differences of the measurements (`FiniteDifferences`) implement it, and a
design of one's own does the same: `ClosedLoop(observer=MyObserver(...))` runs through
`simulate`, the Monte Carlo engine and the tuners unchanged.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PyTree

from ._lie import quadrotor_lie_derivatives
from ._model import QuadrotorParams


class AbstractDerivativeSource(eqx.Module):
    """The interface of a derivative source (module docstring); a subclass implements
    `init`, `estimates` and `step`, and `disturbance_estimate` if it has one."""

    @abc.abstractmethod
    def init(
        self,
        measurement: Float[Array, "4"],
        position_offset: ArrayLike = 0.0,
        yaw_offset: ArrayLike = 0.0,
    ) -> PyTree:
        """The state at $t = 0$."""

    @abc.abstractmethod
    def estimates(
        self,
        state: PyTree,
        measurement: Float[Array, "4"],
        dt: float,
        x: Float[Array, "14"],
        nominal: QuadrotorParams,
    ) -> Float[Array, "4 5"]:
        r"""$\hat y^{(k)}$ at the sampling instant (rows $x, y, z, \psi$, columns $k$)."""

    def disturbance_estimate(self, state: PyTree) -> Float[Array, "4"]:
        r"""$\hat\xi$; zeros for a source that estimates no disturbance."""
        del state
        return jnp.zeros(4, jnp.float64)

    @abc.abstractmethod
    def step(
        self,
        state: PyTree,
        measurement: Float[Array, "4"],
        v: Float[Array, "4"],
        dt: float,
    ) -> tuple[PyTree, Float[Array, "4"]]:
        """The state after one sampling period, and the step's raw injections."""


class TrueDerivatives(AbstractDerivativeSource):
    r"""The idealised source: $\hat y^{(k)} = L_f^k h(x)$ at the true state, computed with the
    controller's model (`nominal`), $k = 0..3$ ($\psi$: 0, 1). No state, no disturbance
    estimate."""

    def init(self, measurement, position_offset=0.0, yaw_offset=0.0) -> tuple:
        del measurement, position_offset, yaw_offset
        return ()

    def estimates(self, state, measurement, dt, x, nominal) -> Float[Array, "4 5"]:
        del state, measurement, dt
        lie = quadrotor_lie_derivatives(x, nominal, order=3)
        y_est = jnp.concatenate([lie.along_f[:4].T, jnp.zeros((4, 1), x.dtype)], axis=1)
        return y_est.at[3, 2:].set(0.0)

    def step(self, state, measurement, v, dt) -> tuple[tuple, Float[Array, "4"]]:
        del measurement, v, dt
        return state, jnp.zeros(4, jnp.float64)


class FiniteDifferences(AbstractDerivativeSource):
    r"""Backward differences of the last four measurements $y_k, y_{k-1}, y_{k-2}, y_{k-3}$:
    $\nabla y / dt$, $\nabla^2 y / dt^2$, $\nabla^3 y / dt^3$ ($\psi$: up to the first). The
    plain baseline against which the observer's chattering is judged. The state holds the
    last three measurements (rows, newest first), all equal to the first one at $t = 0$;
    no disturbance estimate."""

    def init(self, measurement, position_offset=0.0, yaw_offset=0.0) -> Float[Array, "3 4"]:
        del position_offset, yaw_offset
        return jnp.broadcast_to(measurement, (3, 4))

    def estimates(self, state, measurement, dt, x, nominal) -> Float[Array, "4 5"]:
        del x, nominal
        h0, h1, h2, h3 = measurement, state[0], state[1], state[2]
        d1 = (h0 - h1) / dt
        d2 = (h0 - 2 * h1 + h2) / dt**2
        d3 = (h0 - 3 * h1 + 3 * h2 - h3) / dt**3
        est = jnp.stack([h0, d1, d2, d3, jnp.zeros_like(h0)], axis=1)
        return est.at[3, 2:].set(0.0)

    def step(self, state, measurement, v, dt) -> tuple[Float[Array, "3 4"], Float[Array, "4"]]:
        del v, dt
        return jnp.concatenate([measurement[None], state[:2]], axis=0), jnp.zeros(4)

