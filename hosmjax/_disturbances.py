r"""Aerodynamic disturbance forces and moments $A = (A_x, A_y, A_z, A_p, A_q, A_r)$.

Every disturbance is an `eqx.Module` called as `disturbance(t, x, wind) -> (6,)`, with `t` the
time [s], `x` the true extended state and `wind` the wind velocity [m/s] in the inertial
frame held over the current control period (zero when no wind process runs). Array fields
batch under `jax.vmap`; compose with `SumDisturbance`.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._fastmath import sin
from ._validation import check_choice, check_range

READINGS = ("literal", "delayed")


def _f64(x):
    return jnp.asarray(x, dtype=jnp.float64)


def _vec6(x):
    return jnp.broadcast_to(jnp.asarray(x, dtype=jnp.float64), (6,))


class AbstractDisturbance(eqx.Module):
    """Aerodynamic disturbance: `(t, x, wind) -> (A_x, A_y, A_z, A_p, A_q, A_r)` [N, N m]."""

    @abc.abstractmethod
    def __call__(
        self, t: Float[Array, ""], x: Float[Array, "14"], wind: Float[Array, "3"]
    ) -> Float[Array, "6"]:
        """Forces [N] and moments [N m] at time `t`, state `x` and wind velocity `wind`."""


class NoDisturbance(AbstractDisturbance):
    """$A \\equiv 0$ (scenario (a))."""

    def __call__(self, t, x, wind):
        return jnp.zeros(6, dtype=x.dtype)


class ConstantDisturbance(AbstractDisturbance):
    """$A \\equiv$ `value`."""

    value: Float[Array, "6"] = eqx.field(default=0.0, converter=_vec6)

    def __call__(self, t, x, wind):
        return self.value + 0.0 * t


class StepDisturbance(AbstractDisturbance):
    r"""$A_k(t) = $ `value[k]` for $t \ge$ `time[k]`, else 0."""

    value: Float[Array, "6"] = eqx.field(default=0.0, converter=_vec6)
    time: Float[Array, "6"] = eqx.field(default=0.0, converter=_vec6)

    def __call__(self, t, x, wind):
        return jnp.where(t >= self.time, self.value, 0.0)


class SwitchedSinusoid(AbstractDisturbance):
    r"""The paper's switched sinusoids (section V, scenarios (b) and (c)).

    Component $k$ is zero before its switch-on time $t_k$ and afterwards

    - `reading="literal"` (the paper's text read literally, the default):
      $A_k(t) = a_k \sin(\omega_k t + \varphi_k)$, which jumps at $t_k$;
    - `reading="delayed"`: $A_k(t) = a_k \sin(\omega_k (t - t_k) + \varphi_k)$, which starts
      from zero when $\varphi_k = 0$.

    The reading is stored as the array `delayed` (0 or 1 per component), so that cases with
    either reading stack into one batch.
    """

    amplitude: Float[Array, "6"]
    frequency: Float[Array, "6"]
    phase: Float[Array, "6"]
    switch_time: Float[Array, "6"]
    delayed: Float[Array, "6"]

    def __init__(
        self,
        amplitude: ArrayLike = 0.0,
        frequency: ArrayLike = 0.1,
        phase: ArrayLike = 0.0,
        switch_time: ArrayLike = 0.0,
        reading: str = "literal",
    ):
        check_choice("SwitchedSinusoid.reading", reading, READINGS)
        self.amplitude = _vec6(amplitude)
        self.frequency = _vec6(frequency)
        self.phase = _vec6(phase)
        self.switch_time = _vec6(switch_time)
        self.delayed = _vec6(1.0 if reading == "delayed" else 0.0)
        check_range("SwitchedSinusoid.frequency", self.frequency, low=0.0, low_inclusive=True)

    def __call__(self, t, x, wind):
        # componentwise: under `vmap` each component is then a contiguous array over the cases
        # (a (6,) vector puts the component axis innermost in XLA's fused loops)
        parts = []
        for k in range(6):
            shift = self.delayed[k] * self.switch_time[k]
            value = self.amplitude[k] * sin(self.frequency[k] * (t - shift) + self.phase[k])
            parts.append(jnp.where(t >= self.switch_time[k], value, 0.0))
        return jnp.stack(parts)


class AerodynamicDrag(AbstractDisturbance):
    r"""Drag forces from the relative wind (paper, section II: $A_i = \tfrac12 \rho C_i W^2$).

    With relative airspeed $W = w_{\text{mean}} + w - (u_0, v_0, w_0)$ (mean wind plus the wind
    process), $A_i = \tfrac12 \rho\, C_i\, W_i |W_i|$ for the forces, zero moments.
    `coefficients` $C_i$ [m^2] are drag areas (drag coefficient times reference area).
    """

    rho: Float[Array, ""] = eqx.field(default=1.225, converter=_f64)
    coefficients: Float[Array, "3"] = eqx.field(default=(0.05, 0.05, 0.08), converter=_f64)
    mean_wind: Float[Array, "3"] = eqx.field(default=(0.0, 0.0, 0.0), converter=_f64)

    def __check_init__(self):
        check_range("AerodynamicDrag.rho", self.rho, low=0.0, low_inclusive=True)
        check_range(
            "AerodynamicDrag.coefficients", self.coefficients, low=0.0, low_inclusive=True
        )

    def __call__(self, t, x, wind):
        rel = self.mean_wind + wind - x[6:9]
        force = 0.5 * self.rho * self.coefficients * rel * jnp.abs(rel)
        return jnp.concatenate([force, jnp.zeros(3, dtype=force.dtype)])


class SumDisturbance(AbstractDisturbance):
    """The sum of several disturbances (composition, e.g. sinusoids plus drag)."""

    terms: tuple[AbstractDisturbance, ...]

    def __call__(self, t, x, wind):
        total = jnp.zeros(6, dtype=x.dtype)
        for term in self.terms:
            total = total + term(t, x, wind)
        return total


PAPER_SWITCH_TIMES = (10.0, 20.0, 40.0)


def paper_force_disturbance(reading: str = "literal") -> SwitchedSinusoid:
    r"""Scenario (b): $A_x = A_y = A_z = 2 \sin 0.1 t$, switched on at 10, 20 and 40 s."""
    return _paper(amplitude=(2.0, 2.0, 2.0, 0.0, 0.0, 0.0), reading=reading, offset=0)


def paper_moment_disturbance(reading: str = "literal") -> SwitchedSinusoid:
    r"""Scenario (c): $A_p = 0.09 \sin 0.1t$, $A_q = 0.01 \sin 0.1t$, $A_r = 0.2 \sin 0.1t$,
    switched on at 10, 20 and 40 s."""
    return _paper(amplitude=(0.0, 0.0, 0.0, 0.09, 0.01, 0.2), reading=reading, offset=3)


def _paper(amplitude: ArrayLike, reading: str, offset: int) -> SwitchedSinusoid:
    switch = [1e9] * 6
    switch[offset : offset + 3] = PAPER_SWITCH_TIMES
    return SwitchedSinusoid(
        amplitude=amplitude, frequency=0.1, phase=0.0, switch_time=switch, reading=reading
    )
