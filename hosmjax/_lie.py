r"""Lie derivatives by automatic differentiation (paper, equations (8)-(12)).

For an input-affine system $x' = f(x) + \sum_j g_j(x) u_j$, $y = h(x)$, the Lie derivative of
a function $\varphi$ along a field $X$ is $L_X \varphi(x) = \partial\varphi(x)\, X(x)$: one
forward-mode product `jax.jvp(phi, (x,), (X(x),))`. This module builds

$$L_f^k h(x),\ k = 0..R \qquad\text{and}\qquad L_{g_j} L_f^{k} h(x),\ k = 0..R-1$$

with nested `jax.jvp` (no hand-derived formula), finds the vector relative degree
$r_i = \min\{k : L_g L_f^{k-1} h_i \ne 0\}$, and returns the terms of the linearizing
controller: $b_i = L_f^{r_i} h_i$ and $\Delta_{ij} = L_{g_j} L_f^{r_i - 1} h_i$.

Cost. Every derivative is taken along the fields $f(x)$ and $g_j(x)$ at the point, so the
$m$ input directions cost $m$ tangents of one batched `jvp` (never $n$). The quadrotor's
terms (`lie_terms`) are computed per block of outputs at that block's own relative degree:
the positions to order 4 and the yaw to order 2 only (yaw to order 4 costs three times as
much as all three positions to order 4). The quadrotor path works on the state as a tuple
of 14 scalars (`_as_tuple`), not on a `(14,)` array: the forward cost is the same, but the
reverse-mode derivative of nested `jvp`s over an array turns every slice and `at[].set` into
scatters and zero-filled cotangents, while over scalars the transposed program is as small
as the forward one (the README's section on the cost of a gradient has the measurements).
A gradient of the closed loop through the linearizing controller depends on this. `decoupling_terms`
selects with static indices, so a caller that builds the full table
(`quadrotor_lie_derivatives`) and keeps only $b$, $\Delta$ compiles to about the cost of
`lie_terms`. Taylor mode (`jax.experimental.jet` with the ODE recursion
$x_{k+1} = [f(x(t))]_k / (k + 1)$) is not used: at these low orders it carries all 14
states' series and multiplies by instantiated zero series of constants.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._model import (
    N_INPUT,
    OUTPUT_NAMES,
    STATE_NAMES,
    QuadrotorParams,
    _quadrotor_rhs_parts,
    drift,
    input_matrix,
)

Field = Callable[[Array], Array]

RELATIVE_DEGREE: tuple[int, int, int, int] = (4, 4, 4, 2)
"""Vector relative degree of the quadrotor's outputs $(x_0, y_0, z_0, \\psi)$ (`docs/model.md`)."""

# The outputs are the first four states, so `output(x) == x[0:4]`; the quadrotor path slices
# the state blockwise (a slice lets XLA drop what an output does not depend on).
if STATE_NAMES[: len(OUTPUT_NAMES)] != OUTPUT_NAMES:  # pragma: no cover - model invariant
    raise AssertionError("the quadrotor outputs must be the leading states")
_OUTPUT_BLOCKS: tuple[tuple[int, int], ...] = ((0, 3), (3, 4))
"""Output index ranges `[start, stop)` of equal relative degree: positions, yaw."""


class LieDerivatives(eqx.Module):
    r"""All Lie derivatives of the outputs up to order `R`.

    - `along_f[k, i]` $= L_f^k h_i(x)$ for $k = 0..R$.
    - `along_g[j, k, i]` $= L_{g_j} L_f^k h_i(x)$ for $k = 0..R-1$.
    """

    along_f: Float[Array, "R1 p"]
    along_g: Float[Array, "m R p"]


