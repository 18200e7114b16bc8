r"""The paper's high-order sliding-mode observer (equations (19)-(21); MODEL.md).

Per position axis, a third-order Levant differentiator with the known input $v_k$ (19)-(20):

$$\hat x_1' = \hat x_2 + z_1,\ \hat x_2' = \hat x_3 + z_2,\ \hat x_3' = \hat x_4 + z_3,\
\hat x_4' = v + z_4,$$
$$z_1 = \gamma_1 |x_1 - \hat x_1|^{3/4}\operatorname{sign}(\cdot),\ z_2 = \gamma_2
|z_1|^{2/3}\operatorname{sign} z_1,\ z_3 = \gamma_3 |z_2|^{1/2}\operatorname{sign} z_2,\
z_4 = \alpha_4 \operatorname{sign} z_3;$$

for yaw a first-order one with input $v_4$ (21): $z_5 = \gamma_4 |x_5 - \hat x_5|^{1/2}
\operatorname{sign}(\cdot)$, $z_6 = \alpha_6 \operatorname{sign} z_5$. The gains carry the
Lipschitz constant as in Levant's form ($\lambda_i L^{1/(n-i+1)}$, $L = 1$ in the paper).

The equivalent value of $z_4$ ($z_6$) converges in finite time to the lumped disturbance
$\xi_{123}$ ($\xi_4$) while $|\xi| < \alpha L$; its first-order low-pass filtered value
(time constant `filter_time_constant`, exact zero-order-hold discretization) is the
disturbance estimate $\hat\xi$ that the outer loop (14) subtracts.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._differentiator import LevantDifferentiator
from ._validation import check_choice, check_range

DISCRETIZATIONS = ("euler", "taylor")


def _f64(x):
    return jnp.asarray(x, dtype=jnp.float64)


class ObserverState(eqx.Module):
    r"""Observer state: `position[k]` $= (\hat x_1, \hat x_2, \hat x_3, \hat x_4)$ of axis $k$,
    `yaw` $= (\hat x_5, \hat x_6)$, and `filtered` $= \hat\xi$ (the four filtered injections)."""

    position: Float[Array, "3 4"]
    yaw: Float[Array, "2"]
    filtered: Float[Array, "4"]

    def output_derivatives(self) -> Float[Array, "4 5"]:
        r"""Estimates $\hat y^{(k)}$ as rows $x, y, z, \psi$, columns $k = 0..4$ (zeros where
        the observer has no estimate: column 4 and, for yaw, columns 2-4)."""
        pos = jnp.concatenate([self.position, jnp.zeros((3, 1), self.position.dtype)], axis=1)
        yaw = jnp.concatenate([self.yaw, jnp.zeros(3, self.yaw.dtype)])
        return jnp.concatenate([pos, yaw[None]], axis=0)


class HOSMObserver(eqx.Module):
    r"""The paper's observer (20)-(21) with its disturbance-estimate filter.

    **Fields**

    - `gamma` $= (\gamma_1, \gamma_2, \gamma_3, \gamma_4)$, default $(3, 2.5, 1.5, 1.5)$, $> 0$.
    - `alpha` $= (\alpha_4, \alpha_6)$, default $(1.1, 1.1)$, $> 0$.
    - `lipschitz` $= (L_{xyz}, L_\psi)$, default $(1, 1)$, $> 0$: scales the gains as in
      Levant's differentiator.
    - `filter_time_constant` [s], default 0.05, $> 0$: the low-pass filter of $z_4, z_6$ (not
      given in the paper).
    - `discretization` (static): `"euler"` (the paper's implied explicit Euler) or
      `"taylor"` (Taylor-augmented, Levant's accuracy).
    - `smoothing` (static) $\ge 0$: 0 is the exact observer; $\varepsilon > 0$ smooths every
      $|\cdot|^p \operatorname{sign}$ with width $\varepsilon$ (the gradient path of tuning).
    """

    gamma: Float[Array, "*batch 4"] = eqx.field(default=(3.0, 2.5, 1.5, 1.5), converter=_f64)
    alpha: Float[Array, "*batch 2"] = eqx.field(default=(1.1, 1.1), converter=_f64)
    lipschitz: Float[Array, "*batch 2"] = eqx.field(default=(1.0, 1.0), converter=_f64)
    filter_time_constant: Float[Array, "*batch"] = eqx.field(default=0.05, converter=_f64)
    discretization: str = eqx.field(default="euler", static=True)
    smoothing: float = eqx.field(default=0.0, static=True)

    def __check_init__(self):
        check_range("HOSMObserver.smoothing", self.smoothing, low=0.0, low_inclusive=True)
        check_range("HOSMObserver.gamma", self.gamma, low=0.0)
        check_range("HOSMObserver.alpha", self.alpha, low=0.0)
        check_range("HOSMObserver.lipschitz", self.lipschitz, low=0.0)
        check_range("HOSMObserver.filter_time_constant", self.filter_time_constant, low=0.0)
        check_choice("HOSMObserver.discretization", self.discretization, DISCRETIZATIONS)
        if self.gamma.shape[-1:] != (4,) or self.alpha.shape[-1:] != (2,):
            raise ValueError(
                "HOSMObserver.gamma must have 4 entries and HOSMObserver.alpha 2; got shapes "
                f"{self.gamma.shape} and {self.alpha.shape}"
            )

    def differentiators(self) -> tuple[LevantDifferentiator, LevantDifferentiator]:
        """The position (order 3) and yaw (order 1) differentiators with these gains."""
        pos = LevantDifferentiator(
            order=3,
            lipschitz=self.lipschitz[0],
            gains=jnp.concatenate([self.gamma[:3], self.alpha[:1]]),
            discretization=self.discretization,
            smoothing=self.smoothing,
        )
        yaw = LevantDifferentiator(
            order=1,
            lipschitz=self.lipschitz[1],
            gains=jnp.stack([self.gamma[3], self.alpha[1]]),
            discretization=self.discretization,
            smoothing=self.smoothing,
        )
        return pos, yaw

    def init(
        self,
        measurement: Float[Array, "4"],
        position_offset: ArrayLike = 0.0,
        yaw_offset: ArrayLike = 0.0,
    ) -> ObserverState:
        r"""Initial estimate: the measured outputs with zero derivatives, plus offsets
        (`position_offset` broadcast to (3, 4), `yaw_offset` to (2,))."""
        pos = jnp.zeros((3, 4)).at[:, 0].set(measurement[:3])
        pos = pos + jnp.broadcast_to(jnp.asarray(position_offset, jnp.float64), (3, 4))
        yaw = jnp.stack([measurement[3], jnp.zeros(())]) + jnp.broadcast_to(
            jnp.asarray(yaw_offset, jnp.float64), (2,)
        )
        return ObserverState(position=pos, yaw=yaw, filtered=jnp.zeros(4))

    def step(
        self,
        state: ObserverState,
        measurement: Float[Array, "4"],
        v: Float[Array, "4"],
        dt: float,
    ) -> tuple[ObserverState, Float[Array, "4"]]:
        r"""One sampling period: update with the measurement $y_k$ and the known input $v_k$.

        Returns the new state and the raw injections $(z_4^x, z_4^y, z_4^z, z_6)$ used at
        this step (their filtered values are in `state.filtered`).
        """
        pos_diff, yaw_diff = self.differentiators()
        # One differentiator per axis, unrolled: a `vmap` over the three axes would make the
        # axis the innermost (unit-stride) dimension of every fused loop under the case batch.
        steps = [pos_diff.step(state.position[i], measurement[i], dt, v[i]) for i in range(3)]
        pos = jnp.stack([z for z, _ in steps])
        w_pos = jnp.stack([w for _, w in steps])
        yaw, w_yaw = yaw_diff.step(state.yaw, measurement[3], dt, v[3])
        raw = jnp.concatenate([w_pos[:, 3], w_yaw[1:2]])
        gain = -jnp.expm1(-dt / self.filter_time_constant)
        filtered = state.filtered + gain * (raw - state.filtered)
        return ObserverState(position=pos, yaw=yaw, filtered=filtered), raw
