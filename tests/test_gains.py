"""Tunable gains: parameterisation (shared and per axis), records (gains files), and the loop
they build."""

import json

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

import hosmjax as hj


def test_paper_gains_give_the_paper_design():
    g = hj.TunableGains.paper()
    loop = g.apply(hj.paper_loop())
    lam = loop.controller.gains
    np.testing.assert_allclose(lam.position, [625.0, 500.0, 150.0, 20.0], rtol=1e-12)
    np.testing.assert_allclose(lam.yaw, [25.0, 10.0], rtol=1e-12)
    np.testing.assert_allclose(loop.observer.gamma, [3.0, 2.5, 1.5, 1.5], rtol=1e-14)
    np.testing.assert_allclose(loop.observer.alpha, [1.1, 1.1], rtol=1e-14)
    back = hj.TunableGains.from_dict(g.to_dict())
    for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(back), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-14)


def test_poles_to_gains_is_the_polynomial_of_the_poles():
    rng = np.random.default_rng(1)
    poles = -rng.uniform(0.5, 9.0, size=(5, 4))
    lam = hj.poles_to_gains(poles)
    for p, c in zip(poles, lam, strict=True):
        np.testing.assert_allclose(c, np.poly(p)[1:][::-1], rtol=1e-12)


def test_routh_parameters_cover_the_hurwitz_polynomials():
    """Positive Routh parameters give Hurwitz polynomials and back (the paper's (s + 5)^4
    included, whose repeated root is no special point of this parameterisation), and a
    polynomial that is not Hurwitz has none."""
    c = hj.routh_parameters([625.0, 500.0, 150.0, 20.0])
    np.testing.assert_allclose(c, [0.05, 0.16, 0.3125, 0.64], rtol=1e-14)  # by hand
    np.testing.assert_allclose(hj.hurwitz_coefficients(c), [625.0, 500.0, 150.0, 20.0],
                               rtol=1e-13)  # fmt: skip
    rng = np.random.default_rng(2)
    for n in (1, 2, 3, 4, 5):
        for _ in range(20):
            c = np.exp(rng.normal(scale=1.5, size=n))
            a = np.asarray(hj.hurwitz_coefficients(c))
            roots = np.roots(np.concatenate([[1.0], a[::-1]]))
            assert np.all(roots.real < 0), (c, roots)
            np.testing.assert_allclose(hj.routh_parameters(a), c, rtol=1e-8)
    with pytest.raises(ValueError, match="lambda_x must be the coefficients of a Hurwitz"):
        hj.routh_parameters([625.0, 500.0, -150.0, 20.0], "lambda_x")
    # the Jacobian of the coefficients in the Routh parameters is regular at (s + 5)^4, while
    # the one in the poles is singular there (a repeated root)
    jac = jax.jacfwd(lambda r: hj.hurwitz_coefficients(jnp.exp(r)))(jnp.log(c := jnp.asarray(
        hj.routh_parameters([625.0, 500.0, 150.0, 20.0]))))  # fmt: skip
    assert abs(np.linalg.det(np.asarray(jac))) > 1e-6 * np.prod(np.abs(np.asarray(jac)).max(1))
    del c


def test_per_axis_gains_round_trip_and_count():
    g = hj.TunableGains.paper().per_axis()
    assert g.is_per_axis
    params, _ = eqx.partition(g, hj.tune_mask(filter_time_constant=True))
    flat, _ = jax.flatten_util.ravel_pytree(params)
    # gamma 3 x 3 + 1, alpha 3 + 1, filter 4, position controller 3 x 4, yaw controller 2
    assert flat.size == 32
    d = g.to_dict()
    assert set(d["gamma"]) == {"x", "y", "z", "psi"}
    assert set(d["lambda_position"]) == {"x", "y", "z"} == set(d["position_poles"])
    back = hj.TunableGains.from_dict(json.loads(json.dumps(d)))
    for a, b in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(back), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-14)
    shared = hj.TunableGains.paper()
    assert set(shared.to_dict()) == set(d)
    assert isinstance(shared.to_dict()["gamma"], list)


def test_every_candidate_is_hurwitz_and_positive():
    rng = np.random.default_rng(0)
    for g in (hj.TunableGains.paper(), hj.TunableGains.paper().per_axis()):
        flat, unravel = jax.flatten_util.ravel_pytree(g)
        for _ in range(10):
            cand = unravel(flat + jnp.asarray(rng.normal(scale=2.0, size=flat.shape)))
            loop = cand.apply(hj.paper_loop())
            rows = np.atleast_2d(np.asarray(loop.controller.gains.position))
            for coeffs in (*rows, np.asarray(loop.controller.gains.yaw)):
                roots = np.roots(np.concatenate([[1.0], coeffs[::-1]]))
                assert np.all(roots.real < 0)
            assert np.all(np.asarray(loop.observer.position_gains) > 0)
            assert np.all(np.asarray(loop.observer.filter_time_constant) > 0)


