r"""A NumPy implementation of the paper's observer-in-the-loop closed loop: a yardstick.

The loop is `hj.paper_loop()` (HOSM observer as derivative source, reconstructed inner-loop
state, disturbance compensation) with cases `hj.paper_case("b", params=...)`, batched over
N cases in a components-first layout (every signal is an array of shape `(..., N)`, so each
state component is one contiguous row and every operation is one vectorized call). Per
sampling instant $t_k = k\,dt$ it does what `hj.control_step(..., log=False)`
does for that configuration:

1. reference derivatives $y_d^{(i)}(t_k)$, $i = 0..4$, of `SmoothReference` in closed form
   (case-independent, so tabulated for all steps before the loop);
2. the observer's estimates $\hat y^{(i)}$ as the output derivatives (19)-(21);
3. the outer loop (14), $v = y_d^{(r)} - \sum_i \lambda_i e^{(i)} - \hat\xi$;
4. the reconstruction (24)-(27): $\hat\phi$, $\hat\theta$ by arcsin, their rates by the chain
   rule in closed form, $(p, q, r) = M^{-1}(\hat\psi', \hat\theta', \hat\phi')$ (27);
5. the Lie terms $b(\hat x)$, $\Delta(\hat x)$ of (10)-(11) in closed form (hand-derived, see
   `lie_terms`; checked against `hj.lie_terms` by the `__main__`);
6. the inner loop (12), $\bar u = \Delta^{-1}(v - b)$, by a batched `np.linalg.solve`
   (`solver="structured"` instead uses the orthogonal columns of $\Delta$: timing only);
7. the observer update (explicit Euler, the paper's gains, first-order filter of $z_4, z_6$);
8. the plant advanced over $[t_k, t_k + dt]$ by classical RK4 with $\bar u$ held and the
   switched sinusoidal disturbance evaluated at the stage times.

Not implemented (the loop is the paper's noise-free, turbulence-free setting): measurement
noise, Dryden turbulence, the other derivative sources and inner states, the Taylor
discretization, the status/freezing logic of `control_step` (a case that becomes singular,
tilts past the limit or diverges is not flagged and frozen but simply runs on; `ubar` is not
zeroed where $\Delta$ is singular), the `zeta == 0` guard of the reconstruction and the zero
derivative of the clipped arcsin outside its domain (the arcsin arguments are clipped, so the
angles stay finite). None of these branches is taken by the paper's cases.

Agreement. Over the default 0.5 s check the final states agree with `hj.simulate_batch` to
rounding (about 4e-14 m). Over longer horizons no implementation can agree better than the
loop's own sensitivity: the observer's sign switching amplifies rounding differences, and
hosmjax run against itself with the initial position nudged by 1e-15 m already differs by
about 1e-6 after 2 s and 1e-3 after 3 s (NumPy against hosmjax: the same growth). That is
why the disturbance, which switches on at 10 s, is checked on single plant steps.

Run from the repository root (checks agreement with `hj.simulate_batch`, then times):

    .venv/bin/python experiments/benchmarks/numpy_loop.py --out numpy_loop.json
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import json
import os
import platform
import statistics
import time
from pathlib import Path

import numpy as np

# --------------------------------------------------------------------------------------
# Design (what `hj.paper_loop()` fixes) and cases (what varies)
# --------------------------------------------------------------------------------------
PAPER_INITIAL_POSITION = (0.2, -0.2, 0.1)
PAPER_INITIAL_YAW = 0.1
PAPER_OBSERVER_OFFSET = (0.05, 0.1, 0.0, 0.0)  # per position axis: position..jerk
PAPER_YAW_OFFSET = (0.02, 0.0)
PAPER_SWITCH_TIMES = (10.0, 20.0, 40.0)
NEVER = 1e9  # switch-on time of the components a scenario leaves off
SCENARIO_AMPLITUDES = {
    "a": (0.0,) * 6,
    "b": (2.0, 2.0, 2.0, 0.0, 0.0, 0.0),
    "c": (0.0, 0.0, 0.0, 0.09, 0.01, 0.2),
}


@dataclasses.dataclass(frozen=True)
class LoopDesign:
    r"""The controller-observer design of `hj.paper_loop()` as plain floats.

    - `m`, `Ix`, `Iy`, `Iz`, `d`: the nominal model of the Lie terms and reconstruction;
    - `position_gains` $(\lambda_0..\lambda_3)$, `yaw_gains` $(\lambda_4, \lambda_5)$ of (14);
    - `gamma` $(\gamma_1..\gamma_4)$, `alpha` $(\alpha_4, \alpha_6)$, `lipschitz`
      $(L_{xyz}, L_\psi)$ of (20)-(21), `filter_time_constant` of the $\hat\xi$ filter;
    - `ref_*`: the `SmoothReference` $o + a \sin(\omega t + \varphi) + c (1 - e^{-t/T_c})$;
    - `compensate_disturbance`: subtract $\hat\xi$ in (14); `max_sine`: arcsin clip of (24).
    """

    m: float = 2.0
    Ix: float = 1.2416
    Iy: float = 1.2416
    Iz: float = 1.2416
    d: float = 0.1
    position_gains: tuple[float, ...] = (625.0, 500.0, 150.0, 20.0)
    yaw_gains: tuple[float, ...] = (25.0, 10.0)
    gamma: tuple[float, ...] = (3.0, 2.5, 1.5, 1.5)
    alpha: tuple[float, ...] = (1.1, 1.1)
    lipschitz: tuple[float, ...] = (1.0, 1.0)
    filter_time_constant: float = 0.05
    ref_offset: tuple[float, ...] = (0.0, 1.0, 0.0, 0.0)
    ref_amplitude: tuple[float, ...] = (1.0, 1.0, 0.0, 0.5)
    ref_frequency: tuple[float, ...] = (0.5, 0.5, 0.0, 0.2)
    ref_phase: tuple[float, ...] = (0.0, -np.pi / 2, 0.0, 0.0)
    ref_climb: tuple[float, ...] = (0.0, 0.0, -2.0, 0.0)
    ref_climb_time: float = 2.0
    compensate_disturbance: bool = True
    max_sine: float = 1.0 - 1e-9

    @classmethod
    def from_hosmjax(cls, loop) -> LoopDesign:
        """The design of a `hj.ClosedLoop` in the configuration this module implements."""
        import hosmjax as hj

        if not (isinstance(loop.observer, hj.HOSMObserver)
                and isinstance(loop.controller, hj.FeedbackLinearization)
                and isinstance(loop.controller.state, hj.ReconstructedState)):  # fmt: skip
            raise ValueError("only the observer source with the reconstructed state is here")
        obs = loop.observer
        if obs.discretization != "euler" or obs.smoothing != 0.0:
            raise ValueError("only the exact observer with explicit Euler is implemented")
        rows, tf = np.asarray(obs.position_gains), np.asarray(obs.filter_time_constant)
        lam = np.atleast_2d(np.asarray(loop.controller.gains.position))
        if np.any(rows != rows[:1]) or np.any(tf != tf[:1]) or np.any(lam != lam[:1]):
            raise ValueError("only gains shared by the three position axes are implemented")
        if not isinstance(loop.reference, hj.SmoothReference):
            raise ValueError("only SmoothReference is implemented")

        def vec(a):
            return tuple(float(v) for v in np.asarray(a))

        ref, nom = loop.reference, loop.nominal
        return cls(
            m=float(nom.m), Ix=float(nom.Ix), Iy=float(nom.Iy), Iz=float(nom.Iz),
            d=float(nom.d),
            position_gains=vec(lam[0]), yaw_gains=vec(loop.controller.gains.yaw),
            gamma=vec(obs.gamma), alpha=vec(obs.alpha), lipschitz=vec(obs.lipschitz),
            filter_time_constant=float(tf[0]),
            ref_offset=vec(ref.offset), ref_amplitude=vec(ref.amplitude),
            ref_frequency=vec(ref.frequency), ref_phase=vec(ref.phase),
            ref_climb=vec(ref.climb), ref_climb_time=float(ref.climb_time),
            compensate_disturbance=bool(loop.controller.compensate_disturbance),
        )  # fmt: skip

    def observer_coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        r"""$k_i = \lambda_i L^{1/(n-i+1)}$ of the position ($n = 3$, gains
        $(\gamma_1, \gamma_2, \gamma_3, \alpha_4)$) and yaw ($n = 1$, $(\gamma_4, \alpha_6)$)
        differentiators (Levant's form, `LevantDifferentiator._coefficients`)."""
        pos = np.array([*self.gamma[:3], self.alpha[0]])
        yaw = np.array([self.gamma[3], self.alpha[1]])
        pos = pos * self.lipschitz[0] ** np.array([1 / 4, 1 / 3, 1 / 2, 1.0])
        yaw = yaw * self.lipschitz[1] ** np.array([1 / 2, 1.0])
        return pos, yaw


@dataclasses.dataclass(frozen=True)
class Cases:
    """A batch of N cases, components first.

    - `m`, `Ix`, `Iy`, `Iz`, `d`, `g`: true plant parameters, each (N,);
    - `x0` (14, N): initial plant states; `observer_position` (3, 4, N) (axes x, y, z;
      position..jerk) and `observer_yaw` (2, N): initial observer states;
    - `amplitude`, `frequency`, `phase`, `switch_time`, `delayed` (6, 1) or (6, N): the
      `SwitchedSinusoid` disturbance (broadcast over the cases when shared).
    """

    m: np.ndarray
    Ix: np.ndarray
    Iy: np.ndarray
    Iz: np.ndarray
    d: np.ndarray
    g: np.ndarray
    x0: np.ndarray
    observer_position: np.ndarray
    observer_yaw: np.ndarray
    amplitude: np.ndarray
    frequency: np.ndarray
    phase: np.ndarray
    switch_time: np.ndarray
    delayed: np.ndarray

    @property
    def n(self) -> int:
        """Number of cases."""
        return self.x0.shape[1]


def draw_params(n_cases: int, seed: int) -> np.ndarray:
    """(N, 4) perturbed $(m, I_x, I_y, I_z)$, drawn per case in this order:
    $m = 2 (1 \\pm 0.1)$, $I = 1.2416 (1 \\pm 0.2)$ (uniform)."""
    u = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n_cases, 4))
    prm = np.empty_like(u)
    prm[:, 0] = 2.0 * (1 + 0.1 * u[:, 0])
    for j in (1, 2, 3):
        prm[:, j] = 1.2416 * (1 + 0.2 * u[:, j])
    return prm