def lie_derivatives(
    f: Field, g: Callable[[Array], Array], h: Field, x: Float[Array, " n"], order: int
) -> LieDerivatives:
    r"""$L_f^k h$ ($k \le$ `order`) and $L_{g_j} L_f^k h$ ($k <$ `order`) at `x`.

    `f(x) -> (n,)` drift, `g(x) -> (n, m)` input fields as columns, `h(x) -> (p,)` outputs.
    The stack $\Phi_k(x) = (h, L_f h, \dots, L_f^k h)$ is built recursively:
    $\Phi_{k+1} = (\Phi_k, [\partial \Phi_k\, f]_k)$, since the tangent of $\Phi_k$ along $f$ holds
    every $L_f^{j+1} h$. The final level is differentiated once along $f$ and each $g_j$
    together (one batched `jvp`).
    """
    if order < 1:
        raise ValueError(f"order must be >= 1; got {order}")

    level = _level(f, h, order - 1)

    def directions(z):
        return jnp.concatenate([f(z)[None], g(z).T], axis=0)

    vals = level(x)
    tangents = jax.vmap(lambda v: jax.jvp(level, (x,), (v,))[1])(directions(x))
    along_f = jnp.concatenate([vals, tangents[0, -1:]], axis=0)
    return LieDerivatives(along_f=along_f, along_g=tangents[1:])


def _level(f: Field, h: Field, k: int) -> Field:
    r"""The function $x \mapsto (h, L_f h, \dots, L_f^k h)(x)$, shape `(k + 1, p)`."""

    def stack0(z):
        return h(z)[None]

    def raise_level(level):
        def nxt(z):
            vals, tans = jax.jvp(level, (z,), (f(z),))
            return jnp.concatenate([vals, tans[-1:]], axis=0)

        return nxt

    level = stack0
    for _ in range(k):
        level = raise_level(level)
    return level


def flow_derivatives(f: Field, h: Field, x: Float[Array, " n"], order: int) -> Float[Array, "R1 p"]:
    r"""$(h, L_f h, \dots, L_f^{order} h)(x)$: the time derivatives of $h$ along the flow of `f`.

    For a time-varying field, augment the state with time ($X = (t, x)$, $F = (1, f(t, x))$).
    """
    return _level(f, h, order)(x)


def relative_degree(
    f: Field,
    g: Callable[[Array], Array],
    h: Field,
    x: Float[Array, " n"],
    max_order: int,
    rtol: float = 1e-9,
) -> tuple[int, ...]:
    r"""Vector relative degree at `x`: for each output, the smallest $r_i \le$ `max_order`
    with $L_g L_f^{r_i - 1} h_i(x) \ne 0$ (relative to the scale of the row).

    Evaluated at a point, or at a batch of points `x` of shape `(N, n)` (one compiled
    evaluation); then the degree must hold at every point, else `ValueError`. Choose generic
    points (away from singular configurations). Raises `ValueError` when an output has no
    relative degree up to `max_order`.
    """
    xs = jnp.atleast_2d(x)
    lie = jax.jit(jax.vmap(lambda z: lie_derivatives(f, g, h, z, max_order)))(xs)
    along_g = np.abs(np.asarray(lie.along_g))  # (N, m, R, p)
    scale = np.maximum(np.max(along_g, axis=(1, 2, 3), keepdims=True), 1.0)
    nonzero_rows = np.max(along_g > rtol * scale, axis=1)  # (N, R, p)
    degrees = []
    for i in range(nonzero_rows.shape[2]):
        first = {int(np.argmax(row[:, i])) if row[:, i].any() else -1 for row in nonzero_rows}
        if len(first) > 1:
            raise ValueError(f"output {i} has different relative degrees at the given points")
        nonzero = [k for k in first if k >= 0]
        if not nonzero:
            raise ValueError(f"output {i} has no relative degree <= max_order={max_order}")
        degrees.append(nonzero[0] + 1)
    return tuple(degrees)


def decoupling_terms(
    lie: LieDerivatives, degrees: tuple[int, ...]
) -> tuple[Float[Array, " p"], Float[Array, "p m"]]:
    r"""Select $b_i = L_f^{r_i} h_i$ and $\Delta_{ij} = L_{g_j} L_f^{r_i - 1} h_i$ (eqs. (9)-(10);
    `docs/model.md`, "Relative degree and decoupling").

    The degrees are static, so the selection is by slices (not a gather) and XLA drops the
    entries of `lie` that are not selected when they are computed separately (as the blocks
    of `quadrotor_lie_derivatives` are)."""
    degrees = tuple(int(r) for r in degrees)
    b = jnp.stack([lie.along_f[r, i] for i, r in enumerate(degrees)])
    delta = jnp.stack([lie.along_g[:, r - 1, i] for i, r in enumerate(degrees)])
    return b, delta


