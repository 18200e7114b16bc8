r"""Dryden wind turbulence (MIL-F-8785C, low altitude) as a stateful discrete-time process.

The gust velocity is generated on the fly inside a sampled-data closed loop: a
:class:`DrydenTurbulence` holds the physical parameters (airspeed, altitude,
intensities, scale lengths), :meth:`DrydenTurbulence.discretize` turns them once into a
:class:`DiscreteDryden` with the *exact* zero-order discretization of the forming
filters, and :meth:`DiscreteDryden.step` advances the five filter states by one sample
period from a `jax.random` key. Every parameter is an array, so families of cases
(different intensities, airspeeds, altitudes) batch under `jax.vmap`.

**Spectra** (MIL-F-8785C, section 3.7; also MIL-HDBK-1797 and the MathWorks *Dryden
Wind Turbulence Model* block documentation). With spatial frequency $\Omega$ [rad/m],

$$\Phi_u(\Omega) = \sigma_u^2 \frac{2 L_u}{\pi} \frac{1}{1 + (L_u \Omega)^2}, \qquad
\Phi_v(\Omega) = \sigma_v^2 \frac{L_v}{\pi} \frac{1 + 3 (L_v \Omega)^2}{(1 + (L_v\Omega)^2)^2},$$

and $\Phi_w$ as $\Phi_v$ with $(L_w, \sigma_w)$. These are **one-sided** densities:
$\int_0^\infty \Phi_i(\Omega)\, d\Omega = \sigma_i^2$. Taylor's frozen-field hypothesis
$\omega = V \Omega$ gives the one-sided temporal densities
$\Phi_i^t(\omega) = \Phi_i(\omega / V) / V$, again with $\int_0^\infty \Phi_i^t\,d\omega =
\sigma_i^2$.

**Forming filters and normalisation.** The filters quoted in the specification (and in
Moorhouse & Woodcock 1982, AFWAL-TR-81-3109),

$$H_u(s) = \sigma_u \sqrt{\frac{2 L_u}{\pi V}} \frac{1}{1 + \frac{L_u}{V} s}, \qquad
H_v(s) = \sigma_v \sqrt{\frac{L_v}{\pi V}}
\frac{1 + \sqrt{3} \frac{L_v}{V} s}{(1 + \frac{L_v}{V} s)^2},$$

satisfy $|H_i(j\omega)|^2 = \Phi_i^t(\omega)$, i.e. they reproduce the *one-sided*
density when driven by noise whose one-sided density is 1. Unit-intensity white noise
$\xi$ ($E[\xi(t)\xi(t')] = \delta(t - t')$, the derivative of a standard Wiener process)
has two-sided density $S_\xi = 1$ in the convention
$\operatorname{var} = \frac{1}{2\pi}\int_{-\infty}^{\infty} S\, d\omega$, i.e. one-sided
density $1/\pi$; fed through $H_i$ it would give variance $\sigma_i^2/\pi$. Hence the filter
realised here, driven by $dW$, is $\sqrt{\pi}\,H_i(s)$. Check, with $T_i = L_i / V$ and
$K_i$ the gain of $H_i$ ($K_u = \sigma_u\sqrt{2L_u/(\pi V)}$, $K_v = \sigma_v\sqrt{L_v/(\pi V)}$):
$\frac{1}{2\pi}\int \pi |H_u|^2 d\omega = \frac{\pi K_u^2}{2\pi}\frac{\pi}{T_u} =
\sigma_u^2$ and $\frac{1}{2\pi}\int\pi|H_v|^2 d\omega = \frac{K_v^2}{2}\frac{2\pi}{T_v}
= \sigma_v^2$ (using $\int \frac{dx}{(1+x^2)^2} = \int\frac{x^2 dx}{(1+x^2)^2} =
\frac{\pi}{2}$).

**State-space realisation** (all states in m/s). Longitudinal, one state:

$$dx_u = -\frac{x_u}{T_u} dt + \sigma_u \sqrt{2 / T_u}\, dW_u, \qquad u_g = x_u,$$

lateral/vertical, two cascaded first-order lags (with $G = 1/(1 + T s)$ the identity
$(1 + \sqrt3 T s) G^2 = \sqrt3 G + (1 - \sqrt3) G^2$ gives the zero):

$$dx_1 = -\frac{x_1}{T} dt + \sigma \sqrt{2 / T}\, dW, \quad dx_2 = \frac{x_1 - x_2}{T} dt,
\quad v_g = \tfrac{1}{\sqrt2}\left(\sqrt3\, x_1 + (1 - \sqrt3)\, x_2\right).$$

$H_v$ has relative degree 1, so the output has no direct feedthrough of the noise. The
stationary covariances (solutions of $A P + P A^\top + B B^\top = 0$) are $P_u =
\sigma_u^2$ and $P_v = \sigma_v^2 \begin{pmatrix}1 & 1/2\\ 1/2 & 1/2\end{pmatrix}$, with
$C_v P_v C_v^\top = \sigma_v^2$. The autocorrelations are
$R_u(\tau) = \sigma_u^2 e^{-V|\tau|/L_u}$ and
$R_v(\tau) = \sigma_v^2 (1 - \frac{V|\tau|}{2 L_v}) e^{-V|\tau|/L_v}$.

**Exact discretization.** Over one period $\Delta t$,
$x_{k+1} = A_d x_k + \operatorname{chol}(Q_d)\, n_k$, $n_k \sim \mathcal N(0, I)$, with
$A_d = e^{A\Delta t}$ and $Q_d = \int_0^{\Delta t} e^{A s} B B^\top e^{A^\top s} ds$,
for the two-state blocks both from one matrix exponential (Van Loan 1978,
`jax.scipy.linalg.expm`):
$\exp\begin{pmatrix}-A & BB^\top\\ 0 & A^\top\end{pmatrix}\Delta t =
\begin{pmatrix}\cdot & G_{12}\\ 0 & G_{22}\end{pmatrix}$, $A_d = G_{22}^\top$,
$Q_d = A_d G_{12}$; for the scalar $u$ block the same integral is elementary,
$A_d = e^{-\varepsilon}$, $Q_d = \sigma_u^2 (1 - e^{-2\varepsilon})$ with
$\varepsilon = \Delta t / T_u$. Since $A_d P A_d^\top + Q_d = P$ exactly, a state drawn from the
stationary law stays stationary and the output variance is $\sigma_i^2$ for *every*
$\Delta t$ (no transient, no $\Delta t$ dependence). For $\Delta t \ll T$ the two-state
$Q_d$ is ill-conditioned ($\det Q_d \propto \Delta t^4$), so the Van Loan exponential is
evaluated in dimensionless time $t/\Delta t$, with unit intensity, and with $x_2$ rescaled
by $\varepsilon/(1 + \varepsilon)$, $\varepsilon = \Delta t/T$; the Cholesky factor is then
mapped back and multiplied by $\sigma$ (so $\sigma = 0$ is allowed). For coarse steps,
$\varepsilon > 1$, where the Van Loan block $e^{+\varepsilon}$ would eventually overflow,
$Q_d = P - A_d P A_d^\top$ is used instead (exact, and free of cancellation there).

**Low-altitude parameters** (MIL-F-8785C, $h$ in feet, $h < 1000$ ft):
$L_w = h$, $L_u = L_v = h / (0.177 + 0.000823 h)^{1.2}$, $\sigma_w = 0.1\, W_{20}$,
$\sigma_u = \sigma_v = \sigma_w / (0.177 + 0.000823 h)^{0.4}$, with the wind speed at
20 ft $W_{20}$ = 15 / 30 / 45 knots for light / moderate / severe turbulence. The API is
SI (m, m/s); conversions use 1 ft = 0.3048 m and 1 kn = 1852/3600 m/s. Quadrotors fly
lower than the specification contemplates, so $h$ is clamped below at
:data:`MIN_ALTITUDE_FT` = 10 ft (3.048 m) before the formulas are evaluated. The medium /
high altitude model ($h \geq 2000$ ft, exceedance-probability table) and the transition
band are **not implemented**: :meth:`DrydenTurbulence.from_intensity` rejects
$h \geq 1000$ ft with a `ValueError`. Gust angular rates $(p_g, q_g, r_g)$ are not
modelled either.

**Axes.** Outputs $(u_g, v_g, w_g)$ are in the low-altitude turbulence (wind) axes of the
specification: $u_g$ along the mean relative airflow, $w_g$ vertical, $v_g$ completing the
right-handed triad. Rotating them into body axes is the caller's job. The frozen-field
hypothesis requires the airspeed to be large against $\sigma$; for a hovering vehicle a
positive reference airspeed must be chosen by the caller.
"""

