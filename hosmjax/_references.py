r"""Reference trajectories $y_d(t) = (x_d, y_d, z_d, \psi_d)$ with exact derivatives by AD.

The paper does not give its reference (Fig. 3); the default used throughout the project is
`SmoothReference()` (documented in `hosmjax.scenarios`, the one place where the paper's
open choices are made).
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._validation import check_range


def _f64(x):
    return jnp.asarray(x, dtype=jnp.float64)


def time_derivatives(fn, t: Float[Array, ""], order: int) -> Float[Array, "order1 ..."]:
    r"""$(\mathrm{fn}(t), \mathrm{fn}'(t), \dots, \mathrm{fn}^{(order)}(t))$ by nested `jax.jvp`."""

    def level(k):
        if k == 0:
            return lambda s: fn(s)[None]
        prev = level(k - 1)

        def nxt(s):
            vals, tans = jax.jvp(prev, (s,), (jnp.ones_like(s),))
            return jnp.concatenate([vals, tans[-1:]], axis=0)

        return nxt

    return level(order)(jnp.asarray(t, jnp.float64))


class AbstractReference(eqx.Module):
    """A smooth reference $t \\mapsto (x_d, y_d, z_d, \\psi_d)$ [m, m, m, rad]."""

    @abc.abstractmethod
    def __call__(self, t: Float[Array, ""]) -> Float[Array, "4"]:
        """The reference outputs at time `t`."""

    def derivatives(self, t: Float[Array, ""], order: int = 4) -> Float[Array, "5 4"]:
        r"""Row $k$ is $y_d^{(k)}(t)$, $k = 0..order$, exact by automatic differentiation."""
        return time_derivatives(self, t, order)


class SmoothReference(AbstractReference):
    r"""Sinusoids plus a smooth climb, each component

    $$y_{d,i}(t) = o_i + a_i \sin(\omega_i t + \varphi_i) + c_i (1 - e^{-t / T_c}).$$

    The default (chosen for this project; the paper gives none) is a horizontal circle of
    radius 1 m at 0.5 rad/s starting at the origin, a climb to 2 m altitude (z down, so
    $z_d \to -2$) with time constant 2 s, and a slow yaw oscillation of 0.5 rad at 0.2 rad/s.
    """

    offset: Float[Array, "4"] = eqx.field(default=(0.0, 1.0, 0.0, 0.0), converter=_f64)
    amplitude: Float[Array, "4"] = eqx.field(default=(1.0, 1.0, 0.0, 0.5), converter=_f64)
    frequency: Float[Array, "4"] = eqx.field(default=(0.5, 0.5, 0.0, 0.2), converter=_f64)
    phase: Float[Array, "4"] = eqx.field(
        default=(0.0, -jnp.pi / 2, 0.0, 0.0), converter=_f64
    )
    climb: Float[Array, "4"] = eqx.field(default=(0.0, 0.0, -2.0, 0.0), converter=_f64)
    climb_time: Float[Array, ""] = eqx.field(default=2.0, converter=_f64)

    def __check_init__(self):
        check_range("SmoothReference.climb_time", self.climb_time, low=0.0)
        check_range("SmoothReference.frequency", self.frequency, low=0.0, low_inclusive=True)

    def __call__(self, t):
        return (
            self.offset
            + self.amplitude * jnp.sin(self.frequency * t + self.phase)
            + self.climb * (1.0 - jnp.exp(-t / self.climb_time))
        )


class ConstantReference(AbstractReference):
    """A fixed set point $(x_d, y_d, z_d, \\psi_d)$ (regulation studies)."""

    value: Float[Array, "4"] = eqx.field(default=(0.0, 0.0, 0.0, 0.0), converter=_f64)

    def __call__(self, t):
        return self.value + 0.0 * t
