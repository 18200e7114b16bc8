"""The sampled-data closed loop: error dynamics, batching, per-case status."""

import collections

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hosmjax as hj

TRUE_LOOP = hj.paper_loop(
    derivative_source="true", inner_state="true", compensate_disturbance=False
)


def _linear_error_solution(loop, x0, ts):
    """Adaptive diffrax solution of e'''' + l3 e''' + ... + l0 e = 0 (and the yaw pair) from the
    initial error derivatives of the true state."""
    lie = hj.quadrotor_lie_derivatives(x0, loop.nominal)
    yd = loop.reference.derivatives(jnp.zeros(()), 4)
    e0 = lie.along_f[:4].T - yd[:4].T  # (4 outputs, orders 0..3)
    lp, ly = loop.controller.gains.position, loop.controller.gains.yaw

    def field(t, y, args):
        pos, yaw = y
        pos_top = -(pos @ lp)
        yaw_top = -(yaw @ ly)
        return (
            jnp.concatenate([pos[:, 1:], pos_top[:, None]], axis=1),
            jnp.stack([yaw[1], yaw_top]),
        )

    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(field),
        diffrax.Dopri8(),
        t0=0.0,
        t1=float(ts[-1]),
        dt0=1e-3,
        y0=(e0[:3], e0[3, :2]),
        saveat=diffrax.SaveAt(ts=jnp.asarray(ts)),
        stepsize_controller=diffrax.PIDController(rtol=1e-12, atol=1e-14),
        max_steps=100_000,
    )
    pos, yaw = sol.ys
    return jnp.concatenate([pos[:, :, 0], yaw[:, :1]], axis=1)


def _deviation(dt):
    case = hj.paper_case("a")
    every = int(round(0.01 / dt))
    cfg = hj.SimulationConfig(dt=dt, duration=3.0, log_every=every)
    res = hj.simulate_batch(TRUE_LOOP, hj.stack_cases([case]), cfg)
    traj = res.trajectory
    e_sim = np.asarray(traj.tracking_error[0])
    e_lin = np.asarray(_linear_error_solution(TRUE_LOOP, case.x0, traj.t[0]))
    return np.max(np.abs(e_sim - e_lin)), np.max(np.abs(e_lin))


def test_true_state_error_follows_linear_dynamics_first_order_in_dt():
    dev2, scale = _deviation(1e-2)
    dev3, _ = _deviation(1e-3)
    order = np.log10(dev2 / dev3)
    # zero-order hold: the deviation is first order in dt and small against the error itself
    assert 0.85 < order < 1.15, (dev2, dev3, order)
    assert dev3 < 2e-3 * scale


@pytest.mark.slow  # ten times the steps of the dt = 1e-3 test
def test_true_state_error_dynamics_at_1e_4():
    dev3, _ = _deviation(1e-3)
    dev4, _ = _deviation(1e-4)
    assert 0.85 < np.log10(dev3 / dev4) < 1.15


def _perturbed_cases(n, seed=0, noise_std=None):
    rng = np.random.default_rng(seed)
    cases = []
    for _ in range(n):
        params = hj.QuadrotorParams(
            m=2.0 * (1 + 0.1 * rng.uniform(-1, 1)),
            Ix=1.2416 * (1 + 0.2 * rng.uniform(-1, 1)),
            Iy=1.2416 * (1 + 0.2 * rng.uniform(-1, 1)),
            Iz=1.2416 * (1 + 0.2 * rng.uniform(-1, 1)),
        )
        cases.append(hj.paper_case("c", params=params, noise_std=noise_std))
    return hj.stack_cases(cases)


_CFG = hj.SimulationConfig(dt=1e-3, duration=0.2, log_every=20)
_simulate_one = jax.jit(hj.simulate, static_argnums=2)
"""One compiled program for this file's single-case runs of `_CFG` (a paper loop, a paper case:
one structure; `tests/test_gains.py` runs the same program, which the run's compilation cache
then serves)."""


