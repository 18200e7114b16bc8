"""Outer-loop gains from poles, the outer and inner loops, and controllers as classes: the
paper's `FeedbackLinearization` and controllers of one's own through the same loop."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hosmjax as hj


def test_paper_gains_from_poles():
    g = hj.ControllerGains.from_poles()
    np.testing.assert_allclose(g.position, [625.0, 500.0, 150.0, 20.0])
    np.testing.assert_allclose(g.yaw, [25.0, 10.0])
    default = hj.ControllerGains()
    np.testing.assert_allclose(default.position, g.position)


def test_complex_conjugate_poles_accepted():
    g = hj.ControllerGains.from_poles(
        position_poles=[-2 + 1j, -2 - 1j, -3.0, -4.0], yaw_poles=[-1 + 2j, -1 - 2j]
    )
    expected = np.real(np.poly([-2 + 1j, -2 - 1j, -3.0, -4.0]))[1:][::-1]
    np.testing.assert_allclose(g.position, expected, rtol=1e-14)
    np.testing.assert_allclose(g.yaw, [5.0, 2.0], rtol=1e-14)


def test_non_hurwitz_rejected_with_field_name():
    with pytest.raises(ValueError, match="position_poles"):
        hj.ControllerGains.from_poles(position_poles=[-1.0, -2.0, 0.5, -1.0])
    with pytest.raises(ValueError, match="ControllerGains.yaw"):
        hj.ControllerGains(yaw=(-1.0, 2.0))
    with pytest.raises(ValueError, match="yaw_poles must have 2"):
        hj.ControllerGains.from_poles(yaw_poles=[-1.0])


def test_outer_loop_formula():
    g = hj.ControllerGains()
    e = jnp.arange(20.0).reshape(4, 5) * 0.01
    top = jnp.array([1.0, 2.0, 3.0, 4.0])
    zf = jnp.array([0.1, -0.2, 0.3, -0.4])
    v = hj.outer_loop(g, e, top, zf)
    lam = np.array([625.0, 500.0, 150.0, 20.0])
    for k in range(3):
        assert np.isclose(v[k], top[k] - np.dot(lam, e[k, :4]) - zf[k])
    assert np.isclose(v[3], top[3] - 25.0 * e[3, 0] - 10.0 * e[3, 1] - zf[3])


def test_inner_loop_inverts_and_is_nan_free_when_flagged():
    x = hj.hover_state(hj.QuadrotorParams()).at[4].set(0.2).at[5].set(-0.1)
    b, delta = hj.lie_terms(x, hj.QuadrotorParams())
    v = jnp.array([0.5, -0.2, 0.1, 0.3])
    u = hj.inner_loop(b, delta, v, jnp.asarray(True))
    np.testing.assert_allclose(b + delta @ u, v, atol=1e-12)
    singular = jnp.zeros((4, 4))
    u_bad = hj.inner_loop(b, singular, v, jnp.asarray(False))
    assert np.all(np.isfinite(u_bad))


def _input_through_lie_terms(x, v, params, ok):
    """The inner loop's input differentiated through $b$ and the four columns of $\\Delta$."""
    return hj.inner_loop(*hj.lie_terms(x, params), v, ok)


def _input_by_its_rule(x, v, params, ok):
    """The same input as the controller computes it (`linearizing_input`'s derivative)."""
    return hj.linearizing_input(x, v, params, ok, *hj.lie_terms(x, params))


def test_linearizing_input_derivative_equals_ad_through_the_lie_terms():
    """`linearizing_input`'s derivative rule (the solution's derivative, one field along
    $f + g\\bar u$) in reverse mode against forward-mode AD through `lie_terms` and
    `inner_loop`, in the state and the virtual input (the bilinear form $w^T J t$ for a
    random tangent $t$ and cotangent $w$ at each point: two Jacobians that differ give
    different forms for almost every pair); along a tangent of the model's parameters; and
    against central differences. Where `ok` is false the input and its derivative are
    zero."""
    rng = np.random.default_rng(11)
    params = hj.QuadrotorParams(Ix=1.1, Iy=1.3, Iz=1.9)
    hover = np.asarray(hj.hover_state(params))
    xs = jnp.asarray(hover + np.c_[0.3 * rng.standard_normal((5, 12)), 0.4 * np.ones(5),
                                   0.2 * np.ones(5)])  # fmt: skip
    vs = jnp.asarray(rng.standard_normal((5, 4)))
    dxs = jnp.asarray(rng.standard_normal((5, 14))).at[:, 12].set(0.0)
    dvs = jnp.asarray(rng.standard_normal((5, 4)))
    ws = jnp.asarray(rng.standard_normal((5, 4)))
    h = 1e-6

    @jax.jit
    @jax.vmap
    def compare(x, v, dx, dv, w):
        ok = jnp.asarray(True)
        out = {"value": (_input_by_its_rule(x, v, params, ok),
                         _input_through_lie_terms(x, v, params, ok))}  # fmt: skip
        # the rule in reverse mode against AD through the Lie terms in forward mode
        _, pull = jax.vjp(lambda z, y: _input_by_its_rule(z, y, params, ok), x, v)
        gx, gv = pull(w)
        push = jax.jvp(lambda z, y: _input_through_lie_terms(z, y, params, ok), (x, v),
                       (dx, dv))[1]  # fmt: skip
        out["reverse"] = (gx @ dx + gv @ dv, w @ push)
        # and along one tangent of the model's parameters (forward mode, both)
        dp = jax.tree_util.tree_map(lambda a: 0.1 * a, params)
        out["parameters"] = tuple(
            jax.jvp(lambda p, fn=fn: fn(x, v, p, ok), (params,), (dp,))[1]
            for fn in (_input_by_its_rule, _input_through_lie_terms))  # fmt: skip
        tangent = jax.jvp(lambda z: _input_by_its_rule(z, v, params, ok), (x,), (dx,))[1]
        fd = (_input_by_its_rule(x + h * dx, v, params, ok)
              - _input_by_its_rule(x - h * dx, v, params, ok)) / (2 * h)  # fmt: skip
        off = jnp.asarray(False)
        zero = (_input_by_its_rule(x, v, params, off),
                jax.vjp(lambda z, y: _input_by_its_rule(z, y, params, off), x, v)[1](w))
        return out, tangent, fd, zero

    out, tangent, fd, zero = compare(xs, vs, dxs, dvs, ws)
    np.testing.assert_array_equal(*out["value"])  # the same operations
    for mode in ("reverse", "parameters"):
        for g, w in zip(*(jax.tree_util.tree_leaves(t) for t in out[mode]), strict=True):
            assert np.max(np.abs(w)) > 0, mode
            np.testing.assert_allclose(g, w, rtol=0, atol=1e-11 * np.max(np.abs(w)),
                                       err_msg=mode)  # fmt: skip
    np.testing.assert_allclose(tangent, fd, rtol=1e-6,
                               atol=1e-7 * float(jnp.max(jnp.abs(fd))))  # fmt: skip
    assert all(np.all(np.asarray(t) == 0.0) for t in jax.tree_util.tree_leaves(zero))


