"""The vectorizable sine, cosine and cube root: accuracy in ulp (against NumPy for the sine
and cosine, a 100-bit reference for the cube root), derivatives, edge cases."""

import jax
import jax.numpy as jnp
import mpmath
import numpy as np
import pytest

from hosmjax._fastmath import cbrt, cos, sin, sincos


def _ulp_error(got, want):
    return np.max(np.abs(np.asarray(got) - want) / np.spacing(np.maximum(np.abs(want), 1e-300)))


@pytest.mark.parametrize("scale", [1.0, 10.0, 1e3, 1e5])
def test_within_two_ulp_of_numpy(scale):
    x = np.random.default_rng(0).uniform(-scale, scale, 100_000)
    s, c = jax.jit(sincos)(jnp.asarray(x))
    # away from the zeros of sin/cos the error is relative; near a zero, absolute in ulp of 1
    assert _ulp_error(s, np.sin(x)) <= 2.0
    assert _ulp_error(c, np.cos(x)) <= 2.0


def test_special_points_and_nonfinite():
    x = jnp.asarray([0.0, -0.0, np.pi / 2, np.pi, 1e-300, np.inf, np.nan])
    s, c = sincos(x)
    np.testing.assert_allclose(np.asarray(s[:5]), np.sin(np.asarray(x[:5])), rtol=0, atol=1e-16)
    np.testing.assert_allclose(np.asarray(c[:5]), np.cos(np.asarray(x[:5])), rtol=0, atol=1e-16)
    assert np.all(np.isnan(np.asarray(s[5:]))) and np.all(np.isnan(np.asarray(c[5:])))


def test_derivatives_are_the_calculus_of_sin_and_cos():
    x = jnp.linspace(-4.0, 4.0, 17)
    np.testing.assert_allclose(
        jax.vmap(jax.grad(sin))(x), np.cos(np.asarray(x)), rtol=0, atol=2e-16
    )
    np.testing.assert_allclose(
        jax.vmap(jax.grad(cos))(x), -np.sin(np.asarray(x)), rtol=0, atol=2e-16
    )
    third = jax.vmap(jax.grad(jax.grad(jax.grad(sin))))(x)  # sin''' = -cos
    np.testing.assert_allclose(third, -np.cos(np.asarray(x)), rtol=0, atol=4e-16)


def test_dtype_preserved():
    assert sincos(jnp.asarray(0.3))[0].dtype == jnp.float64


_TINY = np.finfo(np.float64).tiny  # smallest normal


def _cbrt_power(x, k: int):
    r"""$\operatorname{sign}(x)^k |x|^{k/3}$ in 100-bit arithmetic, rounded once to float64: a
    reference independent of the libm at hand (NumPy's `cbrt` is itself 3 ulp off on some
    CPUs, where it takes a SIMD path)."""
    with mpmath.workprec(100):
        return np.array([float(mpmath.cbrt(mpmath.mpf(v)) ** k) if v >= 0
                         else float((-mpmath.cbrt(mpmath.mpf(-v))) ** k)
                         for v in np.asarray(x)])  # fmt: skip


def test_cbrt_within_one_ulp_over_every_exponent():
    rng = np.random.default_rng(1)
    n = 200_000
    x = rng.uniform(-1.0, 1.0, n) * 2.0 ** rng.integers(-1021, 1024, n)
    x = x[np.abs(x) >= _TINY]  # normal numbers; subnormals are below
    x = np.concatenate([x, rng.uniform(0.0, 10.0, 50_000), [1.0, 8.0, -27.0, 1e300, _TINY]])
    got = np.asarray(jax.jit(cbrt)(jnp.asarray(x)))
    assert _ulp_error(got, _cbrt_power(x, 1)) <= 1.0
    np.testing.assert_array_equal(got[-5:-1], [1.0, 2.0, -3.0, 1e100])


def test_cbrt_special_values_match_xla():
    x = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 5e-324, -1e-310])
    got = np.asarray(cbrt(jnp.asarray(x)))
    want = np.asarray(jax.jit(jnp.cbrt)(jnp.asarray(x)))  # subnormals read as zero on CPU
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.signbit(got), np.signbit(want))


def test_cbrt_derivative_is_one_third_x_to_the_minus_two_thirds():
    x = jnp.asarray([0.001, 0.5, 2.0, 30.0, -8.0])
    d = jax.vmap(jax.grad(cbrt))(x)
    # cbrt to 0.667 ulp, then a square, a quotient and a third: a few ulp (eps = 2.2e-16)
    np.testing.assert_allclose(d, _cbrt_power(x, -2) / 3.0, rtol=5 * 2.2e-16)
    d2 = jax.vmap(jax.grad(jax.grad(cbrt)))(x)  # (x^(1/3))'' = -2/9 x^(-5/3)
    np.testing.assert_allclose(d2, -2.0 / 9.0 * _cbrt_power(x, -5), rtol=10 * 2.2e-16)
    assert cbrt(jnp.asarray(0.3)).dtype == jnp.float64
