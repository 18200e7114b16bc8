r"""The quadrotor's extended 14-state model (paper, equations (1)-(7); `docs/model.md`).

State, in this order everywhere in the package:

$$x = (x_0, y_0, z_0, \psi, \theta, \phi, u_0, v_0, w_0, p, q, r, \zeta, \xi)$$

with the inertial frame's $z$ pointing down, ZYX Euler angles, inertial velocity
$(u_0, v_0, w_0)$, body rates $\omega = (p, q, r)$ and the thrust $\zeta = u_1$ delayed by the
double integrator (7): $\zeta' = \xi$, $\xi' = \bar u_1$. Inputs
$\bar u = (\bar u_1, u_2, u_3, u_4)$; outputs $y = h(x) = (x_0, y_0, z_0, \psi)$.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._fastmath import sincos
from ._validation import check_range

STATE_NAMES: tuple[str, ...] = (
    "x0", "y0", "z0", "psi", "theta", "phi", "u0", "v0", "w0", "p", "q", "r", "zeta", "xi",
)  # fmt: skip
STATE_UNITS: tuple[str, ...] = (
    "m", "m", "m", "rad", "rad", "rad", "m/s", "m/s", "m/s",
    "rad/s", "rad/s", "rad/s", "N", "N/s",
)  # fmt: skip
INPUT_NAMES: tuple[str, ...] = ("ubar1", "u2", "u3", "u4")
INPUT_UNITS: tuple[str, ...] = ("N/s^2", "N", "N", "N m")
OUTPUT_NAMES: tuple[str, ...] = ("x0", "y0", "z0", "psi")
OUTPUT_UNITS: tuple[str, ...] = ("m", "m", "m", "rad")
DISTURBANCE_NAMES: tuple[str, ...] = ("A_x", "A_y", "A_z", "A_p", "A_q", "A_r")
DISTURBANCE_UNITS: tuple[str, ...] = ("N", "N", "N", "N m", "N m", "N m")
N_STATE = 14
N_INPUT = 4


def _f64(x):
    return jnp.asarray(x, dtype=jnp.float64)


class QuadrotorParams(eqx.Module):
    r"""Physical parameters of the quadrotor (paper, section V; `docs/model.md`, "Parameters").

    Every field is an array, so a batch of parameter sets is a `QuadrotorParams` whose
    fields have a leading batch dimension (and `jax.vmap` maps over it).

    **Fields** (paper values as defaults):

    - `m`: mass [kg], $> 0$ (2).
    - `Ix`, `Iy`, `Iz`: principal inertias [kg m^2], $> 0$ (1.2416 each).
    - `d`: arm length [m], $> 0$ (0.1); the roll and pitch torques are $d u_2$, $d u_3$.
    - `g`: gravity [m/s^2], $> 0$ (9.81).
    - `C`: rotor force-to-moment factor [m], $> 0$: $u_4 = C (F_1 - F_2 + F_3 - F_4)$.
      Not given in the paper; the default 0.05 m is a typical drag-to-thrust ratio of small
      rotors.
    """

    m: Float[Array, "*batch"] = eqx.field(default=2.0, converter=_f64)
    Ix: Float[Array, "*batch"] = eqx.field(default=1.2416, converter=_f64)
    Iy: Float[Array, "*batch"] = eqx.field(default=1.2416, converter=_f64)
    Iz: Float[Array, "*batch"] = eqx.field(default=1.2416, converter=_f64)
    d: Float[Array, "*batch"] = eqx.field(default=0.1, converter=_f64)
    g: Float[Array, "*batch"] = eqx.field(default=9.81, converter=_f64)
    C: Float[Array, "*batch"] = eqx.field(default=0.05, converter=_f64)

    def __check_init__(self):
        for name in ("m", "Ix", "Iy", "Iz", "d", "g", "C"):
            check_range(f"QuadrotorParams.{name}", getattr(self, name), low=0.0)

    @property
    def hover_thrust(self) -> Float[Array, "*batch"]:
        r"""Thrust that balances gravity, $m g$ [N]."""
        return self.m * self.g


def euler_rate_matrix(theta, phi) -> Float[Array, "3 3"]:
    r"""$M(\theta, \phi)$ of (1)-(3): $(\psi', \theta', \phi') = M (p, q, r)$."""
    st, ct = sincos(theta)
    sp, cp = sincos(phi)
    zero = jnp.zeros_like(theta)
    one = jnp.ones_like(theta)
    return jnp.stack(
        [
            jnp.stack([zero, sp / ct, cp / ct]),
            jnp.stack([zero, cp, -sp]),
            jnp.stack([one, sp * st / ct, cp * st / ct]),
        ]
    )


def euler_rate_matrix_inverse(theta, phi) -> Float[Array, "3 3"]:
    r"""Closed-form $M(\theta, \phi)^{-1}$: $(p, q, r) = M^{-1} (\psi', \theta', \phi')$.

    $p = \phi' - S_\theta \psi'$, $q = C_\phi \theta' + S_\phi C_\theta \psi'$,
    $r = -S_\phi \theta' + C_\phi C_\theta \psi'$.
    """
    st, ct = sincos(theta)
    sp, cp = sincos(phi)
    zero = jnp.zeros_like(theta)
    one = jnp.ones_like(theta)
    return jnp.stack(
        [
            jnp.stack([-st, zero, one]),
            jnp.stack([sp * ct, cp, zero]),
            jnp.stack([cp * ct, -sp, zero]),
        ]
    )


def thrust_direction(psi, theta, phi) -> Float[Array, "3"]:
    r"""Unit vector $R e_3$ such that the thrust force is $-\zeta R e_3$ (equations (4)-(6))."""
    return jnp.stack(_thrust_direction_parts(psi, theta, phi))


def _thrust_direction_parts(psi, theta, phi):
    """`thrust_direction` as a tuple (no stack, see `_quadrotor_rhs_parts`)."""
    spsi, cpsi = sincos(psi)
    st, ct = sincos(theta)
    sp, cp = sincos(phi)
    return cp * cpsi * st + sp * spsi, cp * st * spsi - cpsi * sp, ct * cp


def euler_rates(theta, phi, w: Float[Array, "3"]) -> Float[Array, "3"]:
    r"""$M(\theta, \phi)\,\omega$ written out: with $a = S_\phi q + C_\phi r$,
    $\psi' = a / C_\theta$, $\theta' = C_\phi q - S_\phi r$, $\phi' = p + a\,S_\theta / C_\theta$
    (equations (1)-(3))."""
    return jnp.stack(_euler_rates_parts(theta, phi, w[0], w[1], w[2]))


def _euler_rates_parts(theta, phi, p, q, r):
    """`euler_rates` on scalars, as a tuple (no stack, see `_quadrotor_rhs_parts`)."""
    st, ct = sincos(theta)
    sp, cp = sincos(phi)
    a = sp * q + cp * r
    return a / ct, cp * q - sp * r, p + a * st / ct


def quadrotor_rhs(
    x: Float[Array, "14"],
    u: Float[Array, "4"],
    A: Float[Array, "6"],
    params: QuadrotorParams,
) -> Float[Array, "14"]:
    r"""Time derivative of the extended state for given input and aerodynamic terms.

    Equations (1)-(7) of the paper as written in `docs/model.md` ("Dynamics"):

    $$(\psi', \theta', \phi') = M(\theta, \phi)\,\omega,\quad
    m (u_0, v_0, w_0)' = (A_x, A_y, A_z + m g) - \zeta R e_3,$$
    $$J \omega' = -\omega \times J\omega + (A_p + d u_2, A_q + d u_3, A_r + u_4),
    \quad \zeta' = \xi,\quad \xi' = \bar u_1.$$

    `A = (A_x, A_y, A_z, A_p, A_q, A_r)` are the aerodynamic disturbance forces [N] and
    moments [N m]. The right-hand side is affine in `u`. Evaluated by one `jax.jit`-ed
    function, so that the nested `jvp`s of the loop trace it once.
    """
    return _quadrotor_rhs(x, u, A, params)


@jax.jit
def _quadrotor_rhs(x, u, A, params):
    return jnp.stack(_quadrotor_rhs_parts(tuple(x[i] for i in range(14)), u, A, params))


@jax.jit
def _quadrotor_rhs_parts(xs, u, A, params):
    """`quadrotor_rhs` on the state as a tuple of 14 scalars, returning a tuple of 14.

    The plant's solver steps the state in this form (see `plant_step`). Written out
    componentwise and stacked nowhere inside: under `vmap`, small matrix products become
    batched `dot`s, and every intermediate `stack` that becomes the root of one of XLA's
    fused loops is evaluated element by element, each element recomputing the sines it
    shares with the others."""
    psi, theta, phi = xs[3], xs[4], xs[5]
    p, q, r = xs[9], xs[10], xs[11]
    zeta, xi = xs[12], xs[13]
    euler_dot = _euler_rates_parts(theta, phi, p, q, r)
    n = _thrust_direction_parts(psi, theta, phi)  # R e3
    m = params.m
    acc = ((A[0] - zeta * n[0]) / m, (A[1] - zeta * n[1]) / m, (A[2] - zeta * n[2]) / m + params.g)
    Ix, Iy, Iz = params.Ix, params.Iy, params.Iz
    # J w' = -w x (J w) + torque with J = diag(Ix, Iy, Iz)
    w_dot = (
        ((Iy - Iz) * q * r + A[3] + params.d * u[1]) / Ix,
        ((Iz - Ix) * p * r + A[4] + params.d * u[2]) / Iy,
        ((Ix - Iy) * p * q + A[5] + u[3]) / Iz,
    )
    return (xs[6], xs[7], xs[8], *euler_dot, *acc, *w_dot, xi, u[0])


def drift(x: Float[Array, "14"], params: QuadrotorParams) -> Float[Array, "14"]:
    r"""Drift field $f(x)$ of the nominal, undisturbed model: `quadrotor_rhs(x, 0, 0)`."""
    return quadrotor_rhs(x, jnp.zeros(N_INPUT, x.dtype), jnp.zeros(6, x.dtype), params)


def input_matrix(x: Float[Array, "14"], params: QuadrotorParams) -> Float[Array, "14 4"]:
    r"""Input fields $g_j(x)$ as columns: $\partial (\text{rhs}) / \partial \bar u$ (exact: the
    model is affine in $\bar u$)."""
    zero_u = jnp.zeros(N_INPUT, x.dtype)
    zero_a = jnp.zeros(6, x.dtype)
    return jax.jacfwd(lambda u: quadrotor_rhs(x, u, zero_a, params))(zero_u)


def output(x: Float[Array, "14"], params: QuadrotorParams | None = None) -> Float[Array, "4"]:
    r"""Measured outputs $h(x) = (x_0, y_0, z_0, \psi)$."""
    del params
    return x[0:4]


def _rotor_matrix(C) -> Float[Array, "4 4"]:
    one = jnp.ones_like(C)
    zero = jnp.zeros_like(C)
    return jnp.stack(
        [
            jnp.stack([one, one, one, one]),
            jnp.stack([zero, -one, zero, one]),
            jnp.stack([-one, zero, one, zero]),
            jnp.stack([C, -C, C, -C]),
        ]
    )


def rotor_matrix(params: QuadrotorParams) -> Float[Array, "4 4"]:
    r"""The linear map $F \mapsto (u_1, u_2, u_3, u_4)$ of section II with `docs/model.md`'s
    correction 4: $u_1 = \sum F_i$, $u_2 = F_4 - F_2$, $u_3 = F_3 - F_1$,
    $u_4 = C (F_1 - F_2 + F_3 - F_4)$."""
    return _rotor_matrix(params.C)


def controls_from_rotor_forces(
    forces: Float[Array, "4"], params: QuadrotorParams
) -> Float[Array, "4"]:
    """$(u_1, u_2, u_3, u_4)$ from the rotor forces $(F_1, F_2, F_3, F_4)$ [N]."""
    return rotor_matrix(params) @ forces


def rotor_forces(u: Float[Array, "4"], params: QuadrotorParams) -> Float[Array, "4"]:
    r"""Rotor forces $(F_1, \dots, F_4)$ [N] from $(u_1, u_2, u_3, u_4)$: the closed-form
    inverse of `rotor_matrix`.

    With $E = u_4 / C = (F_1 + F_3) - (F_2 + F_4)$:
    $F_{1,3} = ((u_1 + E)/2 \mp u_3)/2$, $F_{2,4} = ((u_1 - E)/2 \mp u_2)/2$.
    """
    u1, u2, u3, u4 = u[0], u[1], u[2], u[3]
    e = u4 / params.C
    s13 = 0.5 * (u1 + e)
    s24 = 0.5 * (u1 - e)
    return jnp.stack([0.5 * (s13 - u3), 0.5 * (s24 - u2), 0.5 * (s13 + u3), 0.5 * (s24 + u2)])


def hover_state(
    params: QuadrotorParams,
    position: ArrayLike = (0.0, 0.0, 0.0),
    psi: ArrayLike = 0.0,
) -> Float[Array, "14"]:
    """Extended state at rest in hover: level, zero velocity, thrust $\\zeta = m g$, $\\xi = 0$."""
    pos = jnp.asarray(position, jnp.float64)
    z = jnp.zeros((), jnp.float64)
    return jnp.concatenate(
        [pos, jnp.stack([_f64(psi), z, z]), jnp.zeros(6), jnp.stack([params.hover_thrust, z])]
    )