def _nominal_fields(params: QuadrotorParams) -> tuple[Field, Callable[[Array], Array]]:
    return (lambda z: drift(z, params)), (lambda z: input_matrix(z, params))


# --------------------------------------------------------------------------------------
# The quadrotor's terms, on the state as a tuple of 14 scalars
# --------------------------------------------------------------------------------------
# The nested `jvp`s below carry the state as a tuple of scalars, the form in which the plant
# is stepped (`_quadrotor_rhs_parts`). On a (14,) array every component the model reads is a
# slice of the state and every field a stack of its components; the reverse-mode derivative
# of the nested `jvp`s then transposes each of those slices into a scatter into a zero
# (14,) array and each stack into slices. On the tuple the same values are built without any
# slice or stack (see the benchmark's Lie section for the cost of both).
def _tuple_fields(params: QuadrotorParams, dtype):
    r"""The drift $f$ and the input fields $g_j$ ($j = 0..3$) of the nominal model on tuples:
    `f(xs) -> tuple of 14`, `g(xs, j) -> tuple of 14` ($\partial F / \partial \bar u_j$ by one
    `jvp` in $\bar u$: exact, the model is affine in $\bar u$)."""
    zero_u = jnp.zeros(N_INPUT, dtype)
    zero_a = jnp.zeros(6, dtype)

    def f(xs):
        return _quadrotor_rhs_parts(xs, zero_u, zero_a, params)

    def g(xs, j):
        e = jnp.zeros(N_INPUT, dtype).at[j].set(1.0)
        return jax.jvp(lambda u: _quadrotor_rhs_parts(xs, u, zero_a, params), (zero_u,), (e,))[1]

    return f, g


def _tuple_output(start: int, stop: int):
    """Outputs `start:stop` of the tuple state (`output(x) == x[0:4]`)."""
    return lambda xs: tuple(xs[start:stop])


def _tuple_levels(f, h, k: int):
    r"""$x \mapsto (h, L_f h, \dots, L_f^k h)(x)$ on tuples: a tuple of `k + 1` tuples."""

    def raise_level(level):
        def nxt(xs):
            vals, tans = jax.jvp(level, (xs,), (f(xs),))
            return (*vals, tans[-1])

        return nxt

    def level(xs):
        return (h(xs),)

    for _ in range(k):
        level = raise_level(level)
    return level


def _tuple_top(f, h, k: int):
    r"""$x \mapsto L_f^k h(x)$ on tuples, by `k` nested `jax.jvp` (the top order only)."""

    def raise_order(phi):
        return lambda xs: jax.jvp(phi, (xs,), (f(xs),))[1]

    phi = h
    for _ in range(k):
        phi = raise_order(phi)
    return phi


def _as_tuple(x: Float[Array, " n"]) -> tuple[Array, ...]:
    return tuple(x[i] for i in range(x.shape[0]))


def quadrotor_lie_derivatives(
    x: Float[Array, "14"], params: QuadrotorParams, order: int = 4
) -> LieDerivatives:
    r"""`lie_derivatives` for the quadrotor's nominal model (drift, input fields, outputs).

    Computed per block of outputs (positions, yaw), on the state as a tuple of scalars, and
    joined along the output axis: the values equal `lie_derivatives(f, g, output, x, order)`
    to rounding, and a caller that uses only part of the table (`decoupling_terms` needs the
    yaw only to order 2) compiles without the rest."""
    if order < 1:
        raise ValueError(f"order must be >= 1; got {order}")
    xs = _as_tuple(x)
    f, g = _tuple_fields(params, x.dtype)
    directions = (f(xs), *(g(xs, j) for j in range(N_INPUT)))
    along_f, along_g = [], []
    for a, b in _OUTPUT_BLOCKS:
        level = _tuple_levels(f, _tuple_output(a, b), order - 1)
        vals = level(xs)
        tans = [jax.jvp(level, (xs,), (d,))[1] for d in directions]
        along_f.append(jnp.stack([jnp.stack(v) for v in (*vals, tans[0][-1])]))
        along_g.append(jnp.stack([jnp.stack([jnp.stack(v) for v in t]) for t in tans[1:]]))
    return LieDerivatives(
        along_f=jnp.concatenate(along_f, axis=-1), along_g=jnp.concatenate(along_g, axis=-1)
    )