@pytest.fixture(scope="module")
def batch_1024():
    """1024 perturbed cases and their batch run (one compiled program for both tests)."""
    cases = _perturbed_cases(1024)
    return cases, hj.simulate_batch(hj.paper_loop(), cases, _CFG)


def test_batch_of_1024_with_one_singular_case(batch_1024):
    bad = 17
    loop = hj.paper_loop()
    cases, clean = batch_1024
    x0_bad = cases.x0.at[bad, 12].set(0.0)  # zero thrust: the decoupling matrix is singular
    with_bad = hj.simulate_batch(loop, eqx.tree_at(lambda c: c.x0, cases, x0_bad), _CFG)
    status = np.asarray(with_bad.status)
    assert status[bad] == hj.Status.SINGULAR
    assert float(with_bad.fail_time[bad]) == 0.0
    others = np.arange(1024) != bad
    assert np.all(status[others] == hj.Status.OK)
    for name in ("state", "inputs", "rotor_forces", "estimates"):
        a = np.asarray(getattr(with_bad.trajectory, name))
        b = np.asarray(getattr(clean.trajectory, name))
        assert np.all(np.isfinite(a)), name
        np.testing.assert_array_equal(a[others], b[others])
    # the failed case is frozen at its initial state
    np.testing.assert_array_equal(with_bad.final.x[bad], x0_bad[bad])


def test_vmap_matches_one_case_at_a_time(batch_1024):
    loop = hj.paper_loop()
    cases, batch = batch_1024
    for i in (0, 511, 1023):
        case_i = jax.tree_util.tree_map(lambda a, i=i: a[i], cases)
        one = _simulate_one(loop, case_i, _CFG)
        np.testing.assert_allclose(
            batch.trajectory.state[i], one.trajectory.state, rtol=1e-12, atol=1e-12
        )
        np.testing.assert_allclose(
            batch.trajectory.inputs[i], one.trajectory.inputs, rtol=1e-10, atol=1e-10
        )


def _count_batched_jaxprs(monkeypatch) -> collections.Counter:
    """How often JAX batches a jaxpr of each size (its number of equations) from here on,
    through JAX's own `batching.batch_jaxpr` (the test is skipped where JAX has no such
    function)."""
    batching = pytest.importorskip("jax._src.interpreters.batching")
    if not hasattr(batching, "batch_jaxpr"):
        pytest.skip("this JAX has no batching.batch_jaxpr")
    counts = collections.Counter()
    original = batching.batch_jaxpr

    def counted(closed_jaxpr, *args, **kwargs):
        counts[len(closed_jaxpr.jaxpr.eqns)] += 1
        return original(closed_jaxpr, *args, **kwargs)

    monkeypatch.setattr(batching, "batch_jaxpr", counted)
    return counts


def test_simulate_batch_second_call_does_not_retrace(monkeypatch):
    """`simulate_batch` builds its jitted call per call; equinox's cache must serve it: a
    second batch of the same shapes is neither traced nor compiled again, and the results
    stay float64."""
    from hosmjax import _simulation

    traces = []
    original = _simulation.simulate

    def counted(*args):
        traces.append(1)
        return original(*args)

    monkeypatch.setattr(_simulation, "simulate", counted)
    cfg = hj.SimulationConfig(dt=1e-3, duration=0.03, log_every=15)  # used by no other test
    loop = hj.paper_loop()
    batched = _count_batched_jaxprs(monkeypatch)
    hj.simulate_batch(loop=loop, cases=_perturbed_cases(3, seed=1), config=cfg)
    assert len(traces) == 1
    # the loop's scan bodies (the logging block, the step) are batched once each: their
    # initial carry is batched from the start (`_batched_like`), so that JAX's scan batching
    # finds its fixed point at once (before, the block was batched twice, the step 5 times)
    large = {n: k for n, k in batched.items() if n >= 500}
    assert len(large) >= 2 and all(k == 1 for k in large.values()), batched
    out = hj.simulate_batch(loop=loop, cases=_perturbed_cases(3, seed=2), config=cfg)
    assert len(traces) == 1
    assert out.trajectory.state.dtype == jnp.float64


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(dt=-1e-3), "SimulationConfig.dt"),
        (dict(dt=1e-3, duration=0.1005, log_every=10), "SimulationConfig.duration"),
        (dict(log_every=0), "SimulationConfig.log_every"),
        (dict(substeps=0), "SimulationConfig.substeps"),
    ],
)
def test_bad_config_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        hj.SimulationConfig(**kwargs)


