"""The unrolled explicit Runge-Kutta solvers against diffrax's tableau solver and known
solutions."""

from typing import ClassVar

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hosmjax as hj
from tests.test_simulation import _plant_args_and_state

_A = np.array([[-0.3, 2.0, 0.0], [-2.0, -0.3, 0.5], [0.0, -0.5, -1.0]])
_Y0 = np.array([1.0, -0.5, 0.25])


def _linear_term():
    return diffrax.ODETerm(lambda t, y, args: args @ y + jnp.sin(3.0 * t) * jnp.ones(3))


def _step(solver, term, t0, t1, y0, args):
    state = solver.init(term, t0, t1, y0, args)
    return solver.step(term, t0, t1, y0, args, state, made_jump=False)


def test_unrolled_rk4_step_equals_diffrax_tableau_step():
    """One step of `UnrolledRK4` and of `RK4` (the same tableau in diffrax's stage loop):
    the new state, the embedded error estimate and the dense output agree to rounding, on a
    time-dependent linear field and on the plant's tuple field."""
    term = _linear_term()
    A = jnp.asarray(_A)
    t0, t1 = jnp.asarray(0.3), jnp.asarray(0.35)
    y_u, e_u, d_u, _, r_u = _step(hj.UnrolledRK4(), term, t0, t1, jnp.asarray(_Y0), A)
    y_r, e_r, d_r, _, _ = _step(hj.RK4(), term, t0, t1, jnp.asarray(_Y0), A)
    np.testing.assert_allclose(y_u, y_r, rtol=0, atol=1e-15)
    np.testing.assert_allclose(e_u, e_r, rtol=0, atol=1e-15)
    np.testing.assert_allclose(d_u["k"], d_r["k"], rtol=0, atol=1e-15)
    assert r_u == diffrax.RESULTS.successful
    assert float(jnp.max(jnp.abs(e_u))) > 1e-6  # the estimate is against Euler: not zero

    plant, x, u, args = _plant_args_and_state(2)
    t0 = jnp.asarray(45.0)  # every disturbance switched on
    got = hj.plant_step(hj.UnrolledRK4(), plant, x, u, t0, 1e-2, args)
    want = hj.plant_step(hj.RK4(scan_kind="bounded"), plant, x, u, t0, 1e-2, args)
    scale = np.maximum(np.abs(np.asarray(want)), 1.0)
    assert np.max(np.abs(np.asarray(got - want)) / scale) < 1e-14


def test_unrolled_rk4_in_diffeqsolve_matches_known_solution_at_fourth_order():
    """`UnrolledRK4` plugs into `diffeqsolve` with constant steps and dense output: against
    the closed-form solution of $y' = A y$ the error falls at order 4, and its dense
    output between steps (diffrax's Hermite interpolation) equals `RK4`'s."""
    term = diffrax.ODETerm(lambda t, y, args: args @ y)
    A = jnp.asarray(_A)
    T = 2.0
    exact = np.asarray(jax.scipy.linalg.expm(jnp.asarray(_A) * T)) @ _Y0
    errors = []
    hs = (0.1, 0.05, 0.025, 0.0125)
    for h in hs:
        sol = diffrax.diffeqsolve(
            term, hj.UnrolledRK4(), t0=0.0, t1=T, dt0=h, y0=jnp.asarray(_Y0), args=A,
            max_steps=1000,
        )  # fmt: skip
        errors.append(float(np.max(np.abs(np.asarray(sol.ys[-1]) - exact))))
    slope = np.polyfit(np.log(hs), np.log(errors), 1)[0]
    assert 3.85 < slope < 4.15, (slope, errors)

    ts = jnp.linspace(0.0, T, 37)  # between the steps of 0.1
    dense = {
        name: diffrax.diffeqsolve(
            _linear_term(), solver, t0=0.0, t1=T, dt0=0.1, y0=jnp.asarray(_Y0), args=A,
            saveat=diffrax.SaveAt(ts=ts), max_steps=1000,
        ).ys  # fmt: skip
        for name, solver in (("unrolled", hj.UnrolledRK4()), ("tableau", hj.RK4()))
    }
    np.testing.assert_allclose(dense["unrolled"], dense["tableau"], rtol=0, atol=1e-14)


def test_unrolled_rk4_derivatives_equal_the_tableau_solvers():
    """Forward- and reverse-mode derivatives of the plant step with respect to the state
    and the input agree with those through diffrax's stage loop to rounding."""
    plant, x, u, args = _plant_args_and_state(0)
    t0 = jnp.asarray(45.0)

    def step(solver):
        return lambda x_, u_: hj.plant_step(solver, plant, x_, u_, t0, 1e-2, args)

    for transform in (jax.jacfwd, jax.jacrev):
        got = transform(step(hj.UnrolledRK4()), argnums=(0, 1))(x, u)
        want = transform(step(hj.RK4(scan_kind="bounded")), argnums=(0, 1))(x, u)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-13)
        assert float(jnp.max(jnp.abs(got[1]))) > 0.0


class _Heun(hj.AbstractUnrolledERK):
    """Heun's second-order method with its embedded Euler estimate: a tableau of the
    user's, unrolled by the same class."""

    tableau: ClassVar[diffrax.ButcherTableau] = diffrax.ButcherTableau(
        a_lower=(np.array([1.0]),),
        b_sol=np.array([0.5, 0.5]),
        b_error=np.array([-0.5, 0.5]),
        c=np.array([1.0]),
    )

    def order(self, terms):
        return 2


def test_a_users_tableau_is_unrolled_and_converges_at_its_order():
    """A subclass with another explicit tableau (Heun) runs in `diffeqsolve` and converges
    at order 2 against the known solution; it equals diffrax's own `Heun` step."""
    term = diffrax.ODETerm(lambda t, y, args: args @ y)
    A = jnp.asarray(_A)
    exact = np.asarray(jax.scipy.linalg.expm(jnp.asarray(_A))) @ _Y0
    hs = (0.05, 0.025, 0.0125)
    errors = [
        float(np.max(np.abs(np.asarray(diffrax.diffeqsolve(
            term, _Heun(), t0=0.0, t1=1.0, dt0=h, y0=jnp.asarray(_Y0), args=A, max_steps=1000,
        ).ys[-1]) - exact)))
        for h in hs
    ]  # fmt: skip
    slope = np.polyfit(np.log(hs), np.log(errors), 1)[0]
    assert 1.9 < slope < 2.1, (slope, errors)
    t0, t1 = jnp.asarray(0.0), jnp.asarray(0.05)
    got = _step(_Heun(), term, t0, t1, jnp.asarray(_Y0), A)[0]
    want = _step(diffrax.Heun(), term, t0, t1, jnp.asarray(_Y0), A)[0]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)


def test_tableau_that_cannot_be_unrolled_is_refused():
    """An FSAL tableau (here diffrax's Tsit5) is refused when the class is defined, with the
    class named."""
    with pytest.raises(ValueError, match="_FSAL.tableau must be explicit, not FSAL"):

        class _FSAL(hj.AbstractUnrolledERK):
            tableau: ClassVar[diffrax.ButcherTableau] = diffrax.Tsit5.tableau

            def order(self, terms):
                return 5