def test_block_solve_matches_lapack():
    """`solve_decoupling` (block elimination, adjugate) against `np.linalg.solve`: on random
    well-conditioned 4x4 systems and on the quadrotor's Delta at random states."""
    solve_decoupling = hj.solve_decoupling

    rng = np.random.default_rng(3)
    for _ in range(50):
        a = rng.standard_normal((4, 4)) + 3 * np.eye(4)
        r = rng.standard_normal(4)
        want = np.linalg.solve(a, r)
        got = np.asarray(solve_decoupling(jnp.asarray(a), jnp.asarray(r)))
        assert np.max(np.abs(got - want)) <= 1e-12 * np.linalg.cond(a) * np.max(np.abs(want))
    params = hj.QuadrotorParams(Ix=1.0, Iy=1.5, Iz=2.0)
    for _ in range(20):
        x = np.asarray(hj.hover_state(params)) + np.r_[0.3 * rng.standard_normal(12), 0, 0]
        _, delta = hj.lie_terms(jnp.asarray(x), params)
        r = rng.standard_normal(4)
        want = np.linalg.solve(np.asarray(delta), r)
        got = np.asarray(solve_decoupling(delta, jnp.asarray(r)))
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)


class _Wrapped(hj.AbstractController):
    """A controller of one's own that hands every step to the paper's."""

    inner: hj.FeedbackLinearization

    def __call__(self, estimates, reference, disturbance_estimate, x, nominal):
        return self.inner(estimates, reference, disturbance_estimate, x, nominal)

    def inner_state(self, estimates, x, nominal):
        return self.inner.inner_state(estimates, x, nominal)


class _Clipped(hj.AbstractController):
    """A controller of one's own: the paper's, with the virtual input clipped to `bound`."""

    inner: hj.FeedbackLinearization
    bound: jax.Array

    def __call__(self, estimates, reference, disturbance_estimate, x, nominal):
        a = self.inner(estimates, reference, disturbance_estimate, x, nominal)
        v = jnp.clip(a.virtual_input, -self.bound, self.bound)
        ok = a.ok
        b, delta = hj.lie_terms(a.inner_state, nominal)
        return hj.ControlAction(virtual_input=v, inputs=hj.inner_loop(b, delta, v, ok), ok=ok,
                                inner_state=a.inner_state)  # fmt: skip


def test_controllers_of_ones_own_run_through_the_loop():
    """A wrapper of the paper's controller gives the paper's loop bitwise (states, inputs, the
    logged inner-loop state); a controller that clips the virtual input runs through the same
    loop and differs exactly where the clip acts; gains files refuse a loop they cannot set."""
    case = hj.paper_case("c")
    cfg = hj.SimulationConfig(dt=2e-3, duration=1.0, log_every=5)
    paper = hj.paper_loop()
    run = jax.jit(hj.simulate, static_argnums=2)
    ref = run(paper, case, cfg)
    wrapped = eqx.tree_at(lambda lp: lp.controller, paper, _Wrapped(inner=paper.controller))
    same = run(wrapped, case, cfg)
    for name in ("state", "inputs", "inner_state", "virtual_input"):
        np.testing.assert_array_equal(getattr(same.trajectory, name),
                                      getattr(ref.trajectory, name), err_msg=name)  # fmt: skip
    v = np.asarray(ref.trajectory.virtual_input)
    loose = _Clipped(inner=paper.controller, bound=jnp.asarray(2.0 * np.abs(v).max()))
    tight = _Clipped(inner=paper.controller, bound=jnp.asarray(0.5 * np.abs(v).max()))
    np.testing.assert_array_equal(
        run(eqx.tree_at(lambda lp: lp.controller, paper, loose), case, cfg).trajectory.state,
        ref.trajectory.state)  # fmt: skip
    clipped = run(eqx.tree_at(lambda lp: lp.controller, paper, tight), case, cfg)
    assert np.all(np.abs(clipped.trajectory.virtual_input) <= float(tight.bound))
    assert not np.allclose(clipped.trajectory.state, ref.trajectory.state)
    with pytest.raises(TypeError, match="the paper's controller .FeedbackLinearization."):
        hj.TunableGains.paper().apply(wrapped)
