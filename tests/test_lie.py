"""Lie derivatives from AD against an independent symbolic derivation (sympy)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from symbolic_quadrotor import symbolic_lie_terms

import hosmjax as hj


@functools.cache
def _symbolic_terms():
    """b(x) and Delta(x) of the quadrotor by symbolic differentiation of `docs/model.md`'s model."""
    fn = symbolic_lie_terms(modules="numpy")
    return lambda x, prm: tuple(np.asarray(a, dtype=np.float64) for a in fn(x, prm))


def _random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, size=(n, 14))
    x[:, 4:6] *= 1.2  # angles up to about 69 degrees
    x[:, 12] = rng.uniform(5.0, 40.0, size=n)
    return x


PARAMS = hj.QuadrotorParams(m=1.7, Ix=0.93, Iy=1.31, Iz=2.05, d=0.13, g=9.81)


def test_relative_degree_is_4_4_4_2():
    r = hj.relative_degree(
        lambda z: hj.drift(z, PARAMS),
        lambda z: hj.input_matrix(z, PARAMS),
        hj.output,
        jnp.asarray(_random_states(16, seed=1)),
        max_order=4,
    )
    assert r == (4, 4, 4, 2)


def test_lie_terms_match_symbolic_derivation():
    sym = _symbolic_terms()
    prm = (1.7, 0.93, 1.31, 2.05, 0.13, 9.81)
    xs = _random_states(20, seed=2)
    b_ad, d_ad = jax.jit(jax.vmap(lambda x: hj.lie_terms(x, PARAMS)))(jnp.asarray(xs))
    for i, x in enumerate(xs):
        b_sym, d_sym = sym(x, prm)
        scale_b = np.max(np.abs(b_sym))
        scale_d = np.max(np.abs(d_sym))
        np.testing.assert_allclose(b_ad[i], b_sym, rtol=0, atol=1e-10 * scale_b)
        np.testing.assert_allclose(d_ad[i], d_sym, rtol=0, atol=1e-10 * scale_d)


def test_decoupling_matrix_singular_at_zero_thrust():
    x = jnp.asarray(_random_states(1, seed=3)[0]).at[12].set(0.0)
    _, delta = hj.lie_terms(x, PARAMS)
    assert abs(float(jnp.linalg.det(delta))) < 1e-12


def test_generic_lie_derivatives_on_a_linear_system():
    """For x' = A x + B u, y = C x: L_f^k h = C A^k x and L_g L_f^k h = C A^k B."""
    rng = np.random.default_rng(4)
    A = jnp.asarray(rng.normal(size=(5, 5)))
    B = jnp.asarray(rng.normal(size=(5, 2)))
    Cm = jnp.asarray(rng.normal(size=(2, 5)))
    x = jnp.asarray(rng.normal(size=5))
    lie = hj.lie_derivatives(lambda z: A @ z, lambda z: B, lambda z: Cm @ z, x, 3)
    for k in range(4):
        np.testing.assert_allclose(
            lie.along_f[k], Cm @ np.linalg.matrix_power(A, k) @ x, rtol=1e-12
        )
    for k in range(3):
        np.testing.assert_allclose(
            lie.along_g[:, k, :].T, Cm @ np.linalg.matrix_power(A, k) @ B, rtol=1e-12
        )


def test_relative_degree_rejects_missing_degree():
    with pytest.raises(ValueError, match="no relative degree"):
        hj.relative_degree(
            lambda z: jnp.zeros(2), lambda z: jnp.zeros((2, 1)), lambda z: z[:1], jnp.ones(2), 3
        )


def test_lie_input_derivative_is_b_plus_delta_u():
    """`lie_input_derivative(x, u)` (one `jvp` along $f + g u$ per block) equals $b + \\Delta u$
    of the symbolic derivation, and its derivative in $x$ (along random directions) equals
    that of $b + \\Delta u$ at fixed $u$ from `lie_terms` (another AD path: five directions)."""
    sym = _symbolic_terms()
    prm = (1.7, 0.93, 1.31, 2.05, 0.13, 9.81)
    xs = _random_states(12, seed=4)
    us = np.random.default_rng(5).normal(size=(12, 4)) * np.array([10.0, 0.5, 0.5, 0.5])
    got = jax.jit(jax.vmap(lambda x, u: hj.lie_input_derivative(x, u, PARAMS)))(
        jnp.asarray(xs), jnp.asarray(us))  # fmt: skip
    for x, u, g in zip(xs, us, got, strict=True):
        b, d = sym(x, prm)
        want = b + d @ u
        np.testing.assert_allclose(g, want, rtol=0, atol=1e-10 * np.max(np.abs(want)))

    def via_terms(x, u):
        b, d = hj.lie_terms(x, PARAMS)
        return b + d @ u

    dxs = jnp.asarray(np.random.default_rng(6).normal(size=(12, 14)))

    @jax.jit
    @jax.vmap
    def tangents(x, u, dx):
        return tuple(jax.jvp(lambda z, fn=fn: fn(z, u), (x,), (dx,))[1]
                     for fn in (lambda z, u: hj.lie_input_derivative(z, u, PARAMS), via_terms))

    a, r = tangents(jnp.asarray(xs), jnp.asarray(us), dxs)
    np.testing.assert_allclose(a, r, rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(r))))
