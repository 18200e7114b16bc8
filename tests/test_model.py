"""The extended model (1)-(7), its parameters and the rotor-force map."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from beartype import beartype
from jaxtyping import jaxtyped

import hosmjax as hj


def _random_state(key):
    k1, k2 = jax.random.split(key)
    x = jax.random.uniform(k1, (14,), minval=-0.6, maxval=0.6)
    return x.at[12].set(15.0 + 10.0 * jax.random.uniform(k2))


def test_default_parameters_are_the_papers():
    p = hj.QuadrotorParams()
    assert (float(p.m), float(p.Ix), float(p.Iy), float(p.Iz)) == (2.0, 1.2416, 1.2416, 1.2416)
    assert (float(p.d), float(p.g)) == (0.1, 9.81)
    assert p.m.dtype == jnp.float64


@pytest.mark.parametrize("field", ["m", "Ix", "Iy", "Iz", "d", "g", "C"])
def test_bad_parameters_name_the_field(field):
    with pytest.raises(ValueError, match=f"QuadrotorParams.{field} must lie in \\(0"):
        hj.QuadrotorParams(**{field: -1.0})
    with pytest.raises(ValueError, match=field):
        hj.QuadrotorParams(**{field: np.array([1.0, np.nan])})


def test_hover_is_an_equilibrium():
    p = hj.QuadrotorParams(m=1.7, Ix=0.9, Iy=1.1, Iz=1.6)
    x = hj.hover_state(p, position=(1.0, -2.0, -3.0), psi=0.4)
    np.testing.assert_allclose(hj.quadrotor_rhs(x, jnp.zeros(4), jnp.zeros(6), p), 0.0, atol=1e-14)


def test_rhs_matches_equations_term_by_term():
    """Independent NumPy transcription of `docs/model.md`'s equations (1)-(7)."""
    p = hj.QuadrotorParams(m=1.7, Ix=0.9, Iy=1.1, Iz=1.6, d=0.12)
    x = np.asarray(_random_state(jax.random.PRNGKey(3)))
    u = np.array([0.3, -0.2, 0.5, 0.1])
    A = np.array([0.4, -0.3, 0.2, 0.05, -0.02, 0.03])
    psi, th, ph = x[3:6]
    pqr = x[9:12]
    S, C, T = np.sin, np.cos, np.tan
    M = np.array(
        [[0, S(ph) / C(th), C(ph) / C(th)], [0, C(ph), -S(ph)], [1, S(ph) * T(th), C(ph) * T(th)]]
    )
    m, zeta = 1.7, x[12]
    acc = np.array(
        [
            A[0] - (C(ph) * C(psi) * S(th) + S(ph) * S(psi)) * zeta,
            A[1] - (C(ph) * S(th) * S(psi) - C(psi) * S(ph)) * zeta,
            A[2] + m * 9.81 - C(th) * C(ph) * zeta,
        ]
    ) / m
    J = np.array([0.9, 1.1, 1.6])
    tau = np.array([A[3] + 0.12 * u[1], A[4] + 0.12 * u[2], A[5] + u[3]])
    wdot = (-np.cross(pqr, J * pqr) + tau) / J
    expected = np.concatenate([x[6:9], M @ pqr, acc, wdot, [x[13], u[0]]])
    got = hj.quadrotor_rhs(jnp.asarray(x), jnp.asarray(u), jnp.asarray(A), p)
    np.testing.assert_allclose(got, expected, rtol=1e-13, atol=1e-13)


def test_gyroscopic_term_vanishes_only_for_equal_inertias():
    x = _random_state(jax.random.PRNGKey(1))
    eq = hj.drift(x, hj.QuadrotorParams())
    uneq = hj.drift(x, hj.QuadrotorParams(Ix=1.0, Iy=1.5, Iz=2.0))
    np.testing.assert_allclose(eq[9:12], 0.0, atol=1e-15)
    assert np.max(np.abs(uneq[9:12])) > 1e-3


def test_rotor_map_roundtrip_and_against_solve():
    p = hj.QuadrotorParams(C=0.03)
    F = jnp.array([4.0, 5.5, 6.0, 3.2])
    u = hj.controls_from_rotor_forces(F, p)
    np.testing.assert_allclose(u, [18.7, 3.2 - 5.5, 6.0 - 4.0, 0.03 * (4 - 5.5 + 6 - 3.2)])
    np.testing.assert_allclose(hj.rotor_forces(u, p), F, rtol=1e-14)
    np.testing.assert_allclose(
        hj.rotor_forces(u, p), np.linalg.solve(np.asarray(hj.rotor_matrix(p)), u), rtol=1e-13
    )


def test_euler_rate_matrix_inverse():
    M = hj.euler_rate_matrix(0.3, -0.7)
    Minv = hj.euler_rate_matrix_inverse(0.3, -0.7)
    np.testing.assert_allclose(M @ Minv, np.eye(3), atol=1e-14)


def test_shapes_are_checked_by_jaxtyping():
    checked = jaxtyped(typechecker=beartype)(hj.quadrotor_rhs)
    p = hj.QuadrotorParams()
    x = hj.hover_state(p)
    assert checked(x, jnp.zeros(4), jnp.zeros(6), p).shape == (14,)
    with pytest.raises(Exception):  # noqa: B017 (jaxtyping's error type varies by version)
        checked(x[:13], jnp.zeros(4), jnp.zeros(6), p)


def test_params_batch_under_vmap():
    ms = jnp.linspace(1.5, 2.5, 5)
    x = hj.hover_state(hj.QuadrotorParams())
    out = jax.vmap(lambda m: hj.drift(x, hj.QuadrotorParams(m=m)))(ms)
    assert out.shape == (5, 14) and out.dtype == jnp.float64
    np.testing.assert_allclose(out[:, 8], 9.81 - 2.0 * 9.81 / ms, rtol=1e-14)
