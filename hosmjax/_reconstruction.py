r"""Output-state reconstruction (paper, equations (24)-(27), with `docs/model.md`'s corrections).

From the observer's estimates of acceleration $a = \hat x_3$ and jerk $j = \hat x_4$ per axis,
the yaw estimate $\hat\psi = \hat x_5$ and rate $\hat x_6$, and the controller's own thrust
states $(\zeta, \xi)$, the nominal undisturbed model is inverted:

$$\hat\phi = \arcsin\!\Big(\frac{-m (a_x S_\psi - a_y C_\psi)}{\zeta}\Big),\qquad
\hat\theta = \arcsin\!\Big(\frac{-m (a_x C_\psi + a_y S_\psi)}{\zeta C_{\hat\phi}}\Big)$$

(correction 1: the $1/C_{\hat\phi}$ is inside the arcsin). Their rates are the derivative of
this map along $(a' = j,\ \psi' = \hat x_6,\ \zeta' = \xi)$, taken with `jax.jvp` rather than
the paper's hand formulas (25)-(26) (correction 5). Body rates follow from
$(p, q, r) = M(\hat\theta, \hat\phi)^{-1} (\hat x_6, \hat\theta', \hat\phi')$ (27), and the
velocity is $\hat x_2$.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._fastmath import cos, sincos
from ._model import QuadrotorParams


def _angles(acc_xy, psi, zeta, m, max_sine):
    """Angles of (24) and their arcsin arguments (clipped to `max_sine` for the angles)."""
    sp, cp = sincos(psi)
    s_phi = -m * (acc_xy[0] * sp - acc_xy[1] * cp) / zeta
    phi = jnp.arcsin(jnp.clip(s_phi, -max_sine, max_sine))
    s_theta = -m * (acc_xy[0] * cp + acc_xy[1] * sp) / (zeta * cos(phi))
    theta = jnp.arcsin(jnp.clip(s_theta, -max_sine, max_sine))
    return jnp.stack([theta, phi]), jnp.stack([s_theta, s_phi])


def reconstruct_state(
    position_estimates: Float[Array, "3 4"],
    yaw_estimates: Float[Array, "2"],
    zeta: Float[Array, ""],
    xi: Float[Array, ""],
    params: QuadrotorParams,
    max_sine: float = 1.0 - 1e-9,
) -> tuple[Float[Array, "14"], Bool[Array, ""]]:
    r"""The reconstructed extended state $\hat x$ (ordered as `STATE_NAMES`) and a flag that is
    true where the map is defined ($|\sin| <$ `max_sine` for both angles, $\zeta \ne 0$).

    `position_estimates[k]` $= (\hat x_1, \hat x_2, \hat x_3, \hat x_4)$ for axis $k$ (position,
    velocity, acceleration, jerk); `yaw_estimates` $= (\hat x_5, \hat x_6)$. Outside the domain
    the arcsin arguments are clipped (no NaN) and the flag is false.
    """
    acc = position_estimates[:2, 2]
    jerk = position_estimates[:2, 3]
    psi, psi_dot = yaw_estimates[0], yaw_estimates[1]
    zeta_safe = jnp.where(zeta == 0.0, 1.0, zeta)

    (angles, sines), (angle_rates, _) = jax.jvp(
        lambda a, p, z: _angles(a, p, z, params.m, max_sine),
        (acc, psi, zeta_safe),
        (jerk, psi_dot, xi),
    )
    theta, phi = angles[0], angles[1]
    # (p, q, r) = M^{-1} (psi', theta', phi'), written out (see `euler_rate_matrix_inverse`)
    st, ct = sincos(theta)
    sp, cp = sincos(phi)
    theta_dot, phi_dot = angle_rates[0], angle_rates[1]
    rates = jnp.stack(
        [
            phi_dot - st * psi_dot,
            cp * theta_dot + sp * ct * psi_dot,
            -sp * theta_dot + cp * ct * psi_dot,
        ]
    )
    ok = (jnp.max(jnp.abs(sines)) < max_sine) & (zeta != 0.0) & jnp.all(jnp.isfinite(sines))
    x_hat = jnp.concatenate(
        [
            position_estimates[:, 0],
            jnp.stack([psi, theta, phi]),
            position_estimates[:, 1],
            rates,
            jnp.stack([zeta, xi]),
        ]
    )
    return x_hat, ok


class AbstractInnerState(eqx.Module):
    r"""The state $x_{\mathrm{in}}$ the inner loop linearizes on (`docs/model.md`, "Inner
    loop"): called as `inner(x, estimates, nominal)` with the true state `x` (14,), the
    derivative source's estimates (4, 5) and the controller's model, it returns
    $x_{\mathrm{in}}$ and whether it is defined (False makes the step singular)."""

    @abc.abstractmethod
    def __call__(
        self, x: Float[Array, "14"], estimates: Float[Array, "4 5"], nominal: QuadrotorParams
    ) -> tuple[Float[Array, "14"], Bool[Array, ""]]: ...


class ReconstructedState(AbstractInnerState):
    r"""The practical loop: the state rebuilt from the estimates by (24)-(27)
    (`reconstruct_state`), with the controller's own thrust states $(\zeta, \xi)$."""

    def __call__(self, x, estimates, nominal):
        return reconstruct_state(estimates[:3, :4], estimates[3, :2], x[12], x[13], nominal)


class TrueState(AbstractInnerState):
    """The idealised loop: the true state, always defined."""

    def __call__(self, x, estimates, nominal):
        del estimates, nominal
        return x, jnp.asarray(True)
