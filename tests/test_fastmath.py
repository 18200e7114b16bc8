"""The vectorizable sine and cosine: accuracy in ulp against NumPy, derivatives, edge cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hosmjax._fastmath import cos, sin, sincos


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
