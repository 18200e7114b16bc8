"""The plant interface (`hosmjax._plant`): the paper's quadrotor against the model's own
functions and closed forms, its failure checks per case, its shapes under jaxtyping, and a
plant of one's own (`small_studies.ActuatorLoss`) through the loop and the Monte Carlo
engine."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from beartype import beartype
from jaxtyping import jaxtyped
from small_studies import ActuatorLoss, small_study

import hosmjax as hj


def _state(seed=0):
    rng = np.random.default_rng(seed)
    x = np.array(hj.hover_state(hj.QuadrotorParams()), dtype=float)
    x[:12] += 0.2 * rng.standard_normal(12)
    x[13] = 0.3
    return jnp.asarray(x)


def _args(t_switch=0.0):
    dist = hj.SwitchedSinusoid(
        amplitude=(0.8, -0.6, 0.5, 0.09, 0.05, 0.2), frequency=(0.7, 0.4, 0.9, 0.3, 0.5, 0.6),
        phase=0.2, switch_time=t_switch,
    )  # fmt: skip
    return hj.PlantArgs(disturbance=dist, wind=jnp.zeros(3))


def test_quadrotor_is_the_model_with_the_disturbance():
    """`vector_field` is `quadrotor_rhs` at the disturbance of `args`; the outputs, controls,
    rotor forces, tilt and position/velocity are those of the model's definitions."""
    params = hj.QuadrotorParams(m=1.9, Ix=1.1, C=0.04)
    plant = hj.Quadrotor(params=params)
    x, u, t = _state(1), jnp.asarray([0.3, 0.02, -0.01, 0.005]), jnp.asarray(2.0)
    args = _args()
    A = args.disturbance(t, x, args.wind)
    assert float(jnp.max(jnp.abs(A))) > 0.1  # switched on
    want = hj.quadrotor_rhs(x, u, A, params)
    np.testing.assert_array_equal(plant.vector_field(t, x, u, args), want)
    np.testing.assert_array_equal(plant.output(x), x[:4])
    controls, forces = plant.actuators(x, u)
    np.testing.assert_array_equal(controls, jnp.concatenate([x[12:13], u[1:]]))
    np.testing.assert_allclose(hj.controls_from_rotor_forces(forces, params), controls, atol=1e-14)
    assert float(plant.tilt(x)) == max(abs(float(x[4])), abs(float(x[5])))
    np.testing.assert_array_equal(plant.position_velocity(x), np.stack([x[:3], x[6:9]], axis=1))
    np.testing.assert_array_equal(plant.default_state(), hj.hover_state(params))


def test_output_derivatives_match_closed_forms():
    """Rows 1 and 2 of `output_derivatives` (nested jvp of the time-augmented field) are the
    velocity and the model's acceleration; row 1 of yaw is the Euler rate $\\psi'$; rows 3-4
    match central differences in time of rows 2-3 along the flow."""
    plant = hj.Quadrotor()
    x, u, t = _state(2), jnp.asarray([0.3, 0.02, -0.01, 0.005]), jnp.asarray(1.5)
    args = _args()
    d = plant.output_derivatives(t, x, u, args, 4)
    assert d.shape == (5, 4)
    dx = plant.vector_field(t, x, u, args)
    np.testing.assert_array_equal(d[0], x[:4])
    np.testing.assert_allclose(d[1], dx[:4], rtol=0, atol=1e-15)
    np.testing.assert_allclose(d[2, :3], dx[6:9], rtol=0, atol=1e-14)
    # along the exact flow, d/dt of row k is row k + 1 (central differences, h = 1e-4)
    h = 1e-4
    solver = hj.RK4()
    fwd = hj.plant_step(solver, plant, x, u, t, h, args, 4)
    back = hj.plant_step(solver, plant, x, u, t, -h, args, 4)
    for k in (2, 3):
        num = (plant.output_derivatives(t + h, fwd, u, args, 4)[k]
               - plant.output_derivatives(t - h, back, u, args, 4)[k]) / (2 * h)  # fmt: skip
        np.testing.assert_allclose(num, d[k + 1], rtol=1e-6, atol=1e-6)