import math
from typing import final

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import block_diag, expm
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from ._validation import check_range, check_shape

__all__ = [
    "DrydenTurbulence",
    "DiscreteDryden",
    "dryden_sample",
    "W20_KNOTS",
    "MIN_ALTITUDE_FT",
    "MAX_ALTITUDE_FT",
]

FT = 0.3048
"""One foot in metres."""
KNOT = 1852.0 / 3600.0
"""One knot in m/s."""
W20_KNOTS: dict[str, float] = {"light": 15.0, "moderate": 30.0, "severe": 45.0}
"""MIL-F-8785C wind speed at 20 ft, $W_{20}$, per intensity name, in knots."""
MIN_ALTITUDE_FT = 10.0
"""Altitudes below this (in feet) are clamped to it before evaluating the spec formulas."""
MAX_ALTITUDE_FT = 1000.0
"""Upper (exclusive) limit of the implemented low-altitude model, in feet."""


def w20_speed(intensity: str, name: str = "intensity") -> float:
    """$W_{20}$ [m/s] of a named MIL-F-8785C intensity (`W20_KNOTS`, case and surrounding
    blanks ignored); ValueError naming `name` and the allowed names otherwise."""
    key = intensity.strip().lower()
    if key not in W20_KNOTS:
        raise ValueError(
            f"{name} must be one of {sorted(W20_KNOTS)} or a W20 wind speed in m/s; "
            f"got {intensity!r}"
        )
    return W20_KNOTS[key] * KNOT


