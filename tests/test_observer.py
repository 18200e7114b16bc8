"""The paper's observer in the loop, the lumped disturbance, and the three scenarios as one
batch."""

import jax
import numpy as np
import pytest

import hosmjax as hj

SCEN = [("a", "literal"), ("b", "literal"), ("b", "delayed"), ("c", "literal")]


@pytest.fixture(scope="module")
def paper_batch():
    cfg = hj.paper_config(duration=12.0, log_every=10)
    result, ds = hj.run_scenarios(SCEN, config=cfg)
    return result, ds


def test_observer_defaults_are_the_papers():
    obs = hj.HOSMObserver()
    np.testing.assert_array_equal(obs.gamma, [3.0, 2.5, 1.5, 1.5])
    np.testing.assert_array_equal(obs.alpha, [1.1, 1.1])
    *pos, yaw = obs.differentiators()
    assert len(pos) == 3
    for p in pos:  # the paper's gains are shared by the three position axes
        np.testing.assert_array_equal(p.gains, [3.0, 2.5, 1.5, 1.1])
        assert p.order == 3
    np.testing.assert_array_equal(yaw.gains, [1.5, 1.1])
    assert yaw.order == 1
    np.testing.assert_array_equal(obs.filter_time_constant, [0.05] * 4)


def test_per_axis_gains_reach_their_axis():
    """Per-axis gains: each position channel's differentiator gets its own row, and a loop
    whose axes share gains gives bitwise the paper observer's step."""
    rows = np.array([[3.0, 2.5, 1.5, 1.1], [4.0, 3.0, 2.0, 1.3], [2.0, 1.5, 1.2, 0.9]])
    obs = hj.HOSMObserver(position_gains=rows, yaw_gains=(1.7, 1.2),
                          filter_time_constant=(0.05, 0.04, 0.03, 0.02))  # fmt: skip
    *pos, yaw = obs.differentiators()
    for p, r in zip(pos, rows, strict=True):
        np.testing.assert_array_equal(p.gains, r)
    np.testing.assert_array_equal(yaw.gains, [1.7, 1.2])
    # a per-axis observer whose rows are the paper's steps exactly as the paper's observer
    paper = hj.HOSMObserver()
    same = hj.HOSMObserver(position_gains=np.tile([3.0, 2.5, 1.5, 1.1], (3, 1)),
                           yaw_gains=(1.5, 1.1))  # fmt: skip
    rng = np.random.default_rng(0)
    state = paper.init(rng.normal(size=4), rng.normal(size=(3, 4)) * 0.1, rng.normal(size=2))
    y, v = rng.normal(size=4) * 0.1, rng.normal(size=4)
    a, ra = paper.step(state, y, v, 1e-3)
    b, rb = same.step(state, y, v, 1e-3)
    for x1, x2 in zip(jax.tree_util.tree_leaves((a, ra)), jax.tree_util.tree_leaves((b, rb)),
                      strict=True):  # fmt: skip
        np.testing.assert_array_equal(x1, x2)
    # the filter time constants act per channel: a faster filter moves its estimate further
    c, raw = obs.step(state, y, v, 1e-3)
    gain = -np.expm1(-1e-3 / np.array([0.05, 0.04, 0.03, 0.02]))
    expected = state.filtered + gain * (np.asarray(raw) - state.filtered)
    np.testing.assert_allclose(c.filtered, expected, rtol=1e-14)


def test_bad_observer_options_name_the_field():
    with pytest.raises(ValueError, match="HOSMObserver.gamma"):
        hj.HOSMObserver(gamma=(3.0, -1.0, 1.5, 1.5))
    with pytest.raises(ValueError, match="HOSMObserver.position_gains"):
        hj.HOSMObserver(position_gains=np.ones((2, 4)))
    with pytest.raises(ValueError, match="HOSMObserver.smoothing_mode"):
        hj.HOSMObserver(smoothing_mode="fuzzy")
    with pytest.raises(ValueError, match="HOSMObserver.filter_time_constant"):
        hj.HOSMObserver(filter_time_constant=0.0)
    with pytest.raises(ValueError, match="HOSMObserver.discretization"):
        hj.HOSMObserver(discretization="rk4")


def test_three_scenarios_run_as_one_batch_without_nan(paper_batch):
    result, ds = paper_batch
    assert ds.sizes["case"] == len(SCEN)
    assert np.all(ds.final_status.values == hj.Status.OK)
    for name in ("true_state", "estimate", "rotor_forces", "lumped_disturbance"):
        assert np.all(np.isfinite(ds[name].values)), name