def test_failure_codes_per_case():
    """Non-finite states fail as NAN, roll or pitch beyond the plant's limit as TILT_LIMIT,
    under vmap with a per-case limit; the limit is range-checked at the boundary."""
    x = hj.hover_state(hj.QuadrotorParams())
    xs = jnp.stack([x, x.at[4].set(0.5), x.at[5].set(-0.5), x.at[7].set(jnp.nan), x.at[4].set(0.5)])
    limits = jnp.asarray([1.4, 0.4, 0.4, 1.4, 0.6])
    codes = jax.vmap(lambda lim, x_: hj.Quadrotor(tilt_limit=lim).failure(x_))(limits, xs)
    S = hj.Status
    assert codes.tolist() == [S.OK, S.TILT_LIMIT, S.TILT_LIMIT, S.NAN, S.OK]
    assert codes.dtype == jnp.int32
    with pytest.raises(ValueError, match=r"Quadrotor.tilt_limit must lie in \(0.0, 1.57"):
        hj.Quadrotor(tilt_limit=0.0)


def test_quadrotor_shapes_are_checked():
    """The annotated shapes of the quadrotor's methods hold (jaxtyping with beartype), and a
    wrong-shaped state is refused by the checker."""
    plant = hj.Quadrotor()
    x, u, t, args = _state(3), jnp.zeros(4), jnp.asarray(0.5), _args()
    for name, call in (
        ("vector_field", lambda f: f(t, x, u, args)),
        ("output", lambda f: f(x)),
        ("failure", lambda f: f(x)),
        ("actuators", lambda f: f(x, u)),
        ("tilt", lambda f: f(x)),
        ("position_velocity", lambda f: f(x)),
    ):
        checked = jaxtyped(typechecker=beartype)(getattr(type(plant), name))
        call(lambda *a, checked=checked: checked(plant, *a))
    checked = jaxtyped(typechecker=beartype)(hj.Quadrotor.output)
    with pytest.raises(Exception, match="14"):
        checked(plant, jnp.zeros(13))


STUDY = small_study("own_plant", cases=4, seed=3)


def test_own_plant_through_the_loop_and_run_study(tmp_path):
    """A plant of one's own (`ActuatorLoss`) runs through `run_study(plant=)` and `simulate`:
    at full efficiency it gives the built-in quadrotor's results to rounding (it steps the
    state array, not the quadrotor's tuple form), and the sampled true parameters reach it;
    through `simulate`, at 60 % efficiency the same case gives another, finite trajectory
    than at full efficiency (one program for both: the efficiency is an array of the
    plant)."""
    study = hj.parse_study(STUDY)
    ref = hj.run_study(study, tmp_path / "ref", chunk_size=4)

    def plant(quadrotor, inputs):
        return ActuatorLoss(inner=quadrotor, efficiency=jnp.asarray(1.0))

    full = hj.run_study(study, tmp_path / "full", chunk_size=4, plant=plant)
    names = ("tracking_rms_position", "rotor_force_tv", "peak_tilt")
    for name in names:
        assert name in ref, list(ref.data_vars)
        np.testing.assert_allclose(full[name], ref[name], rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(ref["plant.m"], full["plant.m"])  # the same sampled cases
    assert np.ptp(ref["plant.m"].values) > 0

    # one case through `simulate`, with the plant in the Case
    case = hj.paper_case("b")
    cfg = hj.SimulationConfig(dt=2e-3, duration=0.4, log_every=10)
    run = jax.jit(hj.simulate, static_argnums=2)

    def own(efficiency):
        plant = ActuatorLoss(inner=case.plant, efficiency=jnp.asarray(efficiency))
        return run(hj.paper_loop(), dataclasses.replace(case, plant=plant), cfg)

    full, weak = own(1.0), own(0.6)  # one program: the efficiency is an array
    np.testing.assert_array_equal(full.trajectory.state[0], case.x0)
    assert int(weak.status) == 0 and np.all(np.isfinite(weak.trajectory.state))
    gap = np.abs(np.asarray(weak.trajectory.state) - np.asarray(full.trajectory.state)).max()
    assert gap > 1e-2, gap  # the lost efficiency reaches the dynamics (0.24 here)
    with pytest.raises(ValueError, match="Case.x0 must have 14 entries"):
        hj.Case(plant=case.plant, x0=jnp.zeros(13))
