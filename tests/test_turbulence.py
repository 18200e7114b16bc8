"""Tests for the MIL-F-8785C Dryden turbulence process (hosmjax._turbulence).

Statistical tolerances are derived, not tuned: for a zero-mean stationary Gaussian
sequence with autocovariance $R_k$, the sample mean of $y_t y_{t+m}$ over $n$ samples has
variance $\\frac{1}{n}\\sum_{|j|<n}(1 - |j|/n)(R_j^2 + R_{j+m} R_{j-m})$ (Isserlis); with
$N$ independent cases it is divided by $N$. Assertions use 4 such standard errors.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from hosmjax import DiscreteDryden, DrydenTurbulence, dryden_sample

FT = 0.3048
KNOT = 1852.0 / 3600.0

# A short-correlation model for the statistical tests: T = L / V = (0.1, 0.2, 1/15) s.
SIGMA = (1.0, 2.0, 0.5)
LENGTH = (3.0, 6.0, 2.0)
SPEED = 30.0
N_SHORT = 300  # one sequence length for the small tests, so they share one compilation


def _model():
    return DrydenTurbulence(SPEED, 10.0, jnp.array(SIGMA), jnp.array(LENGTH))


def _rho(component, tau, length, speed):
    """Analytic Dryden autocorrelation coefficient (independent of the implementation)."""
    r = speed * np.abs(tau) / length
    if component == 0:
        return np.exp(-r)
    return (1.0 - 0.5 * r) * np.exp(-r)


def _se_lag_product(rho, lag, n):
    """Std. error (in units of sigma^2) of the mean of y_t y_{t+lag}, t < n - lag, one case."""
    m = n - lag
    j = np.arange(-(m - 1), m)
    w = 1.0 - np.abs(j) / m
    var = np.sum(w * (rho(j) ** 2 + rho(j + lag) * rho(j - lag))) / m
    return math.sqrt(var)


@pytest.fixture(scope="module")
def sampler():
    return jax.jit(jax.vmap(dryden_sample, in_axes=(None, 0, None, None)), static_argnums=(2,))


# ----------------------------------------------------------------------------------------
# 1. Variance equals sigma^2 whatever dt
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("dt", [1e-3, 1e-2, 0.25])
def test_rms_equals_sigma_for_any_dt(sampler, dt):
    n_cases, n_steps = 128, 20_000
    keys = jax.random.split(jax.random.key(1234), n_cases)
    y = np.asarray(sampler(_model(), keys, n_steps, dt))  # (cases, steps, 3)
    for i in range(3):
        sigma = SIGMA[i]
        ms = np.mean(y[:, :, i] ** 2)  # unbiased for sigma^2 (known zero mean)

        def rho(k, i=i):
            return _rho(i, k * dt, LENGTH[i], SPEED)

        se_ms = sigma**2 * _se_lag_product(rho, 0, n_steps) / math.sqrt(n_cases)
        rms, se_rms = math.sqrt(ms), se_ms / (2.0 * sigma)  # delta method
        print(f"dt={dt:g} comp={'uvw'[i]} rms={rms:.5f} sigma={sigma} se={se_rms:.2e}")
        assert se_rms < 0.01 * sigma  # the test is sharp
        assert abs(rms - sigma) < 4.0 * se_rms


def test_discrete_covariance_is_stationary_and_exact():
    turb = DrydenTurbulence.from_intensity("severe", 12.0, 25.0)
    a, b, c = (np.asarray(m) for m in turb.state_space())
    p = np.asarray(turb.stationary_covariance())
    # Continuous Lyapunov equation and output variance.
    np.testing.assert_allclose(a @ p + p @ a.T + b @ b.T, 0.0, atol=1e-13)
    np.testing.assert_allclose(np.diag(c @ p @ c.T), np.asarray(turb.sigma) ** 2, rtol=1e-13)
    np.testing.assert_allclose(c @ p @ c.T, np.diag(np.diag(c @ p @ c.T)), atol=1e-13)
    for dt in [1e-4, 1e-3, 1e-2, 0.1, 3.0]:
        d = turb.discretize(dt)
        ad, lq = np.asarray(d.transition_matrix), np.asarray(d.noise_cholesky)
        np.testing.assert_allclose(ad, scipy.linalg.expm(a * dt), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(ad @ p @ ad.T + lq @ lq.T, p, rtol=1e-12, atol=1e-13)
        assert np.allclose(lq, np.tril(lq))
        np.testing.assert_allclose(np.asarray(d.stationary_covariance), p, rtol=1e-14)
        np.testing.assert_allclose(np.asarray(d.output_matrix), c)


def _lateral_qd_unit(eps):
    """Exact Q_d of the unit-sigma lateral filter in time units of T (independent formula).

    Q_d = 2 int_0^eps e^{-2s} [[1, s], [s, s^2]] ds.
    """
    if eps < 0.05:  # power series, no cancellation

        def mom(p):
            return sum(
                (-2.0) ** k / math.factorial(k) * eps ** (k + p + 1) / (k + p + 1)
                for k in range(30)
            )

        i0, i1, i2 = mom(0), mom(1), mom(2)
    else:
        e = math.exp(-2.0 * eps)
        i0 = (1.0 - e) / 2.0
        i1 = (1.0 - e * (1.0 + 2.0 * eps)) / 4.0
        i2 = (1.0 - e * (1.0 + 2.0 * eps + 2.0 * eps**2)) / 4.0
    return 2.0 * np.array([[i0, i1], [i1, i2]])


@pytest.mark.parametrize("eps", [1e-7, 1e-4, 1e-2, 0.3, 1.0, 1.0 + 1e-9, 4.0, 1e3, 1e6])
def test_noise_cholesky_against_closed_form(eps):
    """Well conditioned even for dt << T (det Q_d ~ eps^4)."""
    speed, length, sigma = 1.0, 300.0, 1.7
    turb = DrydenTurbulence(speed, 100.0, jnp.full(3, sigma), jnp.full(3, length))
    d = turb.discretize(eps * length / speed)
    lq_ref = sigma * np.linalg.cholesky(_lateral_qd_unit(eps))
    for blk in (0, 1):
        np.testing.assert_allclose(np.asarray(d.noise_lat[blk]), lq_ref, rtol=1e-8)
    np.testing.assert_allclose(
        float(d.noise_u), sigma * math.sqrt(-math.expm1(-2 * eps)), rtol=1e-10
    )
    np.testing.assert_allclose(float(d.transition_u), math.exp(-eps), rtol=1e-12)


# ----------------------------------------------------------------------------------------
# 2. Spectral shape and autocorrelation
# ----------------------------------------------------------------------------------------
def test_transfer_function_matches_mil_spectra():
    """|C (jw - A)^{-1} B|^2 = pi * Phi(w/V)/V: two-sided density of the realised filter."""
    turb = DrydenTurbulence.from_intensity("moderate", 15.0, 40.0)
    a, b, c = (np.asarray(m) for m in turb.state_space())
    v = float(turb.airspeed)
    (su, sv, sw), (lu, lv, lw) = np.asarray(turb.sigma), np.asarray(turb.scale_length)

    def phi_u(om):
        return su**2 * 2 * lu / math.pi / (1 + (lu * om) ** 2)

    def phi_vw(om, s, length):
        x = (length * om) ** 2
        return s**2 * length / math.pi * (1 + 3 * x) / (1 + x) ** 2

    for w in [0.0, 0.03, 0.4, 2.0, 17.0, 300.0]:
        g = c @ np.linalg.solve(1j * w * np.eye(5) - a, b)
        np.testing.assert_allclose(
            np.abs(g) ** 2 - np.diag(np.abs(np.diag(g)) ** 2), 0.0, atol=1e-14
        )
        psd = np.abs(np.diag(g)) ** 2
        ref = np.pi / v * np.array([phi_u(w / v), phi_vw(w / v, sv, lv), phi_vw(w / v, sw, lw)])
        np.testing.assert_allclose(psd, ref, rtol=1e-12)
        # Equivalently pi |H(jw)|^2 with the MIL-F-8785C forming filters.
        s = 1j * w
        hu = su * math.sqrt(2 * lu / (math.pi * v)) / (1 + lu / v * s)
        hv = (
            sv
            * math.sqrt(lv / (math.pi * v))
            * (1 + math.sqrt(3) * lv / v * s)
            / (1 + lv / v * s) ** 2
        )
        np.testing.assert_allclose(psd[:2], np.pi * np.abs([hu, hv]) ** 2, rtol=1e-12)


def test_discrete_autocovariance_is_exact():
    turb = _model()
    dt = 7e-3
    d = turb.discretize(dt)
    ad, c, p = (
        np.asarray(m) for m in (d.transition_matrix, d.output_matrix, d.stationary_covariance)
    )
    for k in [0, 1, 5, 20, 60]:
        r = c @ np.linalg.matrix_power(ad, k) @ p @ c.T
        ref = [SIGMA[i] ** 2 * _rho(i, k * dt, LENGTH[i], SPEED) for i in range(3)]
        np.testing.assert_allclose(np.diag(r), ref, rtol=1e-11, atol=1e-15)


def test_empirical_autocorrelation(sampler):
    dt, n_cases, n_steps = 1e-3, 128, 20_000
    keys = jax.random.split(jax.random.key(99), n_cases)
    y = np.asarray(sampler(_model(), keys, n_steps, dt))
    for i in range(3):
        t_corr = LENGTH[i] / SPEED
        for frac in (0.5, 1.0, 2.0):
            lag = int(round(frac * t_corr / dt))
            est = np.mean(y[:, : n_steps - lag, i] * y[:, lag:, i]) / SIGMA[i] ** 2

            def rho(k, i=i):
                return _rho(i, k * dt, LENGTH[i], SPEED)

            ref = rho(lag)
            se = _se_lag_product(rho, lag, n_steps) / math.sqrt(n_cases)
            print(f"comp={'uvw'[i]} tau/T={frac} est={est:.4f} ref={ref:.4f} se={se:.1e}")
            assert abs(est - ref) < 4.0 * se


# ----------------------------------------------------------------------------------------
# 3. Specification numbers
# ----------------------------------------------------------------------------------------
def test_low_altitude_parameters_hand_computed():
    # h = 100 ft, moderate (W20 = 30 kn): d = 0.177 + 0.0823 = 0.2593.
    turb = DrydenTurbulence.from_intensity("moderate", 10.0, 100 * FT)
    d = 0.2593
    sigma_w = 0.1 * 30 * KNOT
    sigma_u = sigma_w / d**0.4
    l_u = 100 / d**1.2 * FT
    np.testing.assert_allclose(np.asarray(turb.sigma), [sigma_u, sigma_u, sigma_w], rtol=1e-13)
    np.testing.assert_allclose(np.asarray(turb.scale_length), [l_u, l_u, 30.48], rtol=1e-13)
    # Rounded hand values: sigma_w = 1.5433 m/s, sigma_u = 2.6481 m/s, L_u = 153.98 m.
    np.testing.assert_allclose(float(turb.sigma[2]), 1.5433, rtol=1e-4)
    np.testing.assert_allclose(float(turb.sigma[0]), 2.6481, rtol=1e-4)
    np.testing.assert_allclose(float(turb.scale_length[0]), 153.98, rtol=1e-4)
    assert float(turb.airspeed) == 10.0 and float(turb.altitude) == pytest.approx(30.48)


@pytest.mark.parametrize("h_m", [3.048, 50.0, 300.0])
@pytest.mark.parametrize("name,knots", [("light", 15), ("moderate", 30), ("severe", 45)])
def test_low_altitude_formulas(h_m, name, knots):
    h = h_m / FT
    d = 0.177 + 0.000823 * h
    sw = 0.1 * knots * KNOT
    ref_sigma = [sw / d**0.4, sw / d**0.4, sw]
    ref_l = [h / d**1.2 * FT, h / d**1.2 * FT, h * FT]
    for intensity in (name, name.upper(), knots * KNOT):
        turb = DrydenTurbulence.from_intensity(intensity, 5.0, h_m)
        np.testing.assert_allclose(np.asarray(turb.sigma), ref_sigma, rtol=1e-13)
        np.testing.assert_allclose(np.asarray(turb.scale_length), ref_l, rtol=1e-13)


def test_altitude_clamped_at_10_ft():
    low = DrydenTurbulence.from_intensity("light", 5.0, 0.5)
    at10 = DrydenTurbulence.from_intensity("light", 5.0, 10 * FT)
    np.testing.assert_allclose(np.asarray(low.sigma), np.asarray(at10.sigma), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(low.scale_length), np.asarray(at10.scale_length))
    assert float(low.altitude) == 0.5


# ----------------------------------------------------------------------------------------
# 4. Reproducibility and batching
# ----------------------------------------------------------------------------------------
def test_keys_reproducible_and_distinct():
    turb = DrydenTurbulence.from_intensity("moderate", 8.0, 20.0)
    y1 = dryden_sample(turb, jax.random.key(3), N_SHORT, 1e-3)
    y2 = dryden_sample(turb, jax.random.key(3), N_SHORT, 1e-3)
    y3 = dryden_sample(turb, jax.random.key(4), N_SHORT, 1e-3)
    assert y1.shape == (N_SHORT, 3) and y1.dtype == jnp.float64
    np.testing.assert_array_equal(np.asarray(y1), np.asarray(y2))
    assert np.all(np.asarray(y1) != np.asarray(y3))


def test_manual_scan_matches_dryden_sample():
    turb = DrydenTurbulence.from_intensity("light", 8.0, 20.0)
    d = turb.discretize(1e-3)
    assert isinstance(d, DiscreteDryden)
    key = jax.random.key(11)
    k_init, k_steps = jax.random.split(key)
    x = d.init(k_init)
    assert x.shape == (5,)
    step, output = eqx.filter_jit(DiscreteDryden.step), eqx.filter_jit(DiscreteDryden.output)
    ys = []
    step_keys = jax.random.split(k_steps, N_SHORT)
    for i in range(N_SHORT):
        ys.append(output(d, x))
        x = step(d, x, step_keys[i])
    np.testing.assert_allclose(
        np.stack(ys), np.asarray(dryden_sample(turb, key, N_SHORT, 1e-3)), rtol=1e-12, atol=1e-13
    )
    # Block step equals the dense recursion x+ = Ad x + chol(Qd) n.
    x0 = d.init(k_init)
    n = jax.random.normal(k_init, (5,), dtype=jnp.float64)
    dense = d.transition_matrix @ x0 + d.noise_cholesky @ n
    np.testing.assert_allclose(np.asarray(step(d, x0, k_init)), np.asarray(dense), rtol=1e-13)
    # Legacy uint32 keys work too.
    x_legacy = step(d, x0, jax.random.PRNGKey(3))
    assert x_legacy.shape == (5,) and np.all(np.isfinite(np.asarray(x_legacy)))


def test_vmap_over_intensities_matches_single_calls():
    w20 = jnp.array([15.0, 30.0, 45.0, 7.3]) * KNOT
    altitude = jnp.array([5.0, 30.0, 120.0, 2.0])
    airspeed = jnp.array([3.0, 10.0, 25.0, 1.5])
    keys = jax.random.split(jax.random.key(5), 4)
    dt, n = 1e-3, N_SHORT

    def run(w, v, h, k):
        return dryden_sample(DrydenTurbulence.from_intensity(w, v, h), k, n, dt)

    batched = jax.jit(jax.vmap(run))(w20, airspeed, altitude, keys)
    # A batched (stacked) model discretizes in one call, too.
    stacked = DrydenTurbulence.from_intensity(w20, airspeed, altitude).discretize(dt)
    for i in range(4):
        single = run(float(w20[i]), float(airspeed[i]), float(altitude[i]), keys[i])
        np.testing.assert_allclose(
            np.asarray(batched[i]), np.asarray(single), rtol=1e-12, atol=1e-13
        )
        one = DrydenTurbulence.from_intensity(
            float(w20[i]), float(airspeed[i]), float(altitude[i])
        ).discretize(dt)
        for a, b in zip(jax.tree.leaves(stacked), jax.tree.leaves(one), strict=True):
            np.testing.assert_allclose(np.asarray(a[i]), np.asarray(b), rtol=1e-13)
    # Scalar airspeed / altitude broadcast against a batch of intensities.
    mixed = DrydenTurbulence.from_intensity(w20, 10.0, 30.0)
    assert mixed.airspeed.shape == (4,) and mixed.scale_length.shape == (4, 3)
    named = [
        DrydenTurbulence.from_intensity(s, 10.0, 30.0) for s in ("light", "moderate", "severe")
    ]
    np.testing.assert_allclose(
        np.asarray(batched[1]), np.asarray(run(30 * KNOT, 10.0, 30.0, keys[1])), rtol=1e-12
    )
    np.testing.assert_allclose(np.asarray(named[2].sigma), 3 * np.asarray(named[0].sigma))


def test_differentiable_in_parameters():
    def f(v, dt):
        d = DrydenTurbulence.from_intensity("moderate", v, 20.0).discretize(dt)
        return jnp.sum(d.noise_lat) + jnp.sum(d.transition_lat) + d.noise_u

    # dt = 5 s gives dt/T = (0.3, 1.75) for (v, w): both Q_d branches, in one compilation.
    dts = jnp.array([1e-2, 5.0])
    g = jax.jit(jax.vmap(jax.grad(f), in_axes=(None, 0)))(7.0, dts)
    for i in range(2):
        dt = float(dts[i])
        fd = (f(7.0 + 1e-5, dt) - f(7.0 - 1e-5, dt)) / 2e-5  # eager; reuses cached kernels
        np.testing.assert_allclose(float(g[i]), float(fd), rtol=1e-6)


# ----------------------------------------------------------------------------------------
# 5. Validation
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs,field",
    [
        (dict(intensity="moderate", airspeed=0.0, altitude=10.0), "airspeed"),
        (dict(intensity="moderate", airspeed=-3.0, altitude=10.0), "airspeed"),
        (dict(intensity="moderate", airspeed=5.0, altitude=0.0), "altitude"),
        (dict(intensity="moderate", airspeed=5.0, altitude=304.8), "altitude"),
        (dict(intensity="moderate", airspeed=5.0, altitude=1000.0), "altitude"),
        (dict(intensity="extreme", airspeed=5.0, altitude=10.0), "intensity"),
        (dict(intensity=-1.0, airspeed=5.0, altitude=10.0), "intensity"),
    ],
)
def test_from_intensity_rejects_bad_input(kwargs, field):
    with pytest.raises(ValueError, match=field):
        DrydenTurbulence.from_intensity(**kwargs)


def test_constructor_and_dt_validation():
    ok = _model()
    with pytest.raises(ValueError, match="dt"):
        ok.discretize(0.0)
    with pytest.raises(ValueError, match="dt"):
        dryden_sample(ok, jax.random.key(0), 10, -1e-3)
    with pytest.raises(ValueError, match="sigma"):
        DrydenTurbulence(5.0, 10.0, jnp.array([1.0, -1.0, 1.0]), jnp.ones(3))
    with pytest.raises(ValueError, match="scale_length"):
        DrydenTurbulence(5.0, 10.0, jnp.ones(3), jnp.array([1.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="sigma"):
        DrydenTurbulence(5.0, 10.0, jnp.ones(2), jnp.ones(3))
    with pytest.raises(ValueError, match="airspeed"):
        DrydenTurbulence(0.0, 10.0, jnp.ones(3), jnp.ones(3))
    with pytest.raises(ValueError, match="n_steps"):
        dryden_sample(ok, jax.random.key(0), -1, 1e-3)
    # Zero intensity is allowed (calm air) and gives exactly zero gusts.
    calm = DrydenTurbulence.from_intensity(0.0, 5.0, 10.0)
    assert np.all(np.asarray(dryden_sample(calm, jax.random.key(0), N_SHORT, 1e-3)) == 0.0)


def test_validation_skipped_under_tracing():
    """Traced values are not checked, so jit/vmap work (bad values are the caller's job)."""

    def f(v, h, dt):
        return DrydenTurbulence.from_intensity("light", v, h).discretize(dt)

    # Tracing alone is the point (numerical agreement under jit+vmap is tested above).
    d = jax.eval_shape(f, jnp.asarray(4.0), jnp.asarray(12.0), jnp.asarray(1e-3))
    assert d.noise_lat.shape == (2, 2, 2)
