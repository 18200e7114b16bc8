r"""The paper's high-order sliding-mode observer (equations (19)-(21); `docs/model.md`).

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

from ._differentiator import SMOOTHING_MODES, LevantDifferentiator
from ._sources import AbstractDerivativeSource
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


def _gain_table(gamma, alpha):
    r"""Per-axis Levant gains from the paper's $\gamma_{1..4}$ and $(\alpha_4, \alpha_6)$:
    rows $x, y, z$ of $(\gamma_1, \gamma_2, \gamma_3, \alpha_4)$, and $(\gamma_4, \alpha_6)$."""
    gamma, alpha = _f64(gamma), _f64(alpha)
    row = jnp.concatenate([gamma[..., :3], alpha[..., :1]], axis=-1)
    position = jnp.broadcast_to(row[..., None, :], (*row.shape[:-1], 3, 4))
    yaw = jnp.stack([gamma[..., 3], alpha[..., 1]], axis=-1)
    return position, yaw


def _per_channel(x):
    r"""A filter time constant per channel $(x, y, z, \psi)$: a scalar broadcasts to (4,)."""
    x = _f64(x)
    return jnp.broadcast_to(x, (4,)) if x.ndim == 0 else x


class HOSMObserver(AbstractDerivativeSource):
    r"""The paper's observer (20)-(21) with its disturbance-estimate filter, a derivative
    source (`AbstractDerivativeSource`): its estimates are its state, its disturbance
    estimate the filtered injections $\hat\xi$.

    Build it from the paper's gains, `HOSMObserver(gamma=..., alpha=...)`, shared by the three
    position axes as in the paper, or per axis with `position_gains` and `yaw_gains`.

    **Fields**

    - `position_gains` (3, 4) $> 0$: rows $x, y, z$, each the Levant gains
      $(\gamma_1, \gamma_2, \gamma_3, \alpha_4)$ of that axis's third-order differentiator;
      from `gamma`, `alpha` every row is $(\gamma_1, \gamma_2, \gamma_3, \alpha_4)$.
    - `yaw_gains` (2,) $> 0$: $(\gamma_4, \alpha_6)$ of the yaw differentiator.
    - `lipschitz` $= (L_{xyz}, L_\psi)$, default $(1, 1)$, $> 0$: scales the gains as in
      Levant's differentiator.
    - `filter_time_constant` [s] (4,), one per channel $x, y, z, \psi$ (a scalar is shared),
      default 0.05, $> 0$: the low-pass filter of $z_4, z_6$ (not given in the paper).
    - `discretization` (static): `"euler"` (the paper's implied explicit Euler) or
      `"taylor"` (Taylor-augmented, Levant's accuracy).
    - `smoothing` (static) $\ge 0$ and `smoothing_mode` (static, `"relative"` or
      `"absolute"`): 0 is the exact observer; $c > 0$ is the smooth surrogate of tuning's
      gradient path (`LevantDifferentiator`).

    Constructor defaults are the paper's: $\gamma = (3, 2.5, 1.5, 1.5)$, $\alpha = (1.1, 1.1)$.
    """

    position_gains: Float[Array, "*batch 3 4"]
    yaw_gains: Float[Array, "*batch 2"]
    lipschitz: Float[Array, "*batch 2"]
    filter_time_constant: Float[Array, "*batch 4"]
    discretization: str = eqx.field(static=True)
    smoothing: float = eqx.field(static=True)
    smoothing_mode: str = eqx.field(static=True)

    def __init__(
        self,
        gamma: ArrayLike = (3.0, 2.5, 1.5, 1.5),
        alpha: ArrayLike = (1.1, 1.1),
        lipschitz: ArrayLike = (1.0, 1.0),
        filter_time_constant: ArrayLike = 0.05,
        discretization: str = "euler",
        smoothing: float = 0.0,
        smoothing_mode: str = "relative",
        *,
        position_gains: ArrayLike | None = None,
        yaw_gains: ArrayLike | None = None,
    ):
        check_range("HOSMObserver.gamma", gamma, low=0.0)
        check_range("HOSMObserver.alpha", alpha, low=0.0)
        g, a = _f64(gamma), _f64(alpha)
        if g.shape[-1:] != (4,) or a.shape[-1:] != (2,):
            raise ValueError(
                "HOSMObserver.gamma must have 4 entries and HOSMObserver.alpha 2; got shapes "
                f"{g.shape} and {a.shape}"
            )
        position, yaw = _gain_table(g, a)
        self.position_gains = position if position_gains is None else _f64(position_gains)
        self.yaw_gains = yaw if yaw_gains is None else _f64(yaw_gains)
        self.lipschitz = _f64(lipschitz)
        self.filter_time_constant = _per_channel(filter_time_constant)
        self.discretization = discretization
        self.smoothing = smoothing
        self.smoothing_mode = smoothing_mode

    def __check_init__(self):
        check_range("HOSMObserver.smoothing", self.smoothing, low=0.0, low_inclusive=True)
        check_choice("HOSMObserver.smoothing_mode", self.smoothing_mode, SMOOTHING_MODES)
        check_range("HOSMObserver.position_gains", self.position_gains, low=0.0)
        check_range("HOSMObserver.yaw_gains", self.yaw_gains, low=0.0)
        check_range("HOSMObserver.lipschitz", self.lipschitz, low=0.0)
        check_range("HOSMObserver.filter_time_constant", self.filter_time_constant, low=0.0)
        check_choice("HOSMObserver.discretization", self.discretization, DISCRETIZATIONS)
        if self.position_gains.shape[-2:] != (3, 4) or self.yaw_gains.shape[-1:] != (2,):
            raise ValueError(
                "HOSMObserver.position_gains must have shape (3, 4) (rows x, y, z: gamma_1, "
                "gamma_2, gamma_3, alpha_4) and HOSMObserver.yaw_gains 2 entries (gamma_4, "
                f"alpha_6); got {self.position_gains.shape} and {self.yaw_gains.shape}"
            )
        if self.filter_time_constant.shape[-1:] != (4,):
            raise ValueError(
                "HOSMObserver.filter_time_constant must be a scalar or have 4 entries (x, y, z, "
                f"psi); got shape {self.filter_time_constant.shape}"
            )

    @property
    def gamma(self) -> Float[Array, "*batch 4"]:
        r"""$(\gamma_1, \gamma_2, \gamma_3)$ of the $x$ axis and $\gamma_4$: the paper's gains
        when the three axes share theirs."""
        return jnp.concatenate([self.position_gains[..., 0, :3], self.yaw_gains[..., :1]], -1)

    @property
    def alpha(self) -> Float[Array, "*batch 2"]:
        r"""$\alpha_4$ of the $x$ axis and $\alpha_6$ (the paper's when the axes share them)."""
        return jnp.stack([self.position_gains[..., 0, 3], self.yaw_gains[..., 1]], axis=-1)

    def differentiators(self) -> tuple[LevantDifferentiator, ...]:
        """The differentiators of the $x$, $y$, $z$ (order 3) and yaw (order 1) channels."""
        pos = tuple(
            LevantDifferentiator(
                order=3,
                lipschitz=self.lipschitz[0],
                gains=self.position_gains[i],
                discretization=self.discretization,
                smoothing=self.smoothing,
                smoothing_mode=self.smoothing_mode,
            )
            for i in range(3)
        )
        yaw = LevantDifferentiator(
            order=1,
            lipschitz=self.lipschitz[1],
            gains=self.yaw_gains,
            discretization=self.discretization,
            smoothing=self.smoothing,
            smoothing_mode=self.smoothing_mode,
        )
        return (*pos, yaw)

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

    def estimates(
        self,
        state: ObserverState,
        measurement: Float[Array, "4"],
        dt: float,
        x: Float[Array, "14"],
        nominal,
    ) -> Float[Array, "4 5"]:
        r"""$\hat y^{(k)}$ of the state (`ObserverState.output_derivatives`), before the
        update with $y_k$."""
        del measurement, dt, x, nominal
        return state.output_derivatives()

    def disturbance_estimate(self, state: ObserverState) -> Float[Array, "4"]:
        r"""$\hat\xi$: the filtered injections."""
        return state.filtered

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
        *pos_diff, yaw_diff = self.differentiators()
        # One differentiator per axis, unrolled: a `vmap` over the three axes would make the
        # axis the innermost (unit-stride) dimension of every fused loop under the case batch.
        steps = [d.step(state.position[i], measurement[i], dt, v[i])
                 for i, d in enumerate(pos_diff)]  # fmt: skip
        pos = jnp.stack([z for z, _ in steps])
        w_pos = jnp.stack([w for _, w in steps])
        yaw, w_yaw = yaw_diff.step(state.yaw, measurement[3], dt, v[3])
        raw = jnp.concatenate([w_pos[:, 3], w_yaw[1:2]])
        gain = -jnp.expm1(-dt / self.filter_time_constant)
        filtered = state.filtered + gain * (raw - state.filtered)
        return ObserverState(position=pos, yaw=yaw, filtered=filtered), raw
