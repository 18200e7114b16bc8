"""Derivative sources: the built-in baselines, and designs of one's own (written here, not in
the package) through the Monte Carlo engine and a tuning step."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr
from small_studies import small_study

import hosmjax as hj

STUDY = small_study(
    "own_designs",
    sinusoid='phase = {dist = "uniform", low = 0.0, high = 3.0}\nswitch_time = 0.5',
    noise="[0.0, 1e-4]",
    estimate_scale=0.0,
)


class WrappedHOSM(hj.AbstractDerivativeSource):
    """A source of one's own that delegates to the paper's observer (composition)."""

    inner: hj.HOSMObserver

    def init(self, measurement, position_offset=0.0, yaw_offset=0.0):
        return self.inner.init(measurement, position_offset, yaw_offset)

    def estimates(self, state, measurement, dt, x, nominal):
        return self.inner.estimates(state, measurement, dt, x, nominal)

    def disturbance_estimate(self, state):
        return self.inner.disturbance_estimate(state)

    def step(self, state, measurement, v, dt):
        return self.inner.step(state, measurement, v, dt)


def _chain(n: int, bandwidth):
    """$A - L C$ and $[L, B]$ of an $n$-integrator chain with every pole at $-\\omega$."""
    L = jnp.stack([math.comb(n, i) * bandwidth**i for i in range(1, n + 1)])
    A = jnp.eye(n, k=1) - jnp.outer(L, jnp.eye(n)[0])
    B = jnp.stack([L, jnp.eye(n)[n - 1]], axis=1)
    return A, B


class ExactLuenberger(hj.AbstractDerivativeSource):
    r"""A linear observer of each channel's integrator chain (poles at $-\omega$), held input,
    discretized exactly (zero-order hold, by the matrix exponential of the augmented system)
    and no disturbance estimate: an independent design, smooth in its bandwidth."""

    log_bandwidth: jax.Array  # log of (omega_xyz, omega_psi) [rad/s]

    def _discrete(self, n, w, dt):
        A, B = _chain(n, w)
        M = jnp.zeros((n + 2, n + 2)).at[:n, :n].set(A).at[:n, n:].set(B)
        E = jax.scipy.linalg.expm(M * dt)
        return E[:n, :n], E[:n, n:]

    def init(self, measurement, position_offset=0.0, yaw_offset=0.0):
        pos = jnp.zeros((3, 4)).at[:, 0].set(measurement[:3]) + position_offset
        yaw = jnp.zeros(2).at[0].set(measurement[3]) + yaw_offset
        return pos, yaw

    def estimates(self, state, measurement, dt, x, nominal):
        pos, yaw = state
        top = jnp.concatenate([pos, jnp.zeros((3, 1))], axis=1)
        return jnp.concatenate([top, jnp.concatenate([yaw, jnp.zeros(3)])[None]], axis=0)

    def step(self, state, measurement, v, dt):
        pos, yaw = state
        w = jnp.exp(self.log_bandwidth)
        P4, G4 = self._discrete(4, w[0], dt)
        P2, G2 = self._discrete(2, w[1], dt)
        new_pos = jnp.stack([P4 @ pos[i] + G4 @ jnp.stack([measurement[i], v[i]])
                             for i in range(3)])  # fmt: skip
        new_yaw = P2 @ yaw + G2 @ jnp.stack([measurement[3], v[3]])
        return (new_pos, new_yaw), jnp.zeros(4)


class Bandwidth(eqx.Module):
    """A reparameterisation of one's own for the tuners: `apply` sets the user observer's
    bandwidth in the loop (the tuners call `apply(loop, smoothing, smoothing_mode)`)."""

    log_bandwidth: jax.Array

    def apply(self, loop, smoothing=0.0, smoothing_mode="relative"):
        del smoothing, smoothing_mode  # the design has no sign functions to smooth
        return eqx.tree_at(lambda lp: lp.observer.log_bandwidth, loop, self.log_bandwidth)


def test_finite_differences_are_exact_on_polynomials():
    r"""Backward differences of $y = a + b t + c t^2 + d t^3$ sampled at dt: the third
    difference is $6d$ exactly, the second $2c + 6d t - 6 d\,dt$, the first
    $y'(t) - y''(t)\,dt/2 + y'''\,dt^2/6$ (Taylor of the backward difference)."""
    src = hj.FiniteDifferences()
    dt = 0.01
    a, b, c, d = 0.3, -1.2, 0.7, 0.4
    y = lambda t: a + b * t + c * t**2 + d * t**3  # noqa: E731
    state = src.init(jnp.full(4, y(0.0)))
    for k in range(1, 6):
        state = src.step(state, jnp.full(4, y(k * dt)), jnp.zeros(4), dt)[0]
    t = 6 * dt
    est = np.asarray(src.estimates(state, jnp.full(4, y(t)), dt, None, None))
    d1, d2, d3 = b + 2 * c * t + 3 * d * t**2, 2 * c + 6 * d * t, 6 * d
    np.testing.assert_allclose(est[:3, 0], y(t), rtol=1e-14)
    np.testing.assert_allclose(est[:3, 1], d1 - d2 * dt / 2 + d3 * dt**2 / 6, rtol=1e-9)
    np.testing.assert_allclose(est[:3, 2], d2 - d3 * dt, rtol=1e-7)
    np.testing.assert_allclose(est[:3, 3], d3, rtol=1e-5)
    np.testing.assert_array_equal(est[3, 2:], 0.0)  # yaw: up to the first derivative
    np.testing.assert_array_equal(src.disturbance_estimate(state), 0.0)


def test_true_derivatives_equal_the_lie_derivatives():
    """`TrueDerivatives` gives $L_f^k h$ of the true state with the nominal model."""
    x = np.array(hj.hover_state(hj.QuadrotorParams()))
    x[:12] += 0.05 * np.random.default_rng(0).standard_normal(12)
    params = hj.QuadrotorParams(m=2.1)
    est = hj.TrueDerivatives().estimates((), jnp.zeros(4), 1e-3, jnp.asarray(x), params)
    lie = hj.quadrotor_lie_derivatives(jnp.asarray(x), params, order=3).along_f
    np.testing.assert_array_equal(est[:3, :4], np.asarray(lie[:4, :3]).T)
    np.testing.assert_array_equal(est[3, :2], np.asarray(lie[:2, 3]))
    np.testing.assert_array_equal(est[:, 4], 0.0)
    np.testing.assert_array_equal(est[3, 2:], 0.0)


def test_own_design_runs_through_run_study(tmp_path):
    """A study run with `design=` swapping in a source defined in this file: wrapping the
    paper's observer reproduces the built-in study bitwise; an independent linear observer
    runs the same sampled cases (same inputs) and gives other, finite metrics."""
    study = hj.parse_study(STUDY)
    ref = hj.run_study(study, tmp_path / "ref", chunk_size=3)

    def wrapped(loop, inputs):
        return eqx.tree_at(lambda lp: lp.observer, loop, WrappedHOSM(inner=loop.observer))

    own = ExactLuenberger(log_bandwidth=jnp.log(jnp.asarray([25.0, 25.0])))

    def luenberger(loop, inputs):
        return eqx.tree_at(lambda lp: lp.observer, loop, own)

    same = hj.run_study(study, tmp_path / "wrapped", chunk_size=3, design=wrapped)
    xr.testing.assert_identical(same.drop_attrs(), ref.drop_attrs())
    other = hj.run_study(study, tmp_path / "own", chunk_size=3, design=luenberger)
    np.testing.assert_array_equal(other["status"], 0)
    for name in ("tracking_rms_position", "estimation_rms", "rotor_force_tv"):
        assert name in other, list(other.data_vars)
        finite = np.isfinite(ref[name])  # estimation_rms is NaN where yaw has no estimate
        np.testing.assert_array_equal(np.isfinite(other[name]), finite)
        assert not np.allclose(other[name].values[finite], ref[name].values[finite]), name
    inputs = [n for n in ref.data_vars if n.startswith("plant.") or n.startswith("noise.")]
    for name in inputs:
        xr.testing.assert_equal(other[name], ref[name])


def test_own_design_and_reparameterisation_take_a_tuning_step():
    """`tune_gradient` on a loop with the observer of this file, tuning its bandwidth through
    a reparameterisation of this file (`Bandwidth`): the gradient is the forward-mode AD
    gradient through the user's `expm` discretization, the exact training objective never
    rises, and the accepted step moves the bandwidth."""
    cases = hj.stack_cases([
        hj.Case(plant=c.plant, x0=c.x0, disturbance=c.disturbance, noise_std=1e-4,
                key=jax.random.PRNGKey(i))
        for i, c in enumerate([hj.paper_case("b"), hj.paper_case("c")])
    ])  # fmt: skip
    cfg = hj.SimulationConfig(dt=2e-3, duration=0.4, log_every=1)
    weights = hj.ObjectiveWeights(settle=0.1, chattering=1e-4, estimation=1.0)
    own = ExactLuenberger(log_bandwidth=jnp.log(jnp.asarray([12.0, 12.0])))
    # forward mode: two tangents, the bandwidth's two entries (it compiles faster)
    tuner = hj.Tuner(base=hj.ClosedLoop(observer=own), config=cfg, weights=weights,
                     mode="forward")  # fmt: skip
    start = Bandwidth(log_bandwidth=own.log_bandwidth)
    mask = Bandwidth(log_bandwidth=True)
    best, history = hj.tune_gradient(tuner, start, cases, cases, steps=2, mask=mask)
    train = [r["train"] for r in history]
    assert np.all(np.diff(train) <= 0.0), train
    assert any(r["accepted"] for r in history[1:]), history
    assert train[-1] < train[0]
    assert not np.allclose(best.log_bandwidth, start.log_bandwidth)
    assert isinstance(best, Bandwidth)


def test_a_loop_refuses_what_is_not_a_derivative_source():
    with pytest.raises(TypeError, match="ClosedLoop.observer must be an AbstractDerivative"):
        hj.ClosedLoop(observer=hj.ControllerGains())