def test_bad_loop_options_name_the_field():
    with pytest.raises(TypeError, match="ClosedLoop.observer must be an AbstractDerivative"):
        hj.ClosedLoop(observer="oracle")
    with pytest.raises(ValueError, match="derivative_source must be one of"):
        hj.derivative_source("oracle", hj.HOSMObserver())
    with pytest.raises(TypeError, match="FeedbackLinearization.state must be an AbstractInner"):
        hj.FeedbackLinearization(state="true")  # a name belongs to a study file: hj.inner_state
    with pytest.raises(TypeError, match="ClosedLoop.controller must be an AbstractController"):
        hj.ClosedLoop(controller=hj.ControllerGains())  # the gains are the controller's field
    with pytest.raises(ValueError, match="FeedbackLinearization.cos_min"):
        hj.FeedbackLinearization(cos_min=1.5)
    with pytest.raises(ValueError, match="inner_state must be one of"):
        hj.inner_state("estimated")
    with pytest.raises(ValueError, match="Quadrotor.tilt_limit"):
        hj.Quadrotor(tilt_limit=2.0)
    with pytest.raises(TypeError, match="Case.plant must be an AbstractPlant"):
        hj.Case(plant=hj.QuadrotorParams())  # the parameters are the plant's field
    with pytest.raises(ValueError, match="Case.noise_std"):
        hj.Case(noise_std=-0.1)


def test_no_noise_stream_equals_zero_noise(batch_1024):
    """`Case(noise_std=None)` draws no random numbers and gives exactly the run with zero noise
    (and a nonzero noise changes it). The noise-free batch is the 1024-case fixture's (its
    program compiled once); zero and nonzero noise are one program of their own."""
    cases, clean = batch_1024
    assert cases.noise_std is None
    x = np.asarray(clean.trajectory.state)
    loop = hj.paper_loop()
    zero, noisy = (
        np.asarray(hj.simulate_batch(loop, _perturbed_cases(1024, noise_std=s), _CFG)
                   .trajectory.state)
        for s in (0.0, 1e-4)
    )  # fmt: skip
    np.testing.assert_array_equal(zero, x)
    assert np.max(np.abs(noisy - x)) > 0


