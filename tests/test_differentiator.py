"""Tests of Levant's arbitrary-order robust exact differentiator (`hosmjax._differentiator`).

Time convention used throughout: row ``k`` of `differentiate` is the state after the update
that consumed ``samples[0..k]``, an estimate of the derivatives at ``t_{k+1} = (k + 1) dt``.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import jaxtyping
import numpy as np
import pytest
import typeguard
from jaxtyping import Array, Float

from hosmjax import LevantDifferentiator, differentiate, standard_gains

# Test signal f(t) = sin(t) + 0.5 cos(0.7 t); |f^(k)| <= 1 + 0.5 * 0.7^k <= 1.5, so L = 2 is a
# safe Lipschitz constant for every order used here.
L_SAFE = 2.0


def fder(t, k: int):
    """k-th derivative of the test signal."""
    return np.sin(t + k * np.pi / 2) + 0.5 * 0.7**k * np.cos(0.7 * t + k * np.pi / 2)


@functools.cache
def _jitted():
    return jax.jit(differentiate, static_argnames=("order", "discretization"))


def _steady_errors(n, tau, discretization, t_end=20.0, t_start=10.0, lipschitz=L_SAFE):
    """Max |z_i - f^(i)| over [t_start, t_end] (after the transient), i = 0..n."""
    num = int(round(t_end / tau))
    t = tau * np.arange(num)
    zs = np.asarray(
        _jitted()(
            jnp.asarray(fder(t, 0)),
            tau,
            order=n,
            lipschitz=lipschitz,
            discretization=discretization,
        )
    )
    tt = t + tau  # row k estimates time t_{k+1}
    m = tt >= t_start
    return np.array([np.max(np.abs(zs[m, i] - fder(tt[m], i))) for i in range(n + 1)]), zs, tt


def _slopes(x, errs):
    return np.array([np.polyfit(np.log(x), np.log(errs[:, i]), 1)[0] for i in range(errs.shape[1])])


TAUS = np.array([4e-3, 2e-3, 1e-3, 5e-4])


# ----------------------------------------------------------------------------- 1. accuracy order
@pytest.mark.parametrize("n", [2, 3])
def test_taylor_accuracy_order(n):
    # Livne & Levant (2014): |z_i - f^(i)| = O(tau^(n-i+1)).
    # Measured log-log slopes over tau in 4e-3..5e-4 (L = 2, window t in [10, 20]):
    #   n = 2: [2.93, 1.91, 0.94]          (expected 3, 2, 1)
    #   n = 3: [4.00, 3.00, 2.00, 0.99]    (expected 4, 3, 2, 1)
    errs = np.array([_steady_errors(n, tau, "taylor")[0] for tau in TAUS])
    slopes = _slopes(TAUS, errs)
    expected = np.array([n - i + 1 for i in range(n + 1)], dtype=float)
    # Euler would give slope ~1 for every i >= 1, so this tolerance separates the two schemes.
    assert np.all(slopes >= expected - 0.25), (slopes, expected)
    assert np.all(slopes <= expected + 0.5), (slopes, expected)
    # And the errors are small in absolute terms, |z_i - f^(i)| <= mu_i L tau^(n-i+1) with
    # moderate mu_i (measured mu_i <= 27 at tau = 5e-4).
    assert np.all(errs[-1] <= 100.0 * L_SAFE * 5e-4**expected), errs[-1]


@pytest.mark.parametrize("n", [2, 3])
def test_euler_accuracy_order(n):
    # Euler keeps O(tau^(n+1)) for z_0 but only O(tau) for the derivatives. Measured slopes:
    #   n = 2: [2.85, 1.03, 0.91]
    #   n = 3: [3.94, 1.00, 1.02, 0.99]
    errs = np.array([_steady_errors(n, tau, "euler")[0] for tau in TAUS])
    slopes = _slopes(TAUS, errs)
    assert slopes[0] >= n + 1 - 0.35, slopes
    assert np.all((slopes[1:] >= 0.75) & (slopes[1:] <= 1.3)), slopes
    # The O(tau) error of z_i (1 <= i < n) is a time shift: z_i(t) ~ f^(i)(t) + i tau/2 f^(i+1)(t).
    # Measured residual after removing it: <= 0.025 tau (n = 2), <= 0.015 tau (n = 3).
    tau = 1e-3
    _, zs, tt = _steady_errors(n, tau, "euler")
    m = tt >= 10.0
    for i in range(1, n):
        err = zs[m, i] - fder(tt[m], i)
        shift = i * tau / 2 * fder(tt[m], i + 1)
        assert np.max(np.abs(err)) > 0.4 * tau
        assert np.max(np.abs(err - shift)) < 0.05 * tau


# ----------------------------------------------------------------------------- 2. noise law
def test_noise_scaling_law():
    # |z_i - f^(i)| ~ L^(i/(n+1)) eps^((n-i+1)/(n+1)) (Levant 2003). n = 3, taylor, tau = 2e-4,
    # uniform noise in [-eps, eps]. Measured slopes over eps in 1e-6..1e-3:
    #   [0.963, 0.727, 0.486, 0.241]   (theory 1, 0.75, 0.5, 0.25)
    n, tau = 3, 2e-4
    epss = np.array([1e-6, 1e-5, 1e-4, 1e-3])
    num = int(round(20.0 / tau))
    t = tau * np.arange(num)
    eta = np.random.default_rng(1234).uniform(-1.0, 1.0, size=num)
    batch = jnp.asarray(fder(t, 0)[None, :] + epss[:, None] * eta[None, :])
    run = jax.jit(jax.vmap(lambda s: differentiate(s, tau, n, L_SAFE, discretization="taylor")))
    zs = np.asarray(run(batch))
    tt = t + tau
    m = tt >= 10.0
    errs = np.array(
        [
            [np.max(np.abs(zs[j, m, i] - fder(tt[m], i))) for i in range(n + 1)]
            for j in range(epss.size)
        ]
    )
    slopes = _slopes(epss, errs)
    theory = np.array([(n - i + 1) / (n + 1) for i in range(n + 1)])
    assert np.all(np.abs(slopes - theory) <= 0.08), (slopes, theory)
    # The constants mu_i in |z_i - f^(i)| <= mu_i L^(i/(n+1)) eps^((n-i+1)/(n+1)) are moderate.
    scale = L_SAFE ** (np.arange(n + 1) / (n + 1))[None, :] * epss[:, None] ** theory[None, :]
    mu = errs / scale
    assert np.all((mu > 0.05) & (mu < 20.0)), mu


# ----------------------------------------------------------------------------- 3. known input
@pytest.mark.parametrize("discretization", ["euler", "taylor"])
def test_known_input_recovers_unknown_part(discretization):
    # f''' = -cos t + 0.1715 sin(0.7 t); the first term is given as known input u, the second
    # (|d| <= 0.1715) is unknown and bounded by L = 0.3 < max |f'''| ~ 1.17.
    n, tau, lip = 2, 1e-3, 0.3
    num = 20000
    t = tau * np.arange(num)
    u = -np.cos(t)
    d = 0.5 * 0.7**3 * np.sin(0.7 * t)
    np.testing.assert_allclose(u + d, fder(t, 3), atol=1e-12)
    diff = LevantDifferentiator(n, lip, discretization=discretization)

    def body(z, su):
        z_next, w = diff.step(z, su[0], tau, su[1])
        return z_next, (z_next, w)

    z0 = jnp.asarray([fder(0.0, 0), 0.0, 0.0])
    _, (zs, ws) = jax.lax.scan(body, z0, (jnp.asarray(fder(t, 0)), jnp.asarray(u)))
    zs, ws = np.asarray(zs), np.asarray(ws)
    # differentiate(..., known_input=u) is the same scan.
    zs_api = np.asarray(
        differentiate(
            jnp.asarray(fder(t, 0)),
            tau,
            n,
            lip,
            discretization=discretization,
            initial=z0,
            known_input=jnp.asarray(u),
        )
    )
    np.testing.assert_allclose(zs_api, zs, rtol=0, atol=1e-12)
    tt = t + tau
    m = tt >= 10.0
    # Derivatives are exact up to discretization (measured: <= 1.5e-9, 5e-4, 2e-3).
    errs = [np.max(np.abs(zs[m, i] - fder(tt[m], i))) for i in range(n + 1)]
    assert errs[0] < 1e-7 and errs[1] < 5e-3 and errs[2] < 1e-2, errs
    # The averaged last injection w_n (centred moving average over 0.5 s) estimates
    # f''' - u = d (measured max error 3.6e-3 taylor, 4.6e-3 euler, vs max |d| = 0.17).
    k = 501
    avg = np.convolve(ws[:, n], np.ones(k) / k, mode="valid")
    tc = t[(k - 1) // 2 : (k - 1) // 2 + avg.size]  # w(k) is the injection at time t_k
    mc = tc >= 10.0
    d_c = 0.5 * 0.7**3 * np.sin(0.7 * tc[mc])
    assert np.max(np.abs(avg[mc] - d_c)) < 0.01
    # Without the known input the same L is far too small: the estimates are useless.
    zs_blind = np.asarray(
        differentiate(jnp.asarray(fder(t, 0)), tau, n, lip, discretization=discretization)
    )
    assert np.max(np.abs(zs_blind[m, 1] - fder(tt[m], 1))) > 0.5


def test_taylor_known_input_term_is_exact_flow():
    # f a cubic with f''' = c known exactly: the Taylor scheme with the u-term reproduces f from
    # the exact initial state (only roundoff-triggered chattering of size O(L tau) remains).
    n, tau, c, lip = 2, 1e-2, 0.8, 1e-6
    num = 500
    t = tau * np.arange(num)
    f = [
        lambda s: 1 + 0.5 * s + 0.15 * s**2 + c * s**3 / 6,
        lambda s: 0.5 + 0.3 * s + c * s**2 / 2,
        lambda s: 0.3 + c * s,
    ]
    z0 = jnp.asarray([fi(0.0) for fi in f])
    kw = dict(initial=z0, known_input=jnp.full((num,), c))
    err = {}
    for disc in ("taylor", "euler"):
        zs = np.asarray(differentiate(jnp.asarray(f[0](t)), tau, n, lip, discretization=disc, **kw))
        err[disc] = max(np.max(np.abs(zs[:, i] - f[i](t + tau))) for i in range(n + 1))
    # Measured: taylor 2.2e-8, euler 9.7e-2.
    assert err["taylor"] < 1e-6
    assert err["euler"] > 1e-3


# ----------------------------------------------------------------------------- 4. convergence
def test_finite_time_convergence():
    # Wrong initial state; taylor, n = 2. Measured: all errors below (1e-4, 1e-3, 1e-2) from
    # t ~ 5.98 s on, for every tau (continuous limit); e_0 needs 0.65 s for its first decade
    # (1e-1 -> 1e-2) but only 0.12-0.14 s for the three decades 1e-4 -> 1e-7 (finite-time,
    # not exponential, convergence: an exponential rate would need ~2 s for those).
    n = 2
    tol = np.array([1e-4, 1e-3, 1e-2])
    settle = []
    for tau in (1e-3, 5e-4):
        num = int(round(20.0 / tau))
        t = tau * np.arange(num)
        tt = t + tau
        init = jnp.asarray([fder(0.0, 0) + 1.0, -2.0, 3.0])
        zs = np.asarray(
            differentiate(
                jnp.asarray(fder(t, 0)), tau, n, L_SAFE, discretization="taylor", initial=init
            )
        )
        err = np.stack([np.abs(zs[:, i] - fder(tt, i)) for i in range(n + 1)], axis=1)
        assert np.all(err[0] > tol)  # starts far off
        bad = np.nonzero(np.any(err > tol, axis=1))[0]
        assert bad.max() + 1 < num  # converged ...
        t_settle = tt[bad.max() + 1]  # ... and stays below tol for every later sample
        assert 1.0 < t_settle < 8.0
        settle.append(t_settle)

        def last_above(thr, e=err[:, 0], tt=tt):
            return tt[np.nonzero(e > thr)[0].max() + 1]

        first_decade = last_above(1e-2) - last_above(1e-1)
        three_decades = last_above(1e-7) - last_above(1e-4)
        assert three_decades < 0.5 * first_decade, (first_decade, three_decades)
    # Convergence time is a property of the continuous-time system: independent of tau.
    assert abs(settle[0] - settle[1]) < 0.1, settle


# ----------------------------------------------------------------------------- 5. transformations
def _signals(batch=3, num=2000, tau=1e-3):
    t = tau * np.arange(num)
    amps = np.linspace(0.5, 1.5, batch)
    return jnp.asarray(amps[:, None] * np.sin(t)[None, :] + np.cos(0.3 * t)[None, :]), tau


@pytest.mark.parametrize("discretization", ["euler", "taylor"])
def test_vmap_matches_loop(discretization):
    s, tau = _signals()
    batched = jax.vmap(lambda x: differentiate(x, tau, 3, 2.0, discretization=discretization))(s)
    looped = jnp.stack([differentiate(x, tau, 3, 2.0, discretization=discretization) for x in s])
    assert batched.shape == (3, s.shape[1], 4)
    np.testing.assert_allclose(batched, looped, rtol=1e-12, atol=1e-12)
    # vmap over gains (traced gains skip the value checks) also matches.
    gains = jnp.asarray([standard_gains(3), (4.0, 3.0, 2.0, 1.5)])
    by_gains = jax.vmap(lambda g: differentiate(s[0], tau, 3, 2.0, gains=g))(gains)
    np.testing.assert_allclose(
        by_gains[1], differentiate(s[0], tau, 3, 2.0, gains=gains[1]), rtol=1e-12, atol=1e-12
    )


def test_jit_traces_once_and_preserves_dtype():
    traces = []

    @functools.partial(jax.jit, static_argnames=("order",))
    def run(samples, dt, lipschitz, order):
        traces.append(None)  # Python side effect: runs only while tracing
        return differentiate(samples, dt, order, lipschitz, discretization="taylor")

    s, tau = _signals()
    out1 = run(s[0], tau, 2.0, order=2)
    out2 = run(s[1], 0.5 * tau, 3.0, order=2)
    assert len(traces) == 1
    assert out1.dtype == jnp.float64 and out2.dtype == jnp.float64
    np.testing.assert_allclose(
        out1, differentiate(s[0], tau, 2, 2.0, discretization="taylor"), rtol=1e-12, atol=1e-12
    )
    # eqx.filter_jit treats `order` as static automatically.
    out3 = eqx.filter_jit(differentiate)(s[0], tau, 2, 2.0, discretization="taylor")
    np.testing.assert_allclose(out3, out1, rtol=1e-12, atol=1e-12)
    # float32 in, float32 out.
    out32 = differentiate(s[0].astype(jnp.float32), tau, 2, 2.0)
    assert out32.dtype == jnp.float32
    # The module's step under filter_jit.
    diff = LevantDifferentiator(2, 2.0)
    z_next, w = eqx.filter_jit(lambda d, z, y: d.step(z, y, tau))(diff, jnp.zeros(3), s[0, 0])
    assert z_next.dtype == w.dtype == jnp.float64 and z_next.shape == w.shape == (3,)


def test_step_and_injection_form():
    # Injection form vs Levant's recursive form: v_i = z_{i+1} + w_i with
    # w_0 = k_0 |f - z_0|^(n/(n+1)) sign(f - z_0) and z_i - v_{i-1} = -w_{i-1}.
    n, lip, tau = 3, 2.0, 1e-2
    diff = LevantDifferentiator(n, lip)
    gains = np.asarray(standard_gains(n))
    np.testing.assert_allclose(np.asarray(diff.gains), [3.0, 2.0, 1.5, 1.1])
    z = np.array([0.3, -0.2, 0.7, 0.1])
    f = 0.9
    v = np.zeros(n + 1)
    prev = f
    for i in range(n + 1):
        p = (n - i) / (n - i + 1)
        x = z[i] - prev
        v[i] = -gains[i] * lip ** (1 / (n - i + 1)) * np.abs(x) ** p * np.sign(x)
        v[i] += z[i + 1] if i < n else 0.0
        prev = v[i]
    w = np.asarray(diff.injections(jnp.asarray(z), f))
    np.testing.assert_allclose(w + np.append(z[1:], 0.0), v, rtol=1e-12)
    z_next, w2 = diff.step(jnp.asarray(z), f, tau)
    np.testing.assert_allclose(w2, w, rtol=1e-14)
    np.testing.assert_allclose(z_next, z + tau * v, rtol=1e-12)
    # Taylor: extra tau^l / l! z_{i+l} terms and the u-term tau^(n-i+1)/(n-i+1)! u.
    u = 0.37
    taylor = LevantDifferentiator(n, lip, discretization="taylor")
    zt, _ = taylor.step(jnp.asarray(z), f, tau, u)
    zhat = np.append(z, u)
    expected = z + tau * (v + np.append(np.zeros(n), u))
    for i in range(n + 1):
        for lag in range(2, n + 2 - i):
            expected[i] += tau**lag / np.prod(np.arange(1, lag + 1)) * zhat[i + lag]
    np.testing.assert_allclose(zt, expected, rtol=1e-12)


def test_grad_wrt_gains_is_finite():
    n, tau = 3, 1e-3
    t = tau * np.arange(3000)
    s = jnp.asarray(fder(t, 0))
    ref = jnp.asarray(np.stack([fder(t + tau, i) for i in range(n + 1)], axis=1))
    for disc in ("euler", "taylor"):

        def loss(gains, lip, disc=disc):
            zs = differentiate(s, tau, n, lip, gains=gains, discretization=disc)
            return jnp.mean((zs - ref) ** 2)

        # The default initial state makes f - z_0 exactly 0 at the first step (|x|^p at 0).
        g, g_lip = jax.grad(loss, argnums=(0, 1))(jnp.asarray(standard_gains(n)), jnp.asarray(2.0))
        assert g.shape == (n + 1,) and g.dtype == jnp.float64
        assert np.all(np.isfinite(g)) and np.isfinite(g_lip)
        assert np.any(g != 0.0)
    # At exactly zero error, the injections and their derivatives are 0, not NaN.
    diff = LevantDifferentiator(n, 2.0)
    z = jnp.asarray([1.0, 0.0, 0.0, 0.0])
    jac = jax.jacrev(diff.injections)(z, 1.0)
    assert np.all(np.isfinite(jac))
    np.testing.assert_array_equal(diff.injections(z, 1.0), np.zeros(n + 1))
    gg = jax.grad(lambda g: LevantDifferentiator(n, 2.0, g).injections(z, 1.0).sum())(diff.gains)
    assert np.all(np.isfinite(gg))


# Annotation aliases: typeguard>=4 re-parses the source of an instrumented function and would
# read dimension strings written directly in its annotations as forward references.
Samples = Float[Array, " T"]
Estimates = Float[Array, "T n1"]
Vec = Float[Array, " n1"]
Scalar = Float[Array, ""]


def _shape_checked(fn):
    """`fn` with its jaxtyping annotations checked by typeguard, dimensions shared per call."""
    return jaxtyping.jaxtyped(typechecker=None)(typeguard.typechecked(fn))


def test_jaxtyping_shapes():
    s, tau = _signals(batch=1, num=50)
    # The library's own annotations (samples " T", known_input " T", result "T n1").
    checked = _shape_checked(differentiate)
    assert checked(s[0], tau, 2, known_input=jnp.zeros(50)).shape == (50, 3)
    with pytest.raises(typeguard.TypeCheckError):
        checked(s, tau, 2)  # 2-D samples
    with pytest.raises(typeguard.TypeCheckError):
        checked(s[0], tau, 2, known_input=jnp.zeros(49))  # T mismatch
    with pytest.raises(typeguard.TypeCheckError):
        checked(s[0], "0.001", 2)  # dt must be a real scalar
    step = _shape_checked(LevantDifferentiator.step)
    diff = LevantDifferentiator(2)
    z_next, w = step(diff, jnp.zeros(3), s[0, 0], tau)
    assert z_next.shape == w.shape == (3,)
    with pytest.raises(typeguard.TypeCheckError):
        step(diff, jnp.zeros((3, 1)), s[0, 0], tau)
    # A wrapper whose result must have as many rows as samples and n1 = len(initial) columns.

    def run(samples: Samples, initial: Vec, y: Scalar) -> Estimates:
        del y
        return differentiate(samples, tau, initial.shape[0] - 1, initial=initial)

    run = _shape_checked(run)
    assert run(s[0], jnp.zeros(4), s[0, 0]).shape == (50, 4)
    with pytest.raises(typeguard.TypeCheckError):
        run(s[0], jnp.zeros(4), s[0, :2])  # y is not a scalar
    # Checks also hold under vmap (per-example shapes).
    out = jax.vmap(lambda x: checked(x, tau, 2))(jnp.tile(s, (4, 1)))
    assert out.shape == (4, 50, 3)


def test_validation_skipped_for_tracers():
    # Traced values cannot be checked; construction must not fail under jit/grad.
    lip = jax.jit(lambda x: LevantDifferentiator(2, x).lipschitz)(jnp.asarray(3.0))
    assert float(lip) == 3.0
    # Shapes are static and still checked.
    with pytest.raises(ValueError, match="gains"):
        jax.jit(lambda g: LevantDifferentiator(2, 1.0, g).gains)(jnp.ones(2))


# ----------------------------------------------------------------------------- 6. bad input
@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(order=0), "order"),
        (dict(order=-1), "order"),
        (dict(order=2.0), "order"),
        (dict(order=True), "order"),
        (dict(order=6), "gains"),  # no standard gains above order 5
        (dict(order=2, lipschitz=0.0), "lipschitz"),
        (dict(order=2, lipschitz=-1.0), "lipschitz"),
        (dict(order=2, lipschitz=float("nan")), "lipschitz"),
        (dict(order=2, lipschitz=jnp.ones(2)), "lipschitz"),
        (dict(order=2, gains=(1.0, 2.0)), "gains"),
        (dict(order=2, gains=(3.0, -1.5, 1.1)), "gains"),
        (dict(order=2, gains=(3.0, 0.0, 1.1)), "gains"),
        (dict(order=2, discretization="rk4"), "discretization"),
    ],
)
def test_bad_parameters(kwargs, field):
    with pytest.raises(ValueError, match=field):
        LevantDifferentiator(**kwargs)
    s = jnp.zeros(10)
    with pytest.raises(ValueError, match=field):
        differentiate(s, 1e-3, **kwargs)


def test_bad_arguments():
    s = jnp.zeros(10)
    with pytest.raises(ValueError, match="samples"):
        differentiate(jnp.zeros((2, 5)), 1e-3, 2)
    with pytest.raises(ValueError, match="samples"):
        differentiate(jnp.zeros(0), 1e-3, 2)
    with pytest.raises(ValueError, match="samples"):
        differentiate(jnp.asarray(1.0), 1e-3, 2)
    for dt in (0.0, -1e-3, float("inf"), jnp.ones(2), "0.001"):
        with pytest.raises(ValueError, match="dt"):
            differentiate(s, dt, 2)
    with pytest.raises(ValueError, match="initial"):
        differentiate(s, 1e-3, 2, initial=jnp.zeros(2))
    with pytest.raises(ValueError, match="known_input"):
        differentiate(s, 1e-3, 2, known_input=jnp.zeros(9))
    diff = LevantDifferentiator(2)
    with pytest.raises(ValueError, match="z"):
        diff.step(jnp.zeros(4), 0.0, 1e-3)
    with pytest.raises(ValueError, match="sample"):
        diff.injections(jnp.zeros(3), jnp.zeros(2))
    with pytest.raises(ValueError, match="dt"):
        diff.step(jnp.zeros(3), 0.0, -1e-3)
    # Explicit gains make order > 5 usable.
    out = differentiate(s, 1e-3, 6, gains=jnp.linspace(10.0, 1.1, 7))
    assert out.shape == (10, 7)