def paper_cases(n_cases: int, seed: int = 0, scenario: str = "b") -> Cases:
    """The NumPy cases of `hosmjax_cases`: `hj.paper_case(scenario, params=...)` with the
    perturbed mass and inertias of `draw_params`, $d = 0.1$, $g = 9.81$."""
    prm = draw_params(n_cases, seed)
    m, ix, iy, iz = (np.ascontiguousarray(prm[:, j]) for j in range(4))
    d = np.full(n_cases, 0.1)
    g = np.full(n_cases, 9.81)
    x0 = np.zeros((14, n_cases))
    x0[0:3] = np.asarray(PAPER_INITIAL_POSITION)[:, None]
    x0[3] = PAPER_INITIAL_YAW
    x0[12] = m * g  # hover thrust
    obs_pos = np.zeros((3, 4, n_cases))
    obs_pos[:, 0] = x0[0:3]
    obs_pos += np.asarray(PAPER_OBSERVER_OFFSET)[None, :, None]
    obs_yaw = np.zeros((2, n_cases))
    obs_yaw[0] = x0[3]
    obs_yaw += np.asarray(PAPER_YAW_OFFSET)[:, None]
    if scenario not in SCENARIO_AMPLITUDES:
        raise ValueError(f"scenario must be one of {tuple(SCENARIO_AMPLITUDES)}; got {scenario!r}")
    switch = [NEVER] * 6
    if scenario in ("b", "c"):
        first = 0 if scenario == "b" else 3
        switch[first : first + 3] = PAPER_SWITCH_TIMES
    col = lambda v: np.asarray(v, np.float64).reshape(6, 1)
    return Cases(
        m=m, Ix=ix, Iy=iy, Iz=iz, d=d, g=g, x0=x0,
        observer_position=obs_pos, observer_yaw=obs_yaw,
        amplitude=col(SCENARIO_AMPLITUDES[scenario]), frequency=col([0.1] * 6),
        phase=col([0.0] * 6), switch_time=col(switch), delayed=col([0.0] * 6),
    )  # fmt: skip