def test_measurement_noise_is_the_case_stream_at_each_step():
    """Step $k$ measures with $n_k$, the case's noise stream at index $k$: the loop, which
    carries $n_k$ from the step before, takes bitwise the same steps as one whose step $k$ is
    handed that draw afresh; and the draws are standard normal, white and uncorrelated across
    the four outputs."""
    cfg = hj.SimulationConfig(dt=1e-3, duration=0.5, log_every=10)
    loop = hj.paper_loop()
    case = hj.paper_case("b", noise_std=1e-3, seed=5)
    stream = jax.random.fold_in(case.key, 0)  # the measurement noise's stream (`Case.key`)

    def run(carry0):
        def body(c, k):
            carried, fresh = c
            draw = jax.random.normal(jax.random.fold_in(stream, k), (4,))
            fresh = eqx.tree_at(lambda s: s.noise, fresh, draw)
            carried_next = hj.control_step(loop, case, cfg, carried, k, False)[0]
            fresh_next = hj.control_step(loop, case, cfg, fresh, k, False)[0]
            return (carried_next, fresh_next), (carried.noise, draw, carried.x, fresh.x)

        return jax.lax.scan(body, (carry0, carry0), jnp.arange(cfg.n_steps))[1]

    noise, draws, x_carried, x_fresh = map(np.asarray, jax.jit(run)(hj.initial_state(loop, case)))
    np.testing.assert_array_equal(noise, draws)
    np.testing.assert_array_equal(x_carried, x_fresh)
    assert np.max(np.abs(x_carried[-1] - x_carried[0])) > 0
    n = noise.shape[0]  # 500 steps x 4 outputs; 5 standard errors
    assert np.all(np.abs(noise.mean(0)) < 5 / np.sqrt(n))
    assert np.all(np.abs(noise.var(0) - 1.0) < 5 * np.sqrt(2 / n))
    lag1 = [np.corrcoef(noise[:-1, i], noise[1:, i])[0, 1] for i in range(4)]
    assert np.all(np.abs(lag1) < 5 / np.sqrt(n))
    cross = np.corrcoef(noise.T)[np.triu_indices(4, 1)]
    assert np.all(np.abs(cross) < 5 / np.sqrt(n))
    assert hj.initial_state(loop, hj.paper_case("b")).noise is None  # noise-free: no stream


def _plant_args_and_state(seed=0):
    case = hj.paper_case("b")
    args = hj.PlantArgs(disturbance=case.disturbance, wind=jnp.zeros(3))
    rng = np.random.default_rng(seed)
    x = np.array(case.plant.default_state(), dtype=float)
    x[:12] += 0.1 * rng.standard_normal(12)
    u = jnp.asarray([0.3, 0.02, -0.01, 0.005])
    return case.plant, jnp.asarray(x), u, args


def test_plant_step_equals_diffrax_rk4_on_the_array_field():
    """The plant steps the state as a tuple of scalars; one RK4 step of diffrax on the
    (14,) array field `Quadrotor.vector_field` gives the same state to rounding."""
    solver = hj.SimulationConfig().solver
    for seed in range(3):
        plant, x, u, args = _plant_args_and_state(seed)
        term = diffrax.ODETerm(lambda t, x, a, p=plant: p.vector_field(t, x, a[0], a[1]))
        t0, t1 = jnp.asarray(45.0), jnp.asarray(45.0 + 1e-2)  # every force switched on
        state = solver.init(term, t0, t1, x, (u, args))
        want = solver.step(term, t0, t1, x, (u, args), state, made_jump=False)[0]
        got = jax.jit(hj.plant_step, static_argnums=(0, 5))(solver, plant, x, u, t0, 1e-2, args)
        scale = np.maximum(np.abs(np.asarray(want)), 1.0)
        assert np.max(np.abs(np.asarray(got - want)) / scale) < 1e-14
        assert not np.array_equal(np.asarray(got), np.asarray(x))


def test_plant_step_converges_at_fourth_order():
    """Error of `substeps` RK4 steps over 0.2 s with the input held, against an adaptive
    Dopri8 solution: the fitted order is 4."""
    plant, x, u, args = _plant_args_and_state(1)
    t0, h = 45.0, 0.2
    ref = diffrax.diffeqsolve(
        diffrax.ODETerm(lambda t, x_, a: plant.vector_field(t, x_, u, a)),
        diffrax.Dopri8(),
        t0=t0,
        t1=t0 + h,
        dt0=1e-3,
        y0=x,
        args=args,
        stepsize_controller=diffrax.PIDController(rtol=1e-13, atol=1e-15),
        max_steps=100_000,
    ).ys[-1]
    solver = hj.SimulationConfig().solver
    subs = (1, 2, 4, 8)
    t0_ = jnp.asarray(t0)
    errs = [
        float(jnp.max(jnp.abs(hj.plant_step(solver, plant, x, u, t0_, h, args, n) - ref)))
        for n in subs
    ]
    slope = np.polyfit(np.log(h / np.asarray(subs)), np.log(errs), 1)[0]
    assert 3.8 < slope < 4.2, (slope, errs)


