"""Metrics accumulated in the scan: the tuning objective's metrics against a full logged
trajectory (the Monte Carlo chain is checked the same way in `test_montecarlo.py`), one
accumulator for both (their shared values agree on a running case), chains of one's own."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hosmjax as hj

CFG = hj.SimulationConfig(dt=2e-3, duration=1.0, log_every=1)
SETTLE = 0.3


def _run(metric, loop, case, after=False):
    """`metric` folded over every step of `case` in a scan of the loop (not jitted): its
    final state and values. A step counts while the case was running before it, or, with
    `after`, while it still runs after it (the Monte Carlo and the tuning reading)."""
    process = hj.wind_process(case, CFG)

    def step(c, k):
        carry, acc = c
        alive = carry.status == hj.Status.OK
        carry, s = hj.control_step(loop, case, CFG, carry, k, False, process)
        t = jnp.asarray(k, jnp.float64) * CFG.dt
        return (carry, metric.update(acc, s, t, s.status == hj.Status.OK if after else alive)), None

    c0 = (hj.initial_state(loop, case, process), metric.init())
    (final, acc), _ = jax.lax.scan(step, c0, jnp.arange(CFG.n_steps))
    return acc, metric.finalize(acc, final.status, final.fail_time, CFG)


@pytest.fixture(scope="module")
def trajectory():
    """Scenario (c) of the paper for 1 s, every step logged (numpy arrays)."""
    loop, case = hj.paper_loop(), hj.paper_case("c")
    res = jax.jit(hj.simulate, static_argnums=2)(loop, case, CFG)
    assert int(res.status) == hj.Status.OK
    tr = jax.tree_util.tree_map(np.asarray, eqx.filter(res.trajectory, eqx.is_array))
    return loop, case, tr


@pytest.fixture(scope="module")
def tuning_run(trajectory):
    """`run_metrics` (the tuning objective's chain) on the same case (one program for both
    tests that read it)."""
    loop, case, _ = trajectory
    return jax.jit(lambda: hj.run_metrics(loop, case, CFG, SETTLE, None, False))()


def test_tuning_metrics_match_the_logged_trajectory(trajectory, tuning_run):
    """`run_metrics` (the tuning objective's chain) against NumPy sums over every logged
    step: window mean of the squared position error and its peak norm, the estimation
    error and effort of every step, the rotor forces' total variation per second."""
    _, _, tr = trajectory
    m = tuning_run
    n = CFG.n_steps
    k = np.arange(n)
    win = k * CFG.dt >= SETTLE
    e2 = np.sum(tr.tracking_error[:, :3] ** 2, axis=1)
    est = np.concatenate([tr.estimates[:, :3, 0] - tr.state[:, 0:3],
                          tr.estimates[:, :3, 1] - tr.state[:, 6:9]], axis=1)  # fmt: skip
    F = tr.rotor_forces
    np.testing.assert_allclose(m.mse_tracking, e2[win].sum() / win.sum(), rtol=1e-12)
    np.testing.assert_allclose(m.peak_tracking, np.sqrt(e2[win].max()), rtol=1e-12)
    np.testing.assert_allclose(m.mse_estimation, np.sum(est**2) / n, rtol=1e-12)
    np.testing.assert_allclose(m.mean_effort, np.sum(tr.inputs**2) / n, rtol=1e-12)
    np.testing.assert_allclose(m.chattering, np.abs(np.diff(F, axis=0)).sum() / CFG.duration,
                               rtol=1e-12)  # fmt: skip
    assert not bool(m.failed) and float(m.lost_fraction) == 0.0


def test_monte_carlo_and_tuning_share_their_accumulators(trajectory, tuning_run):
    """The values both chains hold come from the same classes: on a running case the tuning
    objective's tracking and chattering are the Monte Carlo metrics' (to rounding), and the
    chains' states hold the same sums."""
    loop, case, _ = trajectory
    mc = hj.monte_carlo_metrics(SETTLE, 0.05)
    tune = hj.tuning_metrics(SETTLE)
    (acc_mc, v_mc), (acc_t, v_t) = jax.jit(
        lambda: (_run(mc, loop, case), _run(tune, loop, case, after=True)))()  # fmt: skip
    np.testing.assert_array_equal(acc_mc[0]["sum_e2"], acc_t[0]["sum_e2"])  # TrackingError
    np.testing.assert_array_equal(v_mc["rotor_force_tv"], v_t["rotor_force_tv"])
    np.testing.assert_array_equal(v_mc["tracking_rms_position"], v_t["tracking_rms_position"])
    m = tuning_run
    np.testing.assert_allclose(m.chattering * CFG.duration, np.sum(v_mc["rotor_force_tv"]),
                               rtol=1e-13)  # fmt: skip
    np.testing.assert_allclose(m.mse_tracking, v_mc["tracking_rms_position"] ** 2, rtol=1e-12)


class _PeakYawError(hj.AbstractMetric):
    """A metric of one's own: the largest yaw tracking error after `settle_time`."""

    settle_time: float = eqx.field(static=True)
    dims = {"yaw_peak": ()}
    units = {"yaw_peak": "rad"}

    def init(self):
        return jnp.zeros(())

    def update(self, state, summary, t, alive):
        win = alive & (t >= self.settle_time)
        return jnp.where(win, jnp.maximum(state, jnp.abs(summary.tracking_error[3])), state)

    def finalize(self, state, status, fail_time, config):
        return {"yaw_peak": state}


def test_a_chain_with_a_metric_of_ones_own(trajectory):
    """A user's metric chained with the package's: its value is the NumPy one, the others
    unchanged by its presence, its dims and units listed; repeated names are refused."""
    loop, case, tr = trajectory
    chain = hj.MetricChain((hj.TrackingError(SETTLE), _PeakYawError(SETTLE)))
    assert chain.value_dims == {"tracking_rms": ("output",), "tracking_peak": ("output",),
                                "tracking_rms_position": (), "yaw_peak": ()}  # fmt: skip
    assert chain.value_units["yaw_peak"] == "rad"
    _, v = jax.jit(lambda: _run(chain, loop, case))()
    win = np.arange(CFG.n_steps) * CFG.dt >= SETTLE
    np.testing.assert_allclose(v["yaw_peak"], np.abs(tr.tracking_error[win, 3]).max(), rtol=1e-14)
    rms = np.sqrt(np.mean(tr.tracking_error[win] ** 2, axis=0))
    np.testing.assert_allclose(v["tracking_rms"], rms, rtol=1e-12)
    repeated = r"MetricChain.metrics: the values \['tracking_peak', 'tracking_rms'"
    with pytest.raises(ValueError, match=repeated):
        hj.MetricChain((hj.TrackingError(SETTLE), hj.TrackingError(0.0)))
    with pytest.raises(ValueError, match="is not an AbstractMetric"):
        hj.MetricChain((hj.TrackingError(SETTLE), object()))