def test_scenario_a_estimation_errors_converge(paper_batch):
    _, ds = paper_batch
    a = ds.sel(case="a-literal")
    err = np.abs(a.estimate - a.true_derivative)
    early = err.sel(time=slice(0.0, 0.2)).max("time")
    late = err.sel(time=slice(8.0, 12.0)).max("time")
    # from the initial offsets (0.05 m, 0.1 m/s) to the discretization floor
    for k, floor in ((0, 1e-5), (1, 1e-3), (2, 1e-2), (3, 5e-2)):
        assert float(late.sel(order=k, output="x0")) < floor, k
    assert float(early.sel(order=0, output="x0")) > 0.04
    assert float(late.sel(order=1, output="psi")) < 2e-3
    e = np.abs(a.tracking_error.sel(time=slice(8.0, 12.0))).max()
    assert float(e) < 1e-3


def test_scenario_c_disturbance_estimate_follows_ground_truth(paper_batch):
    _, ds = paper_batch
    c = ds.sel(case="c-literal").sel(time=slice(10.5, 12.0))
    truth = c.lumped_disturbance.sel(output=["x0", "y0"]).values
    est = c.disturbance_estimate.sel(output=["x0", "y0"]).values
    assert np.max(np.abs(truth)) > 0.05  # A_p acts from 10 s on
    rel = np.sqrt(np.mean((est - truth) ** 2)) / np.sqrt(np.mean(truth**2))
    assert rel < 0.3, rel


def test_lumped_disturbance_equals_formula_13_with_true_inner_state():
    """xi_1 = A_x''/m + a14 A_p + a15 A_q, ..., xi_4 = a45 A_q + a46 A_r (`docs/model.md`)."""
    amp = np.array([0.8, -0.6, 0.5, 0.09, 0.05, 0.2])
    w = np.array([0.7, 0.4, 0.9, 0.3, 0.5, 0.6])
    ph = np.array([0.1, 0.5, -0.3, 0.2, 0.4, -0.1])
    dist = hj.SwitchedSinusoid(amplitude=amp, frequency=w, phase=ph, switch_time=0.0)
    params = hj.QuadrotorParams(m=1.9, Ix=1.1, Iy=1.3, Iz=1.6)
    base = hj.paper_case("a", params=params)
    case = hj.Case(plant=base.plant, x0=base.x0, disturbance=dist)
    loop = hj.ClosedLoop(nominal=params, observer=hj.TrueDerivatives(),
                         controller=hj.FeedbackLinearization(state=hj.TrueState()))  # fmt: skip
    cfg = hj.SimulationConfig(dt=1e-2, duration=2.0, log_every=10)
    res = jax.jit(hj.simulate, static_argnums=2)(loop, case, cfg)
    tr = res.trajectory
    t = np.asarray(tr.t)[:, None]
    A = amp * np.sin(w * t + ph)
    A2 = -(w**2) * A
    x = np.asarray(tr.state)
    psi, th, phi, zeta = x[:, 3], x[:, 4], x[:, 5], x[:, 12]
    S, C = np.sin, np.cos
    m, Ix, Iy, Iz = 1.9, 1.1, 1.3, 1.6
    a14 = zeta * (S(phi) * C(psi) * S(th) - C(phi) * S(psi)) / (m * Ix)
    a15 = -zeta * C(psi) * C(th) / (m * Iy)
    a24 = zeta * (S(phi) * S(psi) * S(th) + C(phi) * C(psi)) / (m * Ix)
    a25 = -zeta * S(psi) * C(th) / (m * Iy)
    a34 = zeta * S(phi) * C(th) / (m * Ix)
    a35 = zeta * S(th) / (m * Iy)
    a45 = S(phi) / (Iy * C(th))
    a46 = C(phi) / (Iz * C(th))
    xi = np.stack(
        [
            A2[:, 0] / m + a14 * A[:, 3] + a15 * A[:, 4],
            A2[:, 1] / m + a24 * A[:, 3] + a25 * A[:, 4],
            A2[:, 2] / m + a34 * A[:, 3] + a35 * A[:, 4],
            a45 * A[:, 4] + a46 * A[:, 5],
        ],
        axis=1,
    )
    np.testing.assert_allclose(np.asarray(tr.lumped_disturbance), xi, rtol=1e-8, atol=1e-10)


def test_measurement_noise_is_seeded_per_case():
    loop = hj.paper_loop()
    cfg = hj.SimulationConfig(dt=1e-3, duration=0.2, log_every=20)
    cases = hj.stack_cases(
        [hj.paper_case("a", noise_std=1e-3, seed=s) for s in (1, 1, 2)]
        + [hj.paper_case("a", noise_std=0.0)]
    )
    st = np.asarray(hj.simulate_batch(loop, cases, cfg).trajectory.estimates)
    np.testing.assert_array_equal(st[0], st[1])
    assert np.max(np.abs(st[0] - st[2])) > 1e-6
    assert np.max(np.abs(st[0] - st[3])) > 1e-6
