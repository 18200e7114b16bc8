"""The linear observers (Khalil's high-gain observer, Han's extended-state observer) on known
signals, at their equilibria, and in the closed loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hosmjax as hj

W = 1.3  # rad/s of the test signal y = 0.3 sin(W t) on every channel


def _signal(t):
    """$y^{(k)}$, $k = 0..4$, of $0.3 \\sin(W t)$."""
    a = 0.3
    return [a * np.sin(W * t), a * W * np.cos(W * t), -a * W**2 * np.sin(W * t),
            -a * W**3 * np.cos(W * t), a * W**4 * np.sin(W * t)]  # fmt: skip


def _run(obs, dt, duration, xi):
    r"""Step `obs` on $y^{(n)} = v + \xi$ with $v = y^{(n)} - \xi$ known: the estimates, the
    disturbance estimates and the raw injections at every sampling instant."""
    ts = np.arange(int(round(duration / dt))) * dt
    d = _signal(ts)
    y = np.stack([d[0]] * 4, axis=1)
    v = np.stack([d[4] - xi(ts)] * 3 + [d[2] - xi(ts)], axis=1)

    def body(s, inp):
        yk, vk = inp
        out = (obs.estimates(s, yk, dt, None, None), obs.disturbance_estimate(s))
        s, raw = obs.step(s, yk, vk, dt)
        return s, (*out, raw)

    s0 = obs.init(jnp.asarray(y[0]))
    _, (est, dist, raw) = jax.lax.scan(body, s0, (jnp.asarray(y), jnp.asarray(v)))
    return ts, np.asarray(est), np.asarray(dist), np.asarray(raw), d


def _late_errors(ts, est, d, after=2.0):
    late = ts > after
    pos = [np.max(np.abs(est[late, 0, k] - d[k][late])) for k in range(4)]
    yaw = [np.max(np.abs(est[late, 3, k] - d[k][late])) for k in range(2)]
    return np.asarray(pos), np.asarray(yaw)


def test_high_gain_observer_converges_on_a_known_signal_first_order_in_dt():
    """With the input known and no disturbance, the estimates of $y, \\dots, y'''$ converge
    to the true derivatives; what is left is the explicit Euler discretization, first order
    in dt (fitted slope)."""
    errors = []
    dts = (2e-3, 1e-3, 5e-4)
    for dt in dts:
        ts, est, _, _, d = _run(hj.HighGainObserver(), dt, 4.0, lambda t: 0.0 * t)
        pos, yaw = _late_errors(ts, est, d)
        errors.append(np.concatenate([pos[1:], yaw[1:]]))
        # the error of y^(k) within 2 dt times the size of y^(k+1) (0.51, 0.66, 0.86)
        assert np.all(pos[1:] < 2 * dt * 0.3 * W ** np.arange(2, 5)), pos
    slopes = np.polyfit(np.log(dts), np.log(np.asarray(errors)), 1)[0]
    np.testing.assert_allclose(slopes, 1.0, atol=0.05)


def test_high_gain_observer_bias_under_a_constant_disturbance_is_epsilon_to_the_n():
    """Plain high-gain observer, $y$ at rest, constant $\\xi$ (so $v = -\\xi$): the discrete
    observer's fixed point is the continuous one, $e_1 = \\varepsilon^n \\xi / a_n$, and the
    raw injection $l_n e_1$ equals $\\xi$; no disturbance estimate (zeros)."""
    xi = 0.7
    for eps in (0.05, 0.025):
        obs = hj.HighGainObserver(epsilon=eps)
        y = jnp.asarray([1.0, -2.0, 0.5, 0.3])
        v = jnp.full(4, -xi)
        s = jax.lax.fori_loop(0, 20000, lambda i, s_, o=obs, y=y, v=v: o.step(s_, y, v, 1e-3)[0],
                              obs.init(y))  # fmt: skip
        raw = obs.step(s, y, v, 1e-3)[1]
        est = obs.estimates(s, y, 1e-3, None, None)
        a4, a2 = 1.0, 1.0  # last coefficients of (s + 1)^4 and (s + 1)^2
        np.testing.assert_allclose(y[:3] - est[:3, 0], eps**4 * xi / a4, rtol=1e-6)
        np.testing.assert_allclose(y[3] - est[3, 0], eps**2 * xi / a2, rtol=1e-6)
        # l_n e_1 with l_n = 1/eps^n: the rounding of e_1 (1e-16 of |y|) is amplified
        np.testing.assert_allclose(raw, xi, rtol=1e-7)
        np.testing.assert_array_equal(obs.disturbance_estimate(s), 0.0)


def test_extended_state_observer_estimates_a_known_disturbance():
    """ESO on a known input with a time-varying disturbance $\\xi = 0.5 + 0.2 \\sin 0.7t$:
    $\\hat\\sigma$ tracks $\\xi$, with a lag error that falls like $1/\\omega_o$ (from 20 to
    80 rad/s: by 3-4.5x), and to within 4 % of $\\xi$'s size at the default 40 rad/s."""
    xi = lambda t: 0.5 + 0.2 * np.sin(0.7 * t)  # noqa: E731
    err = {}
    for w in (20.0, 40.0, 80.0):
        ts, est, dist, _, d = _run(hj.ExtendedStateObserver(bandwidth=w), 1e-3, 4.0, xi)
        late = ts > 2.0
        err[w] = np.max(np.abs(dist[late] - xi(ts[late])[:, None]), axis=0)
    assert np.all(err[40.0] < 0.04 * 0.7), err
    ratio = err[20.0] / err[80.0]
    assert np.all((ratio > 3.0) & (ratio < 4.5)), ratio


def test_extended_state_observer_fixed_point_is_exact():
    """At rest with a constant disturbance, the ESO's fixed point has zero output error and
    $\\hat\\sigma = \\xi$ exactly (to rounding)."""
    obs = hj.ExtendedStateObserver(bandwidth=(30.0, 50.0))
    y = jnp.asarray([0.2, 0.1, -0.4, 0.05])
    xi = jnp.asarray([0.3, -0.2, 0.6, 0.05])
    s = jax.lax.fori_loop(0, 20000, lambda i, s_: obs.step(s_, y, -xi, 1e-3)[0], obs.init(y))
    np.testing.assert_allclose(obs.disturbance_estimate(s), xi, atol=1e-12)
    np.testing.assert_allclose(obs.estimates(s, y, 1e-3, None, None)[:, 0], y, atol=1e-12)


def test_bad_linear_observer_parameters_name_the_field():
    with pytest.raises(ValueError, match="HighGainObserver.epsilon"):
        hj.HighGainObserver(epsilon=-0.1)
    with pytest.raises(ValueError, match="HighGainObserver.position_coefficients must be"):
        hj.HighGainObserver(position_coefficients=[1.0, 1.0, 1.0, 1.0])  # not Hurwitz
    with pytest.raises(ValueError, match="must have 5 entries"):
        hj.HighGainObserver(position_coefficients=[4.0, 6.0, 4.0, 1.0], extended=True)
    with pytest.raises(ValueError, match="ExtendedStateObserver.bandwidth"):
        hj.ExtendedStateObserver(bandwidth=0.0)


def _paper_case_without_offsets(name="b"):
    c = hj.paper_case(name)
    return hj.Case(plant=c.plant, x0=c.x0, disturbance=c.disturbance)


_LOOP_CONFIG = hj.SimulationConfig(dt=1e-3, duration=30.0, log_every=100)


@pytest.mark.parametrize("name", ["high_gain", "extended_state"])
def test_linear_observers_close_the_paper_loop(name):
    """In the paper's loop (scenario b, disturbances switched on at 20 s of 30 s), each
    linear observer as the derivative source, its estimates started at the true outputs,
    tracks the reference to within 5 mm at the end, and estimates the velocity to within
    1 cm/s."""
    loop = hj.paper_loop(derivative_source=name)
    cases = hj.stack_cases([_paper_case_without_offsets()])
    tr = hj.simulate_batch(loop, cases, _LOOP_CONFIG).trajectory
    assert int(np.asarray(tr.status)[0, -1]) == hj.Status.OK
    e = np.asarray(tr.tracking_error)[0, -1, :3]
    assert np.max(np.abs(e)) < 5e-3, e
    est, true = np.asarray(tr.estimates)[0, -1], np.asarray(tr.true_derivatives)[0, -1]
    assert np.max(np.abs(est[:3, 1] - true[1, :3])) < 0.01


def test_linear_observers_peak_where_the_hosm_observer_does_not():
    """The paper's initial estimate offsets: every linear observer, at bandwidths 10 to 80
    rad/s, fails the loop within its first second (from 20 rad/s on: the inner loop singular
    within 10 ms, the peak of the estimated acceleration and jerk); the HOSM observer does
    not fail over the paper's 30 s."""
    cfg = _LOOP_CONFIG  # the test above's: its compiled programs
    cases = hj.stack_cases([hj.paper_case("b")])
    for w in (10.0, 20.0, 40.0, 80.0):
        for obs in (hj.HighGainObserver(epsilon=1 / w), hj.ExtendedStateObserver(w)):
            res = hj.simulate_batch(hj.ClosedLoop(observer=obs), cases, cfg)
            status, fail = int(res.status[0]), float(res.fail_time[0])
            assert status in (hj.Status.SINGULAR, hj.Status.TILT_LIMIT) and fail < 1.0, (obs, w)
            if w >= 20.0:
                assert status == hj.Status.SINGULAR and fail < 0.01, (obs, w, fail)
    res = hj.simulate_batch(hj.ClosedLoop(), cases, cfg)
    assert int(res.status[0]) == hj.Status.OK