_SQRT3 = math.sqrt(3.0)
_SQRT2 = math.sqrt(2.0)
# Output row of the two-state lateral / vertical filter (states in m/s).
_C_LAT = (_SQRT3 / _SQRT2, (1.0 - _SQRT3) / _SQRT2)


def _float(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=jnp.result_type(float))


@jax.jit
def _low_altitude_parameters(
    w20: Float[Array, "*b"], altitude: Float[Array, "*b"]
) -> tuple[Float[Array, "*b 3"], Float[Array, "*b 3"]]:
    r"""MIL-F-8785C low-altitude $(\sigma, L)$ in SI from $W_{20}$ [m/s] and $h$ [m]."""
    h_ft = jnp.maximum(altitude / FT, MIN_ALTITUDE_FT)
    d = 0.177 + 0.000823 * h_ft
    l_uv = h_ft / d**1.2 * FT
    l_w = h_ft * FT
    sigma_w = 0.1 * w20
    sigma_uv = sigma_w / d**0.4
    sigma = jnp.stack([sigma_uv, sigma_uv, sigma_w], axis=-1)
    scale_length = jnp.stack([l_uv, l_uv, l_w], axis=-1)
    return sigma, scale_length


@final
class DrydenTurbulence(eqx.Module):
    r"""Continuous-time Dryden turbulence model (MIL-F-8785C forming filters).

    Fields are arrays, so a batch of models is a pytree of stacked arrays (vmap friendly).

    Attributes:
        airspeed: $V$ [m/s], $> 0$ (frozen-field convection speed).
        altitude: $h$ [m], $> 0$; informational once `sigma`/`scale_length` are set.
        sigma: $(\sigma_u, \sigma_v, \sigma_w)$ [m/s], $\geq 0$.
        scale_length: $(L_u, L_v, L_w)$ [m], $> 0$.

    Build it from the specification with :meth:`from_intensity`, or directly from
    `sigma` and `scale_length`.
    """

    airspeed: Float[Array, "*batch"] = eqx.field(converter=_float)
    altitude: Float[Array, "*batch"] = eqx.field(converter=_float)
    sigma: Float[Array, "*batch 3"] = eqx.field(converter=_float)
    scale_length: Float[Array, "*batch 3"] = eqx.field(converter=_float)

    def __check_init__(self):
        check_range("DrydenTurbulence.airspeed", self.airspeed, low=0.0, note=" m/s")
        check_range("DrydenTurbulence.altitude", self.altitude, low=0.0, note=" m")
        check_shape("DrydenTurbulence.sigma", self.sigma, (3,))
        check_shape("DrydenTurbulence.scale_length", self.scale_length, (3,))
        check_range("DrydenTurbulence.sigma", self.sigma, low=0.0, low_inclusive=True,
                    note=" m/s")  # fmt: skip
        check_range("DrydenTurbulence.scale_length", self.scale_length, low=0.0, note=" m")

    @classmethod
    def from_intensity(
        cls,
        intensity: str | float | Float[ArrayLike, "*#batch"],
        airspeed: Float[ArrayLike, "*#batch"],
        altitude: Float[ArrayLike, "*#batch"],
    ) -> "DrydenTurbulence":
        r"""Low-altitude MIL-F-8785C model from an intensity, airspeed [m/s], altitude [m].

        Args:
            intensity: `"light"`, `"moderate"` or `"severe"` ($W_{20}$ = 15, 30, 45 kn),
                or $W_{20}$ itself in m/s ($\geq 0$; may be a traced / vmapped array).
            airspeed: $V > 0$ [m/s].
            altitude: $0 < h < 304.8$ m (1000 ft). Below 10 ft the formulas use 10 ft.

        With $h$ in feet: $L_w = h$, $L_u = L_v = h/(0.177 + 0.000823 h)^{1.2}$,
        $\sigma_w = 0.1 W_{20}$, $\sigma_u = \sigma_v = \sigma_w/(0.177 + 0.000823 h)^{0.4}$.
        """
        if isinstance(intensity, str):
            w20 = _float(w20_speed(intensity))
        else:
            check_range("intensity", intensity, low=0.0, low_inclusive=True,
                        note=" (a W20 wind speed in m/s)")  # fmt: skip
            w20 = _float(intensity)
        check_range("airspeed", airspeed, low=0.0, note=" m/s")
        check_range(
            "altitude", altitude, low=0.0, high=MAX_ALTITUDE_FT * FT,
            note=" m (the low-altitude model, h < 1000 ft; medium and high altitude are not "
            "implemented)",
        )  # fmt: skip
        # Common (batch) shape for all fields, so the model stacks / vmaps consistently.
        w20, airspeed, altitude = jnp.broadcast_arrays(w20, _float(airspeed), _float(altitude))
        sigma, scale_length = _low_altitude_parameters(w20, altitude)
        return cls(airspeed, altitude, sigma, scale_length)

    @property
    def time_constant(self) -> Float[Array, "*batch 3"]:
        r"""$T_i = L_i / V$ [s]."""
        return self.scale_length / self.airspeed[..., None]

    def state_space(
        self,
    ) -> tuple[Float[Array, "5 5"], Float[Array, "5 3"], Float[Array, "3 5"]]:
        r"""Continuous realisation $(A, B, C)$, $dx = A x\,dt + B\,dW$, $y = C x$.

        State order $(x_u, x_{v,1}, x_{v,2}, x_{w,1}, x_{w,2})$, in m/s. $C (sI - A)^{-1} B
        = \sqrt{\pi}\,\operatorname{diag}(H_u, H_v, H_w)$. Unbatched models only.
        """
        t_u, t_v, t_w = self.time_constant
        s_u, s_v, s_w = self.sigma

        def lat(t):
            return jnp.array([[-1.0, 0.0], [1.0, -1.0]]) / t

        a = block_diag(jnp.reshape(-1.0 / t_u, (1, 1)), lat(t_v), lat(t_w))
        z = jnp.zeros(())
        b = jnp.stack(
            [
                jnp.stack([s_u * jnp.sqrt(2.0 / t_u), z, z]),
                jnp.stack([z, s_v * jnp.sqrt(2.0 / t_v), z]),
                jnp.stack([z, z, z]),
                jnp.stack([z, z, s_w * jnp.sqrt(2.0 / t_w)]),
                jnp.stack([z, z, z]),
            ]
        )
        return a, b, _output_matrix()

    def stationary_covariance(self) -> Float[Array, "5 5"]:
        r"""Solution $P$ of $A P + P A^\top + B B^\top = 0$ (closed form). Unbatched only."""
        return _stationary_chol(self.sigma) @ _stationary_chol(self.sigma).T

    def discretize(self, dt: Float[ArrayLike, "..."]) -> "DiscreteDryden":
        r"""Exact discretization at period `dt` [s] ($> 0$): $A_d$, $\operatorname{chol}(Q_d)$.

        Works on batched models (leading batch dimensions) and under `jit` / `vmap`.
        """
        check_range("dt", dt, low=0.0, note=" s")
        dt = jnp.broadcast_to(_float(dt), self.airspeed.shape)
        eps = dt[..., None] / self.time_constant  # (..., 3), dt / T_i
        ad_u, l_u = _discretize_first_order(eps[..., 0])
        ad_lat, l_lat = _discretize_lateral(eps[..., 1:])  # (..., 2, 2, 2)
        s = self.sigma
        return DiscreteDryden(
            dt=dt,
            sigma=s,
            transition_u=ad_u,
            noise_u=s[..., 0] * l_u,
            transition_lat=ad_lat,
            noise_lat=s[..., 1:, None, None] * l_lat,
        )


