"""The disturbance models: values against their closed forms, batched under `vmap`."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hosmjax as hj


@pytest.mark.parametrize("reading", ["literal", "delayed"])
def test_switched_sinusoid_is_the_papers_formula(reading):
    """$A_k = a_k \\sin(\\omega_k (t - s_k t_k) + \\varphi_k)$ for $t \\ge t_k$, else 0, with
    $s_k = 1$ for the delayed reading; batched over cases and times."""
    rng = np.random.default_rng(0)
    n = 5
    amp = rng.uniform(0.0, 2.0, (n, 6))
    w = rng.uniform(0.05, 2.0, (n, 6))
    ph = rng.uniform(0.0, 2 * np.pi, (n, 6))
    ts = rng.uniform(0.0, 50.0, (n, 6))
    dists = jax.vmap(lambda a, b, c, d: hj.SwitchedSinusoid(a, b, c, d, reading=reading))(
        amp, w, ph, ts
    )
    times = np.linspace(0.0, 60.0, 13)
    got = jax.vmap(lambda d: jax.vmap(lambda t: d(t, jnp.zeros(14), jnp.zeros(3)))(times))(dists)
    t = times[None, :, None]
    arg = w[:, None] * (t - (ts[:, None] if reading == "delayed" else 0.0)) + ph[:, None]
    want = np.where(t >= ts[:, None], amp[:, None] * np.sin(arg), 0.0)
    assert got.shape == (n, times.size, 6)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
