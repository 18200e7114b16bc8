"""Output-state reconstruction (24)-(27) is the exact inverse of the undisturbed model."""

import jax
import jax.numpy as jnp
import numpy as np

import hosmjax as hj

PARAMS = hj.QuadrotorParams(m=1.8, Ix=0.9, Iy=1.4, Iz=2.1)


def _random_states(n, seed):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, size=(n, 14))
    x[:, 3] = rng.uniform(-np.pi, np.pi, size=n)
    x[:, 4:6] = rng.uniform(-1.3, 1.3, size=(n, 2))
    x[:, 9:12] *= 2.0
    x[:, 12] = rng.uniform(5.0, 40.0, size=n)
    x[:, 13] = rng.uniform(-5.0, 5.0, size=n)
    return jnp.asarray(x)


@jax.jit
@jax.vmap
def _roundtrip(x):
    lie = hj.quadrotor_lie_derivatives(x, PARAMS, order=4)
    pos = lie.along_f[:4, :3].T  # (3 axes, position..jerk)
    yaw = lie.along_f[:2, 3]
    return hj.reconstruct_state(pos, yaw, x[12], x[13], PARAMS)


def test_reconstruction_roundtrip_on_random_states():
    xs = _random_states(200, seed=0)
    x_hat, ok = _roundtrip(xs)
    assert bool(jnp.all(ok))
    np.testing.assert_allclose(x_hat, xs, rtol=1e-12, atol=1e-12)


def test_out_of_domain_is_flagged_not_nan():
    pos = jnp.zeros((3, 4)).at[0, 2].set(-50.0)  # acceleration no thrust direction can give
    x_hat, ok = hj.reconstruct_state(
        pos, jnp.zeros(2), jnp.asarray(19.62), jnp.asarray(0.0), PARAMS
    )
    assert not bool(ok)
    assert bool(jnp.all(jnp.isfinite(x_hat)))