def _block_tops(f):
    r"""For each block of outputs of one relative degree $r$ (`_OUTPUT_BLOCKS`): its index range
    and $x \mapsto L_f^{r-1} h(x)$ on tuples, whose derivative along a field gives the block's
    Lie terms."""
    for start, stop in _OUTPUT_BLOCKS:
        degree = RELATIVE_DEGREE[start]
        if any(r != degree for r in RELATIVE_DEGREE[start:stop]):  # pragma: no cover
            raise AssertionError("an output block must have one relative degree")
        yield start, stop, _tuple_top(f, _tuple_output(start, stop), degree - 1)


@jax.jit
def lie_terms(
    x: Float[Array, "14"], params: QuadrotorParams
) -> tuple[Float[Array, "4"], Float[Array, "4 4"]]:
    r"""The linearizing terms of the quadrotor at `x` (eq. (8)-(12)):

    $$\operatorname{col}(x_0'''', y_0'''', z_0'''', \psi'') = b(x) + \Delta(x) \bar u,$$

    $b_i = L_f^{r_i} h_i$, $\Delta_{ij} = L_{g_j} L_f^{r_i-1} h_i$, $r = (4, 4, 4, 2)$, all from
    `jax.jvp` of the nominal model. `x` ordered as `STATE_NAMES`.

    Each block of outputs is differentiated only to its own degree: $L_f^3$ of the positions
    and $L_f$ of the yaw, each once more along $f, g_1, \dots, g_4$. The state is carried as a
    tuple of scalars through the nested `jvp`s, so that the derivative of this function
    (reverse mode, in gradient tuning) stays a small multiple of its value. The values equal
    `decoupling_terms(quadrotor_lie_derivatives(x, params), RELATIVE_DEGREE)` to rounding.
    """
    xs = _as_tuple(x)
    f, g = _tuple_fields(params, x.dtype)
    directions = (f(xs), *(g(xs, j) for j in range(N_INPUT)))
    b, rows = [], []
    for start, stop, phi in _block_tops(f):
        tans = [jax.jvp(phi, (xs,), (d,))[1] for d in directions]
        b.extend(tans[0])
        rows.extend(jnp.stack([t[i] for t in tans[1:]]) for i in range(stop - start))
    return jnp.stack(b), jnp.stack(rows)


def lie_input_derivative(
    x: Float[Array, "14"], u: Float[Array, "4"], params: QuadrotorParams
) -> Float[Array, "4"]:
    r"""$b(x) + \Delta(x)\,u = L_{F_u} L_f^{r_i - 1} h_i(x)$: the outputs' derivatives of
    order $r = (4, 4, 4, 2)$ along the nominal field with the input held,
    $F_u(x) = f(x) + \sum_j g_j(x) u_j$ (the model is affine in $u$), by one `jax.jvp` per
    block of outputs instead of one per direction $f, g_1, \dots, g_4$ (`lie_terms`).

    Its derivative in $x$ at fixed $u$ is $\partial b\,\delta x + (\partial \Delta\,
    \delta x)\,u$: what the inner loop's input $\bar u = \Delta^{-1}(v - b)$ needs of the
    Lie terms' derivative (`linearizing_input`), at a fifth of the tangents."""
    xs = _as_tuple(x)
    f, _ = _tuple_fields(params, x.dtype)
    field = _quadrotor_rhs_parts(xs, u, jnp.zeros(6, x.dtype), params)
    out = []
    for _, _, phi in _block_tops(f):
        out.extend(jax.jvp(phi, (xs,), (field,))[1])
    return jnp.stack(out)