def test_bad_gains_rejected_with_name():
    with pytest.raises(ValueError, match="position_poles"):
        hj.TunableGains.from_values(position_poles=(-1.0, -2.0, 3.0, -1.0))
    with pytest.raises(ValueError, match="lambda_position"):
        hj.TunableGains.from_values(lambda_position=(625.0, 500.0, -150.0, 20.0))
    with pytest.raises(ValueError, match="gamma"):
        hj.TunableGains.from_values(gamma=(1.0, -1.0, 1.0, 1.0))
    d = hj.TunableGains.paper().to_dict()
    with pytest.raises(ValueError, match="unknown keys \\['gamma_x'\\]"):
        hj.TunableGains.from_dict({**d, "gamma_x": 1.0})
    with pytest.raises(ValueError, match="lacks the keys \\['alpha'\\]"):
        hj.TunableGains.from_dict({k: v for k, v in d.items() if k != "alpha"})
    with pytest.raises(ValueError, match="lambda_position is not the polynomial of position_p"):
        hj.TunableGains.from_dict({**d, "lambda_position": [600.0, 500.0, 150.0, 20.0]})
    # the earlier files, with poles only, are read as they were
    old = {k: v for k, v in d.items() if not k.startswith("lambda")}
    old["position_poles"] = [-4.0, -4.5, -5.5, -6.0]
    g = hj.TunableGains.from_dict(old)
    np.testing.assert_allclose(g.lambda_position[0], np.poly([-4.0, -4.5, -5.5, -6.0])[1:][::-1],
                               rtol=1e-12)  # fmt: skip
    # complex poles are written as [re, im] pairs and read back
    g = hj.TunableGains.from_values(position_poles=[-2 + 1j, -2 - 1j, -3.0, -4.0])
    rec = json.loads(json.dumps(g.to_dict()))
    assert [-2.0, 1.0] in [[round(x, 9) for x in p] for p in rec["position_poles"]
                           if isinstance(p, list)]  # fmt: skip
    np.testing.assert_allclose(hj.TunableGains.from_dict(rec).lambda_position, g.lambda_position,
                               rtol=1e-12)  # fmt: skip
    with pytest.raises(ValueError, match="gains.gamma must have 4 entries"):
        hj.TunableGains.from_dict({**d, "gamma": [1.0, 2.0]})
    with pytest.raises(ValueError, match="gains.alpha.psi"):
        hj.TunableGains.from_dict({**d, "alpha": {"x": 1.0, "y": 1.0, "z": 1.0, "psi": [1, 2]}})


def test_load_gains_names_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_bytes(b"\xff\xfe{")
    with pytest.raises(ValueError, match="bad.json is not UTF-8"):
        hj.load_gains(bad)
    bad.write_text("{")
    with pytest.raises(ValueError, match="bad.json is not valid JSON"):
        hj.load_gains(bad)
    with pytest.raises(ValueError, match="cannot read the gains file"):
        hj.load_gains(tmp_path / "missing.json")


def test_loop_gains_build_the_same_loop_as_apply():
    """`loop_from_gains(loop_gains(record))` (the Monte Carlo path) and `TunableGains.apply`
    give bitwise the same simulation, shared or per axis."""
    rng = np.random.default_rng(3)
    base = hj.paper_loop()
    case = hj.paper_case("b")
    # one program for loops of one structure; with the shared gains it is the program of
    # the single-case runs in tests/test_simulation.py (same configuration and case structure)
    cfg = hj.SimulationConfig(dt=1e-3, duration=0.2, log_every=20)
    run = jax.jit(hj.simulate, static_argnums=2)
    for g in (hj.TunableGains.paper(), hj.TunableGains.paper().per_axis()):
        flat, unravel = jax.flatten_util.ravel_pytree(g)
        g = unravel(flat + jnp.asarray(rng.normal(scale=0.2, size=flat.shape)))
        a = run(g.apply(base), case, cfg)
        b = run(hj.loop_from_gains(base, hj.loop_gains(g)), case, cfg)
        np.testing.assert_array_equal(a.trajectory.state, b.trajectory.state)
        # a record read back gives the same values to the last bits of the log coordinates
        values = hj.loop_gains(json.loads(json.dumps(g.to_dict())))
        for k, v in hj.loop_gains(g).items():
            np.testing.assert_allclose(values[k], v, rtol=1e-13)


def test_pole_sign_errors_say_which_convention_each_file_uses(tmp_path):
    """A gains file lists the poles (negative); a study file the poles' speeds (positive):
    each error says so."""
    d = hj.TunableGains.paper().to_dict()
    d["position_poles"] = [5.0, 5.0, 5.0, 5.0]
    path = tmp_path / "positive.json"
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="negative for a stable loop.*position_pole"):
        hj.load_gains(path)
    with pytest.raises(ValueError, match=r"speed p > 0 of the poles at -p"):
        hj.parse_study("[study]\ncases = 1\n[controller]\nposition_pole = -5.0\n")