def _van_loan(a: Float[Array, "n n"], bbt: Float[Array, "n n"]):
    """$A_d = e^{A}$ and $Q_d = \\int_0^1 e^{As} BB^T e^{A^T s} ds$ (unit period)."""
    n = a.shape[-1]
    m = jnp.block([[-a, bbt], [jnp.zeros_like(a), a.T]])
    g = expm(m)
    ad = g[n:, n:].T
    qd = ad @ g[:n, n:]
    return ad, 0.5 * (qd + qd.T)


def _discretize_first_order(eps: Float[Array, "*b"]):
    r"""Unit-$\sigma$ OU process $dx = -x\,dt/T + \sqrt{2/T}\,dW$ over $\Delta t = \varepsilon T$.

    The scalar Van Loan integral is elementary: $A_d = e^{-\varepsilon}$,
    $Q_d = 1 - e^{-2\varepsilon}$ (evaluated with `expm1`, accurate for tiny $\varepsilon$).
    """
    return jnp.exp(-eps), jnp.sqrt(-jnp.expm1(-2.0 * eps))


_VAN_LOAN_MAX_EPS = 1.0
"""Above this $\\Delta t / T$ the two-state $Q_d$ comes from $P - A_d P A_d^\\top$ instead."""


@jax.jit
def _discretize_lateral(eps: Float[Array, "*b"]):
    r"""Unit-$\sigma$ two-state Dryden filter over $\Delta t = \varepsilon T$, well scaled.

    For $\varepsilon \leq 1$ (the normal case): Van Loan in time units of $\Delta t$ and
    with $x_2 = s z_2$, $s = \varepsilon/(1+\varepsilon)$, where the drift is
    $\begin{pmatrix}-\varepsilon & 0\\ 1 + \varepsilon & -\varepsilon\end{pmatrix}$ and the
    diffusion $2\varepsilon\, e_1 e_1^\top$, so that $Q_d$ in $z$ coordinates is well
    conditioned however small $\varepsilon$ is. For $\varepsilon > 1$ the Van Loan block
    $e^{+\varepsilon}$ would overflow (at $\varepsilon \gtrsim 700$), so the exact identity
    $Q_d = P - A_d P A_d^\top$, free of cancellation there, is used with
    $A_d = e^{-\varepsilon}\begin{pmatrix}1 & 0\\ \varepsilon & 1\end{pmatrix}$. Each branch
    sees a clamped $\varepsilon$, so the unused one stays finite (and so do gradients).
    Returns $A_d$ and lower-triangular chol$(Q_d)$ in $x$ coordinates.
    """
    p = jnp.array([[1.0, 0.5], [0.5, 0.5]])

    def one(e):
        z = jnp.zeros(())
        ev = jnp.minimum(e, _VAN_LOAN_MAX_EPS)
        s = ev / (1.0 + ev)
        a = jnp.stack([jnp.stack([-ev, z]), jnp.stack([1.0 + ev, -ev])])
        bbt = jnp.stack([jnp.stack([2.0 * ev, z]), jnp.stack([z, z])])
        ad_z, qd_z = _van_loan(a, bbt)
        scale = jnp.stack([jnp.ones(()), s])
        ad_vl = ad_z * scale[:, None] / scale[None, :]
        chol_vl = jnp.linalg.cholesky(qd_z) * scale[:, None]

        eb = jnp.maximum(e, _VAN_LOAN_MAX_EPS)
        ad_big = jnp.exp(-eb) * jnp.stack([jnp.stack([jnp.ones(()), z]), jnp.stack([eb, 1.0])])
        qd_big = p - ad_big @ p @ ad_big.T
        chol_big = jnp.linalg.cholesky(0.5 * (qd_big + qd_big.T))

        small = e <= _VAN_LOAN_MAX_EPS
        return jnp.where(small, ad_vl, ad_big), jnp.where(small, chol_vl, chol_big)

    flat = jnp.reshape(eps, (-1,))
    ad, chol = jax.vmap(one)(flat)
    return jnp.reshape(ad, (*eps.shape, 2, 2)), jnp.reshape(chol, (*eps.shape, 2, 2))


