r"""Feedback-linearizing controller (paper, equations (12)-(14)).

A controller of the loop is an `AbstractController` (its interface below);
`FeedbackLinearization` is the paper's, built from the functions of this module.

Inner loop (12): $\bar u = \Delta(x)^{-1} (v - b(x))$.

Outer loop (14), for $k = x, y, z$ and yaw:

$$v_k = y_{dk}'''' - \lambda_3 e_k''' - \lambda_2 e_k'' - \lambda_1 e_k' - \lambda_0 e_k
 - \hat\xi_k, \qquad v_4 = \psi_d'' - \lambda_5 e_\psi' - \lambda_4 e_\psi - \hat\xi_4,$$

with $(\lambda_0..\lambda_3)$ the coefficients of $\prod_i (s - p_i)$ over the four position
poles and $(\lambda_4, \lambda_5)$ those of the yaw pair; the paper's choice is
$(s+5)^4$ and $(s+5)^2$, i.e. $(625, 500, 150, 20)$ and $(25, 10)$.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, ArrayLike, Bool, Float

from ._fastmath import cos
from ._lie import lie_input_derivative, lie_terms
from ._model import QuadrotorParams
from ._reconstruction import AbstractInnerState, ReconstructedState
from ._validation import check_range, is_concrete


def _f64(x):
    return jnp.asarray(x, dtype=jnp.float64)


def poly_from_poles(poles: ArrayLike) -> Float[Array, " n"]:
    r"""Coefficients $(c_0, \dots, c_{n-1})$ of the monic $\prod_i (s - p_i) = s^n + c_{n-1}
    s^{n-1} + \dots + c_0$, lowest order first. Complex poles must come in conjugate pairs."""
    poles = jnp.asarray(poles)
    coeffs = jnp.poly(poles)  # highest order first, leading 1
    return jnp.real(coeffs[1:][::-1]).astype(jnp.float64)


def _check_hurwitz(name: str, coeffs) -> None:
    if not is_concrete(coeffs):
        return
    c = np.asarray(coeffs, dtype=np.float64)
    if c.ndim > 1:
        for row in c.reshape(-1, c.shape[-1]):
            _check_hurwitz(name, row)
        return
    roots = np.roots(np.concatenate([[1.0], c[::-1]]))
    if not np.all(np.isfinite(c)) or np.any(roots.real >= 0):
        raise ValueError(
            f"{name} must be the coefficients of a Hurwitz polynomial (all roots with "
            f"negative real part); got coefficients {c.tolist()} with roots {roots.tolist()}"
        )


class ControllerGains(eqx.Module):
    r"""Outer-loop gains of (14): `position` $= (\lambda_0, \lambda_1, \lambda_2, \lambda_3)$ and
    `yaw` $= (\lambda_4, \lambda_5)$, lowest order first. `position` of shape (4,) is shared by
    the $x$, $y$, $z$ axes (the paper); of shape (3, 4) it holds one row per axis.

    Both must be coefficients of Hurwitz polynomials (checked for concrete values). Build them
    from poles with `ControllerGains.from_poles`; the default is the paper's $(s+5)^4$,
    $(s+5)^2$.
    """

    position: Float[Array, "*batch 4"] = eqx.field(
        default=(625.0, 500.0, 150.0, 20.0), converter=_f64
    )
    yaw: Float[Array, "*batch 2"] = eqx.field(default=(25.0, 10.0), converter=_f64)

    def __check_init__(self):
        if self.position.shape[-1:] != (4,):
            raise ValueError(
                f"ControllerGains.position must have 4 entries; got {self.position.shape}"
            )
        if self.yaw.shape[-1:] != (2,):
            raise ValueError(f"ControllerGains.yaw must have 2 entries; got {self.yaw.shape}")
        _check_hurwitz("ControllerGains.position", self.position)
        _check_hurwitz("ControllerGains.yaw", self.yaw)

    @classmethod
    def from_poles(
        cls, position_poles: ArrayLike = (-5.0,) * 4, yaw_poles: ArrayLike = (-5.0,) * 2
    ) -> ControllerGains:
        """Gains whose error dynamics have the given closed-loop poles (negative real parts)."""
        pos = np.asarray(position_poles)
        yaw = np.asarray(yaw_poles)
        if pos.shape != (4,):
            raise ValueError(f"position_poles must have 4 entries; got shape {pos.shape}")
        if yaw.shape != (2,):
            raise ValueError(f"yaw_poles must have 2 entries; got shape {yaw.shape}")
        for name, p in (("position_poles", pos), ("yaw_poles", yaw)):
            check_range(f"real part of {name}", np.real(p), high=0.0)
        return cls(position=poly_from_poles(pos), yaw=poly_from_poles(yaw))


def outer_loop(
    gains: ControllerGains,
    error_derivatives: Float[Array, "4 5"],
    reference_top: Float[Array, "4"],
    disturbance_estimate: Float[Array, "4"],
) -> Float[Array, "4"]:
    r"""The virtual input $v$ of (14).

    `error_derivatives[i, k]` $= e_i^{(k)}$ (rows $x, y, z, \psi$; columns up to order 4,
    yaw uses columns 0-1 only); `reference_top` $= (x_d'''', y_d'''', z_d'''', \psi_d'')$;
    `disturbance_estimate` $= \hat\xi$ (the filtered injections, zero to switch it off).
    """
    # written as sums of products (a small matrix product is a batched `dot` under `vmap`)
    pos = reference_top[:3] - jnp.sum(error_derivatives[:3, :4] * gains.position, axis=-1)
    yaw = reference_top[3] - jnp.sum(error_derivatives[3, :2] * gains.yaw, axis=-1)
    return jnp.concatenate([pos, yaw[None]]) - disturbance_estimate


def solve_decoupling(delta: Float[Array, "4 4"], rhs: Float[Array, "4"]) -> Float[Array, "4"]:
    r"""$\Delta^{-1} r$ by block elimination, written out elementwise (no LAPACK call).

    With $\Delta = \begin{pmatrix} P & q \\ s^\top & d \end{pmatrix}$ ($P$ the 3x3 block of
    the positions and the inputs $\bar u_1, u_2, u_3$), $P^{-1}$ by its adjugate and the
    Schur complement $\sigma = d - s^\top P^{-1} q$:
    $\bar u_4 = (r_4 - s^\top P^{-1} r_{1:3}) / \sigma$,
    $\bar u_{1:3} = P^{-1} (r_{1:3} - q\,\bar u_4)$.

    For the quadrotor the yaw torque does not reach the positions at order 4 ($q = 0$), $P$
    is invertible exactly when $\zeta \ne 0$, and the Schur complement is
    $\sigma = C_\phi / (I_z C_\theta)$: $\Delta$ is singular at $C_\phi = 0$ and undefined
    at $C_\theta = 0$ ($\det\Delta = -\zeta^2 d^2 C_\phi / (m^3 I_x I_y I_z C_\theta)$,
    `docs/model.md`, "Relative degree and decoupling"); the result agrees with
    `jnp.linalg.solve` to the rounding of a well-conditioned 4x4 solve (tested), without a
    batched LAPACK call per case."""
    P = [[delta[i, j] for j in range(3)] for i in range(3)]
    # adjugate of P (transpose of the cofactor matrix)
    c00 = P[1][1] * P[2][2] - P[1][2] * P[2][1]
    c01 = P[1][2] * P[2][0] - P[1][0] * P[2][2]
    c02 = P[1][0] * P[2][1] - P[1][1] * P[2][0]
    c10 = P[0][2] * P[2][1] - P[0][1] * P[2][2]
    c11 = P[0][0] * P[2][2] - P[0][2] * P[2][0]
    c12 = P[0][1] * P[2][0] - P[0][0] * P[2][1]
    c20 = P[0][1] * P[1][2] - P[0][2] * P[1][1]
    c21 = P[0][2] * P[1][0] - P[0][0] * P[1][2]
    c22 = P[0][0] * P[1][1] - P[0][1] * P[1][0]
    det = P[0][0] * c00 + P[0][1] * c01 + P[0][2] * c02
    adj = ((c00, c10, c20), (c01, c11, c21), (c02, c12, c22))

    def p_inv(v):
        return [(adj[i][0] * v[0] + adj[i][1] * v[1] + adj[i][2] * v[2]) / det for i in range(3)]

    q = [delta[0, 3], delta[1, 3], delta[2, 3]]
    s = [delta[3, 0], delta[3, 1], delta[3, 2]]
    r = [rhs[0], rhs[1], rhs[2]]
    w = p_inv(q)
    y = p_inv(r)
    sigma = delta[3, 3] - (s[0] * w[0] + s[1] * w[1] + s[2] * w[2])
    u4 = (rhs[3] - (s[0] * y[0] + s[1] * y[1] + s[2] * y[2])) / sigma
    return jnp.stack([y[0] - w[0] * u4, y[1] - w[1] * u4, y[2] - w[2] * u4, u4])


def inner_loop(
    b: Float[Array, "4"], delta: Float[Array, "4 4"], v: Float[Array, "4"], ok
) -> Float[Array, "4"]:
    r"""$\bar u = \Delta^{-1} (v - b)$ (eq. (12)), NaN-free where `ok` is false.

    Where the case is flagged singular, $\Delta$ is replaced by the identity so that no NaN
    or Inf is produced; the caller freezes such a case. The solve is `solve_decoupling`.
    """
    eye = jnp.eye(4, dtype=delta.dtype)
    delta_safe = jnp.where(ok, delta, eye)
    rhs = jnp.where(ok, v - b, jnp.zeros_like(b))
    return solve_decoupling(delta_safe, rhs)


def linearizing_input(
    x: Float[Array, "14"],
    v: Float[Array, "4"],
    params: QuadrotorParams,
    ok: Bool[Array, ""],
    b: Float[Array, "4"],
    delta: Float[Array, "4 4"],
) -> Float[Array, "4"]:
    r"""The inner loop's input $\bar u = \Delta(x)^{-1} (v - b(x))$ (eq. (12), `inner_loop`)
    from the Lie terms `b, delta` $= b(x), \Delta(x)$ of `lie_terms(x, params)`, with the
    derivative of the solution of $b(x) + \Delta(x)\,\bar u = v$:

    $$\delta\bar u = \Delta^{-1}\big(\delta v - \partial_x [b + \Delta \bar u]\,\delta x
      - \partial_p [b + \Delta \bar u]\,\delta p\big),$$

    the bracket at fixed $\bar u$ (`lie_input_derivative`). That is the derivative of
    `inner_loop(*lie_terms(x, params), v, ok)` (the value is the same operations), taken along
    one field $f + \sum_j g_j \bar u_j$ instead of differentiating $b$ and the four columns
    of $\Delta$ separately. `b` and `delta` are values only: no derivative flows through
    them. Where `ok` is false the input and its derivative are zero."""
    return _linearizing_input(x, v, params, ok, jax.lax.stop_gradient(b),
                              jax.lax.stop_gradient(delta))  # fmt: skip


@jax.custom_jvp
def _linearizing_input(x, v, params, ok, b, delta):
    return inner_loop(b, delta, v, ok)


def _is_zero(t) -> bool:
    return isinstance(t, SymbolicZero)


def _linearizing_input_jvp(primals, tangents):
    x, v, params, ok, b, delta = primals
    dx, dv, dparams = tangents[:3]  # those of `b` and `delta` are not read
    u = inner_loop(b, delta, v, ok)
    # only the parameters with a tangent are differentiated (the loop's nominal model has none)
    moving = jax.tree_util.tree_map(lambda t: not _is_zero(t), dparams, is_leaf=_is_zero)
    dyn, static = eqx.partition(params, moving)
    if _is_zero(dx) and not jax.tree_util.tree_leaves(dyn):
        dpsi = jnp.zeros_like(v)
    else:
        dpsi = jax.jvp(lambda x_, p_: lie_input_derivative(x_, u, eqx.combine(p_, static)),
                       (x, dyn),
                       (jnp.zeros_like(x) if _is_zero(dx) else dx,
                        eqx.filter(dparams, moving, is_leaf=_is_zero)))[1]  # fmt: skip
    return u, inner_loop(dpsi, delta, jnp.zeros_like(v) if _is_zero(dv) else dv, ok)


_linearizing_input.defjvp(_linearizing_input_jvp, symbolic_zeros=True)


def hurwitz_coefficients(c: Float[ArrayLike, "*rows n"]) -> Float[Array, "*rows n"]:
    r"""Coefficients $(a_0, \dots, a_{n-1})$, lowest order first, of the monic polynomial
    $s^n + a_{n-1} s^{n-1} + \dots + a_0$ whose Routh continued fraction has the parameters
    $c_1, \dots, c_n$, row by row:

    $$\frac{N(s)}{D(s)} = c_1 s + \cfrac{1}{c_2 s + \cfrac{1}{\ddots + \cfrac{1}{c_n s}}},
    \qquad p(s) \propto N(s) + D(s).$$

    The polynomial is Hurwitz if and only if every $c_i > 0$ (Routh's criterion in Wall's
    continued-fraction form: H.S. Wall, "Polynomials whose zeros have negative real parts",
    Amer. Math. Monthly 52(6), 1945), so $c = e^{\rho}$ parameterises all monic Hurwitz
    polynomials of degree $n$, one to one and smoothly, repeated roots included (where the
    map from poles to coefficients has a singular Jacobian). Inverse: `routh_parameters`."""
    c = jnp.asarray(c, jnp.float64)
    n = c.shape[-1]
    zero = jnp.zeros((*c.shape[:-1], n + 1), c.dtype)
    num = zero.at[..., 1].set(c[..., n - 1])  # c_n s
    den = zero.at[..., 0].set(1.0)
    for k in range(n - 2, -1, -1):  # N_k = c_k s N_{k+1} + D_{k+1}, D_k = N_{k+1}
        shifted = jnp.concatenate([zero[..., :1], num[..., :-1]], axis=-1)
        num, den = c[..., k : k + 1] * shifted + den, num
    p = num + den
    return p[..., :n] / p[..., n:]


def routh_parameters(coeffs: ArrayLike, name: str = "coefficients") -> np.ndarray:
    r"""The Routh continued-fraction parameters $c_1, \dots, c_n$ of the monic polynomial with
    coefficients $(a_0, \dots, a_{n-1})$ (lowest order first; rows for a 2-D array), the
    inverse of `hurwitz_coefficients`. ValueError naming `name` unless the polynomial is
    Hurwitz (every $c_i > 0$)."""
    a = np.asarray(coeffs, np.float64)
    if a.ndim > 1:
        return np.stack([routh_parameters(row, name) for row in a.reshape(-1, a.shape[-1])]
                        ).reshape(a.shape)  # fmt: skip
    n = a.size
    p = np.concatenate([a, [1.0]])  # lowest order first
    parity = n % 2
    num = np.where(np.arange(n + 1) % 2 == parity, p, 0.0)  # the part of degree n
    den = p - num  # degree n - 1
    out = []
    for k in range(n):
        deg = n - k
        lead_d = den[deg - 1]
        if not (np.isfinite(lead_d) and lead_d > 0):
            _check_hurwitz(name, a)
            raise ValueError(f"{name} must be the coefficients of a Hurwitz polynomial; got {a}")
        ck = num[deg] / lead_d
        if not (np.isfinite(ck) and ck > 0):
            _check_hurwitz(name, a)
            raise ValueError(f"{name} must be the coefficients of a Hurwitz polynomial; got {a}")
        out.append(ck)
        rem = num - ck * np.concatenate([[0.0], den[:-1]])
        rem[deg] = 0.0
        num, den = den, rem
    return np.asarray(out)


def top_derivative(derivs: Float[Array, "5 4"]) -> Float[Array, "4"]:
    """$(x_0'''', y_0'''', z_0'''', \\psi'')$ from rows of derivatives $k = 0..4$."""
    return jnp.concatenate([derivs[4, :3], derivs[2, 3:4]])


class ControlAction(eqx.Module):
    """What a controller returns for one sampling step: the virtual input $v$ (4,), which the
    derivative source takes as its known input; the plant's inputs $\\bar u$ (4,); whether
    they are defined (False freezes the case as singular); and the state the controller
    acted on (14,)."""

    virtual_input: Float[Array, "4"]
    inputs: Float[Array, "4"]
    ok: Bool[Array, ""]
    inner_state: Float[Array, "14"]


class AbstractController(eqx.Module):
    r"""The interface of a controller (`docs/model.md`, "Controllers"): called once per
    sampling step as `controller(estimates, reference, disturbance_estimate, x, nominal)`
    with the derivative source's estimates (4, 5) (rows $x, y, z, \psi$, columns the
    derivative order), the reference's derivatives $y_d^{(k)}$ (5, 4) (rows $k = 0..4$), the
    source's disturbance estimate $\hat\xi$ (4,), the true state `x` (14,) (for idealised
    components only: a practical controller reads the estimates) and its model's parameters
    `nominal`; it returns a `ControlAction`. `inner_state(estimates, x, nominal)` is the
    state it acts on, which `simulate` logs (default: `x`)."""

    @abc.abstractmethod
    def __call__(
        self,
        estimates: Float[Array, "4 5"],
        reference: Float[Array, "5 4"],
        disturbance_estimate: Float[Array, "4"],
        x: Float[Array, "14"],
        nominal: QuadrotorParams,
    ) -> ControlAction: ...

    def inner_state(self, estimates, x, nominal) -> Float[Array, "14"]:
        """The state the controller acts on (logged by `simulate`); default the true state."""
        del estimates, nominal
        return x


class FeedbackLinearization(AbstractController):
    r"""The paper's controller: the outer loop (14) with `gains` on the estimated error
    derivatives $e^{(k)} = \hat y^{(k)} - y_d^{(k)}$, minus $\hat\xi$ when
    `compensate_disturbance`, and the inner loop (12) $\bar u = \Delta^{-1}(v - b)$ at the
    state of its component `state` (`AbstractInnerState`: `ReconstructedState()` by
    (24)-(27), the default, or `TrueState()`).

    - `gains`: $\lambda$ (`ControllerGains`, default the paper's $(s+5)^4$, $(s+5)^2$);
    - `compensate_disturbance` (static, default True);
    - `zeta_min` [N] $\ge 0$: thrust below which $\Delta$ counts as singular (default 0.1);
    - `cos_min` in $[0, 1]$: $\cos\theta$ or $\cos\phi$ of the inner-loop state below
      which $\Delta$ counts as singular (default 0.01, about 89.4 deg).
    """

    gains: ControllerGains = eqx.field(default_factory=ControllerGains)
    state: AbstractInnerState = eqx.field(default_factory=ReconstructedState)
    compensate_disturbance: bool = eqx.field(default=True, static=True)
    zeta_min: Float[Array, ""] = eqx.field(default=0.1, converter=jnp.asarray)
    cos_min: Float[Array, ""] = eqx.field(default=0.01, converter=jnp.asarray)

    def __check_init__(self):
        if not isinstance(self.gains, ControllerGains):
            raise TypeError(f"FeedbackLinearization.gains must be ControllerGains; got "
                            f"{type(self.gains).__name__}")  # fmt: skip
        if not isinstance(self.state, AbstractInnerState):
            raise TypeError(
                "FeedbackLinearization.state must be an AbstractInnerState "
                f"(ReconstructedState(), TrueState() or one's own); got {self.state!r}"
            )
        check_range("FeedbackLinearization.zeta_min", self.zeta_min, low=0.0)
        check_range("FeedbackLinearization.cos_min", self.cos_min, low=0.0, high=1.0)

    def __call__(self, estimates, reference, disturbance_estimate, x, nominal):
        err = estimates - reference.T
        err = err.at[3, 2:].set(0.0)
        zf = disturbance_estimate if self.compensate_disturbance else jnp.zeros(4, x.dtype)
        v = outer_loop(self.gains, err, top_derivative(reference), zf)
        x_in, rec_ok = self.state(x, estimates, nominal)
        b, delta = lie_terms(x_in, nominal)
        ok = (
            rec_ok
            & (jnp.abs(x_in[12]) > self.zeta_min)
            & (cos(x_in[4]) > self.cos_min)
            & (cos(x_in[5]) > self.cos_min)
            & jnp.all(jnp.isfinite(delta))
            & jnp.all(jnp.isfinite(b))
        )
        # the input's derivative by `linearizing_input`'s rule, not through `b` and `delta`
        inputs = linearizing_input(x_in, v, nominal, ok, b, delta)
        return ControlAction(virtual_input=v, inputs=inputs, ok=ok, inner_state=x_in)

    def inner_state(self, estimates, x, nominal):
        return self.state(x, estimates, nominal)[0]