def test_logged_samples_equal_control_step_with_log():
    """`simulate` logs the first step of each block from the record kept in its scan; the
    samples equal `control_step(..., log=True)` stepped one at a time, and the block extremes
    are the minimum and maximum of every step's rotor forces and disturbance estimate."""
    loop = hj.paper_loop()
    case = hj.paper_case("b")
    cfg = hj.SimulationConfig(dt=1e-3, duration=0.04, log_every=5)
    traj = jax.jit(lambda c: hj.simulate(loop, c, cfg))(case).trajectory
    step = jax.jit(lambda c, k, log: hj.control_step(loop, case, cfg, c, k, log), static_argnums=2)
    carry = hj.initial_state(loop, case)
    extremes = ("rotor_forces_min", "rotor_forces_max",
                "disturbance_estimate_min", "disturbance_estimate_max")  # fmt: skip
    block = {"rotor_forces": [], "disturbance_estimate": []}
    for k in range(cfg.n_steps):
        block["disturbance_estimate"].append(np.asarray(carry.observer.filtered))
        if k % cfg.log_every == 0:
            carry, sig = step(carry, k, True)
            i = k // cfg.log_every
            for name in type(sig).__dataclass_fields__:
                if name in extremes:
                    continue
                want = getattr(sig, name)
                got = getattr(traj, name)[i]
                np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12, err_msg=name)
        else:
            carry, sig = step(carry, k, False)
        block["rotor_forces"].append(np.asarray(sig.rotor_forces))
        if k % cfg.log_every == cfg.log_every - 1:
            i = k // cfg.log_every
            for name, values in block.items():
                v = np.stack(values)
                lo, hi = getattr(traj, f"{name}_min")[i], getattr(traj, f"{name}_max")[i]
                np.testing.assert_allclose(lo, v.min(0), rtol=1e-12, atol=1e-12, err_msg=name)
                np.testing.assert_allclose(hi, v.max(0), rtol=1e-12, atol=1e-12, err_msg=name)
                assert np.all(np.ptp(v, axis=0) > 0), name  # the signals move within a block
            block = {name: [] for name in block}


def test_trajectory_nbytes_is_the_logged_trajectory():
    """The size estimate behind `hosmjax simulate`'s memory guard, from shapes alone, equals
    the bytes of the trajectory a run returns."""
    loop, case = hj.paper_loop(), hj.paper_case("b")
    res = _simulate_one(loop, case, _CFG)  # the vmap test's program
    got = sum(a.nbytes for a in jax.tree_util.tree_leaves(res.trajectory))
    assert hj.trajectory_nbytes(loop, case, _CFG) == got
    longer = hj.SimulationConfig(dt=_CFG.dt, duration=2 * _CFG.duration, log_every=_CFG.log_every)
    assert hj.trajectory_nbytes(loop, case, longer) == 2 * got


X64_PROBE = """
import jax
import hosmjax as hj
assert not jax.config.jax_enable_x64, "importing hosmjax switched on float64"
try:
    hj.simulate_batch(hj.paper_loop(), hj.stack_cases([hj.paper_case("a")]),
                      hj.SimulationConfig(dt=1e-2, duration=0.1, log_every=1))
except RuntimeError as exc:
    assert "jax_enable_x64" in str(exc), exc
    print("refused")
"""


def test_import_changes_no_setting_and_float32_runs_are_refused():
    """Importing hosmjax leaves JAX's float64 mode as it was (off by default), and a
    simulation started without it is refused with the way to switch it on, not run in
    float32 (a fresh process: the test session runs with float64 on)."""
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    p = subprocess.run([sys.executable, "-c", X64_PROBE], capture_output=True, text=True,
                       env=env, check=False)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip() == "refused"