def _output_matrix() -> Float[Array, "3 5"]:
    c1, c2 = _C_LAT
    return jnp.array(
        [
            [1.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, c1, c2, 0.0, 0.0],
            [0.0, 0.0, 0.0, c1, c2],
        ]
    )


def _stationary_chol(sigma: Float[Array, "3"]) -> Float[Array, "5 5"]:
    lat = jnp.array([[1.0, 0.0], [0.5, 0.5]])
    return block_diag(jnp.reshape(sigma[0], (1, 1)), sigma[1] * lat, sigma[2] * lat)


@final
class DiscreteDryden(eqx.Module):
    r"""Exactly discretized Dryden filters: $x_{k+1} = A_d x_k + \operatorname{chol}(Q_d) n_k$.

    Block structure (state $(x_u, x_{v,1}, x_{v,2}, x_{w,1}, x_{w,2})$, m/s): a scalar
    AR(1) for $u$ and two $2\times2$ lower-triangular blocks for $v$, $w$, so one `step` is
    a few multiply-adds plus five standard normals. Create with
    :meth:`DrydenTurbulence.discretize`.

    Attributes:
        dt: sample period $\Delta t$ [s].
        sigma: $(\sigma_u, \sigma_v, \sigma_w)$ [m/s] (for the stationary initial law).
        transition_u: $e^{-\Delta t/T_u}$.
        noise_u: $\sigma_u\sqrt{1 - e^{-2\Delta t/T_u}}$.
        transition_lat: $A_d$ blocks for $(v, w)$, shape (2, 2, 2).
        noise_lat: chol$(Q_d)$ blocks for $(v, w)$, shape (2, 2, 2).
    """

    dt: Float[Array, "*batch"]
    sigma: Float[Array, "*batch 3"]
    transition_u: Float[Array, "*batch"]
    noise_u: Float[Array, "*batch"]
    transition_lat: Float[Array, "*batch 2 2 2"]
    noise_lat: Float[Array, "*batch 2 2 2"]

    def init(self, key: PRNGKeyArray) -> Float[Array, "5"]:
        r"""Draw $x_0 \sim \mathcal N(0, P)$ from the stationary law (no transient)."""
        n = jax.random.normal(key, (5,), dtype=self.sigma.dtype)
        x_u = self.sigma[0] * n[0]
        lat = n[1:].reshape(2, 2)
        x1 = self.sigma[1:] * lat[:, 0]
        x2 = self.sigma[1:] * 0.5 * (lat[:, 0] + lat[:, 1])
        return jnp.concatenate([x_u[None], jnp.stack([x1, x2], axis=-1).reshape(4)])

    def step(self, state: Float[Array, "5"], key: PRNGKeyArray) -> Float[Array, "5"]:
        r"""One sample period: $x_{k+1} = A_d x_k + \operatorname{chol}(Q_d)\,n_k$."""
        n = jax.random.normal(key, (5,), dtype=state.dtype)
        x_u = self.transition_u * state[0] + self.noise_u * n[0]
        lat = state[1:].reshape(2, 2)
        n_lat = n[1:].reshape(2, 2)
        x_lat = jnp.sum(self.transition_lat * lat[:, None, :], axis=-1) + jnp.sum(
            self.noise_lat * n_lat[:, None, :], axis=-1
        )
        return jnp.concatenate([x_u[None], x_lat.reshape(4)])

    def output(self, state: Float[Array, "5"]) -> Float[Array, "3"]:
        r"""Gust velocity $(u_g, v_g, w_g)$ [m/s], $v_g = (\sqrt3 x_1 + (1-\sqrt3) x_2)/\sqrt2$."""
        c1, c2 = _C_LAT
        lat = state[1:].reshape(2, 2)
        return jnp.concatenate([state[:1], c1 * lat[:, 0] + c2 * lat[:, 1]])

    @property
    def transition_matrix(self) -> Float[Array, "5 5"]:
        """Dense $A_d$ (unbatched only; for inspection)."""
        return block_diag(
            jnp.reshape(self.transition_u, (1, 1)), self.transition_lat[0], self.transition_lat[1]
        )

    @property
    def noise_cholesky(self) -> Float[Array, "5 5"]:
        """Dense lower-triangular chol$(Q_d)$ (unbatched only; for inspection)."""
        return block_diag(jnp.reshape(self.noise_u, (1, 1)), self.noise_lat[0], self.noise_lat[1])

    @property
    def output_matrix(self) -> Float[Array, "3 5"]:
        """$C$ with $y = C x$ (no feedthrough)."""
        return _output_matrix()

    @property
    def stationary_covariance(self) -> Float[Array, "5 5"]:
        r"""Stationary $P$ (unbatched only): $A_d P A_d^\top + Q_d = P$."""
        chol = _stationary_chol(self.sigma)
        return chol @ chol.T


def dryden_sample(
    turbulence: DrydenTurbulence,
    key: PRNGKeyArray,
    n_steps: int,
    dt: Float[ArrayLike, ""],
) -> Float[Array, "n_steps 3"]:
    r"""Gust velocities $y_0, \dots, y_{n-1}$ at $t_k = k\,\Delta t$ via `lax.scan`.

    $y_0$ comes from a stationary draw. `n_steps` must be static under `jit`.
    """
    if not isinstance(n_steps, int | np.integer) or n_steps < 0:
        raise ValueError(f"n_steps must be a non-negative int; got {n_steps!r}")
    check_range("dt", dt, low=0.0, note=" s")
    return _sample(turbulence, key, int(n_steps), _float(dt))


@eqx.filter_jit
def _sample(turbulence: DrydenTurbulence, key: PRNGKeyArray, n_steps: int, dt: Array):
    disc = turbulence.discretize(dt)
    k_init, k_steps = jax.random.split(key)
    x0 = disc.init(k_init)

    def body(x, k):
        return disc.step(x, k), disc.output(x)

    _, ys = jax.lax.scan(body, x0, jax.random.split(k_steps, n_steps))
    return ys
