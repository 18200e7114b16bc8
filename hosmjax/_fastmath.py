r"""Vectorizable float64 sine and cosine (one range reduction for both).

XLA's float64 `sin` and `cos` on CPU are scalar library calls (the README's performance
section has the timings) that break the vectorization of the fused loops they sit in; the
closed loop evaluates about sixty of them per case and step (attitude angles in every plant
stage and Lie derivative, the disturbance sinusoids). `sincos` computes both from one
reduction with plain multiply-add arithmetic, which XLA vectorizes.

Method (as in fdlibm's `__kernel_sin`/`__kernel_cos`, whose minimax coefficients are used):

1. Cody-Waite reduction: $k = \operatorname{round}(2x/\pi)$,
   $r = ((x - k P_1) - k P_2) - k P_3$ with $P_1 + P_2 + P_3 = \pi/2$ split so that $P_1$
   and $P_2$ carry 33 bits: $k P_1$ and $k P_2$ are exact for $|k| < 2^{20}$, so $r$ is
   accurate to a few ulp of $r$ for $|x| \lesssim 1.6 \cdot 10^6$.
2. Degree-13 odd and degree-14 even polynomials on $|r| \le \pi/4$ (error below 1 ulp).
3. The quadrant $k \bmod 4$ swaps and negates.

Accuracy (tested against NumPy): within 2 ulp of the correctly rounded result for
$|x| \le 10^5$, i.e. a change of results at rounding level only. Beyond $|x| \approx 1.6
\cdot 10^6$ the reduction loses accuracy; the package's arguments (angles, $\omega t$ over
the horizons of a study) stay far below that.

Derivatives: a `jax.custom_jvp` with $\sin' = \cos$, $\cos' = -\sin$ evaluated by the same
function, so nested `jax.jvp` (Lie derivatives) and reverse mode see the exact calculus.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = ["cbrt", "cos", "sin", "sincos"]

_TWO_OVER_PI = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e00  # first 33 bits of pi/2
_PIO2_2 = 6.07710050630396597660e-11  # next 33 bits
_PIO2_3 = 2.02226624879595063154e-21  # the rest
_S = (
    -1.66666666666666324348e-01,
    8.33333333332248946124e-03,
    -1.98412698298579493134e-04,
    2.75573137070700676789e-06,
    -2.50507602534068634195e-08,
    1.58969099521155010221e-10,
)
_C = (
    4.16666666666666019037e-02,
    -1.38888888888741095749e-03,
    2.48015872894767294178e-05,
    -2.75573143513906633035e-07,
    2.08757232129817482790e-09,
    -1.13596475577881948265e-11,
)


def _kernels(r):
    z = r * r
    ps = _S[1] + z * (_S[2] + z * (_S[3] + z * (_S[4] + z * _S[5])))
    s = r + (z * r) * (_S[0] + z * ps)
    pc = z * (_C[0] + z * (_C[1] + z * (_C[2] + z * (_C[3] + z * (_C[4] + z * _C[5])))))
    hz = 0.5 * z
    w = 1.0 - hz
    c = w + (((1.0 - w) - hz) + z * pc)
    return s, c


@jax.jit  # traced once per shape: the loop calls it hundreds of times under nested `jvp`
def _sincos(x):
    k = jnp.round(x * _TWO_OVER_PI)
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3
    s, c = _kernels(r)
    q = jnp.where(jnp.isfinite(k), k, 0.0).astype(jnp.int64)
    swap = (q & 1) == 1
    sin_v = jnp.where(swap, c, s)
    cos_v = jnp.where(swap, s, c)
    sin_v = jnp.where((q & 2) != 0, -sin_v, sin_v)
    cos_v = jnp.where(((q + 1) & 2) != 0, -cos_v, cos_v)
    return sin_v, cos_v


@jax.custom_jvp
def sincos(x: Float[ArrayLike, "*shape"]) -> tuple[Float[Array, "*shape"], Float[Array, "*shape"]]:
    r"""$(\sin x, \cos x)$ elementwise, from one range reduction (see the module docstring);
    within 2 ulp of NumPy for $|x| \le 10^5$. Non-finite input gives NaN."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating) or x.dtype != jnp.float64:
        return jnp.sin(x), jnp.cos(x)
    return _sincos(x)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def sin(x: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
    r"""$\sin x$ by `sincos` (XLA merges it with a `cos` of the same argument)."""
    return sincos(x)[0]


def cos(x: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
    r"""$\cos x$ by `sincos` (XLA merges it with a `sin` of the same argument)."""
    return sincos(x)[1]


# --------------------------------------------------------------------------------------
# Cube root
# --------------------------------------------------------------------------------------
_CBRT_B1 = 715094163  # (1023 - 1023/3 - 0.03306235651) * 2**20
_CBRT_P = (
    1.87595182427177009643,
    -1.88497979543377169875,
    1.621429720105354466140,
    -0.758397934778766047437,
    0.145996192886612446982,
)


@jax.jit
def _cbrt(x):
    bits = jax.lax.bitcast_convert_type(x, jnp.uint64)
    sign = bits & jnp.uint64(0x8000000000000000)
    high = ((bits >> jnp.uint64(32)) & jnp.uint64(0x7FFFFFFF)).astype(jnp.uint32)
    high_t = high // jnp.uint32(3) + jnp.uint32(_CBRT_B1)
    t = jax.lax.bitcast_convert_type(sign | (high_t.astype(jnp.uint64) << jnp.uint64(32)), x.dtype)
    # cbrt(x) = t * cbrt(x / t**3) ~= t * P(t**3 / x), to about 23 bits
    r = (t * t) * (t / x)
    p0, p1, p2, p3, p4 = _CBRT_P
    t = t * ((p0 + r * (p1 + r * p2)) + ((r * r) * r) * (p3 + r * p4))
    # round t away from zero to 23 bits, so that t * t below is exact
    tb = jax.lax.bitcast_convert_type(t, jnp.uint64)
    tb = (tb + jnp.uint64(0x80000000)) & jnp.uint64(0xFFFFFFFFC0000000)
    t = jax.lax.bitcast_convert_type(tb, x.dtype)
    # one Newton step to 53 bits (error < 0.667 ulp)
    s = t * t
    r = x / s
    w = t + t
    r = (r - t) / (w + r)
    t = t + t * r
    # Zeros and subnormals give a signed zero (XLA's CPU arithmetic reads subnormal inputs
    # as zero, as its own `cbrt` does); infinities and NaN give themselves.
    tiny = high < jnp.uint32(0x00100000)
    t = jnp.where(tiny, jnp.copysign(jnp.zeros_like(x), x), t)
    return jnp.where(jnp.isfinite(x), t, x + x)


@jax.custom_jvp
def cbrt(x: Float[ArrayLike, "*shape"]) -> Float[Array, "*shape"]:
    r"""$\sqrt[3]{x}$ elementwise with plain arithmetic that XLA vectorizes (XLA's float64
    `cbrt` on CPU is a scalar library call; the README's performance section has the
    timings).

    Method of fdlibm's `cbrt` (FreeBSD `s_cbrt.c`, whose constants are used): an estimate
    from the exponent bits divided by 3, a degree-4 polynomial to about 23 bits, rounded so
    that its square is exact, and one Newton step; error below 0.667 ulp (tested to 1 ulp
    against a 100-bit reference; zeros, infinities and NaN give themselves; subnormal inputs
    give a signed zero, as XLA's `cbrt`, since XLA's CPU arithmetic reads them as zero). The
    derivative is $\tfrac13 x^{-2/3}$, as for `jnp.cbrt`."""
    x = jnp.asarray(x)
    if x.dtype != jnp.float64:
        return jnp.cbrt(x)
    return _cbrt(x)


@cbrt.defjvp
def _cbrt_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    c = cbrt(x)
    return c, dx * (1.0 / 3.0) / (c * c)