def hosmjax_cases(n_cases: int, seed: int = 0, scenario: str = "b"):
    """The matching batched `hj.Case`: `hj.paper_case(scenario)` with the parameters of
    `draw_params`, built as one batch (no Python loop over the cases)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import hosmjax as hj

    prm = draw_params(n_cases, seed)
    one = hj.paper_case(scenario)
    batched = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a, (n_cases,) + jnp.shape(a)) if eqx.is_array(a) else a, one
    )
    full = lambda v: np.full(n_cases, float(v))  # noqa: E731
    params = hj.QuadrotorParams(
        m=prm[:, 0], Ix=prm[:, 1], Iy=prm[:, 2], Iz=prm[:, 3],
        d=full(one.plant.params.d), g=full(one.plant.params.g), C=full(one.plant.params.C),
    )  # fmt: skip
    position, psi = hj.PAPER_DEFAULTS["initial_position"], hj.PAPER_DEFAULTS["initial_yaw"]
    x0 = jax.vmap(lambda p: hj.hover_state(p, position=position, psi=psi))(params)
    plants = hj.Quadrotor(params=params, tilt_limit=full(one.plant.tilt_limit))
    return eqx.tree_at(lambda c: (c.plant, c.x0), batched, (plants, x0))


def cases_from_hosmjax(cases) -> Cases:
    """`Cases` from a batched `hj.Case` with a `SwitchedSinusoid` disturbance (its noise and
    turbulence are ignored: the NumPy loop has neither)."""
    import hosmjax as hj

    if not isinstance(cases.disturbance, hj.SwitchedSinusoid):
        raise ValueError("only SwitchedSinusoid disturbances are implemented")
    a = lambda v: np.array(v, np.float64)
    p = cases.plant.params
    n = a(cases.x0).shape[0]
    pos0 = a(cases.x0)[:, 0:3]
    obs_pos = np.zeros((n, 3, 4))
    obs_pos[:, :, 0] = pos0
    obs_pos = obs_pos + a(cases.observer_offset)
    obs_yaw = np.stack([a(cases.x0)[:, 3], np.zeros(n)], axis=1) + a(cases.yaw_offset)
    dist = cases.disturbance
    return Cases(
        m=a(p.m), Ix=a(p.Ix), Iy=a(p.Iy), Iz=a(p.Iz), d=a(p.d), g=a(p.g),
        x0=np.ascontiguousarray(a(cases.x0).T),
        observer_position=np.ascontiguousarray(obs_pos.transpose(1, 2, 0)),
        observer_yaw=np.ascontiguousarray(obs_yaw.T),
        amplitude=a(dist.amplitude).T, frequency=a(dist.frequency).T, phase=a(dist.phase).T,
        switch_time=a(dist.switch_time).T, delayed=a(dist.delayed).T,
    )  # fmt: skip


# --------------------------------------------------------------------------------------
# The pieces of one step
# --------------------------------------------------------------------------------------
def reference_derivatives(design: LoopDesign, t: np.ndarray) -> np.ndarray:
    r"""$y_d^{(i)}(t)$ of `SmoothReference`, shape (T, 5, 4) (rows $i = 0..4$), in closed form:
    with $u = \omega t + \varphi$ and $E = e^{-t/T_c}$,

    $$y_d = o + a \sin u + c (1 - E),\quad y_d^{(i)} = a \omega^i \sin(u + i\pi/2)
      - c (-1/T_c)^i E \quad (i \ge 1).$$
    """
    t = np.asarray(t, np.float64)[:, None]
    a, w = np.asarray(design.ref_amplitude), np.asarray(design.ref_frequency)
    c, tc = np.asarray(design.ref_climb), design.ref_climb_time
    u = w * t + np.asarray(design.ref_phase)
    s, co, e = np.sin(u), np.cos(u), np.exp(-t / tc)
    out = np.empty((t.shape[0], 5, 4))
    out[:, 0] = np.asarray(design.ref_offset) + a * s + c * (1.0 - e)
    out[:, 1] = a * w * co + c * e / tc
    out[:, 2] = -a * w**2 * s - c * e / tc**2
    out[:, 3] = -a * w**3 * co + c * e / tc**3
    out[:, 4] = a * w**4 * s - c * e / tc**4
    return out


def outer_loop(design: LoopDesign, yd: np.ndarray, obs_pos, obs_yaw, filtered) -> np.ndarray:
    r"""The virtual input $v$ (4, N) of (14) with the observer's estimates as the output
    derivatives: $e^{(i)} = \hat y^{(i)} - y_d^{(i)}$,
    $v_{xyz} = y_d'''' - \sum_{i=0}^{3} \lambda_i e^{(i)} - \hat\xi$,
    $v_\psi = \psi_d'' - \lambda_4 e_\psi - \lambda_5 e_\psi' - \hat\xi_4$."""
    err = obs_pos - yd[:4, :3].T[:, :, None]  # (3, 4, N)
    lp, ly = design.position_gains, design.yaw_gains
    v = np.empty((4, obs_pos.shape[-1]))
    v[:3] = yd[4, :3, None] - (
        err[:, 0] * lp[0] + err[:, 1] * lp[1] + err[:, 2] * lp[2] + err[:, 3] * lp[3]
    )
    v[3] = yd[2, 3] - ((obs_yaw[0] - yd[0, 3]) * ly[0] + (obs_yaw[1] - yd[1, 3]) * ly[1])
    if design.compensate_disturbance:
        v -= filtered
    return v


def reconstruct(design: LoopDesign, obs_pos, obs_yaw, zeta, xi):
    r"""The reconstructed attitude and body rates (24)-(27) from the observer's accelerations
    $a$, jerks $j$ and yaw $(\hat\psi, \hat\psi')$, and the thrust states $(\zeta, \xi)$.

    With $S_\phi = -m (a_x S_\psi - a_y C_\psi)/\zeta$ and
    $S_\theta = -m (a_x C_\psi + a_y S_\psi)/(\zeta C_\phi)$ (24, `docs/model.md` correction 1),
    $\hat\phi = \arcsin S_\phi$, $\hat\theta = \arcsin S_\theta$. Their rates by the chain rule
    along $(a' = j, \psi' = \hat\psi', \zeta' = \xi)$: with $g_x = j_x + a_y \hat\psi'$,
    $g_y = j_y - a_x \hat\psi'$,

    $$\dot S_\phi = \frac{-m (g_x S_\psi - g_y C_\psi) - S_\phi \xi}{\zeta},\quad
      \dot\phi = \frac{\dot S_\phi}{C_\phi},\quad
      \dot S_\theta = \frac{-m (g_x C_\psi + g_y S_\psi) - S_\theta (\xi C_\phi - \zeta S_\phi
      \dot\phi)}{\zeta C_\phi},\quad \dot\theta = \frac{\dot S_\theta}{C_\theta}$$

    (correction 5 of (25)-(26)); then (27) $p = \dot\phi - S_\theta \hat\psi'$,
    $q = C_\phi \dot\theta + S_\phi C_\theta \hat\psi'$,
    $r = -S_\phi \dot\theta + C_\phi C_\theta \hat\psi'$.

    Returns `(sines, cosines, rates)`: $(S_\psi, S_\theta, S_\phi)$, $(C_\psi, C_\theta,
    C_\phi)$ and $(p, q, r)$, each a tuple of (N,) arrays ($\cos = \sqrt{1 - \sin^2}$: the
    angles lie in $[-\pi/2, \pi/2]$, so the angles themselves are never needed).
    """
    m, lim = design.m, design.max_sine
    ax, ay = obs_pos[0, 2], obs_pos[1, 2]
    jx, jy = obs_pos[0, 3], obs_pos[1, 3]
    psi, psid = obs_yaw[0], obs_yaw[1]
    spsi, cpsi = np.sin(psi), np.cos(psi)
    s_phi = -m * (ax * spsi - ay * cpsi) / zeta
    sphi = np.clip(s_phi, -lim, lim)
    cphi = np.sqrt(1.0 - sphi * sphi)
    den = zeta * cphi
    s_th = -m * (ax * cpsi + ay * spsi) / den
    sth = np.clip(s_th, -lim, lim)
    cth = np.sqrt(1.0 - sth * sth)
    gx = jx + ay * psid
    gy = jy - ax * psid
    phid = (-m * (gx * spsi - gy * cpsi) - s_phi * xi) / zeta / cphi
    thd = (-m * (gx * cpsi + gy * spsi) - s_th * (xi * cphi - zeta * sphi * phid)) / den / cth
    p = phid - sth * psid
    q = cphi * thd + sphi * cth * psid
    r = cphi * cth * psid - sphi * thd
    return (spsi, sth, sphi), (cpsi, cth, cphi), (p, q, r)


def lie_terms_sc(design: LoopDesign, sines, cosines, rates, zeta, xi):
    r"""$b$ (4, N) and $\Delta$ (4, 4, N) of (10)-(11) for the nominal model, in closed form
    from the attitude's sines and cosines, the body rates and the thrust states.

    Positions ($r = 4$): with $R = R_z(\psi) R_y(\theta) R_x(\phi)$, $R' = R[\omega]_\times$,
    $p'' = g e_3 - \zeta R e_3 / m$, so
    $p'''' = -(\bar u_1 R e_3 + 2 \xi R(\omega \times e_3) + \zeta R(\omega \times (\omega
    \times e_3) + \omega' \times e_3))/m$ with $\omega \times e_3 = (q, -p, 0)$,
    $\omega \times (\omega \times e_3) = (rp, rq, -(p^2 + q^2))$ and
    $\omega' = (k_p qr + d u_2/I_x,\ k_q pr + d u_3/I_y,\ k_r pq + u_4/I_z)$,
    $k_p = (I_y - I_z)/I_x$, $k_q = (I_z - I_x)/I_y$, $k_r = (I_x - I_y)/I_z$:

    $$b_{xyz} = -\big(a_1 R e_1 + a_2 R e_2 + a_3 R e_3\big)/m,\quad
      a_1 = 2\xi q + \zeta (rp + k_q pr),\ a_2 = -2\xi p + \zeta (rq - k_p qr),\
      a_3 = -\zeta (p^2 + q^2),$$
    $$\Delta_{xyz} = \big[-R e_3/m,\ \zeta d R e_2 / (m I_x),\ -\zeta d R e_1/(m I_y),\ 0\big].$$

    Yaw ($r = 2$): $\psi' = (S_\phi q + C_\phi r)/C_\theta$,
    $\psi'' = [\theta'(\phi' + S_\theta \psi') + S_\phi q' + C_\phi r']/C_\theta$ with
    $\theta' = C_\phi q - S_\phi r$, $\phi' = p + S_\theta \psi'$:

    $$b_\psi = \frac{\theta'(p + 2 S_\theta \psi') + S_\phi k_q pr + C_\phi k_r pq}{C_\theta},
      \quad \Delta_\psi = \Big(0,\ 0,\ \frac{d S_\phi}{I_y C_\theta},
      \ \frac{C_\phi}{I_z C_\theta}\Big).$$
    """
    spsi, sth, sphi = sines
    cpsi, cth, cphi = cosines
    p, q, r = rates
    m, d = design.m, design.d
    kp = (design.Iy - design.Iz) / design.Ix
    kq = (design.Iz - design.Ix) / design.Iy
    kr = (design.Ix - design.Iy) / design.Iz
    re1 = np.stack([cpsi * cth, spsi * cth, -sth])
    sts, stc = sth * sphi, sth * cphi
    re2 = np.stack([cpsi * sts - spsi * cphi, spsi * sts + cpsi * cphi, cth * sphi])
    re3 = np.stack([cpsi * stc + spsi * sphi, spsi * stc - cpsi * sphi, cth * cphi])
    qd, rd = kq * p * r, kr * p * q
    a1 = 2.0 * xi * q + zeta * (r * p + qd)
    a2 = zeta * (r * q - kp * q * r) - 2.0 * xi * p
    a3 = -zeta * (p * p + q * q)
    n = p.shape[-1]
    b = np.empty((4, n))
    b[:3] = -(a1 * re1 + a2 * re2 + a3 * re3) / m
    delta = np.zeros((4, 4, n))
    delta[:3, 0] = re3 * (-1.0 / m)
    delta[:3, 1] = (zeta * (d / (m * design.Ix))) * re2
    delta[:3, 2] = (zeta * (-d / (m * design.Iy))) * re1
    thd = cphi * q - sphi * r
    psid = (sphi * q + cphi * r) / cth
    b[3] = (thd * (p + 2.0 * sth * psid) + sphi * qd + cphi * rd) / cth
    delta[3, 2] = sphi * (d / design.Iy) / cth
    delta[3, 3] = cphi / (design.Iz * cth)
    return b, delta


def lie_terms(design: LoopDesign, x: np.ndarray):
    """`lie_terms_sc` at states `x` (14, N) (the nominal model's $b$, $\\Delta$, as
    `hj.lie_terms(x, nominal)` per case)."""
    s, c = np.sin(x[3:6]), np.cos(x[3:6])
    return lie_terms_sc(design, tuple(s), tuple(c), tuple(x[9:12]), x[12], x[13])


def inner_loop(b: np.ndarray, delta: np.ndarray, v: np.ndarray) -> np.ndarray:
    r"""$\bar u = \Delta^{-1}(v - b)$ (12), (4, N), by one batched LAPACK solve."""
    rhs = (v - b).T[:, :, None]
    return np.linalg.solve(delta.transpose(2, 0, 1), rhs)[:, :, 0].T


def inner_loop_structured(b: np.ndarray, delta: np.ndarray, v: np.ndarray) -> np.ndarray:
    r"""(12) solved by the structure of $\Delta$ (`lie_terms_sc`) instead of LU, for timing
    only (hosmjax solves the 4x4 system). The position block of $\Delta$ is
    $[c_1, c_2, c_3, 0] = [-R e_3/m,\ \alpha R e_2,\ -\beta R e_1,\ 0]$ with $R$ orthonormal:
    its columns are orthogonal, so with $w = v - b$, $\bar u_j = c_j^T w_{xyz} / c_j^T c_j$
    ($j = 1, 2, 3$) and $u_4 = (w_\psi - \Delta_{\psi 3} u_3)/\Delta_{\psi 4}$ (the yaw row is
    $(0, 0, \Delta_{\psi 3}, \Delta_{\psi 4})$). Equal to `inner_loop` up to rounding."""
    w = v - b
    wp = w[:3]
    col = lambda j: delta[:3, j]
    u = np.empty_like(w)
    u[0] = (col(0) * wp).sum(axis=0) / (col(0) * col(0)).sum(axis=0)
    u[1] = (col(1) * wp).sum(axis=0) / (col(1) * col(1)).sum(axis=0)
    u[2] = (col(2) * wp).sum(axis=0) / (col(2) * col(2)).sum(axis=0)
    u[3] = (w[3] - delta[3, 2] * u[2]) / delta[3, 3]
    return u


INNER_SOLVERS = {"lapack": inner_loop, "structured": inner_loop_structured}


def observer_step(design: LoopDesign, obs_pos, obs_yaw, filtered, y, v, dt):
    r"""One explicit-Euler step of the observer (20)-(21) and the filter of $\hat\xi$.

    Per position axis, with $e = y - \hat x_1$ and $s = \operatorname{sign} e$ (all the
    injections share it): $z_1 = k_0 s |e|^{3/4}$, $z_2 = k_1 s |z_1|^{2/3}$,
    $z_3 = k_2 s |z_2|^{1/2}$, $z_4 = k_3 s$, and
    $\hat x_i \leftarrow \hat x_i + dt\,z_i + dt\,\hat x_{i+1}$ ($\hat x_5 := v$). Yaw:
    $z_5 = k_4 s |e|^{1/2}$, $z_6 = k_5 s$. Filter:
    $\hat\xi \leftarrow \hat\xi + (1 - e^{-dt/\tau})(z_{4,6} - \hat\xi)$.
    """
    kpos, kyaw = design.observer_coefficients()
    e = y[:3] - obs_pos[:, 0]
    s = np.sign(e)
    q = np.sqrt(np.sqrt(np.abs(e)))
    a0 = kpos[0] * (q * q * q)
    c = np.cbrt(a0)
    a1 = kpos[1] * (c * c)
    a2 = kpos[2] * np.sqrt(a1)
    w = np.stack([s * a0, s * a1, s * a2, s * kpos[3]], axis=1)  # (3, 4, N)
    shift = np.concatenate([obs_pos[:, 1:], v[:3, None]], axis=1)
    pos_new = obs_pos + dt * w + dt * shift
    e5 = y[3] - obs_yaw[0]
    s5 = np.sign(e5)
    w_yaw = np.stack([s5 * (kyaw[0] * np.sqrt(np.abs(e5))), s5 * kyaw[1]])
    yaw_new = obs_yaw + dt * w_yaw + dt * np.stack([obs_yaw[1], v[3]])
    raw = np.concatenate([w[:, 3], w_yaw[1:]])
    gain = -np.expm1(-dt / design.filter_time_constant)
    return pos_new, yaw_new, filtered + gain * (raw - filtered)


def disturbance(cases: Cases, t: float) -> np.ndarray:
    r"""`SwitchedSinusoid` $A(t)$, (6, 1) or (6, N): $a \sin(\omega (t - \delta t_k) +
    \varphi)$ for $t \ge t_k$, else 0 ($\delta = 1$ for the delayed reading)."""
    shift = cases.delayed * cases.switch_time
    value = cases.amplitude * np.sin(cases.frequency * (t - shift) + cases.phase)
    return np.where(t >= cases.switch_time, value, 0.0)


def plant_rhs(x: np.ndarray, u: np.ndarray, a: np.ndarray, cases: Cases) -> np.ndarray:
    r"""The true plant $x' = F(x, \bar u, A)$ of (1)-(7) (`quadrotor_rhs`), (14, N):
    $(\psi', \theta', \phi') = M(\theta, \phi)\,\omega$,
    $(u_0, v_0, w_0)' = ((A_x, A_y, A_z + m g) - \zeta R e_3)/m$,
    $J \omega' = -\omega \times J\omega + (A_p + d u_2, A_q + d u_3, A_r + u_4)$,
    $\zeta' = \xi$, $\xi' = \bar u_1$."""
    (spsi, sth, sphi), (cpsi, cth, cphi) = np.sin(x[3:6]), np.cos(x[3:6])
    p, q, r = x[9], x[10], x[11]
    zeta = x[12]
    m, ix, iy, iz = cases.m, cases.Ix, cases.Iy, cases.Iz
    out = np.empty_like(x)
    out[0:3] = x[6:9]
    out[3] = (sphi / cth) * q + (cphi / cth) * r
    out[4] = cphi * q - sphi * r
    out[5] = p + (sphi * sth / cth) * q + (cphi * sth / cth) * r
    out[6] = (a[0] - zeta * (cphi * cpsi * sth + sphi * spsi)) / m
    out[7] = (a[1] - zeta * (cphi * sth * spsi - cpsi * sphi)) / m
    out[8] = (a[2] + m * cases.g - zeta * (cth * cphi)) / m
    jp, jq, jr = ix * p, iy * q, iz * r
    out[9] = ((a[3] + cases.d * u[1]) - (q * jr - r * jq)) / ix
    out[10] = ((a[4] + cases.d * u[2]) - (r * jp - p * jr)) / iy
    out[11] = ((a[5] + u[3]) - (p * jq - q * jp)) / iz
    out[12] = x[13]
    out[13] = u[0]
    return out


def plant_step(x: np.ndarray, u: np.ndarray, t: float, dt: float, cases: Cases) -> np.ndarray:
    r"""Classical RK4 over $[t, t + h]$ with $\bar u$ held and $A$ at the stage times (the
    `RK4` tableau as diffrax applies it: $h = (t + dt) - t$, $k_i = h F_i$)."""
    h = (t + dt) - t
    a_mid = disturbance(cases, t + 0.5 * h)
    k1 = h * plant_rhs(x, u, disturbance(cases, t), cases)
    k2 = h * plant_rhs(x + 0.5 * k1, u, a_mid, cases)
    k3 = h * plant_rhs(x + 0.5 * k2, u, a_mid, cases)
    k4 = h * plant_rhs(x + k3, u, disturbance(cases, t + h), cases)
    return x + (k1 * (1 / 6) + k2 * (1 / 3) + k3 * (1 / 3) + k4 * (1 / 6))


# --------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------
def run_loop(
    design: LoopDesign, cases: Cases, n_steps: int, dt: float = 1e-3, solver: str = "lapack"
) -> dict:
    r"""Run the closed loop for `n_steps` sampling periods (steps 1-8 of the module
    docstring at each $t_k = k\,dt$), the inner loop solved by `INNER_SOLVERS[solver]`.

    Returns a dict of arrays, cases first: `x` (N, 14) final plant states, `tracking_error`
    (N, 4) $h(x_k) - y_d(t_k)$ at the last step $k = $ `n_steps - 1`
    (`StepSummary.tracking_error`), the final observer states `observer_position` (N, 3, 4),
    `observer_yaw` (N, 2), `filtered` (N, 4), and `finite` (N,) (all final states finite)."""
    if n_steps < 1:
        raise ValueError(f"n_steps must be >= 1; got {n_steps}")
    solve = INNER_SOLVERS[solver]
    x = cases.x0.copy()
    obs_pos, obs_yaw = cases.observer_position.copy(), cases.observer_yaw.copy()
    filtered = np.zeros((4, cases.n))
    yd_all = reference_derivatives(design, np.arange(n_steps) * dt)
    for k in range(n_steps):
        t = k * dt
        yd = yd_all[k]
        v = outer_loop(design, yd, obs_pos, obs_yaw, filtered)
        sines, cosines, rates = reconstruct(design, obs_pos, obs_yaw, x[12], x[13])
        b, delta = lie_terms_sc(design, sines, cosines, rates, x[12], x[13])
        ubar = solve(b, delta, v)
        y = x[0:4]  # noise-free measurement
        if k == n_steps - 1:
            err = y - yd[0][:, None]
        obs_pos, obs_yaw, filtered = observer_step(design, obs_pos, obs_yaw, filtered, y, v, dt)
        x = plant_step(x, ubar, t, dt, cases)
    return dict(
        x=x.T.copy(),
        tracking_error=err.T.copy(),
        observer_position=obs_pos.transpose(2, 0, 1).copy(),
        observer_yaw=obs_yaw.T.copy(),
        filtered=filtered.T.copy(),
        finite=np.all(np.isfinite(x), axis=0),
    )


def simulate_numpy(
    n_cases: int, n_steps: int, dt: float = 1e-3, seed: int = 0, solver: str = "lapack"
) -> dict:
    """`run_loop` of the paper's design on `paper_cases(n_cases, seed)` (scenario (b), the
    cases of `hosmjax_cases`); the dict also holds the wall time `wall_s` of the loop."""
    design, cases = LoopDesign(), paper_cases(n_cases, seed)
    t0 = time.perf_counter()
    out = run_loop(design, cases, n_steps, dt, solver)
    out["wall_s"] = time.perf_counter() - t0
    return out


# --------------------------------------------------------------------------------------
# Check against hosmjax, and timing
# --------------------------------------------------------------------------------------
def check_against_hosmjax(n_cases: int = 8, duration: float = 0.5, dt: float = 1e-3) -> dict:
    """Max abs differences to hosmjax: the final plant and observer states after `duration`
    against `hj.simulate_batch(hj.paper_loop(), hosmjax_cases(n_cases), ...)` (and with the
    structured inner solve), the cases, the design, the Lie terms at random states against
    `hj.lie_terms` (relative), and one plant step with the disturbance on against
    `hj.plant_step`."""
    import jax
    import jax.numpy as jnp

    import hosmjax as hj

    loop = hj.paper_loop()
    design = LoopDesign.from_hosmjax(loop)
    hj_cases = hosmjax_cases(n_cases)
    cases = cases_from_hosmjax(hj_cases)
    own = paper_cases(n_cases)
    case_diff = max(
        float(np.max(np.abs(getattr(cases, f.name) - getattr(own, f.name))))
        for f in dataclasses.fields(Cases)
    )
    config = hj.SimulationConfig(dt=dt, duration=duration, log_every=10)
    t0 = time.perf_counter()
    res = jax.block_until_ready(hj.simulate_batch(loop, hj_cases, config))
    hj_wall = time.perf_counter() - t0
    ours = run_loop(design, own, config.n_steps, dt)
    structured = run_loop(design, own, config.n_steps, dt, "structured")
    fin = res.final
    maxdiff = lambda a, b: float(np.max(np.abs(np.asarray(a) - b)))
    diff = {
        "design_equal_to_default": design == LoopDesign(),
        "cases_max_abs_diff": case_diff,
        "state_max_abs_diff": maxdiff(fin.x, ours["x"]),
        "state_max_abs": float(np.max(np.abs(ours["x"]))),
        "observer_position_max_abs_diff": maxdiff(fin.observer.position, ours["observer_position"]),
        "observer_yaw_max_abs_diff": maxdiff(fin.observer.yaw, ours["observer_yaw"]),
        "filtered_max_abs_diff": maxdiff(fin.observer.filtered, ours["filtered"]),
        "structured_state_max_abs_diff": maxdiff(fin.x, structured["x"]),
        "hosmjax_status_ok": bool(np.all(np.asarray(res.status) == 0)),
        "hosmjax_first_call_s": hj_wall,
    }
    # Lie terms at random states (tilts up to about 70 deg) against the AD terms.
    rng = np.random.default_rng(1)
    xs = rng.uniform(-1.0, 1.0, size=(64, 14))
    xs[:, 4:6] *= 1.2
    xs[:, 12] = 15.0 + 10.0 * xs[:, 12]
    b_ad, d_ad = jax.jit(jax.vmap(hj.lie_terms, in_axes=(0, None)))(jnp.asarray(xs), loop.nominal)
    b, delta = lie_terms(design, np.ascontiguousarray(xs.T))
    scale = max(float(np.max(np.abs(b_ad))), float(np.max(np.abs(d_ad))))
    lie_diff = max(
        float(np.max(np.abs(np.asarray(b_ad) - b.T))),
        float(np.max(np.abs(np.asarray(d_ad) - delta.transpose(2, 0, 1)))),
    )
    diff["lie_terms_max_rel_diff"] = lie_diff / scale
    # One plant step (RK4, disturbance switched on) at random states and inputs around the
    # switch-on times, against hosmjax's `plant_step`: the short loop run above ends before
    # the first switch-on at 10 s, and a longer one cannot resolve it (module docstring).
    def hj_step(case, x, u, t):
        args = hj.PlantArgs(disturbance=case.disturbance, wind=jnp.zeros(3))
        return hj.plant_step(config.solver, case.plant, x, u, t, dt, args, config.substeps)

    hj_steps = jax.jit(jax.vmap(hj_step, in_axes=(0, 0, 0, None)))
    x = own.x0 + 0.1 * rng.standard_normal((14, n_cases))
    u = np.array([[0.0], [0.05], [-0.05], [0.02]]) + 0.1 * rng.standard_normal((4, n_cases))
    step_diff = 0.0
    for t in (5.0, 10.0 - dt / 2, 10.0, 20.0 - dt / 4, 30.0, 40.0 - dt / 2, 45.0):
        ref = hj_steps(hj_cases, jnp.asarray(x.T), jnp.asarray(u.T), jnp.asarray(t))
        step_diff = max(step_diff, maxdiff(ref, plant_step(x, u, t, dt, own).T))
    diff["plant_step_max_abs_diff"] = step_diff
    diff.update(n_cases=n_cases, duration=duration, dt=dt, n_steps=config.n_steps)
    return diff


def time_loop(
    sizes, n_steps: int, repeats: int, dt: float = 1e-3, solvers=("lapack",)
) -> list[dict]:
    """Wall time of `run_loop` (paper design, `paper_cases`) per batch size and inner-loop
    solver: the median of `repeats` runs (and the best, the steadier figure on a shared
    machine)."""
    design = LoopDesign()
    rows = []
    for solver in solvers:
        for n in sizes:
            cases = paper_cases(n)
            run_loop(design, cases, 5, dt, solver)  # warm-up (allocator, LAPACK)
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                run_loop(design, cases, n_steps, dt, solver)
                times.append(time.perf_counter() - t0)
            med = statistics.median(times)
            rate = n * n_steps / med
            best_ns = 1e9 * min(times) / (n * n_steps)
            row = dict(solver=solver, n_cases=n, n_steps=n_steps, median_s=med, times_s=times)
            rows.append(
                row
                | dict(
                    case_steps_per_s=rate,
                    ns_per_case_step=1e9 / rate,
                    best_ns_per_case_step=best_ns,
                )
            )
            print(
                f"numpy {solver:10s} N={n:6d}  {rate / 1e6:8.3f} M case-steps/s  "
                f"{1e9 / rate:7.0f} ns/case-step  ({1e3 * med / n_steps:.3f} ms/step, "
                f"median of {repeats}; best {best_ns:.0f} ns/case-step)",
                flush=True,
            )
    return rows


def keep_freed_memory() -> bool:
    """Ask glibc's malloc to keep freed memory (`mallopt`: mmap threshold 32 MiB, no trimming),
    so that the loop's large temporaries (a (14, 4096) array is 460 kB, above the default
    128 kB mmap threshold) reuse mapped pages instead of page-faulting fresh ones at every
    allocation. Process-wide; returns whether it was applied (Linux with glibc only)."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    return bool(libc.mallopt(m_mmap_threshold, 32 << 20)) and bool(
        libc.mallopt(m_trim_threshold, 1 << 30)
    )


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[1024, 4096])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--solvers", nargs="+", default=["lapack", "structured"], choices=list(INNER_SOLVERS)
    )
    p.add_argument("--check-cases", type=int, default=8)
    p.add_argument("--check-duration", type=float, default=0.5)
    p.add_argument("--no-check", action="store_true", help="skip the hosmjax comparison")
    p.add_argument(
        "--no-malloc-tuning", action="store_true", help="time without `keep_freed_memory`"
    )
    p.add_argument("--out", default=None, help="write the results as JSON to this path")
    a = p.parse_args(argv)
    check = None
    if not a.no_check:
        import jax

        jax.config.update("jax_enable_x64", True)  # hosmjax computes in float64
        check = check_against_hosmjax(a.check_cases, a.check_duration)
        print(
            f"agreement with hj.simulate_batch (N={check['n_cases']}, {check['n_steps']} "
            f"steps): final states max abs diff {check['state_max_abs_diff']:.3e} "
            f"(states up to {check['state_max_abs']:.3g}); observer "
            f"{check['observer_position_max_abs_diff']:.3e} / "
            f"{check['observer_yaw_max_abs_diff']:.3e}, filter "
            f"{check['filtered_max_abs_diff']:.3e}; Lie terms rel "
            f"{check['lie_terms_max_rel_diff']:.1e}; cases diff {check['cases_max_abs_diff']:g}; "
            f"structured solve {check['structured_state_max_abs_diff']:.3e}; one plant step "
            f"with the disturbance on {check['plant_step_max_abs_diff']:.3e}",
            flush=True,
        )
    malloc_tuned = False if a.no_malloc_tuning else keep_freed_memory()
    rows = time_loop(a.sizes, a.steps, a.repeats, solvers=a.solvers)
    if a.out:
        out = Path(a.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        meta = dict(
            numpy=np.__version__, cpu_count=os.cpu_count(), machine=platform.machine(),
            python=platform.python_version(), layout="components-first (..., N)",
            malloc_tuned=malloc_tuned, load_average=os.getloadavg(),
        )  # fmt: skip
        out.write_text(json.dumps(dict(meta=meta, check=check, rows=rows), indent=2))
        print(f"wrote {out}")


if __name__ == "__main__":
    main()
